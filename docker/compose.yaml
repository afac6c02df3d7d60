# hairlook on one host: the API, PostgreSQL, Redis and render workers. From the repository root:
#
#   cp docker/.env.example docker/.env        # then set the tokens and the database password in it
#   docker compose -f docker/compose.yaml up -d --build                 # API, database, broker, a lavapipe worker
#   docker compose -f docker/compose.yaml --profile gpu up -d --build   # and one worker per NVIDIA GPU
#   docker compose -f docker/compose.yaml up -d --scale worker=2        # more lavapipe workers (CPU cores shared)
#
# Compose reads docker/.env (the project directory is this file's folder) for the ${...} below; the secrets
# live there only, each passed to the services that need it. The API is published on
# ${HAIRLOOK_BIND}:${HAIRLOOK_PORT} (default 127.0.0.1:8000); Redis and PostgreSQL stay on the stack's network.
# Data: volume `data` (the API's HAIRLOOK_DATA_DIR: outputs/, assets/, tmp/), `postgres` (the job store),
# `redis` (queued messages; the API sends a lost one again anyway). Migrations run when the API starts.
name: hairlook

x-worker: &worker
  init: true
  restart: unless-stopped
  # SIGTERM: Celery's warm shutdown lets the render in progress finish; one that outlives this is killed and
  # its job goes back to the queue when its lease expires
  stop_grace_period: 60s
  environment:
    HAIRLOOK_SERVER: http://api:8000
    HAIRLOOK_BROKER_URL: redis://redis:6379/0
    HAIRLOOK_WORKER_TOKEN: ${HAIRLOOK_WORKER_TOKEN:?set HAIRLOOK_WORKER_TOKEN in docker/.env}
  depends_on:
    api:
      condition: service_healthy
    redis:
      condition: service_healthy

x-gpu-worker: &gpu-worker
  <<: *worker
  profiles: [gpu]
  build:
    context: ..
    dockerfile: docker/Dockerfile.worker-nvidia
  image: hairlook-worker-nvidia:0.1.0

services:
  redis:
    # Debian 12's redis-server is 7.0.15, the version the distributed-queue tests run against
    image: redis:7.0.15-bookworm
    command: ["redis-server", "--appendonly", "yes", "--save", ""]
    restart: unless-stopped
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 10s
      timeout: 5s
      retries: 5

  postgres:
    # PostgreSQL 15 as in Debian 12 (the store's PostgreSQL tests); tag and digest pinned
    image: postgres:15.13-bookworm@sha256:d1f651d3a24650cd68a4e7fcf4eef7bd772c2ec965c3563f36b91c1fecddac76
    restart: unless-stopped
    environment:
      POSTGRES_USER: hairlook
      POSTGRES_DB: hairlook
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "hairlook", "-d", "hairlook"]
      interval: 10s
      timeout: 5s
      retries: 5

  api:
    build:
      context: ..
      dockerfile: docker/Dockerfile.api
    image: hairlook-api:0.1.0
    init: true
    restart: unless-stopped
    environment:
      HAIRLOOK_QUEUE: celery
      HAIRLOOK_DATABASE_URL: postgresql://hairlook:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in docker/.env}@postgres:5432/hairlook
      HAIRLOOK_BROKER_URL: redis://redis:6379/0
      HAIRLOOK_API_TOKEN: ${HAIRLOOK_API_TOKEN:?set HAIRLOOK_API_TOKEN in docker/.env}
      HAIRLOOK_WORKER_TOKEN: ${HAIRLOOK_WORKER_TOKEN:?set HAIRLOOK_WORKER_TOKEN in docker/.env}
    ports:
      - "${HAIRLOOK_BIND:-127.0.0.1}:${HAIRLOOK_PORT:-8000}:8000"
    volumes:
      - data:/data
    depends_on:
      postgres:
        condition: service_healthy
      redis:
        condition: service_healthy

  # lavapipe (CPU): consumes hairlook.any, hairlook.lavapipe and hairlook.cpu
  worker:
    <<: *worker
    build:
      context: ..
      dockerfile: docker/Dockerfile.worker
    image: hairlook-worker:0.1.0

  # One worker per NVIDIA GPU (profile gpu; needs the NVIDIA Container Toolkit). Each reserves its GPU by UUID
  # and names the same device to hairpt with --device: NVIDIA's Vulkan device UUID is the GPU UUID that
  # `nvidia-smi -L` prints after "GPU-" (check once: `docker compose run --rm worker-gpu0 devices` lists it;
  # a mismatch stops the worker with the usable devices named). A GPU with native LSS also
  # consumes hairlook.native_lss. More GPUs: copy a service, with the next HAIRLOOK_GPU<n>_UUID.
  worker-gpu0:
    <<: *gpu-worker
    command: ["worker", "--device", "${HAIRLOOK_GPU0_UUID}"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["GPU-${HAIRLOOK_GPU0_UUID}"]
              capabilities: [gpu, graphics, compute]

  worker-gpu1:
    <<: *gpu-worker
    command: ["worker", "--device", "${HAIRLOOK_GPU1_UUID}"]
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["GPU-${HAIRLOOK_GPU1_UUID}"]
              capabilities: [gpu, graphics, compute]

volumes:
  data:
  postgres:
  redis:
