# IMCopilot server: small MLP policies, CPU torch is enough.
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md docker-compose.yml ./
COPY services ./services
COPY sim ./sim
COPY dexmode ./dexmode
RUN pip install --no-cache-dir 'torch>=2.4,<2.15' --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir '.[copilot]'
EXPOSE 50061 9102
HEALTHCHECK --interval=5s --timeout=5s CMD dexmode health grpc 127.0.0.1:50061
CMD ["dexmode", "serve", "copilot", "--port", "50061"]
