# VLA servers on GPUs, one per pod (the NVIDIA device plugin serves nvidia.com/gpu); the rest stays on CPUs.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources: [../../base]
patches:
  - target: { kind: Deployment, name: vla-server }
    patch: |-
      - op: replace
        path: /spec/template/spec/containers/0/env/0/value
        value: cuda
      - op: add
        path: /spec/template/spec/containers/0/resources/limits/nvidia.com~1gpu
        value: 1
      - op: add
        path: /spec/template/spec/tolerations
        value: [{ key: nvidia.com/gpu, operator: Exists, effect: NoSchedule }]
