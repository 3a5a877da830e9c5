# DexMoDE deployment: the single source of truth for what runs (DESIGN §9).
# `docker compose up` runs it in containers; `dexmode up` runs the same commands as local processes
# (other services' host names resolve to 127.0.0.1 there, and `redis` is embedded when REDIS_URL is unset).

x-common-env: &common-env
  REDIS_URL: ${REDIS_URL:-redis://redis:6379/0}
  DEXMODE_LOG_FORMAT: ${DEXMODE_LOG_FORMAT:-json}
  OMP_NUM_THREADS: ${OMP_NUM_THREADS:-1}

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--save", "", "--appendonly", "yes", "--port", "6379"]
    ports: ["6379:6379"]
    healthcheck:
      test: ["CMD", "redis-cli", "-p", "6379", "ping"]
      interval: 2s
      timeout: 2s
      retries: 30

  vla_server:
    build: { context: ., dockerfile: docker/vla_server.Dockerfile }
    image: dexmode/vla_server:latest
    command: ["dexmode", "serve", "vla", "--preset", "${VLA_PRESET:-tiny}", "--checkpoint", "${VLA_CHECKPOINT:-services/vla_server/checkpoints/demo_tiny}",
              "--port", "50051", "--metrics-port", "9101", "--device", "${VLA_DEVICE:-cpu}", "--threads", "1"]
    environment:
      <<: *common-env
      DEXMODE_VLA_TOKEN: ${DEXMODE_VLA_TOKEN:-}
    expose: ["50051", "9101"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "dexmode", "health", "grpc", "127.0.0.1:50051"]
      interval: 2s
      timeout: 5s
      retries: 90
      start_period: 10s

  copilot_server:
    build: { context: ., dockerfile: docker/copilot_server.Dockerfile }
    image: dexmode/copilot_server:latest
    command: ["dexmode", "serve", "copilot", "--port", "50061", "--metrics-port", "9102"]
    environment:
      <<: *common-env
    expose: ["50061", "9102"]
    healthcheck:
      test: ["CMD", "dexmode", "health", "grpc", "127.0.0.1:50061"]
      interval: 2s
      timeout: 5s
      retries: 60

  robot_gateway:
    build: { context: ., dockerfile: docker/robot_gateway.Dockerfile }
    image: dexmode/robot_gateway:latest
    command: ["dexmode", "serve", "robot", "--backend", "${ROBOT_BACKEND:-mujoco}", "--scene", "${ROBOT_SCENE:-tabletop}",
              "--port", "8080", "--grpc-port", "50071",
              "--vla-target", "dns:///vla_server:50051", "--copilot-target", "dns:///copilot_server:50061"]
    environment:
      <<: *common-env
      MUJOCO_GL: egl
    ports: ["8080:8080", "50071:50071"]
    depends_on:
      redis: { condition: service_healthy }
      vla_server: { condition: service_healthy }
      copilot_server: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "dexmode", "health", "http", "http://127.0.0.1:8080/readyz"]
      interval: 2s
      timeout: 5s
      retries: 60
