"""Scenes of the grid benchmark (issue 2): a 1,000-vertex cloud, with noise, with
inverse_square, and scattered blobs for the front's corner count."""

from __future__ import annotations

import numpy as np


def cloud(
    n: int = 1000,
    seed: int = 2,
    falloff: str = "soft",
    noise: bool = False,
    width: int = 1280,
    height: int = 720,
) -> dict:
    """n vertices in a ball of radius 2, blobs that overlap into a lumpy mass."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = d * 2.0 * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    field: dict = {"falloff": falloff, "threshold": 0.3}
    radius = rng.uniform(0.2, 0.35, n)
    if falloff == "inverse_square":
        # R^2/d^2 tails add up over 1,000 vertices: smaller radii give a mass of similar size
        radius = radius * 0.2
        field["threshold"] = 1.0
    if noise:
        field["noise"] = {"amplitude": 0.3, "frequency": 4.0, "octaves": 3}
    return {
        "mesh": {"vertices": pos.tolist(), "radius": radius.tolist(), "strength": 1.0},
        "field": field,
        "camera": {
            "position": [1.5, 2.0, 7.5],
            "look_at": [0, 0, 0],
            "fov_y_deg": 40,
            "width": width,
            "height": height,
        },
    }


def scattered(n: int = 60, seed: int = 3, width: int = 640, height: int = 360) -> dict:
    """n small separate blobs in a 10-unit box: mostly empty space."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-5, 5, (n, 3))
    return {
        "mesh": {"vertices": pos.tolist(), "radius": 0.4, "strength": 1.0},
        "field": {"falloff": "soft", "threshold": 0.3},
        "camera": {
            "position": [0, 3, 18],
            "look_at": [0, 0, 0],
            "fov_y_deg": 40,
            "width": width,
            "height": height,
        },
        "render": {"grid": {"resolution": 256}},
    }
