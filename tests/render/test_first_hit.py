"""The grid method returns the first crossing of F = T on every pixel of a full frame.

Gross pixels (FIELD.md section 8: coverage disagreements plus hits off by more than 1e-3 of the
scene size, against the float64 reference) are counted on whole frames. Each test here failed
on the renderer that walked each cell's interpolant on its own (a sign change between the last
sample of one cell and the first of the next, or at a brick boundary, sent the ray on to the
exit surface).
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
from isomarch.server.render.reference import render_reference
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL, compare, scene_size


def two_balls(width: int = 1280, height: int = 720, **render) -> Scene:
    """The minimal document without noise: two soft balls fused at a waist."""
    doc = copy.deepcopy(MINIMAL)
    del doc["field"]["noise"]
    doc["camera"].update(width=width, height=height)
    doc["render"] = render
    return Scene.model_validate(doc)


def test_readme_scene_pixel_is_the_front_surface(renderer):
    """The README's own document at 640x480: pixel (199, 230) was drawn at Z = 4.1345, the exit
    surface, where F first crosses T at 3.7261."""
    scene = Scene.model_validate(MINIMAL)
    frame = renderer.render(scene)
    ref = render_reference(scene)
    assert ref.hit[230, 199] and abs(ref.depth[230, 199] - 3.7261) < 1e-3
    assert abs(frame.channels["Z"][230, 199] - ref.depth[230, 199]) < 1e-4
    c = compare(frame, ref, scene_size(scene))
    assert c.wrong_depth == 0 and c.false_hits == 0, c
    assert c.depth_max < 1e-4, c  # measured 8.6e-6
    # One grazing ray at the silhouette crosses F > T over a chord shorter than a cell with F - T
    # below 1e-4 where no corner of its cells is inside: a sub-cell feature, the grid's known
    # weakness. Measured 1 miss of 307,200 pixels at 160 cells; at 320 cells none.
    assert c.misses <= 3, c
    fine = Scene.model_validate({**MINIMAL, "render": {"grid": {"resolution": 320}}})
    c = compare(renderer.render(fine), ref, scene_size(scene))
    assert c.gross == 0, c


@pytest.fixture(scope="module")
def two_balls_ref():
    return render_reference(two_balls())


@pytest.mark.parametrize("resolution", [160, 320, 640])
def test_two_balls_full_hd_frame_has_no_gross_pixel(renderer, two_balls_ref, resolution):
    """Finer grids made it worse: 2, 8 and 23 gross pixels at 160, 320 and 640 before."""
    scene = two_balls(grid={"resolution": resolution})
    c = compare(renderer.render(scene), two_balls_ref, scene_size(scene))
    assert c.gross == 0, c
    assert c.depth_max < 1e-4, c  # measured <= 4e-6


def test_coarse_grid_never_hits_a_wrong_root(renderer, two_balls_ref):
    """At 40 cells the interpolant's root lies cells away from F's on rays that clip a cell:
    the true-field search is sized in cells, so no hit is declared spurious or moved to another
    layer. The interpolant still misses the rim where F exceeds T by less than its error in
    cells without an inside corner (the grid's known weakness on sub-cell features): 28 of
    921,600 pixels, all silhouette misses."""
    scene = two_balls(grid={"resolution": 40})
    c = compare(renderer.render(scene), two_balls_ref, scene_size(scene))
    assert c.wrong_depth == 0 and c.false_hits == 0, c
    assert c.misses <= 2 * 28, c
    assert c.depth_max < 1e-4, c


def _lattice_aligned_scenes(renderer):
    """Axis-aligned cameras whose central row and column run in lattice planes: through a cell
    edge inside a brick, along a brick edge and through a brick corner, both ways along each
    axis. Odd image sizes put the central ray exactly on the axis."""
    base = two_balls(65, 49)
    prep, grid = renderer.prepare_grid(base)
    lat = grid.lattice
    centre_cells = np.floor((np.array([0.0, 0.0, 0.0]) - prep.origin) / lat.cell).astype(int)
    out = []
    for name, shift in (("cell edge", (3, 5)), ("brick edge", (0, 3)), ("brick corner", (0, 0))):
        for axis in range(3):
            for sign in (1.0, -1.0):
                others = [a for a in range(3) if a != axis]
                pos = np.zeros(3)
                for a, s in zip(others, shift):
                    k = (centre_cells[a] // lat.brick) * lat.brick + s
                    pos[a] = prep.origin[a] + k * lat.cell
                look = pos.copy()
                pos[axis] = sign * 4.0
                look[axis] = 0.0
                up = [0.0, 0.0, 1.0] if axis == 1 else [0.0, 1.0, 0.0]
                doc = base.model_dump(mode="json")
                doc["camera"].update(position=pos.tolist(), look_at=look.tolist(), up=up)
                out.append((f"{name} axis {axis} sign {sign:+.0f}", Scene.model_validate(doc)))
    return out


def test_rays_on_cell_and_brick_faces_and_edges(renderer):
    bad = []
    for name, scene in _lattice_aligned_scenes(renderer):
        ref = render_reference(scene)
        c = compare(renderer.render(scene), ref, scene_size(scene))
        assert ref.hit.sum() > 100, name
        if c.gross or c.depth_max >= 1e-4:
            bad.append((name, c))
    assert not bad, bad


@pytest.mark.parametrize("noise", [False, True])
def test_camera_inside_the_surface_sees_the_inside_first(renderer, noise):
    """The ray starts inside: the sign it carries comes from the cell or brick it starts in."""
    doc = copy.deepcopy(MINIMAL)
    if not noise:
        del doc["field"]["noise"]
    doc["camera"].update(position=[-0.4, 0.0, 0.05], look_at=[0.6, 0.1, -0.2], width=160,
                         height=120, fov_y_deg=70)
    scene = Scene.model_validate(doc)
    ref = render_reference(scene)
    c = compare(renderer.render(scene), ref, scene_size(scene))
    assert ref.hit.all()
    assert c.gross == 0, c
