# Imitator: the API and its data volume.
#
#   echo "IMITATOR_API_KEYS=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')" > .env
#   docker compose up --build        # API on http://127.0.0.1:8000 (bearer key from .env)
#
# IMITATOR_API_KEYS is required: the container binds 0.0.0.0, and the service refuses a non-loopback
# bind without keys. Compose reads it from the shell environment or from ./.env (keep .env out of git).
#
# Enrolment workers: today the API process itself dispatches enrolment jobs, starting one
# `python -m service.worker --job ID` subprocess per job (service/jobs.py), up to IMITATOR_WORKERS at
# once, inside the `api` container. There is no standalone worker that polls the database for queued
# jobs yet, and the API marks any job still "running" as failed when it starts (restart recovery), so
# a second container must not run jobs. The `worker` service below is therefore only declared (profile
# `standalone-worker`, never started by a plain `docker compose up`): it shares the image and the data
# volume, and exits with a message until such a mode exists.

x-imitator-image: &image
  build:
    context: .
    dockerfile: Dockerfile
  image: imitator:0.1.0

volumes:
  imitator-data:

services:
  api:
    <<: *image
    command: ["imitator", "serve"]
    environment:
      IMITATOR_HOST: 0.0.0.0
      IMITATOR_PORT: "8000"
      IMITATOR_DATA_DIR: /data
      IMITATOR_API_KEYS: ${IMITATOR_API_KEYS:?set IMITATOR_API_KEYS (comma-separated bearer keys) in the environment or .env}
      # Enrolment worker subprocesses run in this container (see above).
      IMITATOR_WORKERS: ${IMITATOR_WORKERS:-1}
      IMITATOR_THREADS: ${IMITATOR_THREADS:-1}
      IMITATOR_MAX_CONCURRENT_ANIMATIONS: ${IMITATOR_MAX_CONCURRENT_ANIMATIONS:-1}
      IMITATOR_LOG_LEVEL: ${IMITATOR_LOG_LEVEL:-info}
    ports:
      # Published on the host's loopback only; put a TLS proxy in front for anything else.
      - "127.0.0.1:8000:8000"
    volumes:
      - imitator-data:/data
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped
    stop_grace_period: 20s

  worker:
    <<: *image
    profiles: ["standalone-worker"]
    command:
      - sh
      - -c
      - >-
        echo 'imitator: no standalone enrolment worker yet; the api container runs enrolment
        subprocesses itself (IMITATOR_WORKERS). See docker-compose.yml.' >&2; exit 64
    environment:
      IMITATOR_DATA_DIR: /data
    volumes:
      - imitator-data:/data
    depends_on:
      - api
    restart: "no"
