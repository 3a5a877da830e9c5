# DexMoDE on a cluster: the same services as docker-compose.yml. `kubectl apply -k deploy/k8s/overlays/cpu` (or gpu).
# Needs a Secret `dexmode` first (README "Kubernetes"): redis-password (required), vla-token, copilot-token,
# robot-token, teleop-token (optional; unset = no auth). A ConfigMap `teleop-calibration` is optional.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: dexmode
labels:
  - pairs: { app.kubernetes.io/part-of: dexmode }
resources:
  - namespace.yaml
  - redis.yaml
  - vla-server.yaml
  - copilot-server.yaml
  - robot-gateway.yaml
  - teleop-gateway.yaml
