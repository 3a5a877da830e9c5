# IMCopilot skills: small CPU policies.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: copilot-server
spec:
  replicas: 1
  selector:
    matchLabels: { app: copilot-server }
  template:
    metadata:
      labels: { app: copilot-server }
      annotations: { prometheus.io/scrape: "true", prometheus.io/port: "9102" }
    spec:
      securityContext: { runAsNonRoot: true, runAsUser: 10001 }
      containers:
        - name: copilot-server
          image: dexmode/copilot_server:latest
          command: ["dexmode", "serve", "copilot", "--port", "50061", "--metrics-port", "9102"]
          env:
            - name: DEXMODE_COPILOT_TOKEN
              valueFrom: { secretKeyRef: { name: dexmode, key: copilot-token, optional: true } }
            - { name: DEXMODE_LOG_FORMAT, value: json }
          ports:
            - { name: grpc, containerPort: 50061 }
            - { name: metrics, containerPort: 9102 }
          readinessProbe:
            grpc: { port: 50061 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50061 }
            initialDelaySeconds: 20
            periodSeconds: 10
          resources:
            requests: { cpu: 500m, memory: 1Gi }
            limits: { cpu: "2", memory: 2Gi }
---
apiVersion: v1
kind: Service
metadata:
  name: copilot-server
spec:
  clusterIP: None
  selector: { app: copilot-server }
  ports: [{ name: grpc, port: 50061, targetPort: grpc }]
