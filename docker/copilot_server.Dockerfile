# IMCopilot server: small MLP policies, CPU torch is enough.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /app
# Dependencies first (torch is its CPU build), each at its locked version and hash.
COPY requirements/copilot.lock /tmp/requirements.lock
RUN pip install --require-hashes --no-deps -r /tmp/requirements.lock \
        --extra-index-url https://download.pytorch.org/whl/cpu \
    && rm /tmp/requirements.lock
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
RUN pip install --no-deps . && useradd --system --uid 10001 --no-create-home dexmode
USER 10001
EXPOSE 50061 9102
HEALTHCHECK --interval=5s --timeout=5s CMD ["dexmode", "health", "grpc", "127.0.0.1:50061"]
CMD ["dexmode", "serve", "copilot", "--port", "50061"]
