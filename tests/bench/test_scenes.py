"""The scene suite of the report: every case is a valid scene document, and the JSON export in
bench/scenes/json/ is what the generator builds (run `suite.py --write` after changing it)."""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from isomarch.server.render.scene import Scene

SCENES = Path(__file__).resolve().parents[2] / "bench" / "scenes"


def _suite():
    name = "isomarch_bench_suite"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, SCENES / "suite.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


suite = _suite()
CASES = suite.cases()


def test_names_are_unique_and_the_issue_groups_are_all_there():
    names = [c.name for c in CASES]
    assert len(names) == len(set(names))
    assert {c.group for c in CASES} == {"smooth", "cloud", "thin", "falloff", "stiff", "extreme"}
    falloffs = {c.doc["field"]["falloff"] for c in CASES if c.group == "falloff"}
    assert falloffs == {"linear", "soft", "wyvill", "blinn", "inverse_square"}
    assert max(len(c.doc["mesh"]["vertices"]) for c in CASES) == 100_000
    assert set(suite.SMOKE) <= set(names)
    for c in CASES:
        assert c.base is None or c.base in names


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_case_is_a_valid_scene(case):
    scene = Scene.model_validate(case.doc)
    assert (scene.camera.width, scene.camera.height) == suite.DEFAULT_SIZE
    assert case.scene_size() > 0


def _same(a, b, path: str = "") -> str | None:
    """Where two JSON values differ (None: nowhere), floats compared to 1e-12 relative: numpy's
    random normals and powers round differently by an ulp on different CPUs (SIMD paths), and
    the export was written on one of them."""
    if isinstance(a, float) or isinstance(b, float):
        ok = isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(
            a, b, rel_tol=1e-12, abs_tol=1e-300)
        return None if ok else f"{path}: {a!r} != {b!r}"
    if isinstance(a, dict) and isinstance(b, dict):
        if set(a) != set(b):
            return f"{path}: keys {sorted(a)} != {sorted(b)}"
        return next((d for k in a if (d := _same(a[k], b[k], f"{path}.{k}"))), None)
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{path}: {len(a)} items != {len(b)}"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := _same(x, y, f"{path}[{i}]"))),
                    None)
    return None if a == b else f"{path}: {a!r} != {b!r}"


def test_json_export_matches_the_generator():
    exported = {p.stem: json.loads(p.read_text()) for p in (SCENES / "json").glob("*.json")}
    want = {c.name: c.doc for c in CASES if c.name not in suite.NOT_EXPORTED}
    assert set(exported) == set(want)
    for name, doc in want.items():
        diff = _same(exported[name], json.loads(json.dumps(doc)), name)
        assert diff is None, diff


def test_minimal_document_is_field_md_section_7():
    doc = suite.minimal((640, 480))
    assert doc == {
        "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
        "field": {"falloff": "soft", "threshold": 0.3,
                  "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2}},
        "camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40,
                   "width": 640, "height": 480},
    }
    assert "noise" not in suite.minimal(noise=False)["field"]
    assert "noise" in suite.MINIMAL["field"]  # building one without noise left the constant


def test_film_cases_are_valid_scenes_at_film_size():
    film = suite.film_cases()
    names = [c.name for c in film]
    assert len(names) == len(set(names)) and not set(names) & set(suite.NOT_EXPORTED)
    assert {"smooth_blobs", "cloud_1k"} <= set(names)
    for c in film:
        scene = Scene.model_validate(c.doc)
        assert (scene.camera.width, scene.camera.height) == suite.FILM_SIZE
        assert c.scene_size() > 0
    noisy = {c.name: c.doc["field"].get("noise") is not None for c in film}
    assert noisy["minimal_noise"] and not noisy["minimal_two_balls"]


def test_animated_cases_move_a_little_per_frame():
    anims = {a.name: a for a in suite.animated_cases()}
    assert set(anims) == {"anim_balls_drift", "anim_noise_offset"}
    for a in anims.values():
        assert len(a.frames) == suite.ANIMATION_FRAMES
        for doc in a.frames:
            scene = Scene.model_validate(doc)
            assert (scene.camera.width, scene.camera.height) == suite.ANIMATION_SIZE
        assert a.scene_size() > 0
    # the balls drift by a small fraction of a default grid cell per frame, nothing else changes
    drift = anims["anim_balls_drift"].frames
    cell = 2.2 / 160  # the support box's longest side over the default resolution, an upper bound
    for f0, f1 in zip(drift, drift[1:]):
        step = np.abs(np.subtract(f1["mesh"]["vertices"], f0["mesh"]["vertices"])).max()
        assert 0 < step < 0.25 * cell
        assert {k: v for k, v in f0.items() if k != "mesh"} == {
            k: v for k, v in f1.items() if k != "mesh"}
        assert "noise" not in f0["field"]
    # the noise offset moves, the vertices stay
    moving = anims["anim_noise_offset"].frames
    offsets = [tuple(d["field"]["noise"]["offset"]) for d in moving]
    assert len(set(offsets)) == len(offsets)
    assert all(d["mesh"] == moving[0]["mesh"] for d in moving)
    shorter = suite.animated_cases((48, 27), frames=3)
    assert all(len(a.frames) == 3 and a.frames[0]["camera"]["width"] == 48 for a in shorter)
