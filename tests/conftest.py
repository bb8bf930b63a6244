"""Shared fixtures: one Renderer per OpenCL device (PoCL always; GPUs when present)."""

from __future__ import annotations

import pyopencl as cl
import pytest
from isomarch.server.render.engine import Renderer


def _device_names() -> list[str]:
    names = ["pocl"]
    for plat in cl.get_platforms():
        if "portable computing language" in plat.name.lower():
            continue
        for dev in plat.get_devices():
            if dev.type & cl.device_type.GPU:
                names.append(dev.name.strip())
    return names


def _device_params(names: list[str]) -> list:
    """One fixture param per device name; every non-PoCL one carries the ``gpu`` mark.

    The mark is put on the param, so it is on the test items at collection time and
    ``-m gpu`` / ``-m "not gpu"`` select on it (a mark applied inside the fixture comes after
    selection and selects nothing)."""
    return [
        pytest.param(name, id=name)
        if name == "pocl"
        else pytest.param(name, id=name, marks=pytest.mark.gpu)
        for name in names
    ]


@pytest.fixture(scope="session", params=_device_params(_device_names()))
def renderer(request: pytest.FixtureRequest) -> Renderer:
    """A Renderer on each available device (tests using it run once per device)."""
    return Renderer(device=request.param)


@pytest.fixture(scope="session")
def pocl() -> Renderer:
    """The PoCL renderer only (for tests that compare against a fixed tolerance on the CPU)."""
    return Renderer(device="pocl")
