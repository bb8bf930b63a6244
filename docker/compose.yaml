# A render farm on one Docker host: Redis, the service in farm mode, N workers, and one shared
# volume for the frames. Several machines: see docs/farm.md (the same pieces, with Redis and the
# storage root reachable from every machine).
#
#   docker compose -f docker/compose.yaml up --build --scale worker=4
#
# NOT RUN YET: docker is not available on the machine this was written on; untested.
name: isomarch-farm

x-image: &image
  image: isomarch:latest
  build:
    context: ..
    dockerfile: docker/Dockerfile

services:
  redis:
    image: redis:7-bookworm
    # append-only file: queued frames and reports survive a restart of Redis
    command: ["redis-server", "--appendonly", "yes"]
    volumes:
      - redis:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      retries: 10

  service:
    <<: *image
    command: ["serve"]
    environment:
      ISOMARCH_JOBS_MODE: farm
      ISOMARCH_REDIS_URL: redis://redis:6379/0
      ISOMARCH_STORAGE_ROOT: /srv/isomarch/frames
      ISOMARCH_FRAME_LEASE_S: "15"
    ports:
      - "8000:8000"
    volumes:
      - data:/srv/isomarch/data
      - frames:/srv/isomarch/frames
    depends_on:
      redis:
        condition: service_healthy

  worker:
    <<: *image
    command:
      ["worker", "--redis", "redis://redis:6379/0", "--storage-root", "/srv/isomarch/frames"]
    volumes:
      - frames:/srv/isomarch/frames
    deploy:
      replicas: 2
    # SIGTERM lets the frame in progress finish; a worker killed before that loses its lease
    # and the frame is rendered again by another worker
    stop_grace_period: 2m
    depends_on:
      redis:
        condition: service_healthy

volumes:
  redis:
  data:
  frames:
