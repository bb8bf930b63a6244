"""Prepare once, render many: frames that share mesh, field and grid settings reuse one
prepared field and grid (Renderer's content-keyed cache), whatever their camera."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from isomarch.server.render import engine
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL


def scene(**changes) -> Scene:
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=96, height=72)
    for path, value in changes.items():
        node = doc
        *head, last = path.split(".")
        for key in head:
            node = node.setdefault(key, {})
        node[last] = value
    return Scene.model_validate(doc)


@pytest.fixture
def fresh(renderer):
    renderer._prepared.clear()
    renderer._bounds.clear()
    yield renderer
    renderer._prepared.clear()
    renderer._bounds.clear()


@pytest.mark.parametrize("method", ["grid", "march", "segment"])
def test_a_new_camera_reuses_the_prepared_field_and_draws_the_same(fresh, method):
    a = scene(**{"render.method": method})
    b = scene(**{"render.method": method, "camera.position": [0.5, 0.3, 3.8],
                 "render.channels": ["N", "T"]})
    first = fresh.render(a)
    assert first.stats["grid_cached"] is False
    moved = fresh.render(b)
    assert moved.stats["grid_cached"] is True and moved.stats["prep_s"] == 0.0
    fresh._prepared.clear()
    again = fresh.render(b)
    assert again.stats["grid_cached"] is False
    for name, arr in again.channels.items():
        np.testing.assert_array_equal(moved.channels[name], arr, err_msg=name)
    # the file (and its ETag) does not say whether the grid came from the cache
    assert moved.to_exr() == again.to_exr()


@pytest.mark.parametrize(
    "change",
    [
        {"mesh.vertices": [[-0.4, 0, 0], [0.41, 0, 0]]},
        {"mesh.radius": 0.71},
        {"field.threshold": 0.31},
        {"field.noise": None},
        {"render.grid": {"resolution": 80}},
        {"render.grid": {"no_miss": False}},
        {"render.tail_cutoff": 1e-6},
    ],
    ids=["vertex", "radius", "threshold", "noise", "resolution", "no_miss", "tail_cutoff"],
)
def test_what_shapes_the_field_or_grid_is_not_reused(fresh, change):
    fresh.render(scene())
    assert fresh.render(scene(**change)).stats["grid_cached"] is False


def test_the_cache_is_bounded_and_least_recently_used_goes_first(fresh, monkeypatch):
    monkeypatch.setattr(fresh, "prepared_entries", 2)
    s1, s2, s3 = (scene(**{"field.threshold": t}) for t in (0.30, 0.31, 0.32))
    fresh.render(s1)
    fresh.render(s2)
    assert fresh.render(s1).stats["grid_cached"]  # s1 is now the most recent
    fresh.render(s3)  # evicts s2
    assert len(fresh._prepared) == 2
    assert fresh.render(s1).stats["grid_cached"]
    assert not fresh.render(s2).stats["grid_cached"]
    monkeypatch.setattr(fresh, "prepared_bytes", 1)  # over the byte bound: only the newest
    f3 = fresh.render(s3)
    assert list(fresh._prepared) == [engine.prepared_key(s3, f3.stats["resolution"])]
    monkeypatch.setattr(fresh, "prepared_entries", 0)  # off
    fresh._prepared.clear()
    fresh.render(s1)
    assert not fresh.render(s1).stats["grid_cached"]


def test_an_empty_field_is_cached_too(fresh):
    empty = scene(**{"field.threshold": 5.0})
    assert fresh.render(empty).channels["A"].max() == 0
    assert fresh.render(empty).stats["grid_cached"]
