"""The estimate's memory figure is an upper bound on what a frame holds on the device."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from isomarch.server.render.estimate import estimate
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import KernelSpec

from .helpers import MINIMAL


def _lens_beside_a_line() -> dict:
    """One vertex that reaches T beside a line of weak ones that cannot: the analytic box is
    11 x 2 x 2, the tightened one a small cube, so the real lattice has far more bricks than
    one sized on the analytic box."""
    xs = np.linspace(-5, 5, 11)
    return {
        "mesh": {
            "vertices": [[0.0, 0.0, 0.0]] + [[x, 0.0, 0.0] for x in xs if x != 0],
            "radius": 1.0,
            "strength": [1.0] + [0.12] * 10,
        },
        "field": {"falloff": "soft", "threshold": 0.3},
        "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 64,
                   "height": 48},
    }


def _inverse_square_cloud() -> dict:
    rng = np.random.default_rng(3)
    n = 300
    return {
        "mesh": {"vertices": rng.uniform(-1, 1, (n, 3)).tolist(), "radius": 0.05},
        "field": {"falloff": "inverse_square", "threshold": 1.0},
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 64,
                   "height": 48},
    }


CASES = {
    "readme": copy.deepcopy(MINIMAL),
    "lens beside a line": _lens_beside_a_line(),
    "inverse_square cloud": _inverse_square_cloud(),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("method", ["grid", "march"])
def test_the_estimate_bounds_the_device_memory_of_the_frame(renderer, name, method):
    doc = {**CASES[name], "render": {"method": method, "channels": ["N", "T"]}}
    scene = Scene.model_validate(doc)
    bound = estimate(scene).memory_bytes
    renderer._prepared.clear()
    frame = renderer.render(scene)
    (ready,) = renderer._prepared.values()
    spec = KernelSpec.for_scene(scene)
    w, h = scene.camera.width, scene.camera.height
    outputs = w * h * 4 * (4 + 1 + 4 * (spec.normals + spec.positions) + spec.distance)
    held = ready.nbytes + outputs
    assert held <= bound, (frame.stats.get("bricks_kept"), held, bound)
