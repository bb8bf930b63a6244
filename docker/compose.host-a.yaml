# Host A of the three-host farm of docs/farm.md: the service and Redis, and the NFS server of
# the frames. Laid over compose.yaml:
#
#   docker compose -f docker/compose.yaml -f docker/compose.host-a.yaml up -d --build
#
# It changes two things. Redis is published on host A's private address, for the workers of
# hosts B and C (REDIS_BIND: an address of the private network, never 0.0.0.0 on a host with a
# public interface). The frames volume is the directory host A exports over NFS (FRAMES_DIR,
# owned by uid 10001), bound into the service instead of a Docker-managed volume. Set WORKERS=0
# in docker/.env when host A renders nothing itself.
#
# NOT RUN: no Docker engine where this was written; tests/deploy checks the merged structure.
services:
  redis:
    ports:
      - "${REDIS_BIND:?set REDIS_BIND to host A's private address}:${REDIS_PORT:-6379}:6379"

volumes:
  frames:
    driver: local
    driver_opts:
      type: none
      o: bind
      device: ${FRAMES_DIR:-/srv/isomarch/frames}
