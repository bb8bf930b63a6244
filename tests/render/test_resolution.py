"""grid.resolution "auto": the number of cells follows the image footprint and the vertices'
supports (lattice.grid_resolution), and a frame's stats say what was chosen and why."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from isomarch.server.render import prep as P
from isomarch.server.render.lattice import footprint_pixels, grid_resolution
from isomarch.server.render.scene import GridSettings, Scene

from .helpers import MINIMAL


def scene(width: int = 640, height: int = 480, distance: float = 4.0, **render) -> Scene:
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=width, height=height, position=[0, 0, distance])
    doc["render"] = render
    return Scene.model_validate(doc)


def test_footprint_is_the_bounding_sphere_as_the_camera_sees_it():
    s = scene()
    prep = P.prepare_field(s)
    radius = np.linalg.norm(prep.box_hi) / 2
    centre = prep.origin + prep.box_hi / 2
    dist = np.linalg.norm(centre - np.asarray(s.camera.position))
    # the disk the sphere projects to, through the image centre, in pixels
    focal = 480 / (2 * math.tan(math.radians(40) / 2))
    want = 2 * focal * radius / math.sqrt(dist**2 - radius**2)
    assert footprint_pixels(s.camera, prep) == pytest.approx(want, rel=1e-12)
    # twice as far: about half the pixels
    far = footprint_pixels(scene(distance=8.0).camera, prep)
    assert 0.4 * want < far < 0.5 * want


def test_a_camera_inside_or_close_is_charged_the_image():
    prep = P.prepare_field(scene())
    assert footprint_pixels(scene(distance=0.1).camera, prep) == math.hypot(640, 480)
    assert footprint_pixels(scene(distance=1.2).camera, prep) == math.hypot(640, 480)


@pytest.mark.parametrize(
    "width, height, want",
    [(64, 48, 20), (160, 120, 20), (320, 240, 40), (640, 480, 80), (1280, 960, 160),
     (4096, 3072, 160)],
)
def test_auto_takes_the_rung_nearest_the_footprint(width, height, want):
    s = scene(width, height)
    res, why, px = grid_resolution(s.render.grid, s.camera, P.prepare_field(s))
    assert (res, why) == (want, "footprint"), px
    assert res in GridSettings.AUTO_RESOLUTIONS


def test_cell_pixels_trades_cells_for_screen_size():
    s = scene(640, 480, grid={"cell_pixels": 2.0})
    assert grid_resolution(s.render.grid, s.camera, P.prepare_field(s))[0] == 160
    s = scene(640, 480, grid={"cell_pixels": 8.0})
    assert grid_resolution(s.render.grid, s.camera, P.prepare_field(s))[0] == 40


def test_small_supports_ask_for_cells_no_larger_than_them():
    """A cloud of small vertices seen small: the footprint alone gives 20 cells, each holding
    dozens of supports; the median support radius asks for more."""
    rng = np.random.default_rng(3)
    doc = copy.deepcopy(MINIMAL)
    doc["mesh"] = {"vertices": rng.uniform(-1, 1, (400, 3)).tolist(), "radius": 0.015}
    doc["camera"].update(width=64, height=48)
    s = Scene.model_validate(doc)
    prep = P.prepare_field(s)
    # the box is about 2.1 across: 138 support radii, nearest 160 on the log scale
    assert 120 < float(np.max(prep.box_hi)) / 0.015 < 150
    assert grid_resolution(s.render.grid, s.camera, prep)[:2] == (160, "support")


def test_a_set_resolution_is_kept():
    s = scene(64, 48, grid={"resolution": 333})
    assert grid_resolution(s.render.grid, s.camera, P.prepare_field(s)) == (333, "set", 0.0)
    assert s.render.grid.resolution_bound == 333
    assert scene().render.grid.resolution_bound == 160


def test_frames_state_the_choice_and_a_zoom_reprepares_only_across_a_rung(renderer):
    renderer._prepared.clear()
    renderer._bounds.clear()
    a = renderer.render(scene(320, 240))
    assert (a.stats["resolution"], a.stats["resolution_from"]) == (40, "footprint")
    assert a.stats["footprint_px"] > 0 and not a.stats["grid_cached"]
    # a dolly of 10%: the same rung, the prepared grid is reused
    b = renderer.render(scene(320, 240, distance=4.4))
    assert b.stats["resolution"] == 40 and b.stats["grid_cached"]
    assert b.stats["footprint_px"] < a.stats["footprint_px"]
    # twice the pixels across: the next rung, a new grid on the same field bound
    c = renderer.render(scene(640, 480))
    assert c.stats["resolution"] == 80 and not c.stats["grid_cached"]
    set_ = renderer.render(scene(320, 240, grid={"resolution": 56}))
    assert (set_.stats["resolution"], set_.stats["resolution_from"]) == (56, "set")
    assert "footprint_px" not in set_.stats
