# syntax=docker/dockerfile:1
# The isomarch images, from one file in three stages:
#   build  a virtual environment with the pinned, hash-checked dependencies of
#          docker/requirements.lock (the one lock of every image) and the project itself;
#   cpu    the runtime image: that environment, PoCL on the CPU (the pocl-binary-distribution
#          wheel, no system OpenCL), a non-root user (uid and gid 10001), the health probe;
#   gpu    the cpu image plus NVIDIA's OpenCL ICD file: the driver comes from the host.
# The HTTP service and the farm worker are the same image with another command:
#   docker run ... isomarch:TAG serve        (the default command)
#   docker run ... isomarch:TAG worker       (settings from ISOMARCH_* variables, see compose.yaml)
#
# Build from the repository root (the context; Dockerfile.dockerignore says what is sent):
#   docker build -f docker/Dockerfile --target cpu -t isomarch:TAG .
#   docker build -f docker/Dockerfile --target gpu -t isomarch:TAG-gpu .
# docker/compose.yaml does the same, each image built once and used by every service of it.
# Images are linux/amd64 only: pocl-binary-distribution 3.0 has no other wheel.
#
# NOT BUILT OR RUN: the machines this was written on have no Docker engine. Checked without one
# (tests/deploy/test_deploy.py): hadolint; the lock installed into a clean venv the way the
# build stage installs it, then the entry point's commands and a PoCL render from it; the health
# probe against a real worker and a real service. Not tried: building these images, running a
# container, the NVIDIA runtime.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# ---------------------------------------------------------------------------------- build
FROM ${PYTHON_IMAGE} AS build
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/isomarch/venv
ENV PATH=/opt/isomarch/venv/bin:$PATH
WORKDIR /src
# The dependencies first, alone in their layer: it is rebuilt only when the lock changes. With
# --require-hashes pip refuses any file whose hash is not in the lock, and any dependency the
# lock forgot; --only-binary: nothing is compiled here (every pin has a wheel for this image).
COPY docker/requirements.lock docker/requirements.lock
RUN pip install --require-hashes --only-binary=:all: -r docker/requirements.lock
# The project without its dependencies (all in the lock), built with the lock's setuptools and
# wheel (its build-system requirements are pinned there too), so no unpinned byte comes in.
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY kernels ./kernels
RUN pip install --no-deps --no-build-isolation . \
 && pip check

# ------------------------------------------------------------------------------------ cpu
FROM ${PYTHON_IMAGE} AS cpu
# The uid and gid that write the job store, the frames and the kernel cache; an NFS export of
# the frames must let this uid write (docs/farm.md, "Shared storage").
ARG ISOMARCH_UID=10001
RUN groupadd --gid "${ISOMARCH_UID}" isomarch \
 && useradd --uid "${ISOMARCH_UID}" --gid isomarch --create-home \
        --home-dir /home/isomarch --shell /usr/sbin/nologin isomarch \
 && mkdir -p /srv/isomarch/data /srv/isomarch/frames /var/cache/isomarch \
 && chown -R isomarch:isomarch /srv/isomarch /var/cache/isomarch
# the venv links to the base image's /usr/local/bin/python3.11: same base as build, so it is here
COPY --from=build /opt/isomarch/venv /opt/isomarch/venv
COPY --chmod=0755 docker/healthcheck.py /usr/local/bin/isomarch-healthcheck

# The service listens on every interface inside the container (compose publishes it on the
# host's loopback by default). The job store lives on the data volume (local to the service),
# the frames on the storage root (shared with every worker). Kernel caches: PoCL's own
# (POCL_CACHE_DIR: pyopencl leaves PoCL builds to it), pyopencl's invoker cache (under
# XDG_CACHE_HOME) and NVIDIA's compute cache (CUDA_CACHE_PATH), all under one volume, so a
# new container does not compile again what the last one did.
ENV PATH=/opt/isomarch/venv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    HOME=/home/isomarch \
    ISOMARCH_HOST=0.0.0.0 \
    ISOMARCH_PORT=8000 \
    ISOMARCH_DATA_DIR=/srv/isomarch/data \
    ISOMARCH_STORAGE_ROOT=/srv/isomarch/frames \
    XDG_CACHE_HOME=/var/cache/isomarch \
    POCL_CACHE_DIR=/var/cache/isomarch/pocl \
    CUDA_CACHE_PATH=/var/cache/isomarch/nv
# No VOLUME here: the compose files mount each of these paths, and an anonymous volume would
# hide a worker whose shared storage was not mounted (its frames would go nowhere visible).
USER ${ISOMARCH_UID}:${ISOMARCH_UID}
WORKDIR /home/isomarch
EXPOSE 8000
# The probe of whatever the container runs (serve: GET /v1/health; worker: its heartbeat in
# Redis); python and urllib, no curl in the image. See docker/healthcheck.py.
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 \
    CMD ["isomarch-healthcheck"]
ENTRYPOINT ["isomarch-server"]
CMD ["serve"]

# ------------------------------------------------------------------------------------ gpu
# NVIDIA GPUs through OpenCL. The driver is the host's: the NVIDIA container toolkit mounts its
# libraries (libnvidia-opencl.so.1 among them) into a container given a GPU, for the
# capabilities NVIDIA_DRIVER_CAPABILITIES names ("compute" is CUDA and OpenCL; "utility" is
# nvidia-smi). The ICD loader inside the pyopencl wheel reads /etc/OpenCL/vendors (besides its
# own directory, where PoCL is), so this one file makes the GPU a platform beside PoCL.
# Why not FROM nvidia/cuda or nvidia/opencl: OpenCL needs none of the CUDA toolkit's libraries,
# and those images carry another Python (3.10 on Ubuntu 22.04, 3.12 on 24.04), which would
# need a second lock and a second build of the environment; this stage reuses the cpu one.
FROM cpu AS gpu
COPY docker/nvidia.icd /etc/OpenCL/vendors/nvidia.icd
ENV NVIDIA_DRIVER_CAPABILITIES=compute,utility \
    ISOMARCH_DEVICES=NVIDIA
