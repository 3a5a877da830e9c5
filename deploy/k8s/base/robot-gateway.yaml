# One gateway per robot (it owns that robot's 50 Hz loop): a single replica, replaced (never two at once).
# Another robot is another copy of this Deployment with its own name, robot id and backend.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: robot-gateway-robot0
spec:
  replicas: 1
  strategy: { type: Recreate }
  selector:
    matchLabels: { app: robot-gateway, robot: robot0 }
  template:
    metadata:
      labels: { app: robot-gateway, robot: robot0 }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: robot-gateway
          image: dexmode/robot_gateway:latest
          command: ["dexmode", "serve", "robot", "--backend", "mujoco", "--scene", "tabletop",
                    "--port", "8080", "--grpc-port", "50071",
                    "--vla-target", "dns:///vla-server:50051", "--copilot-target", "dns:///copilot-server:50061"]
          env:
            - { name: DEXMODE_ROBOT_ROBOT_ID, value: robot0 }
            - { name: MUJOCO_GL, value: egl }
            - name: REDIS_PASSWORD
              valueFrom: { secretKeyRef: { name: dexmode, key: redis-password } }
            - { name: REDIS_URL, value: "redis://:$(REDIS_PASSWORD)@redis:6379/0" }
            - name: DEXMODE_ROBOT_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: robot-token, optional: true } }
            - name: DEXMODE_VLA_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: vla-token, optional: true } }
            - name: DEXMODE_COPILOT_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: copilot-token, optional: true } }
            - { name: DEXMODE_LOG_FORMAT, value: json }
          ports:
            - { name: http, containerPort: 8080 }
            - { name: teleop, containerPort: 50071 }
          readinessProbe:
            httpGet: { path: /readyz, port: http }
            periodSeconds: 2
          livenessProbe:
            httpGet: { path: /healthz, port: http }
            periodSeconds: 10
          resources:
            requests: { cpu: "2", memory: 2Gi }
            limits: { cpu: "3", memory: 4Gi }
---
apiVersion: v1
kind: Service
metadata:
  name: robot-gateway-robot0
spec:
  selector: { app: robot-gateway, robot: robot0 }
  ports:
    - { name: http, port: 8080, targetPort: http }
    - { name: teleop, port: 50071, targetPort: teleop }
