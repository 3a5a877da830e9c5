# Robot gateway: control loop + REST + MuJoCo backend. The image carries no deep-learning framework.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 MUJOCO_GL=egl
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
RUN pip install --no-cache-dir '.[gateway]'
EXPOSE 8080 50071
HEALTHCHECK --interval=5s --timeout=5s CMD dexmode health http http://127.0.0.1:8080/readyz
CMD ["dexmode", "serve", "robot", "--backend", "mujoco", "--port", "8080"]
