#!/bin/sh
# `make lock`: regenerate docker/requirements.lock, the one lock of every image (both targets of
# docker/Dockerfile install it with pip --require-hashes), from pyproject.toml: the project's
# dependencies, its server extra and its build-system requirements (the image builds the
# project with --no-build-isolation, so setuptools and wheel are pinned too), every file hashed.
# It resolves for the images' interpreter and platform (CPython 3.11, glibc 2.36: Debian
# bookworm, x86_64), whatever machine runs it. uv runs from a throwaway venv, pinned here.
# Review the diff, commit it, and rebuild the images (docs/farm.md, "Upgrades").
set -eu
cd "$(dirname "$0")/.."

UV_VERSION=0.13.15
venv="${TMPDIR:-/tmp}/isomarch-lock-venv"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check "uv==$UV_VERSION"

python3 -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"]))' |
    "$venv/bin/uv" pip compile pyproject.toml - \
        --extra server \
        --generate-hashes \
        --python-version 3.11 \
        --python-platform x86_64-manylinux_2_36 \
        --custom-compile-command "make lock" \
        --quiet \
        --output-file docker/requirements.lock
echo "docker/requirements.lock: $(grep -c '^[a-z0-9]' docker/requirements.lock) packages pinned"
