"""The cost channel: the field (or interpolant) evaluations each pixel's ray made."""

from __future__ import annotations

import copy

import numpy as np
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL


def scene(**render) -> Scene:
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=120, height=90)
    doc["render"] = {"channels": ["cost", "T"], **render}
    return Scene.model_validate(doc)


def test_march_cost_is_its_steps_through_the_box(renderer):
    """A missed ray through the box evaluates F once per step and once at its start: twice the
    steps, twice the cost; rays that miss the box cost nothing."""
    a = renderer.render(scene(method="march", march={"steps": 100}))
    b = renderer.render(scene(method="march", march={"steps": 200}))
    miss = (a.channels["A"] == 0) & (b.channels["A"] == 0)
    through = miss & (a.channels["cost"] > 0)
    assert through.sum() > 100 and (miss & ~through).sum() > 100
    assert np.all(b.channels["cost"][miss & ~through] == 0)
    ratio = b.channels["cost"][through].mean() / a.channels["cost"][through].mean()
    assert 1.8 < ratio < 2.2, ratio
    # a hit costs its steps up to the crossing plus the bisection's
    hit = a.channels["A"] > 0
    assert np.all(a.channels["cost"][hit] >= 1 + 10)


def test_grid_cost_is_spent_near_the_surface_only(renderer):
    f = renderer.render(scene())
    cost, hit = f.channels["cost"], f.channels["A"] > 0
    assert np.all(cost[hit] >= 1)  # at least the cubic of the cell that holds the hit
    assert np.median(cost[~hit]) == 0  # empty space and empty bricks cost nothing
    assert cost[hit].mean() < 20, cost[hit].mean()  # measured 8


def test_no_miss_and_segment_count_their_steps(renderer):
    grid = renderer.render(scene(grid={"no_miss": False})).channels["cost"]
    no_miss = renderer.render(scene(grid={"no_miss": True}))
    segment = renderer.render(scene(method="segment"))
    hit = no_miss.channels["A"] > 0
    # tracing F with Lipschitz-safe steps costs more per hit than the interpolant's root
    assert no_miss.channels["cost"][hit].mean() > grid[hit].mean()
    assert np.all(segment.channels["cost"][segment.channels["A"] > 0] >= 2)
