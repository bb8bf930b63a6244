"""The tail cut of the infinite-support falloffs (render.tail_cutoff, up to its limit 1e-2): the
kernels drop a term where |s_i| k(q) < tail_cutoff * T, and server/render/prep.py documents
that this changes F by at most n_cut * tail_cutoff * T * max|1 + a fbm| at any point. Checked
against the float64 field, which cuts nothing, at the largest cut the document allows and
1,000 vertices (where the documented bound reaches 10 T)."""

from __future__ import annotations

import numpy as np
import pytest
from isomarch.server.render.reference import falloff_kernel, field_value
from isomarch.server.render.scene import Scene

from .test_field import eval_kernel


def _cloud(falloff: str, noise: bool, cutoff: float) -> Scene:
    rng = np.random.default_rng(21)
    n = 1000
    doc = {
        "mesh": {
            "vertices": rng.uniform(-2, 2, (n, 3)).tolist(),
            "radius": rng.uniform(0.05, 0.12, n).tolist(),
            "strength": rng.uniform(0.2, 1.0, n).tolist(),
        },
        "field": {"falloff": falloff, "threshold": 1.0, "sharpness": 2.0},
        "camera": {"position": [0, 0, 9], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 8,
                   "height": 8},
        "render": {"tail_cutoff": cutoff},
    }
    if noise:
        doc["field"]["noise"] = {"amplitude": 0.3, "frequency": 1.5, "octaves": 2}
    return Scene.model_validate(doc)


@pytest.mark.parametrize("falloff", ["blinn", "inverse_square"])
@pytest.mark.parametrize("noise", [False, True])
def test_the_cut_changes_f_by_no_more_than_the_terms_it_drops(renderer, falloff, noise):
    scene = _cloud(falloff, noise, 1e-2)
    pos, rad, st = scene.mesh.arrays()
    rng = np.random.default_rng(5)
    world = rng.uniform(-1.5, 1.5, (1500, 3))
    dmin = np.min(np.linalg.norm(world[:, None] - pos[None], axis=2) / rad[None], axis=1)
    world = world[dmin > 0.3]  # away from the singular centres of inverse_square
    out, _, exact, prep = eval_kernel(renderer, scene, world)
    inside_box = np.all((exact - prep.origin >= 0) & (exact - prep.origin <= prep.box_hi), axis=1)
    exact, got = exact[inside_box], out[inside_box, 3].astype(np.float64)
    f = field_value(exact, scene)
    # what the cut drops at each point, in float64: the terms below tail_cutoff * T
    q = np.sum((exact[:, None] - pos[None]) ** 2, axis=2) / rad[None] ** 2
    terms = st[None] * falloff_kernel(scene.field.falloff, q, scene.field.sharpness)
    cut = np.abs(terms) < scene.render.tail_cutoff * scene.field.threshold
    dropped = np.where(cut, np.abs(terms), 0.0).sum(axis=1)
    nlo, nhi = scene.field.noise.factor_range() if noise else (1.0, 1.0)
    m = max(abs(nlo), abs(nhi))
    n_cut = cut.sum(axis=1)
    T = scene.field.threshold
    err = np.abs(got - f)
    tol = 2e-5 * np.maximum(np.abs(f), T)  # float32 of the kept terms
    # the documented bound, and the sharper one: the terms actually dropped
    assert np.all(err <= n_cut * scene.render.tail_cutoff * T * m + tol)
    assert np.all(err <= dropped * m * (1 + 1e-6) + tol)
    # and the cut does change F here (else this test would show nothing)
    assert np.max(dropped) > 10 * np.max(tol)
