"""The stiff and extreme cases of the scene suite (bench/scenes/suite.py) against the reference.

Each case is rendered with the default settings of every method (grid, grid in its no-miss
mode, march, segment) at 64x36 and held to its ``Bound`` (the suite's DEFAULT_BOUND unless the
case says why not): coverage disagreement, depth error p99 relative to the case's size, normal
error p99; and to no gross pixel at all (FIELD.md section 8: a coverage disagreement, or a hit
off by more than 1e-3 of the size; a p99 bound alone would let 1% of the pixels be wrong by any
amount), with the largest depth error under DEPTH_MAX. Every hit must lie on the surface: its
distance estimate |F - T| / |grad F| (float64, at the hit rebuilt from the T channel) below 1e-3
of the size, which needs no reference at all. No channel may hold a NaN or an Inf. A translated
or scaled copy is held to the same bound as the case it copies, and its errors to twice that
case's (plus one pixel of coverage and 1e-6 of the size in depth: the rounding of float32
coordinates in a local frame).

Where a case fails because of the renderer, its test is marked xfail(strict=True) with the
diagnosis, so a fix shows up as an XPASS to remove the mark.
"""

from __future__ import annotations

import importlib.util
import sys
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from isomarch.server.render.reference import field_gradient, field_value, render_reference
from isomarch.server.render.scene import Scene

from .helpers import compare

SIZE = (64, 36)
SUITE_PATH = Path(__file__).resolve().parents[2] / "bench" / "scenes" / "suite.py"
#: the largest depth error allowed on any pixel, relative to the size: 3x the worst measured
#: (1.7e-4, stiff_threshold_high with segment tracing; the others measure <= 5e-5)
DEPTH_MAX = 5e-4
#: the methods, as render settings
METHODS = {
    "grid": {"method": "grid", "grid": {"no_miss": False, "resolution": 160}},
    "no_miss": {"method": "grid"},  # the defaults: no-miss, the resolution from the image
    "march": {"method": "march"},
    "segment": {"method": "segment"},
}
#: a hit whose distance to the surface, |F - T| / |grad F|, is over this fraction of the size
#: is not on the surface at all (ten times the depth bound; none is allowed)
OFF_SURFACE = 1e-3


def _load_suite():
    name = "isomarch_bench_suite"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, SUITE_PATH)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


suite = _load_suite()
ALL = suite.by_name(SIZE)
CASES = {n: c for n, c in ALL.items() if c.group in ("stiff", "extreme")}

#: (case, method) -> why the test is expected to fail (none left: add one with its reason
#: rather than loosening a bound)
KNOWN: dict[tuple[str, str], str] = {}


@cache
def _reference(name: str):
    case = ALL[name]
    return render_reference(
        Scene.model_validate(case.doc), samples_per_unit=case.reference_samples_per_unit
    )


@cache
def _measure(renderer, name: str, method: str):
    case = ALL[name]
    scene = Scene.model_validate(
        {**case.doc, "render": {**METHODS[method], "channels": ["N", "P", "T", "cost"]}}
    )
    frame = renderer.render(scene)
    ref = _reference(name)
    c = compare(frame, ref, case.scene_size())
    a = frame.channels["A"] > 0.5
    nonfinite = sorted(k for k, v in frame.channels.items() if not np.all(np.isfinite(v)))
    # the hit points in float64 from the ray distance (P is float32 world: useless at 1e7)
    d = scene.camera.ray_directions()[a]
    p = np.asarray(scene.camera.position) + frame.channels["T"][a].astype(np.float64)[:, None] * d
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.abs(field_value(p, scene) - scene.field.threshold) / np.linalg.norm(
            field_gradient(p, scene), axis=1
        )
    off = int(np.sum(~(dist <= OFF_SURFACE * case.scene_size())))
    return c, nonfinite, float(ref.hit.mean()), off


def _params():
    out = []
    for name in CASES:
        for method in METHODS:
            marks = []
            if (name, method) in KNOWN:
                marks.append(pytest.mark.xfail(strict=True, reason=KNOWN[(name, method)]))
            out.append(pytest.param(name, method, marks=marks, id=f"{name}-{method}"))
    return out


@pytest.mark.parametrize("name, method", _params())
def test_case_within_its_bound(renderer, name, method):
    case = CASES[name]
    bound = case.bound
    c, nonfinite, hit, off = _measure(renderer, name, method)
    assert hit > 0.01, "the case must show a surface at this image size"
    assert not nonfinite, f"NaN or Inf in {nonfinite}"
    assert off == 0, f"{off} hits off the surface by more than {OFF_SURFACE:g} of the size"
    assert c.gross == 0, c  # measured: 0 on every case and method
    assert c.depth_max <= DEPTH_MAX, c
    assert c.coverage_disagree <= bound.coverage, c
    assert c.depth_p99 <= bound.depth_p99, c
    assert c.normal_p99_deg is not None and c.normal_p99_deg <= bound.normal_p99_deg, c


COPIES = [(n, c.base) for n, c in CASES.items() if c.base is not None]


@pytest.mark.parametrize("name, base", COPIES, ids=[n for n, _ in COPIES])
@pytest.mark.parametrize("method", list(METHODS))
def test_copy_errors_within_twice_the_originals(renderer, name, base, method):
    """A translated or scaled copy: the same bound as the original (test above, and here for a
    base outside the stiff and extreme groups), and errors within twice the original's."""
    assert ALL[name].bound == ALL[base].bound
    c, nonfinite, _, off = _measure(renderer, name, method)
    b, b_nonfinite, _, b_off = _measure(renderer, base, method)
    assert not nonfinite and not b_nonfinite
    one_pixel = 1.0 / (SIZE[0] * SIZE[1])
    assert c.coverage_disagree <= 2 * b.coverage_disagree + one_pixel, (c, b)
    assert c.depth_p99 <= 2 * b.depth_p99 + 1e-6, (c, b)
    # the root polish stops within 8 float32 steps of t (im_t_tol), and where F's float32
    # rounding differs in the copy the largest error of one pixel moves by more: measured
    # 8.7e-6 of the size on the 1e-4 copy (its original: 1.5e-6), still 100x under the bar
    assert c.depth_max <= 2 * b.depth_max + 1e-5, (c, b)
    assert c.normal_p99_deg <= 2 * b.normal_p99_deg + 1e-3, (c, b)
    assert c.gross <= 2 * b.gross
    assert off <= 2 * b_off
