"""The scene suite of the report: every case is a valid scene document, and the JSON export in
bench/scenes/json/ is what the generator builds (run `suite.py --write` after changing it)."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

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


def test_json_export_matches_the_generator():
    exported = {p.stem: json.loads(p.read_text()) for p in (SCENES / "json").glob("*.json")}
    want = {c.name: c.doc for c in CASES if c.name not in suite.NOT_EXPORTED}
    assert set(exported) == set(want)
    for name, doc in want.items():
        assert exported[name] == json.loads(json.dumps(doc)), name
