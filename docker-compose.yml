# Imitator: the API and its data volume.
#
#   echo "IMITATOR_API_KEYS=$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')" > .env
#   docker compose up --build        # API on http://127.0.0.1:8000 (bearer key from .env)
#
# IMITATOR_API_KEYS is required: the container binds 0.0.0.0, and the service refuses a non-loopback
# bind without keys. Compose reads it from the shell environment or from ./.env (keep .env out of git).
#
# Default (`docker compose up`): embedded mode. The `api` container dispatches enrolment jobs itself, one
# `python -m imitator.service.worker` subprocess per job, up to IMITATOR_WORKERS at once; SQLite and files in
# the `imitator-data` volume; no other server.
#
# Fleet mode (profile `scale`, docs/fleet.md): PostgreSQL for the metadata, RabbitMQ for the job queue, two API
# replicas (`api-scale`, host ports 8001-8002; put a load balancer in front) that only enqueue enrolments, and two
# `imitator worker` containers that run them. Replicas and workers share the `imitator-fleet-data` volume (job
# inputs, profile versions, animations): on several hosts that volume must be shared storage (NFS, a
# ReadWriteMany volume). Also set IMITATOR_OWNER_SECRET (the same for every replica) in .env:
#
#   echo "IMITATOR_OWNER_SECRET=$(python3 -c 'import secrets; print(secrets.token_hex(32))')" >> .env
#   docker compose --profile scale up --build api-scale worker     # pulls in postgres and rabbitmq
#
# (`docker compose --profile scale up` with no service names also starts the embedded `api` on 8000, on its own
# volume; it does not touch the fleet's data.) The database and broker passwords below default to "imitator":
# both servers are reachable only on the compose network (no published ports); set IMITATOR_PG_PASSWORD and
# IMITATOR_RABBITMQ_PASSWORD in .env for anything else.

x-imitator-image: &image
  build:
    context: .
    dockerfile: Dockerfile
  image: imitator:0.1.0

volumes:
  imitator-data:
  imitator-fleet-data:
  imitator-postgres:
  imitator-rabbitmq:

x-fleet-env: &fleet-env
  IMITATOR_DATA_DIR: /data
  IMITATOR_DATABASE_URL: postgresql://imitator:${IMITATOR_PG_PASSWORD:-imitator}@postgres:5432/imitator
  IMITATOR_QUEUE_URL: amqp://imitator:${IMITATOR_RABBITMQ_PASSWORD:-imitator}@rabbitmq:5672/%2F
  IMITATOR_JOB_TIMEOUT_S: ${IMITATOR_JOB_TIMEOUT_S:-3600}
  IMITATOR_LOG_LEVEL: ${IMITATOR_LOG_LEVEL:-info}

x-fleet-depends: &fleet-depends
  postgres:
    condition: service_healthy
  rabbitmq:
    condition: service_healthy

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

  # ---------------------------------------------------------------- fleet mode: profile `scale`
  postgres:
    image: postgres:16.4-bookworm
    profiles: ["scale"]
    environment:
      POSTGRES_USER: imitator
      POSTGRES_PASSWORD: ${IMITATOR_PG_PASSWORD:-imitator}
      POSTGRES_DB: imitator
    volumes:
      - imitator-postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "imitator", "-d", "imitator"]
      interval: 5s
      timeout: 5s
      start_period: 10s
      retries: 10
    restart: unless-stopped

  rabbitmq:
    image: rabbitmq:3.13.7
    profiles: ["scale"]
    environment:
      RABBITMQ_DEFAULT_USER: imitator
      RABBITMQ_DEFAULT_PASS: ${IMITATOR_RABBITMQ_PASSWORD:-imitator}
      # A worker acknowledges a job's message when the job ends; RabbitMQ's default consumer_timeout (30 min)
      # would take the message back from a longer enrolment. 2 h > IMITATOR_JOB_TIMEOUT_S (1 h).
      RABBITMQ_SERVER_ADDITIONAL_ERL_ARGS: "-rabbit consumer_timeout 7200000"
    volumes:
      - imitator-rabbitmq:/var/lib/rabbitmq
    healthcheck:
      test: ["CMD", "rabbitmq-diagnostics", "-q", "ping"]
      interval: 10s
      timeout: 10s
      start_period: 20s
      retries: 10
    restart: unless-stopped

  api-scale:
    <<: *image
    profiles: ["scale"]
    command: ["imitator", "serve"]
    environment:
      <<: *fleet-env
      IMITATOR_HOST: 0.0.0.0
      IMITATOR_PORT: "8000"
      IMITATOR_API_KEYS: ${IMITATOR_API_KEYS:?set IMITATOR_API_KEYS (comma-separated bearer keys) in the environment or .env}
      # every replica must hash keys alike; the API refuses fleet mode without it
      IMITATOR_OWNER_SECRET: ${IMITATOR_OWNER_SECRET:-}
      IMITATOR_THREADS: ${IMITATOR_THREADS:-1}
      IMITATOR_MAX_CONCURRENT_ANIMATIONS: ${IMITATOR_MAX_CONCURRENT_ANIMATIONS:-1}
    deploy:
      replicas: 2
    ports:
      - "127.0.0.1:8001-8002:8000"
    volumes:
      - imitator-fleet-data:/data
    depends_on: *fleet-depends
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
    profiles: ["scale"]
    command: ["imitator", "worker"]
    environment:
      <<: *fleet-env
      # jobs one worker container runs at once
      IMITATOR_WORKERS: ${IMITATOR_WORKERS:-1}
    deploy:
      replicas: 2
    volumes:
      - imitator-fleet-data:/data
    depends_on: *fleet-depends
    healthcheck:
      # the worker touches this file on every reaper tick (every few seconds) while it is consuming
      test: ["CMD", "python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/tmp/imitator-worker.alive') > 60)"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped
    # SIGTERM: the worker hands its running job back (queued again for another worker) before it exits
    stop_grace_period: 40s
