# Teleop gateway: operator devices in (WebSocket, gRPC), feedback and the VR view out. Common code only: no sim,
# no deep-learning framework.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# Dependencies first, each at its locked version and hash: editing the source does not reinstall them.
COPY requirements/teleop.lock /tmp/requirements.lock
RUN pip install --require-hashes --no-deps -r /tmp/requirements.lock && rm /tmp/requirements.lock
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY dexmode ./dexmode
RUN pip install --no-deps . && useradd --system --uid 10001 --no-create-home dexmode
USER 10001
EXPOSE 8090 50081
HEALTHCHECK --interval=5s --timeout=5s CMD ["dexmode", "health", "http", "http://127.0.0.1:8090/readyz"]
CMD ["dexmode", "serve", "teleop", "--port", "8090", "--grpc-port", "50081"]
