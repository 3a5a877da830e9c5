# MoDE-VLA servers: replicas behind a headless Service, so the gateway's `dns:///` target balances across pods
# client-side (round-robin); an autoscaler follows the servers' queue depth (a Prometheus adapter serves it).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: vla-server
spec:
  replicas: 1
  selector:
    matchLabels: { app: vla-server }
  template:
    metadata:
      labels: { app: vla-server }
      annotations: { prometheus.io/scrape: "true", prometheus.io/port: "9101" }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: vla-server
          image: dexmode/vla_server:latest
          command: ["dexmode", "serve", "vla", "--port", "50051", "--metrics-port", "9101", "--threads", "2"]
          env:
            - { name: DEXMODE_VLA_DEVICE, value: cpu }
            - { name: DEXMODE_VLA_CHECKPOINT, value: services/vla_server/checkpoints/demo }
            - name: DEXMODE_VLA_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: vla-token, optional: true } }
            - { name: DEXMODE_LOG_FORMAT, value: json }
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: metrics, containerPort: 9101 }
          readinessProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50051 }
            initialDelaySeconds: 30
            periodSeconds: 10
          resources:
            requests: { cpu: "2", memory: 4Gi }
            limits: { cpu: "4", memory: 8Gi }
---
apiVersion: v1
kind: Service
metadata:
  name: vla-server
spec:
  clusterIP: None  # headless: DNS answers every ready pod, the gRPC client balances
  selector: { app: vla-server }
  ports: [{ name: grpc, port: 50051, targetPort: grpc }]
---
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: vla-server
spec:
  scaleTargetRef: { apiVersion: apps/v1, kind: Deployment, name: vla-server }
  minReplicas: 1
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric: { name: dexmode_vla_queue_depth }
        target: { type: AverageValue, averageValue: "4" }
