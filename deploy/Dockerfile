# One image for every vtwin service; the service is chosen by the command (see compose.yaml).
# CPU onnxruntime only; no torch, no SUMO (build sites and videos with `vtwin twin` outside).
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    VTWIN_MODEL=/app/models/vtwin-detector.onnx

WORKDIR /app
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY twin ./twin
COPY training ./training
COPY benchmarks ./benchmarks
COPY models ./models
# Zenoh configs (plain and TLS) for --zenoh-config / $VTWIN_ZENOH_CONFIG.
COPY deploy/zenoh /etc/vtwin/zenoh
# Editable, so the committed model next to the sources is found as in a checkout.
RUN pip install -e . && useradd --create-home vtwin
USER vtwin
ENTRYPOINT []
CMD ["vtwin", "--help"]
