"""Features smaller than a cell: the grid's no-miss mode and segment tracing miss none of them.

The default grid may miss a feature that falls between lattice corners (the 2005 note's known
weakness); `render.grid.no_miss` traces the cells whose bound admits a crossing on the true
field with Lipschitz-safe steps, and `method: "segment"` does so along the whole ray. Both are
held to 0 gross pixels (FIELD.md section 8) against the float64 reference on full frames.
"""

from __future__ import annotations

import numpy as np
import pytest
from isomarch.server.render.reference import render_reference
from isomarch.server.render.scene import Scene

from .helpers import compare, scene_size


def _camera(position, look_at, fov=30.0, w=96, h=72) -> dict:
    return {"position": position, "look_at": look_at, "fov_y_deg": fov, "width": w, "height": h}


#: thin features at 40 cells along the box (cells of about 0.04 to 0.06 units)
CASES = {
    # two soft balls joined by a neck 0.037 across (F at the midpoint is 0.23502)
    "neck": {
        "mesh": {"vertices": [[-0.5, 0, 0], [0.5, 0, 0]], "radius": 0.7},
        "field": {"falloff": "soft", "threshold": 0.234},
        "camera": _camera([0, 0.35, 1.6], [0, 0, 0], fov=8),
    },
    # a blob 0.02 across (a cell is ~0.05) beside a big one
    "tiny blob": {
        "mesh": {"vertices": [[-0.6, 0, 0], [0.62, 0.013, 0.007]], "radius": [1.0, 0.06],
                 "strength": [1.0, 1.0]},
        "field": {"falloff": "wyvill", "threshold": 0.9},
        "camera": _camera([0.3, 0.1, 2.5], [0.3, 0, 0], fov=30),
    },
    # a flat sliver: a ring of strong vertices cancelled by a negative core, blinn
    "sliver": {
        "mesh": {
            "vertices": [[np.cos(a) * 0.6, 0.0, np.sin(a) * 0.6] for a in np.linspace(0, 6, 7)]
            + [[0, 0, 0]],
            "radius": 0.45,
            "strength": [1.0] * 7 + [-2.2],
        },
        "field": {"falloff": "blinn", "threshold": 0.55, "sharpness": 6.0},
        "camera": _camera([0.2, 1.6, 1.9], [0, 0, 0], fov=40),
    },
}


def _scene(name: str, **render) -> Scene:
    return Scene.model_validate({**CASES[name], "render": render})


@pytest.fixture(scope="module")
def references():
    return {name: render_reference(_scene(name)) for name in CASES}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize(
    "render",
    [
        {"method": "grid", "grid": {"resolution": 40, "no_miss": True}},
        {"method": "grid", "grid": {"resolution": 160, "no_miss": True}},
        {"method": "segment"},
        {},  # the defaults: no-miss, the resolution from the image
    ],
    ids=["no_miss-40", "no_miss-160", "segment", "default"],
)
def test_sub_cell_features_have_no_gross_pixel(renderer, references, name, render):
    ref = references[name]
    assert ref.hit.sum() > 50, "the case must show its feature"
    scene = _scene(name, **render)
    c = compare(renderer.render(scene), ref, scene_size(scene))
    assert c.gross == 0, c
    assert c.depth_max < 2e-4, c


def test_the_plain_grid_misses_them(renderer, references):
    """What the no-miss mode is for: at 40 cells the interpolant alone loses some of these
    pixels, so the test above can fail."""
    gross = {}
    for name in CASES:
        scene = _scene(name, grid={"resolution": 40, "no_miss": False})
        gross[name] = compare(renderer.render(scene), references[name], scene_size(scene)).gross
    assert sum(gross.values()) > 0, gross


def test_no_miss_code_is_compiled_only_when_asked(renderer):
    off = renderer.programs.get(_spec(no_miss=False))
    on = renderer.programs.get(_spec(no_miss=True))
    assert "im_maybe_cells" not in off.kernels and "im_maybe_cells" in on.kernels
    names = {n.strip() for n in off.program.get_info(0x1168).split(";")}  # KERNEL_NAMES
    assert "im_maybe_cells" not in names


def _spec(no_miss: bool):
    from isomarch.server.render.spec import KernelSpec

    return KernelSpec.for_scene(_scene("neck", grid={"no_miss": no_miss}))
