# MoDE-VLA server: CUDA base, torch with CUDA, one process per GPU.
FROM nvidia/cuda:12.4.1-cudnn-runtime-ubuntu22.04
ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1
RUN apt-get update && apt-get install -y --no-install-recommends python3.11 python3.11-venv python3-pip \
    && rm -rf /var/lib/apt/lists/* && python3.11 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /app
COPY pyproject.toml README.md ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
COPY docker-compose.yml ./
RUN pip install --no-cache-dir 'torch>=2.4,<2.15' --index-url https://download.pytorch.org/whl/cu124 \
    && pip install --no-cache-dir '.[vla]'
EXPOSE 50051 9101
HEALTHCHECK --interval=5s --timeout=5s --start-period=30s CMD dexmode health grpc 127.0.0.1:50051
CMD ["dexmode", "serve", "vla", "--port", "50051", "--device", "cuda"]
