# UniAD inference service: the torch-free runtime and the HTTP + zenoh server with the bundled
# nano model. Runtime dependencies only (`pip install .` without extras: no torch).
#   docker build -t uniad-service .
#   docker run --rm -p 8000:8000 -p 7447:7447 uniad-service
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# onnxruntime uses OpenMP (libgomp); on x86-64 pip installs onnxruntime-openvino (onnxruntime
# with the OpenVINO execution provider, its libraries bundled); opencv-python-headless needs no
# GUI libraries.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml requirements.lock README.md ./
# Every folder of the `uniad` package (pyproject.toml's package-dir mapping); the torch-side
# modules are installed but never imported by `uniad serve`.
COPY uniad/ uniad/
COPY cli/ cli/
COPY world/ world/
COPY model/ model/
COPY export/ export/
COPY runtime/ runtime/
COPY service/ service/
COPY clients/ clients/
COPY metrics/ metrics/
COPY bench/ bench/
RUN pip install -c requirements.lock . \
    && python -c "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)" \
    && rm -rf /app/uniad /app/cli /app/world /app/model /app/export /app/runtime /app/service \
       /app/clients /app/metrics /app/bench

# The bundled model (the trained nano export), read through UNIAD_MODELS.
COPY models/uniad-nano/ models/uniad-nano/

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin uniad
USER uniad

# In a container the published ports need 0.0.0.0 (outside containers the defaults are loopback).
# HTTP answers only the Host names localhost, 127.0.0.1 and [::1] by default: clients that use
# another name need UNIAD_ALLOWED_HOSTS.
# Zenoh on 0.0.0.0 is unauthenticated unless UNIAD_ZENOH_AUTH_FILE (mount a 'user:password'
# dictionary) or UNIAD_ZENOH_TLS_ROOT_CA/_CERT/_KEY with tls/ endpoints are set; with
# UNIAD_API_KEY set, `uniad serve` refuses to start without one of them (or
# UNIAD_ZENOH_ENABLED=false, or UNIAD_ZENOH_ALLOW_UNAUTHENTICATED=true).
# docs/SERVICE.md, "Security and limits".
ENV UNIAD_MODELS=/app/models/uniad-nano \
    UNIAD_HOST=0.0.0.0 \
    UNIAD_ZENOH_LISTEN=tcp/0.0.0.0:7447
EXPOSE 8000 7447

HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4).status != 200)"]

# The README's start command (`make run` runs `uniad serve`).
CMD ["uniad", "serve"]
