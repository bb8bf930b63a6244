"""The world-aligned lattice (server/render/lattice.py): frames of an animation share cells."""

from __future__ import annotations

import copy
import math

import numpy as np
import pyopencl as cl
import pytest
from hypothesis import given
from hypothesis import strategies as st
from isomarch.server.render import prep as P
from isomarch.server.render.lattice import LADDER_STEPS, ladder_cell, world_lattice
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import BRICK

from .helpers import MINIMAL


@given(st.floats(1e-6, 1e6), st.integers(4, 4096))
def test_ladder_cell_is_a_rung_at_or_below_the_asked_size(longest, resolution):
    cell = ladder_cell(longest, resolution)
    k = math.log2(cell) * LADDER_STEPS
    assert abs(k - round(k)) < 1e-6
    assert cell <= longest / resolution * (1 + 1e-9)
    assert cell > longest / resolution / 2 ** (1 / LADDER_STEPS) * (1 - 1e-9)


@pytest.mark.parametrize("offset", [0.0, 123.456, -7.3e6])
def test_world_lattice_is_snapped_to_bricks_and_covers_the_box(offset):
    doc = copy.deepcopy(MINIMAL)
    doc["mesh"]["vertices"] = [[x + offset, y, z] for x, y, z in doc["mesh"]["vertices"]]
    prep = P.prepare_field(Scene.model_validate(doc))
    moved, lat = world_lattice(prep, 160, BRICK)
    k = moved.origin / lat.brick_size
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    assert np.all(moved.origin <= prep.origin)
    assert np.all(moved.origin + lat.extent >= prep.origin + prep.box_hi)
    # the same vertices in the moved frame
    np.testing.assert_allclose(moved.pos + moved.origin, prep.pos + prep.origin, atol=1e-9)


def test_a_vertex_moving_a_little_keeps_every_cell(renderer):
    """Frames whose vertices move by a fraction of a cell sit on one lattice: same cell edge,
    same world origin, and the corners of bricks the move does not reach are bit-identical."""
    doc = copy.deepcopy(MINIMAL)
    del doc["field"]["noise"]
    doc["render"] = {"grid": {"resolution": 160}}  # a fine lattice: many bricks out of reach
    a = Scene.model_validate(doc)
    prep_a, grid_a = renderer.prepare_grid(a)
    cell = grid_a.lattice.cell
    doc["mesh"]["vertices"][1] = [0.4 + 0.37 * cell, 0.21 * cell, 0.0]
    prep_b, grid_b = renderer.prepare_grid(Scene.model_validate(doc))
    assert grid_b.lattice.cell == cell
    np.testing.assert_array_equal(prep_a.origin, prep_b.origin)
    assert grid_a.lattice.bricks == grid_b.lattice.bricks
    corners = []
    for grid in (grid_a, grid_b):
        host = np.empty((grid.kept.shape[0], (BRICK + 1) ** 3), np.float32)
        cl.enqueue_copy(renderer.queue, host, grid.corners_dev)
        corners.append({tuple(b): host[i] for i, b in enumerate(grid.kept.tolist())})
    bsize = grid_a.lattice.brick_size
    # bricks wholly left of the moved vertex's support (x < 0.4 - 0.7)
    far = [b for b in corners[0] if prep_a.origin[0] + (b[0] + 1) * bsize < -0.31]
    assert len(far) > 10
    for b in far:
        np.testing.assert_array_equal(corners[0][b], corners[1][b])
