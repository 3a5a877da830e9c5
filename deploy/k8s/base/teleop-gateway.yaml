# One teleop gateway per robot (one operator station operates a robot): a single replica, replaced (never two at
# once), the client of that robot's gateway. Another robot's station is another copy pointing at its gateway.
# Operator calibrations come from an optional ConfigMap `teleop-calibration` (one `<operator>.json` per key, from
# `dexmode teleop calibrate`), read-only; without it every operator gets the identity.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: teleop-gateway-robot0
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector:
    matchLabels: { app: teleop-gateway, robot: robot0 }
  template:
    metadata:
      labels: { app: teleop-gateway, robot: robot0 }
      annotations: { prometheus.io/scrape: "true", prometheus.io/port: "8090" }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: teleop-gateway
          image: dexmode/teleop_gateway:latest
          command: ["dexmode", "serve", "teleop", "--port", "8090", "--grpc-port", "50081",
                    "--robot-url", "http://robot-gateway-robot0:8080", "--robot-grpc", "robot-gateway-robot0:50071"]
          env:
            # its own device/view token, and the robot gateway's (it is its client)
            - name: DEXMODE_TELEOP_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: teleop-token, optional: true } }
            - name: DEXMODE_ROBOT_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: robot-token, optional: true } }
            - { name: DEXMODE_TELEOP_CALIBRATION_DIR, value: /etc/dexmode/calibration }
            - { name: DEXMODE_LOG_FORMAT, value: json }
          ports:
            - { name: http, containerPort: 8090 }
            - { name: grpc, containerPort: 50081 }
          readinessProbe:
            httpGet: { path: /readyz, port: http }
            periodSeconds: 2
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 10
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { cpu: "2", memory: 1Gi }
          volumeMounts: [{ name: calibration, mountPath: /etc/dexmode/calibration, readOnly: true }]
      volumes:
        - name: calibration
          configMap: { name: teleop-calibration, optional: true }
---
apiVersion: v1
kind: Service
metadata:
  name: teleop-gateway-robot0
spec:
  selector: { app: teleop-gateway, robot: robot0 }
  ports:
    - { name: http, port: 8090, targetPort: http }  # the devices' WebSocket and the VR view
    - { name: grpc, port: 50081, targetPort: grpc }
