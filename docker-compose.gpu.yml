# GPU VLA servers, one GPU each: docker compose -f docker-compose.yml -f docker-compose.gpu.yml up
# (needs the NVIDIA container toolkit; --scale vla_server=N takes N GPUs).
services:
  vla_server:
    environment:
      DEXMODE_VLA_DEVICE: cuda
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
