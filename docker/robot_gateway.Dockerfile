# Robot gateway: control loop + REST + MuJoCo backend. The image carries no deep-learning framework.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 MUJOCO_GL=egl PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
# Dependencies first, each at its locked version and hash: editing the source does not reinstall them.
COPY requirements/gateway.lock /tmp/requirements.lock
RUN pip install --require-hashes --no-deps -r /tmp/requirements.lock && rm /tmp/requirements.lock
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
RUN pip install --no-deps . && useradd --system --uid 10001 --no-create-home dexmode
USER 10001
EXPOSE 8080 50071
HEALTHCHECK --interval=5s --timeout=5s CMD ["dexmode", "health", "http", "http://127.0.0.1:8080/readyz"]
CMD ["dexmode", "serve", "robot", "--backend", "mujoco", "--port", "8080"]
