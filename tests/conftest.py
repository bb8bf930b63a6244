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


@pytest.fixture(scope="session", params=_device_names())
def renderer(request: pytest.FixtureRequest) -> Renderer:
    """A Renderer on each available device (tests using it run once per device)."""
    if request.param != "pocl":
        request.applymarker(pytest.mark.gpu)
    return Renderer(device=request.param)


@pytest.fixture(scope="session")
def pocl() -> Renderer:
    """The PoCL renderer only (for tests that compare against a fixed tolerance on the CPU)."""
    return Renderer(device="pocl")
