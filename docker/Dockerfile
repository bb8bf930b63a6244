# syntax=docker/dockerfile:1
# The isomarch image: the HTTP service and the farm worker are the same code, another command
#   docker run ... isomarch serve                         (the default command)
#   docker run ... isomarch worker --redis redis://HOST:6379/0 --storage-root /srv/isomarch/frames
#
# NOT BUILT OR RUN YET: docker is not available on the machine this was written on, so this
# file and compose.yaml are untested. Build from the repository root:
#   docker build -f docker/Dockerfile -t isomarch .
# OpenCL is PoCL on the CPU, from the pocl-binary-distribution wheel (no system OpenCL). For a
# GPU, start from the vendor's runtime image instead and pass --device to the worker.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 10001 isomarch \
 && mkdir -p /srv/isomarch/data /srv/isomarch/frames \
 && chown -R isomarch:isomarch /srv/isomarch

WORKDIR /opt/isomarch
# the files the install needs, nothing else (see Dockerfile.dockerignore)
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY kernels ./kernels
RUN pip install '.[server]'

USER isomarch
# The service listens on every interface inside the container; the job store stays on the
# data volume (local to the service), the frames on the storage root (shared with workers).
ENV ISOMARCH_HOST=0.0.0.0 \
    ISOMARCH_DATA_DIR=/srv/isomarch/data \
    ISOMARCH_STORAGE_ROOT=/srv/isomarch/frames
VOLUME ["/srv/isomarch/data", "/srv/isomarch/frames"]
EXPOSE 8000

ENTRYPOINT ["isomarch-server"]
CMD ["serve"]
