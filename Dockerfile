# The ParCo-SDF inference service: a slim, torch-free runtime serving the bundled model (service/bundled/).
#
#   docker build -t parco-sdf .
#   docker run --rm -p 8000:8000 -p 50051:50051 parco-sdf   # then: curl localhost:8000/readyz
#
# HTTP on 8000 and gRPC (parco.v1, grpc.health.v1, reflection) on 50051, from one process.
#
# Settings are PARCO_* environment variables (see the README), e.g. -e PARCO_MAX_SESSIONS=16.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PARCO_HOST=0.0.0.0 \
    PARCO_PORT=8000 \
    PARCO_GRPC_PORT=50051

WORKDIR /app
# The base install has no torch: training and export extras are not installed here. A regular (not
# editable) install: the bundled model is package data of parco.service, so /app is only the build.
COPY pyproject.toml README.md LICENSE ./
COPY parco/ parco/
COPY core/ core/
COPY model/ model/
COPY export/ export/
COPY service/ service/
COPY clients/ clients/
COPY bench/ bench/
COPY proto/ proto/
RUN pip install ".[redis]" \
    && cd / && rm -rf /app \
    && python -c "import parco.service.app, parco.clients, sys; assert 'torch' not in sys.modules" \
    && useradd --create-home --uid 10001 parco
WORKDIR /home/parco
USER parco

EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; port = os.environ.get('PARCO_PORT', '8000'); sys.exit(urllib.request.urlopen(f'http://127.0.0.1:{port}/readyz', timeout=2).status != 200)"]
CMD ["parco", "serve"]
