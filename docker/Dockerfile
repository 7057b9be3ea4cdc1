# syntax=docker/dockerfile:1
# trajcast: the REST service (and, with another command, the simulated fleet) in one small image.
#
#   docker build -f docker/Dockerfile -t trajcast .        (the build context is the repository root)
#   docker run -p 127.0.0.1:8000:8000 -p 14550:14550/udp -v trajcast-data:/data \
#       -e TRAJCAST_API_KEYS='{"<a random key of 16+ characters>": "trajcast.read"}' trajcast
#
# Authentication is on: the service refuses to start until TRAJCAST_API_KEYS (development) or
# TRAJCAST_JWKS_URL / TRAJCAST_JWKS_FILE with TRAJCAST_JWT_AUDIENCE is set. docker/compose.yaml
# runs both services with a key it takes from TRAJCAST_API_KEY. Inside the container the service
# listens on all interfaces (HTTP and MAVLink); what reaches it is what `-p` publishes: above, HTTP
# for this machine only, MAVLink for vehicles anywhere ("Listen addresses" in docs/service.md).

# --- build: a virtual environment with CPU torch and trajcast -------------------------------------
FROM python:3.11-slim AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# The CPU-only build of torch from PyTorch's CPU index (no CUDA libraries: hundreds of MB instead of
# several GB), pinned to the version pyproject.toml pins; `pip install .` then finds it satisfied.
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
WORKDIR /src
COPY pyproject.toml README.md ./
COPY sim ./sim
COPY models ./models
COPY service ./service
COPY trajcast ./trajcast
# a regular (not editable) install: the package data (the shipped pretrained models in
# models/pretrained, vehicle profiles, fleet scenarios, the web view) is baked into the venv
RUN pip install . && trajcast models list

# --- runtime: the venv on a clean slim base, as an unprivileged user ---------------------------------
FROM python:3.11-slim
COPY --from=build /opt/venv /opt/venv
# /data/registry exists (the user's) so that a volume of its own mounted there (the replicas' shared
# registry, docker/compose.scale.yaml) starts out the user's too: Docker copies a new volume's owner
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/trajcast trajcast \
    && mkdir -p /data /data/registry \
    && chown 10001:10001 /data /data/registry
# Settings are TRAJCAST_* variables (service/settings.py); the model registry and the flight
# database live on the /data volume, and so does numba's cache of compiled kernels (kept across
# restarts). The command line below sets the bind address and the MAVLink listener.
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    NUMBA_CACHE_DIR=/data/numba-cache \
    TRAJCAST_PORT=8000 \
    TRAJCAST_REGISTRY=/data/registry \
    TRAJCAST_FLIGHTS_DB=/data/flights.sqlite
VOLUME /data
WORKDIR /home/trajcast
USER 10001:10001
# HTTP (REST API, /docs, the web view) and MAVLink from the vehicles
EXPOSE 8000 14550/udp
# slim has no curl: the image's own Python asks /healthz
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('TRAJCAST_PORT', '8000'), timeout=4)" || exit 1
CMD ["trajcast", "serve", "--host", "0.0.0.0", "--mavlink", "udpin:0.0.0.0:14550"]
