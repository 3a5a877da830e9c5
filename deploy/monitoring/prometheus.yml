# Prometheus for the compose fleet (`docker compose --profile monitoring up`): every service's /metrics.
# Targets are compose service names. The VLA servers are found by DNS, so each replica of
# `--scale vla_server=N` is scraped on its own. With DEXMODE_ROBOT_TOKEN set, the robot gateway's /metrics
# needs it too: add `authorization: {credentials_file: /etc/prometheus/robot_token}` to its job and mount the file.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: robot_gateway
    static_configs:
      - targets: ["robot_gateway:8080"]

  - job_name: vla_server
    dns_sd_configs:
      - names: ["vla_server"]
        type: A
        port: 9101
        refresh_interval: 15s

  - job_name: copilot_server
    static_configs:
      - targets: ["copilot_server:9102"]

  - job_name: teleop_gateway
    static_configs:
      - targets: ["teleop_gateway:8090"]
