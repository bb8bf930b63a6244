# Render hosts B and C of the three-host farm of docs/farm.md: workers only, reaching Redis on
# host A and writing frames to host A's NFS export.
#
#   cp docker/farm.env.example docker/.env     # REDIS_PASSWORD, REDIS_HOST, NFS_SERVER, ISOMARCH_TAG
#   docker compose -f docker/compose.worker.yaml up -d
#   docker compose -f docker/compose.worker.yaml --profile gpu up -d     # GPU hosts
#
# The images are not built here: they are the ones built once on host A (or by CI), tagged
# ISOMARCH_TAG and pushed to a registry or copied with docker save | docker load (the runbook
# says how). The worker definitions are those of compose.yaml but for Redis's address and the
# frames volume; tests/deploy/test_deploy.py holds the two files to that.
#
# NOT RUN: no Docker engine where this was written; tests/deploy checks the structure.
name: isomarch-workers

x-farm-env: &farm-env
  ISOMARCH_REDIS_URL: "redis://:${REDIS_PASSWORD:?set REDIS_PASSWORD in docker/.env}\
    @${REDIS_HOST:?set REDIS_HOST to host A's private address}:${REDIS_PORT:-6379}/0"
  ISOMARCH_FARM_QUEUE: ${ISOMARCH_FARM_QUEUE:-isomarch}
  ISOMARCH_LOG_LEVEL: ${ISOMARCH_LOG_LEVEL:-info}

services:
  worker:
    image: ${ISOMARCH_IMAGE:-isomarch}:${ISOMARCH_TAG:?set ISOMARCH_TAG to the tag host A runs}
    command: ["worker"]
    environment:
      <<: *farm-env
      ISOMARCH_DEVICES: pocl
      # WORKERS x WORKER_THREADS <= this host's cores: PoCL ignores the container's cpuset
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
    stop_grace_period: ${WORKER_STOP_GRACE:-2m}
    restart: unless-stopped

  # one GPU per worker service; see compose.yaml
  worker-gpu:
    profiles: [gpu]
    image: ${ISOMARCH_IMAGE:-isomarch}:${ISOMARCH_TAG:?set ISOMARCH_TAG to the tag host A runs}-gpu
    command: ["worker"]
    environment:
      <<: *farm-env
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
    stop_grace_period: ${WORKER_STOP_GRACE:-2m}
    restart: unless-stopped

volumes:
  # host A's export (docs/farm.md, "Shared storage"), mounted by Docker's local driver when a
  # container first needs it. NFS_SERVER is an IP address (the kernel's NFS client gets it as is).
  frames:
    driver: local
    driver_opts:
      type: nfs
      o: addr=${NFS_SERVER:?set NFS_SERVER to the NFS server's address},nfsvers=4.2,rw,hard,noatime
      device: ":${NFS_EXPORT:-/srv/isomarch/frames}"
  # local to this host: the kernel caches hold SQLite files, which NFS does not lock safely
  kernel-cache:
