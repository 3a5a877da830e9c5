# MoDE-VLA server: one process per GPU. The torch wheel from the package index carries its own CUDA libraries,
# so the base is a slim Python (the host's NVIDIA driver comes in through the container toolkit).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
COPY requirements/vla-cuda.lock /tmp/requirements.lock
RUN pip install --require-hashes --no-deps -r /tmp/requirements.lock && rm /tmp/requirements.lock
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
RUN pip install --no-deps . && useradd --system --uid 10001 --no-create-home dexmode
USER 10001
EXPOSE 50051 9101
HEALTHCHECK --interval=5s --timeout=5s --start-period=30s CMD ["dexmode", "health", "grpc", "127.0.0.1:50051"]
CMD ["dexmode", "serve", "vla", "--port", "50051", "--device", "cuda"]
