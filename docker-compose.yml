# DexMoDE deployment: the single source of truth for what runs (DESIGN §9).
# `docker compose up` runs it in containers on any host (the VLA on the CPU); add `-f docker-compose.gpu.yml`
# for GPU VLA servers. `dexmode up` runs the same commands as local processes (other services' host names
# resolve to 127.0.0.1 there, and `redis` is the embedded store when REDIS_URL is unset).
# Containers need REDIS_PASSWORD (in the environment or .env); tokens are optional (unset: no auth).
# `docker compose --profile monitoring up` adds Prometheus (:9090) and Grafana (:3000, the DexMoDE dashboard);
# without the profile they do not run, and `dexmode up` never runs them.

x-common-env: &common-env
  REDIS_URL: ${REDIS_URL:-redis://:${REDIS_PASSWORD:-}@redis:6379/0}
  DEXMODE_LOG_FORMAT: ${DEXMODE_LOG_FORMAT:-json}
  OMP_NUM_THREADS: ${OMP_NUM_THREADS:-1}
  # TLS on every gRPC surface when set: a directory with ca.pem, cert.pem, key.pem (`dexmode tls init`),
  # mounted at the same path in every container (see README)
  DEXMODE_TLS_DIR: ${DEXMODE_TLS_DIR:-}

services:
  redis:
    image: redis:7.2-alpine
    # Not published: only the services reach it, with the password; the AOF lives in a named volume.
    command: ["redis-server", "--save", "", "--appendonly", "yes", "--port", "6379", "--dir", "/data",
              "--requirepass", "${REDIS_PASSWORD:?set REDIS_PASSWORD (environment or .env)}"]
    environment:
      REDISCLI_AUTH: ${REDIS_PASSWORD:-}
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "-p", "6379", "ping"]
      interval: 2s
      timeout: 2s
      retries: 30

  vla_server:
    build: { context: ., dockerfile: docker/vla_server.Dockerfile }
    image: dexmode/vla_server:latest
    command: ["dexmode", "serve", "vla", "--preset", "${VLA_PRESET:-mini}", "--checkpoint", "${VLA_CHECKPOINT:-services/vla_server/checkpoints/demo}",
              "--port", "50051", "--metrics-port", "9101", "--threads", "1"]
    environment:
      <<: *common-env
      DEXMODE_VLA_DEVICE: ${VLA_DEVICE:-cpu}
      DEXMODE_VLA_TOKEN: ${DEXMODE_VLA_TOKEN:-}
    expose: ["50051", "9101"]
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
      DEXMODE_COPILOT_TOKEN: ${DEXMODE_COPILOT_TOKEN:-}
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
      # its own REST/Teleop token, and the servers' tokens (it is their client)
      DEXMODE_ROBOT_TOKEN: ${DEXMODE_ROBOT_TOKEN:-}
      DEXMODE_VLA_TOKEN: ${DEXMODE_VLA_TOKEN:-}
      DEXMODE_COPILOT_TOKEN: ${DEXMODE_COPILOT_TOKEN:-}
    # published on the host's loopback only (DEXMODE_BIND=0.0.0.0 to serve a lab network)
    ports: ["${DEXMODE_BIND:-127.0.0.1}:8080:8080", "${DEXMODE_BIND:-127.0.0.1}:50071:50071"]
    depends_on:
      redis: { condition: service_healthy }
      vla_server: { condition: service_healthy }
      copilot_server: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "dexmode", "health", "http", "http://127.0.0.1:8080/readyz"]
      interval: 2s
      timeout: 5s
      retries: 60

  teleop_gateway:
    build: { context: ., dockerfile: docker/teleop_gateway.Dockerfile }
    image: dexmode/teleop_gateway:latest
    command: ["dexmode", "serve", "teleop", "--port", "8090", "--grpc-port", "50081",
              "--robot-url", "http://robot_gateway:8080", "--robot-grpc", "robot_gateway:50071"]
    environment:
      <<: *common-env
      # its own device/view token, and the robot gateway's (it is its client)
      DEXMODE_TELEOP_TOKEN: ${DEXMODE_TELEOP_TOKEN:-}
      DEXMODE_ROBOT_TOKEN: ${DEXMODE_ROBOT_TOKEN:-}
      # per-operator calibration files (`dexmode teleop calibrate`); empty: $DEXMODE_DATA_DIR/teleop/calibration
      DEXMODE_TELEOP_CALIBRATION_DIR: ${DEXMODE_TELEOP_CALIBRATION_DIR:-}
    # devices and the VR view: the host's loopback only unless DEXMODE_BIND says otherwise
    ports: ["${DEXMODE_BIND:-127.0.0.1}:8090:8090", "${DEXMODE_BIND:-127.0.0.1}:50081:50081"]
    depends_on:
      robot_gateway: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "dexmode", "health", "http", "http://127.0.0.1:8090/readyz"]
      interval: 2s
      timeout: 5s
      retries: 60

  # --- monitoring (profile): deploy/monitoring/ ---------------------------------------------------------
  prometheus:
    image: prom/prometheus:v2.55.1
    profiles: [monitoring]
    command: ["--config.file=/etc/prometheus/prometheus.yml", "--storage.tsdb.path=/prometheus",
              "--storage.tsdb.retention.time=15d"]
    volumes: ["./deploy/monitoring/prometheus.yml:/etc/prometheus/prometheus.yml:ro", "prometheus-data:/prometheus"]
    ports: ["${DEXMODE_BIND:-127.0.0.1}:9090:9090"]
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 5s
      retries: 30

  grafana:
    image: grafana/grafana:11.3.0
    profiles: [monitoring]
    environment:
      # anyone who reaches the port may view (the host's loopback unless DEXMODE_BIND says otherwise)
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      # unset: Grafana's admin/admin, which it asks to change at the first login
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/dexmode.json
    volumes:
      - ./deploy/monitoring/grafana/datasources.yml:/etc/grafana/provisioning/datasources/dexmode.yml:ro
      - ./deploy/monitoring/grafana/dashboards.yml:/etc/grafana/provisioning/dashboards/dexmode.yml:ro
      - ./deploy/monitoring/dashboards:/var/lib/grafana/dashboards:ro
      - grafana-data:/var/lib/grafana
    ports: ["${DEXMODE_BIND:-127.0.0.1}:3000:3000"]
    depends_on:
      prometheus: { condition: service_healthy }
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 5s
      timeout: 5s
      retries: 30

volumes:
  redis-data:
  prometheus-data:
  grafana-data:
