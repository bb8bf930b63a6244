# A render farm on one Docker host: Redis, the service in farm mode, CPU workers, and a GPU
# worker in the "gpu" profile. It is also host A of the three-host layout of docs/farm.md
# (with compose.host-a.yaml over it; hosts B and C run compose.worker.yaml).
#
#   cp docker/farm.env.example docker/.env        # set REDIS_PASSWORD and ISOMARCH_TOKEN there
#   docker compose -f docker/compose.yaml up -d --build
#   docker compose -f docker/compose.yaml --profile gpu up -d --build      # and the GPU worker
#
# Every knob is a variable of docker/.env (farm.env.example lists them); the two secrets have no
# default, and compose refuses to start without them. The service is published on the host's
# loopback only, unless SERVICE_BIND says otherwise; Redis is not published at all.
#
# NOT RUN: the machines this was written on have no Docker engine. tests/deploy/test_deploy.py
# checks this file's structure (against the compose-spec schema, and the facts above) and the
# commands it runs, without Docker.
name: isomarch

# One image for the service and the CPU workers: only the service has a `build`, so it is built
# once (compose does not pull an image that another service of the project builds).
x-image: &image ${ISOMARCH_IMAGE:-isomarch}:${ISOMARCH_TAG:-latest}
x-gpu-image: &gpu-image ${ISOMARCH_IMAGE:-isomarch}:${ISOMARCH_TAG:-latest}-gpu

# What the service and the workers both need to reach the farm's Redis. The password is part of
# the URL, so it must be URL-safe: make it with `openssl rand -hex 32`.
x-farm-env: &farm-env
  ISOMARCH_REDIS_URL: redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in docker/.env}@redis:6379/0
  ISOMARCH_FARM_QUEUE: ${ISOMARCH_FARM_QUEUE:-isomarch}
  ISOMARCH_LOG_LEVEL: ${ISOMARCH_LOG_LEVEL:-info}

services:
  redis:
    image: ${REDIS_IMAGE:-redis:7.2-bookworm}
    # The image's own user, not root. The password reaches redis-server through a config file
    # written at start (mode 600, in the container), not its command line, where ps shows it;
    # redis-cli (the healthcheck) reads REDISCLI_AUTH. Append-only file: queued frames and the
    # workers' reports survive a restart of Redis.
    user: redis
    environment:
      REDISCLI_AUTH: ${REDIS_PASSWORD:?set REDIS_PASSWORD in docker/.env}
    command:
      - sh
      - -c
      - >-
        umask 077 &&
        printf 'requirepass %s\n' "$$REDISCLI_AUTH" > /tmp/redis-auth.conf &&
        exec redis-server /tmp/redis-auth.conf --appendonly yes --dir /data
    volumes:
      - redis:/data
    # without AUTH, redis-cli prints NOAUTH and still exits 0: the probe looks for the PONG
    healthcheck:
      test: ["CMD-SHELL", "redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  service:
    image: *image
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: cpu
    command: ["serve"]
    environment:
      <<: *farm-env
      ISOMARCH_JOBS_MODE: farm
      # every endpoint but /v1/health needs "Authorization: Bearer <token>" (8+ characters)
      ISOMARCH_TOKEN: ${ISOMARCH_TOKEN:?set ISOMARCH_TOKEN in docker/.env}
      ISOMARCH_FRAME_LEASE_S: ${ISOMARCH_FRAME_LEASE_S:-15}
      ISOMARCH_FRAME_MAX_FAILURES: ${ISOMARCH_FRAME_MAX_FAILURES:-3}
      ISOMARCH_FRAME_TIME_LIMIT_S: ${ISOMARCH_FRAME_TIME_LIMIT_S:-3600}
      # the service renders POST /v1/render itself, on PoCL: its share of the host's cores
      POCL_MAX_PTHREAD_COUNT: ${SERVICE_THREADS:-2}
    ports:
      - "${SERVICE_BIND:-127.0.0.1}:${SERVICE_PORT:-8000}:8000"
    volumes:
      - data:/srv/isomarch/data
      - frames:/srv/isomarch/frames
      - kernel-cache:/var/cache/isomarch
    healthcheck:
      test: ["CMD", "isomarch-healthcheck", "service"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    # serve stops within 5 s (uvicorn's graceful shutdown); its job store is on the data volume
    stop_grace_period: 30s
    restart: unless-stopped

  worker:
    image: *image
    command: ["worker"]
    environment:
      <<: *farm-env
      ISOMARCH_DEVICES: pocl
      # PoCL starts one thread per core of the machine, whatever the container's cpuset: give
      # each worker its share, WORKERS x WORKER_THREADS <= the host's cores (minus the service's)
      POCL_MAX_PTHREAD_COUNT: ${WORKER_THREADS:-2}
    volumes:
      - frames:/srv/isomarch/frames
      - kernel-cache:/var/cache/isomarch
    deploy:
      replicas: ${WORKERS:-1}
    healthcheck:
      test: ["CMD", "isomarch-healthcheck", "worker"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    # SIGTERM lets the frame in progress finish; a worker killed before that loses its lease
    # and the frame is rendered again by another worker (nothing is lost, time is)
    stop_grace_period: ${WORKER_STOP_GRACE:-2m}
    restart: unless-stopped

  # One GPU per worker: device_ids pins it. Do not --scale this service: Docker's nvidia driver
  # gives `count: N` the devices 0..N-1, so every replica would get GPU 0. A second GPU is a
  # second service (see docs/farm.md), or a second project: GPU_ID=1 docker compose -p ...
  worker-gpu:
    profiles: [gpu]
    image: *gpu-image
    build:
      context: ..
      dockerfile: docker/Dockerfile
      target: gpu
    command: ["worker"]
    environment:
      <<: *farm-env
      # an OpenCL device selector: a substring of the platform or device name
      ISOMARCH_DEVICES: ${GPU_DEVICE:-NVIDIA}
    volumes:
      - frames:/srv/isomarch/frames
      - kernel-cache:/var/cache/isomarch
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${GPU_ID:-0}"]
              capabilities: [gpu]
    healthcheck:
      test: ["CMD", "isomarch-healthcheck", "worker"]
      interval: 15s
      timeout: 10s
      retries: 3
      start_period: 60s
    depends_on:
      redis:
        condition: service_healthy
    stop_grace_period: ${WORKER_STOP_GRACE:-2m}
    restart: unless-stopped

volumes:
  redis:
  # the job store (SQLite): local to the service, never on shared storage
  data:
  # the frames: shared by the service and every worker (NFS on several hosts: compose.host-a.yaml)
  frames:
  # PoCL's, pyopencl's and NVIDIA's kernel caches; local to each host (SQLite inside: not NFS)
  kernel-cache:
