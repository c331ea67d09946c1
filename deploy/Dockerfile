# One image for every vtwin service; the service is chosen by the command (see compose.yaml).
# CPU onnxruntime only; no torch, no SUMO, no plotting (build sites and videos with `vtwin twin`
# outside). A plain (non-editable) install: the committed model ships inside the package.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /src
COPY pyproject.toml README.md ./
COPY models ./models
COPY common ./common
COPY twin ./twin
COPY services ./services
COPY harness ./harness
COPY survey ./survey
COPY training ./training
COPY benchmarks ./benchmarks
COPY cli ./cli
# Zenoh configs (plain and TLS) for --zenoh-config / $VTWIN_ZENOH_CONFIG.
COPY deploy/zenoh /etc/vtwin/zenoh
# /data belongs to the service user: a named volume mounted there starts as a copy of it, so
# the logger can write its database.
RUN pip install . && rm -rf /src/build && useradd --create-home vtwin \
    && mkdir /data && chown vtwin:vtwin /data
WORKDIR /home/vtwin
USER vtwin
ENTRYPOINT []
CMD ["vtwin", "--help"]
