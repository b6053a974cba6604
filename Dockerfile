# syntax=docker/dockerfile:1
# Imitator image: `docker build -t imitator .`. One image, two roles (docs/fleet.md):
# * embedded (default, `imitator serve` with no IMITATOR_QUEUE_URL): one API container with SQLite and files on its
#   /data volume, which runs enrolments in worker subprocesses (`python -m imitator.service.worker`) inside this
#   same container; docker-compose.yml's `api`;
# * fleet mode: API replicas (`imitator serve` with IMITATOR_DATABASE_URL=postgresql://..., IMITATOR_QUEUE_URL=amqp://...)
#   and separate `imitator worker` containers that consume the queue, all on one shared /data volume (or blobs on S3
#   with IMITATOR_BLOB_URL); docker-compose.yml's `scale` profile and deploy/k8s/.
# The API process never imports torch; torch (CPU build) is installed for the enrolment workers.

# --- three.js for the web page at / and Swagger UI for /docs (service/webui.py serves them from node_modules; no CDN) -----------
FROM node:20-bookworm-slim AS web
WORKDIR /app
COPY package.json package-lock.json ./
# --omit=dev: only `three`; the glTF validator and playwright are test tools, not needed at runtime.
RUN npm ci --omit=dev --no-audit --no-fund --loglevel=error

# --- runtime ---------------------------------------------------------------------------------------
FROM python:3.11-slim-bookworm

# The Makefile's DEBS (speech synthesisers from Debian main: corpus.tts, the aligner, enrolment tools).
ARG DEBS="espeak-ng libespeak-ng1 festival flite festvox-kallpc16k festvox-us-slt-hts"
# Shared libraries the pinned wheels load but do not bundle: opencv-contrib-python (imported by
# mediapipe for video enrolment) needs libGL and GLib.
ARG RUNTIME_LIBS="libgl1 libglib2.0-0"
# Not version-pinned (DL3008): bookworm point releases replace these versions; the Makefile does the same.
# hadolint ignore=DL3008
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends $DEBS $RUNTIME_LIBS \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
# Dependencies first (cached layer). The lock pins torch==2.13.0+cpu, which lives on the PyTorch CPU
# index (plain `torch` from PyPI would be the multi-GB CUDA build). mediapipe 0.10.14 needs protobuf<5
# and pulls jax; it is installed without deps, its real deps are in the lock (as in the Makefile).
COPY requirements-lock.txt ./
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -r requirements-lock.txt \
 && pip install --no-deps mediapipe==0.10.14

# The project itself, as one installed package `imitator` (the shipped model inside it, found through
# importlib.resources). The web page's three.js is served from ./node_modules: WORKDIR /app.
COPY . .
COPY --from=web /app/node_modules ./node_modules
RUN pip install --no-deps . \
 && python -m imitator.export.whisper /app/assets/default_model/export \
 && groupadd --system --gid 10001 imitator \
 && useradd --system --uid 10001 --gid 10001 --home-dir /home/imitator --create-home imitator \
 && mkdir -p /data \
 && chown 10001:10001 /data

ENV IMITATOR_HOST=0.0.0.0 \
    IMITATOR_PORT=8000 \
    IMITATOR_DATA_DIR=/data \
    IMITATOR_MODEL_DIR=/app/assets/default_model/export \
    IMITATOR_RUN_DIR=/app/assets/default_model
# A non-loopback bind needs IMITATOR_API_KEYS (the service refuses to start without it): pass it at run time.

# Numeric, so a host or orchestrator can tell it is not root without reading /etc/passwd.
USER 10001:10001
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:%s/healthz' % os.environ.get('IMITATOR_PORT', '8000'), timeout=4)"]
CMD ["imitator", "serve"]
