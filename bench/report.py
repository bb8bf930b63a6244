"""Error against run time: the work-precision report of every scene in bench/scenes/ (issue 3).

Every case of the suite (``bench/scenes/suite.py``) is rendered with every *family* of settings
in :data:`FAMILIES`, each a line of settings from cheap to fine with the same number of points
(6; a method without a knob is one point): plain marching at 6 ``render.march.steps``, the
grid without ``render.grid.no_miss`` at 6 ``render.grid.resolution`` with ``refine_iters`` 8
(the default) and again with 0, and, once the scene model has them, segment tracing
(``render.method = "segment"``), the grid with ``render.grid.no_miss`` at the 6 resolutions,
and the defaults (a render object that says nothing but the method: the grid at the
resolution the image footprint gives, no-miss unless it is an inverse_square cloud). A family
whose field is not in the scene model at run time is left out (and named in the report), so
the report runs before and after they land. Each image is compared with the float64
reference (``render_reference``) in FIELD.md section 8's terms:

* coverage disagreement: the share of pixels where hit and miss differ, split into misses
  (the reference hits, the render does not) and false hits;
* depth error: ``|Z - Z_ref|`` over the pixels both hit, relative to the case's size (the
  diagonal of the vertices' support box unless the case names another length): mean, p99, max;
* gross pixels, a count: coverage disagreements plus pixels both hit whose depth error is over
  ``GROSS_DEPTH`` (1e-3) of the size (a skipped front surface, a root on another layer);
* normal error: the angle between the N channel and the reference normal: mean, p99, max.

A setting *meets the bar* when its coverage disagreement is below 0.1%, its depth p99 below
1e-4 of the size, and it has no gross pixel (and no non-finite value).

Run time is the median ``total_s`` of the frame's statistics over ``--repeat`` runs after one
untimed warm-up run (PoCL JIT-compiles a kernel at its first launch), and more runs while they
add up to less than ``--min-time`` seconds (up to MAX_TIMED_RUNS): the same warm-up and the
same rule for every setting of every method. Along each family the sweep stops once a
run, or the next one's predicted time, is over ``--cap`` seconds (listed as skipped).

For each case and family the report gives how many of its settings meet the bar, the fastest
that does (or, where none does, the closest one and its errors) and its time against the
fastest march setting meeting it; the whole sweep is in each case's table and plot.

Two more sections:

* flicker (issue "The first hit, always"): short animations of the minimal document
  (``suite.animated_cases``: its balls drifting by a fraction of a cell per frame, its noise
  offset moving), 8 frames at 160x90, a few settings per family: the share of pixels whose
  coverage flips between consecutive frames where the reference's does not, and the temporal
  depth noise, the p99 over the pixels every frame and the reference cover of ``|dZ -
  dZ_ref|`` between consecutive frames over the size (mean over frame pairs, and the max);
* film: the headline cases (``suite.film_cases``) measured at 1280x720 with the grid at 160
  cells, march at 160 and 640 steps, and the extra families when present (the defaults among
  them): time, coverage, depth p99
  and max, gross pixels. On by default in the full report (a few minutes); the smoke run does
  it at 96x54.

Images of the sweep are small, so the grid's preparation (a cost per frame, not per pixel)
weighs more than it would at film sizes; the summary therefore also gives each family's ratio
to march extrapolated to 1280x720 (``fixed + render_s * pixels``; an estimate, labelled as such);
the film section measures the headline cases there.

Writes into ``--out``: ``report.json`` (every figure, device, library versions, date, git
state), ``report.md`` (the tables) and ``<case>.png`` (one work-precision plot per case).

    .venv/bin/python bench/report.py --out bench/results/report           # make report
    .venv/bin/python bench/report.py --smoke --out bench/results/tmp/rs    # make report-smoke
    .venv/bin/python bench/report.py --out /tmp/r --scenes cloud_1k,falloff_soft --no-film
    .venv/bin/python bench/report.py --out /tmp/f --no-sweep --no-flicker  # the film section
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import os
import platform
import statistics
import subprocess
import sys
import time
import traceback
from dataclasses import asdict, dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

#: the bar: depth p99 below this fraction of the case's size ...
BAR_DEPTH_P99 = 1e-4
#: ... with coverage disagreement below this fraction of the pixels ...
BAR_COVERAGE = 1e-3
#: ... and at most this many gross pixels (FIELD.md section 8: a frame is right when it has none)
BAR_GROSS = 0
#: a pixel both cover is gross when its depth error is over this fraction of the size
GROSS_DEPTH = 1e-3
#: the image the speedup is extrapolated to
FILM = (1280, 720)
#: march's steps when a document says nothing
DEFAULT_MARCH_STEPS = 640
#: the smoke run's film size
SMOKE_FILM = (96, 54)


def load_suite() -> ModuleType:
    """bench/scenes/suite.py as a module (bench/ is not a package)."""
    name = "isomarch_bench_suite"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, HERE / "scenes" / "suite.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------------------------------------
# Settings
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Setting:
    """One point of the sweep: a render object, and the family (line) it is drawn on."""

    family: str
    label: str
    render_json: str  # the render object, as canonical JSON (hashable)

    @property
    def render_doc(self) -> dict:
        return json.loads(self.render_json)

    @property
    def method(self) -> str:
        return self.render_doc["method"]

    def key(self) -> str:
        return self.render_json


#: short names of the knobs in labels
_KNOB_NAMES = {"march.steps": "steps", "grid.resolution": "res"}


@dataclass(frozen=True, eq=False)
class Family:
    """A line of settings: a render object with one knob (a dotted path into it) swept over
    `values` (the full report), `smoke`, `flicker` and `film` (the sections' subsets). Without
    a knob the family is one setting, in every section. `requires` ("Class.field" of
    isomarch.server.render.scene): the family is left out unless that model has that field."""

    name: str
    render: dict
    knob: str | None = None
    values: tuple = ()
    smoke: tuple = ()
    flicker: tuple = ()
    film: tuple = ()
    requires: str | None = None

    def available(self) -> bool:
        if self.requires is None:
            return True
        from isomarch.server.render import scene as scene_model

        cls, name = self.requires.split(".")
        model = getattr(scene_model, cls, None)
        return model is not None and name in getattr(model, "model_fields", {})

    @property
    def method(self) -> str:
        return self.render["method"]

    def settings(self, section: str = "values") -> list[Setting]:
        """The family's settings for one section: "values" (the full sweep), "smoke",
        "flicker" or "film"."""
        if self.knob is None:
            return [Setting(self.name, self.name, json.dumps(self.render, sort_keys=True))]
        out = []
        *path, last = self.knob.split(".")
        for v in getattr(self, section):
            r = copy.deepcopy(self.render)
            node = r
            for k in path:
                node = node.setdefault(k, {})
            node[last] = v
            label = f"{self.name} {_KNOB_NAMES.get(self.knob, last)}={v}"
            out.append(Setting(self.name, label, json.dumps(r, sort_keys=True)))
        return out


#: the grid's resolutions and march's step counts of the full sweep: 6 points each
RESOLUTIONS = (20, 40, 80, 160, 320, 640)
STEPS = (20, 40, 80, 160, 640, 2560)

#: The families of the sweep. Adding a method or a knob is one line here; `requires` keeps a
#: line out until the scene model has its field.
FAMILIES = [
    Family("march", {"method": "march"}, "march.steps", STEPS, smoke=(80, 320),
           flicker=(80, 640), film=(160, 640)),
    Family("grid", {"method": "grid", "refine_iters": 8, "grid": {"no_miss": False}},
           "grid.resolution", RESOLUTIONS, smoke=(40, 160), flicker=(40, 160), film=(160,)),
    Family("grid refine=0", {"method": "grid", "refine_iters": 0, "grid": {"no_miss": False}},
           "grid.resolution", RESOLUTIONS, smoke=(40, 160), flicker=(160,)),
    Family("segment", {"method": "segment"}, requires="RenderSettings.segment"),
    Family("grid no_miss", {"method": "grid", "refine_iters": 8, "grid": {"no_miss": True}},
           "grid.resolution", RESOLUTIONS, smoke=(40, 160), flicker=(40, 160), film=(160,),
           requires="GridSettings.no_miss"),
    # what a document without a render object gets: the resolution from the image footprint,
    # grid.no_miss 'auto'
    Family("default", {"method": "grid"}, requires="GridSettings.cell_pixels"),
    # the grid or segment tracing by server/render/auto.py's cost model
    Family("auto", {"method": "auto"}),
]


def families() -> list[Family]:
    """The families whose fields the scene model has now."""
    return [f for f in FAMILIES if f.available()]


def sweep(smoke: bool) -> list[list[Setting]]:
    """The available families' settings, each from cheap to fine."""
    return [f.settings("smoke" if smoke else "values") for f in families()]


def default_labels() -> set[str]:
    """The labels of the settings a document without a render object gets (the default
    family) and of march's default steps."""
    out = set()
    for f in families():
        for s in f.settings("values"):
            r = s.render_doc
            if r == {"method": "march", "march": {"steps": DEFAULT_MARCH_STEPS}} or r == {
                "method": "grid"
            }:
                out.add(s.label)
    return out


def _render_object(setting: Setting) -> dict:
    return {**setting.render_doc, "channels": ["N", "T"]}


# ---------------------------------------------------------------------------------------------
# Errors against the reference
# ---------------------------------------------------------------------------------------------


def _stats(x: np.ndarray) -> dict[str, float | None]:
    if x.size == 0:
        return {"mean": None, "p99": None, "max": None}
    return {
        "mean": float(np.mean(x)),
        "p99": float(np.percentile(x, 99)),
        "max": float(np.max(x)),
    }


#: a hit whose distance estimate |F - T| / |grad F| exceeds this fraction of the size is off
#: the surface: a root the method made up, not an inaccurate one
OFF_SURFACE = 1e-3


def off_surface(channels: dict[str, np.ndarray], scene, size: float) -> int:
    """Hits farther from the surface than OFF_SURFACE * size, by the float64 field at the hit
    rebuilt from the T channel (no reference needed)."""
    from isomarch.server.render.reference import field_gradient, field_value

    a = channels["A"] >= 0.5
    if not a.any():
        return 0
    d = scene.camera.ray_directions()[a]
    p = np.asarray(scene.camera.position) + channels["T"][a].astype(np.float64)[:, None] * d
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.abs(field_value(p, scene) - scene.field.threshold) / np.linalg.norm(
            field_gradient(p, scene), axis=1
        )
    return int(np.sum(~(dist <= OFF_SURFACE * size)))


def meets_bar(e: dict[str, Any]) -> bool:
    """The bar, from a run's errors: coverage, depth p99, gross pixels, finite values."""
    d99 = e["depth"]["p99"]
    depth_ok = (d99 is not None and d99 < BAR_DEPTH_P99) or (d99 is None
                                                            and e["reference_hits"] == 0)
    return bool(depth_ok and e["coverage"] < BAR_COVERAGE and e["gross_pixels"] <= BAR_GROSS
                and not e["nonfinite"])


def errors(channels: dict[str, np.ndarray], ref, size: float) -> dict[str, Any]:
    """Coverage, depth, gross and normal errors of a frame's channels against a ReferenceImage
    (channels and reference of the same pixels)."""
    nonfinite = sorted(k for k, v in channels.items() if not np.all(np.isfinite(v)))
    a = channels["A"] >= 0.5
    npix = a.size
    both = a & ref.hit
    z = channels["Z"][both].astype(np.float64)
    dz = np.abs(z - ref.depth[both]) / size
    dz = np.where(np.isfinite(dz), dz, np.inf)
    miss = int(np.sum(ref.hit & ~a))
    false = int(np.sum(a & ~ref.hit))
    gross_depth = int(np.sum(dz > GROSS_DEPTH))
    out: dict[str, Any] = {
        "pixels": int(npix),
        "reference_hits": int(ref.hit.sum()),
        "coverage": float(np.mean(a != ref.hit)),
        "misses": float(miss / npix),
        "false_hits": float(false / npix),
        "miss_pixels": miss,
        "false_hit_pixels": false,
        "gross_depth_pixels": gross_depth,
        "gross_pixels": miss + false + gross_depth,
        "depth": _stats(dz),
        "depth_over_1e-2": float(np.sum(dz > 1e-2) / npix),
        "normal_deg": {"mean": None, "p99": None, "max": None},
        "nonfinite": nonfinite,
    }
    if "N.X" in channels and both.any():
        n = np.stack([channels[f"N.{c}"] for c in "XYZ"], -1)[both].astype(np.float64)
        nr = ref.normal[both]
        ok = np.all(np.isfinite(nr), axis=1) & np.all(np.isfinite(n), axis=1)
        nn = np.linalg.norm(n[ok], axis=1)
        cos = np.sum(n[ok] * nr[ok], axis=1) / np.where(nn > 0, nn, 1.0)
        out["normal_deg"] = _stats(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    out["meets_bar"] = meets_bar(out)
    return out


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


#: timed runs of one setting at most, however short its frames (--min-time)
MAX_TIMED_RUNS = 15


def timed(
    renderer, scene, repeat: int, warmup: bool, min_s: float = 0.0
) -> tuple[Any, dict[str, Any]]:
    """Renders `scene`: one untimed warm-up run (unless told not to), then `repeat` timed runs,
    and more while they add up to less than `min_s` seconds (at most MAX_TIMED_RUNS: a frame
    of a few milliseconds is at the mercy of the machine's load, and three of them decide
    nothing), the same rule for every setting; returns the last frame and the medians of its
    statistics' times."""
    if warmup:
        renderer.render(scene)
    runs: list = []
    spent = 0.0
    while len(runs) < repeat or (spent < min_s and len(runs) < MAX_TIMED_RUNS):
        frame = renderer.render(scene)
        runs.append(frame.stats)
        spent += float(frame.stats["total_s"])
    med: dict[str, Any] = {
        k: statistics.median(float(r.get(k, 0.0)) for r in runs)
        for k in ("total_s", "field_s", "prep_s", "render_s", "build_s")
    }
    med["runs"] = len(runs)
    med["warmup_runs"] = int(warmup)
    med["all_total_s"] = [float(r["total_s"]) for r in runs]
    med["corners_evaluated"] = int(frame.stats.get("corners_evaluated", 0))
    return frame, med


#: the interleaved timing of the fastest, default and auto settings goes on while its rounds
#: add up to under this many times --min-time (at most MAX_TIMED_RUNS rounds)
INTERLEAVED_MIN_TIMES = 5


def interleaved(renderer, doc: dict, runs: list[dict], args) -> dict[str, Any] | None:
    """The fastest setting meeting the bar, the default and auto timed again in rounds, one
    run of each per round, so that a slow spell of the shared machine (which the sweep's
    settings, timed one after another, each meet alone) weighs on the three alike: the
    medians per label. None where there is nothing to compare."""
    from isomarch.server.render.scene import Scene

    best = _best(runs)
    rows = {r["label"]: r for r in runs if r.get("time")}
    labels = list(dict.fromkeys(x for x in (best and best["label"], "default", "auto")
                                if x in rows))
    if best is None or len(labels) < 2:
        return None
    scenes = {k: Scene.model_validate({**doc, "render": {**rows[k]["render"],
                                                          "channels": ["N", "T"]}})
              for k in labels}
    times: dict[str, list[float]] = {k: [] for k in labels}
    spent, rounds = 0.0, 0
    budget = INTERLEAVED_MIN_TIMES * args.min_time
    while rounds < args.repeat or (spent < budget and rounds < MAX_TIMED_RUNS):
        for k, scene in scenes.items():
            t = float(renderer.render(scene).stats["total_s"])
            times[k].append(t)
            spent += t
        rounds += 1
    return {"rounds": rounds, "best": best["label"],
            "s": {k: statistics.median(v) for k, v in times.items()}}


def film_time(t: dict[str, Any], pixels: int) -> float:
    """The frame's time extrapolated to FILM: the per-frame part plus render_s per pixel."""
    fixed = t["total_s"] - t["render_s"]
    return fixed + t["render_s"] * (FILM[0] * FILM[1]) / pixels


def _with_size(doc: dict, w: int, h: int) -> dict:
    return {**doc, "camera": {**doc["camera"], "width": int(w), "height": int(h)}}


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.2e}"


def _err_line(e: dict[str, Any]) -> str:
    return (f"cov {100 * e['coverage']:.3f}% (miss {e['miss_pixels']}, false "
            f"{e['false_hit_pixels']})  depth p99 {_g(e['depth']['p99'])} max "
            f"{_g(e['depth']['max'])}  gross {e['gross_pixels']}")


# ---------------------------------------------------------------------------------------------
# One case of the sweep
# ---------------------------------------------------------------------------------------------


def run_case(renderer, case, size: tuple[int, int], args, log) -> dict[str, Any]:
    from isomarch.server.render.reference import render_reference
    from isomarch.server.render.scene import Scene

    w = max(8, round(size[0] * case.image_scale))
    h = max(8, round(size[1] * case.image_scale))
    doc = _with_size(case.doc, w, h)
    length = case.scene_size()
    t0 = time.perf_counter()
    ref = render_reference(Scene.model_validate(doc),
                           samples_per_unit=case.reference_samples_per_unit)
    ref_s = time.perf_counter() - t0
    # The reference only sees crossings its step h resolves: check it against itself at h / 2.
    fine = render_reference(Scene.model_validate(doc), samples_per_unit=2.0 / ref.step)
    both = ref.hit & fine.hit
    self_check = {
        "coverage": float(np.mean(ref.hit != fine.hit)),
        "coverage_pixels": int(np.sum(ref.hit != fine.hit)),
        "depth_max": float(np.max(np.abs(ref.depth[both] - fine.depth[both]), initial=0.0))
        / length,
    }
    log(f"{case.name}: {w}x{h}, {len(doc['mesh']['vertices'])} vertices, reference {ref_s:.2f}s, "
        f"{100 * ref.hit.mean():.1f}% hit")
    out: dict[str, Any] = {
        "name": case.name,
        "group": case.group,
        "about": case.about,
        "base": case.base,
        "size": length,
        "width": w,
        "height": h,
        "vertices": len(doc["mesh"]["vertices"]),
        "falloff": doc["field"]["falloff"],
        "reference_s": ref_s,
        "reference_step": ref.step,
        "reference_self_check": self_check,
        "reference_hit_fraction": float(ref.hit.mean()),
        "runs": [],
        "skipped": [],
    }
    done: dict[str, dict] = {}
    for family in sweep(args.smoke):
        prev_t: float | None = None
        for i, setting in enumerate(family):
            key = setting.key()
            if key in done:  # the same render object in another family: measured once
                row = {**done[key], "family": setting.family, "label": setting.label}
                out["runs"].append(row)
                prev_t = row["time"]["total_s"] if row.get("time") else prev_t
                continue
            row: dict[str, Any] = {
                "family": setting.family,
                "label": setting.label,
                "method": setting.method,
                "render": setting.render_doc,
            }
            scene = Scene.model_validate({**doc, "render": _render_object(setting)})
            try:
                frame, tm = timed(renderer, scene, args.repeat, not args.no_warmup, args.min_time)
                row["time"] = tm
                row["ran"] = frame.stats["method"]
                row["error"] = errors(frame.channels, ref, length)
                row["error"]["off_surface_pixels"] = off_surface(frame.channels, scene, length)
            except Exception as exc:  # a crash is a finding: keep it in the report
                row["time"] = None
                row["crash"] = f"{type(exc).__name__}: {exc}"
                row["traceback"] = traceback.format_exc(limit=4)
                out["runs"].append(row)
                done[key] = row
                log(f"  {setting.label}: CRASH {row['crash']}")
                break
            out["runs"].append(row)
            done[key] = row
            e = row["error"]
            log(f"  {setting.label:28s} {tm['total_s']:7.3f}s  {_err_line(e)}  normal p99 "
                f"{_g(e['normal_deg']['p99'])}  off-surface {e['off_surface_pixels']}"
                f"{'  NONFINITE ' + str(e['nonfinite']) if e['nonfinite'] else ''}"
                f"{'  *' if e['meets_bar'] else ''}")
            t = tm["total_s"]
            growth = min(max(t / prev_t, 1.5), 8.0) if prev_t else 2.0
            prev_t = t
            nxt = family[i + 1] if i + 1 < len(family) else None
            over = t > args.cap or t * growth > args.cap
            if nxt is not None and nxt.key() not in done and over:
                for s in family[i + 1 :]:
                    out["skipped"].append({"family": s.family, "label": s.label,
                                           "why": f"predicted {t * growth:.1f}s > cap {args.cap}s"})
                break
    summarize(out)
    out["interleaved"] = interleaved(renderer, doc, out["runs"], args)
    return out


def _best(rows: list[dict]) -> dict | None:
    ok = [r for r in rows if r.get("time") and r["error"]["meets_bar"]]
    return min(ok, key=lambda r: r["time"]["total_s"]) if ok else None


def _closest(rows: list[dict]) -> dict | None:
    """The run nearest the bar: fewest gross pixels, then smallest coverage, then depth p99."""
    ok = [r for r in rows if r.get("time")]
    if not ok:
        return None
    p99 = [r["error"]["depth"]["p99"] for r in ok]
    return min(zip(ok, p99), key=lambda x: (x[0]["error"]["gross_pixels"],
                                            x[0]["error"]["coverage"],
                                            x[1] if x[1] is not None else 0.0))[0]


def _brief(r: dict) -> dict[str, Any]:
    e = r["error"]
    return {"label": r["label"], "s": r["time"]["total_s"], "coverage": e["coverage"],
            "depth_p99": e["depth"]["p99"], "depth_max": e["depth"]["max"],
            "gross_pixels": e["gross_pixels"]}


def summarize(case: dict[str, Any]) -> None:
    """Adds the fastest settings meeting the bar (overall, per method, per family), speedups
    and flags to a case's result."""
    runs = list({r["label"]: r for r in case["runs"]}.values())  # one row per setting
    best = _best(runs)
    march = [r for r in runs if r["method"] == "march"]
    grid = [r for r in runs if r["method"] == "grid"]
    mbest, gbest = _best(march), _best(grid)
    pixels = case["width"] * case["height"]
    s: dict[str, Any] = {
        "best": best and best["label"],
        "best_s": best and best["time"]["total_s"],
        "march_best": mbest and mbest["label"],
        "march_best_s": mbest and mbest["time"]["total_s"],
        "grid_best": gbest and gbest["label"],
        "grid_best_s": gbest and gbest["time"]["total_s"],
        "speedup": None,
        "grid_speedup": None,
        "grid_speedup_film": None,
        "families": {},
    }
    if best and mbest:
        s["speedup"] = mbest["time"]["total_s"] / best["time"]["total_s"]
    if gbest and mbest:
        s["grid_speedup"] = mbest["time"]["total_s"] / gbest["time"]["total_s"]
        s["grid_speedup_film"] = film_time(mbest["time"], pixels) / film_time(gbest["time"], pixels)
    for fam in dict.fromkeys(r["family"] for r in runs):
        rows = [r for r in runs if r["family"] == fam]
        fb, close = _best(rows), _closest(rows)
        s["families"][fam] = {
            "method": rows[0]["method"],
            "settings": len(rows),
            "measured": sum(1 for r in rows if r.get("time")),
            "meeting": sum(1 for r in rows if r.get("time") and r["error"]["meets_bar"]),
            "best": fb and fb["label"],
            "best_s": fb and fb["time"]["total_s"],
            "vs_march": (mbest["time"]["total_s"] / fb["time"]["total_s"]) if fb and mbest
            else None,
            "vs_march_film": (film_time(mbest["time"], pixels) / film_time(fb["time"], pixels))
            if fb and mbest else None,
            "closest": None if fb or close is None else _brief(close),
        }
    finest = max((r for r in march if r.get("time")), key=lambda r: r["render"]["march"]["steps"],
                 default=None)
    if finest is not None and mbest is None:
        s["march_finest"] = finest["label"]
        s["march_finest_error"] = {
            "coverage": finest["error"]["coverage"],
            "depth_p99": finest["error"]["depth"]["p99"],
            "gross_pixels": finest["error"]["gross_pixels"],
        }
    case["summary"] = s
    flags = []
    for r in case["runs"]:
        if r.get("crash"):
            flags.append(f"{r['label']}: crash: {r['crash']}")
        elif r["error"]["nonfinite"]:
            flags.append(f"{r['label']}: non-finite values in {', '.join(r['error']['nonfinite'])}")
    # Wrong roots at the defaults and at the fastest setting meeting the bar (which has no gross
    # pixel by the bar, but may still have off-surface hits by the field at its T channel).
    defaults = default_labels()
    watch = {best and best["label"], *defaults}
    for r in runs:
        if not r.get("time") or r["label"] not in watch:
            continue
        e = r["error"]
        if e["gross_pixels"]:
            what = " (default)" if r["label"] in defaults else ""
            flags.append(f"{r['label']}{what}: {e['gross_pixels']} gross pixels ("
                         f"{e['miss_pixels']} misses, {e['false_hit_pixels']} false hits, "
                         f"{e['gross_depth_pixels']} depth errors over {GROSS_DEPTH:g} of the "
                         f"size; depth max {_g(e['depth']['max'])})")
        if e.get("off_surface_pixels"):
            flags.append(f"{r['label']}: {e['off_surface_pixels']} hits off the surface "
                         f"(|F - T| / |grad F| over {OFF_SURFACE:g} of the size)")
    sc = case["reference_self_check"]
    if sc["coverage"] > BAR_COVERAGE / 2 or sc["depth_max"] > BAR_DEPTH_P99 / 10:
        flags.append(f"the reference at h and h/2 disagree: coverage {100 * sc['coverage']:.3f}%, "
                     f"depth max {sc['depth_max']:.2e}: errors here are partly the reference's")
    elif sc.get("coverage_pixels"):
        flags.append(f"the reference at h and h/2 disagree on {sc['coverage_pixels']} pixels: "
                     "as many gross pixels here may be the reference's")
    case["flags"] = sorted(set(flags))


# ---------------------------------------------------------------------------------------------
# Flicker: animated cases
# ---------------------------------------------------------------------------------------------


def flicker_metrics(cov: list[np.ndarray], z: list[np.ndarray], ref_hit: list[np.ndarray],
                    ref_depth: list[np.ndarray], size: float) -> dict[str, Any]:
    """Temporal errors of a sequence of frames (coverage masks and Z) against the reference's.

    flip_share: pixels whose coverage changes between consecutive frames while the
    reference's does not, over (frame pairs x pixels); depth_noise: per frame pair, the p99 over
    the pixels both frames and both references cover of |(Z1 - Z0) - (Zref1 - Zref0)| / size;
    its mean over the pairs and the max over every such pixel."""
    pairs = len(cov) - 1
    npix = cov[0].size
    flips = ref_flips = stuck = 0
    p99s, dmax = [], 0.0
    for k in range(pairs):
        steady = ref_hit[k] == ref_hit[k + 1]
        flips += int(np.sum((cov[k] != cov[k + 1]) & steady))
        ref_flips += int(np.sum(~steady))
        stuck += int(np.sum((cov[k] == cov[k + 1]) & ~steady))
        all_cover = cov[k] & cov[k + 1] & ref_hit[k] & ref_hit[k + 1]
        if all_cover.any():
            dz = (z[k + 1][all_cover].astype(np.float64) - z[k][all_cover]) - (
                ref_depth[k + 1][all_cover] - ref_depth[k][all_cover])
            dz = np.abs(dz) / size
            dz = np.where(np.isfinite(dz), dz, np.inf)
            p99s.append(float(np.percentile(dz, 99)))
            dmax = max(dmax, float(dz.max()))
    return {
        "frame_pairs": pairs,
        "flip_pixels": flips,
        "flip_share": flips / (pairs * npix) if pairs else 0.0,
        "reference_flip_pixels": ref_flips,
        "unflipped_pixels": stuck,
        "depth_noise_p99_mean": float(np.mean(p99s)) if p99s else None,
        "depth_noise_max": dmax if p99s else None,
    }


def flicker_settings(smoke: bool) -> list[Setting]:
    return [s for f in families() for s in f.settings("smoke" if smoke else "flicker")]


def run_flicker(renderer, anim, args, log) -> dict[str, Any]:
    from isomarch.server.render.reference import render_reference
    from isomarch.server.render.scene import Scene

    docs = anim.frames
    length = anim.scene_size()
    w, h = docs[0]["camera"]["width"], docs[0]["camera"]["height"]
    t0 = time.perf_counter()
    refs = [render_reference(Scene.model_validate(d)) for d in docs]
    ref_s = time.perf_counter() - t0
    out: dict[str, Any] = {
        "name": anim.name,
        "about": anim.about,
        "frames": len(docs),
        "width": w,
        "height": h,
        "size": length,
        "reference_s": ref_s,
        "reference_flip_pixels": int(sum(np.sum(refs[k].hit != refs[k + 1].hit)
                                         for k in range(len(refs) - 1))),
        "runs": [],
    }
    log(f"{anim.name}: {len(docs)} frames of {w}x{h}, references {ref_s:.2f}s, "
        f"{out['reference_flip_pixels']} reference coverage flips")
    for setting in flicker_settings(args.smoke):
        row: dict[str, Any] = {"family": setting.family, "label": setting.label,
                               "method": setting.method, "render": setting.render_doc}
        try:
            cov, z, errs, secs = [], [], [], []
            for d, ref in zip(docs, refs):
                scene = Scene.model_validate({**d, "render": _render_object(setting)})
                frame = renderer.render(scene)
                secs.append(float(frame.stats["total_s"]))
                cov.append(frame.channels["A"] >= 0.5)
                z.append(frame.channels["Z"])
                errs.append(errors(frame.channels, ref, length))
        except Exception as exc:
            row["crash"] = f"{type(exc).__name__}: {exc}"
            out["runs"].append(row)
            log(f"  {setting.label}: CRASH {row['crash']}")
            continue
        row.update(flicker_metrics(cov, z, [r.hit for r in refs], [r.depth for r in refs],
                                   length))
        p99 = [e["depth"]["p99"] for e in errs if e["depth"]["p99"] is not None]
        row.update(
            coverage_mean=float(np.mean([e["coverage"] for e in errs])),
            depth_p99_mean=float(np.mean(p99)) if p99 else None,
            gross_pixels=int(sum(e["gross_pixels"] for e in errs)),
            gross_pixels_max_frame=int(max(e["gross_pixels"] for e in errs)),
            frame_s_median=statistics.median(secs),
        )
        out["runs"].append(row)
        log(f"  {setting.label:28s} flips {row['flip_pixels']} ({100 * row['flip_share']:.3f}%) "
            f"depth noise p99 {_g(row['depth_noise_p99_mean'])} max "
            f"{_g(row['depth_noise_max'])}  gross (all frames) {row['gross_pixels']}")
    return out


# ---------------------------------------------------------------------------------------------
# Film: headline cases at 1280x720
# ---------------------------------------------------------------------------------------------


def film_settings() -> list[Setting]:
    return [s for f in families() for s in f.settings("film")]


def run_film(renderer, case, size: tuple[int, int], args, log) -> dict[str, Any]:
    from isomarch.server.render.reference import render_reference
    from isomarch.server.render.scene import Scene

    doc = _with_size(case.doc, *size)
    length = case.scene_size()
    t0 = time.perf_counter()
    ref = render_reference(Scene.model_validate(doc),
                           samples_per_unit=case.reference_samples_per_unit)
    ref_s = time.perf_counter() - t0
    out: dict[str, Any] = {"name": case.name, "about": case.about, "width": size[0],
                           "height": size[1], "vertices": len(doc["mesh"]["vertices"]),
                           "size": length, "reference_s": ref_s,
                           "reference_hit_fraction": float(ref.hit.mean()), "runs": []}
    log(f"film {case.name}: {size[0]}x{size[1]}, reference {ref_s:.2f}s, "
        f"{100 * ref.hit.mean():.1f}% hit")
    for setting in film_settings():
        row: dict[str, Any] = {"family": setting.family, "label": setting.label,
                               "method": setting.method, "render": setting.render_doc}
        scene = Scene.model_validate({**doc, "render": _render_object(setting)})
        try:
            frame, tm = timed(renderer, scene, args.repeat, not args.no_warmup, args.min_time)
        except Exception as exc:
            row["time"] = None
            row["crash"] = f"{type(exc).__name__}: {exc}"
            out["runs"].append(row)
            log(f"  {setting.label}: CRASH {row['crash']}")
            continue
        row["time"] = tm
        row["ran"] = frame.stats["method"]
        row["error"] = errors(frame.channels, ref, length)
        out["runs"].append(row)
        log(f"  {setting.label:28s} {tm['total_s']:7.3f}s  {_err_line(row['error'])}"
            f"{'  *' if row['error']['meets_bar'] else ''}")
    out["interleaved"] = interleaved(renderer, doc, out["runs"], args)
    return out


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


def plot_case(case: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    npix = case["width"] * case["height"]
    floors = {"depth": 1e-9, "coverage": 50.0 / npix, "gross": 0.5, "normal": 1e-3}
    panels = [
        ("depth", "depth error p99 / size", lambda e: e["depth"]["p99"], BAR_DEPTH_P99),
        ("coverage", "coverage disagreement (% pixels)", lambda e: 100 * e["coverage"],
         100 * BAR_COVERAGE),
        ("gross", "gross pixels (count; bar: none)", lambda e: e["gross_pixels"], None),
        ("normal", "normal error p99 (degrees)", lambda e: e["normal_deg"]["p99"], None),
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(19, 4.4))
    fams: dict[str, list[dict]] = {}
    for r in case["runs"]:
        if r.get("time"):
            fams.setdefault(r["family"], []).append(r)
    styles = ["o-", "s-", "^-", "v-", "D-", "x-"]
    best = case["summary"]["best"]
    for ax, (key, title, get, bar) in zip(axes, panels):
        for k, (fam, rows) in enumerate(fams.items()):
            xs = [r["time"]["total_s"] for r in rows]
            ys = [get(r["error"]) for r in rows]
            ys = [floors[key] if (y is None or y <= 0) else y for y in ys]
            ax.plot(xs, ys, styles[k % len(styles)], label=fam, ms=4,
                    lw=2.2 if fam == "march" else 1.2, color="black" if fam == "march" else None)
            for r, x, y in zip(rows, xs, ys):
                if r["label"] == best:
                    ax.plot([x], [y], "*", ms=16, color="gold", mec="black", zorder=5)
        if bar is not None:
            ax.axhline(bar, ls="--", color="red", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("run time per frame (s, median)")
        ax.set_title(title, fontsize=10)
        ax.grid(True, which="both", alpha=0.25)
    axes[0].legend(fontsize=8, loc="best")
    s = case["summary"]
    line = (f"fastest meeting the bar: {best} ({s['best_s']:.3g}s)" if best
            else "no setting meets the bar")
    fig.suptitle(f"{case['name']} ({case['width']}x{case['height']}, {case['vertices']} vertices, "
                 f"{case['falloff']}): {line}. Dashed: the bar; zero errors drawn at the bottom "
                 "edge; star: fastest meeting the bar", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.93))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _against_fastest_lines(report: dict[str, Any]) -> list[str]:
    lines = ["| case | px | fastest meeting the bar | s | default s | x fastest | bar | "
             "auto ran | auto s | x fastest | bar | rounds |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    within = {"default": [0, 0], "auto": [0, 0]}
    for c in [*report["cases"], *report.get("film", [])]:
        runs = {r["label"]: r for r in c["runs"]}
        il = c.get("interleaved")
        if not il:
            lines.append(f"| {c['name']} | {c['width']}x{c['height']} | none | - |"
                         + " - |" * 8)
            continue
        t_best = il["s"][il["best"]]
        cells = [il["best"], _t(t_best)]
        for label in ("default", "auto"):
            r, t = runs.get(label), il["s"].get(label)
            if r is None or t is None:
                cells += ["-"] * (3 if label == "default" else 4)
                continue
            x = t / t_best
            within[label][0] += x <= 1.25
            within[label][1] += 1
            ok = "yes" if r["error"]["meets_bar"] else ""
            cells += ([_t(t), _x(x), ok] if label == "default"
                      else [r.get("ran", "-"), _t(t), _x(x), ok])
        lines.append(f"| {c['name']} | {c['width']}x{c['height']} | " + " | ".join(cells)
                     + f" | {il['rounds']} |")
    lines += ["", "Within 1.25x of the fastest meeting the bar: "
              + "; ".join(f"{k} {v[0]} of {v[1]} cases" for k, v in within.items()) + "."]
    return lines


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3f}"


def _t(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def _x(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}x"


def _summary_lines(report: dict[str, Any]) -> list[str]:
    lines = [
        "| case | px | family | meet the bar | fastest meeting the bar (or closest) | s "
        "| coverage % | depth p99 | gross px | vs fastest march meeting it "
        "| same at 1280x720 (est.) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in report["cases"]:
        for fam, f in c["summary"]["families"].items():
            row = next((r for r in c["runs"] if r["label"] == f["best"]), None)
            if row is not None:
                b = _brief(row)
                name = f"**{b['label']}**" if b["label"] == c["summary"]["best"] else b["label"]
            elif f["closest"] is not None:
                b = f["closest"]
                name = f"none (closest: {b['label']})"
            else:
                b, name = None, "none (crashed)"
            lines.append(
                f"| {c['name']} | {c['width']}x{c['height']} | {fam} | "
                f"{f['meeting']}/{f['settings']} | {name} | {_t(b and b['s'])} | "
                f"{_pct(b and b['coverage'])} | {_g(b and b['depth_p99'])} | "
                f"{b['gross_pixels'] if b else '-'} | {_x(f['vs_march'])} | "
                f"{_x(f['vs_march_film'])} |"
            )
    return lines


def _flicker_lines(report: dict[str, Any]) -> list[str]:
    lines = [
        "| animation | px x frames | setting | flips % (reference steady) | flip px "
        "| temporal depth noise p99 (mean over pairs) | temporal depth noise max "
        "| coverage % (mean) | depth p99 (mean) | gross px (all frames) | gross px (worst frame) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in report["flicker"]:
        for r in a["runs"]:
            px = f"{a['width']}x{a['height']} x {a['frames']}"
            if "crash" in r:
                lines.append(f"| {a['name']} | {px} | {r['label']} | crash: {r['crash']} |"
                             + " |" * 7)
                continue
            lines.append(
                f"| {a['name']} | {px} | {r['label']} | {_pct(r['flip_share'])} | "
                f"{r['flip_pixels']} | {_g(r['depth_noise_p99_mean'])} | "
                f"{_g(r['depth_noise_max'])} | {_pct(r['coverage_mean'])} | "
                f"{_g(r['depth_p99_mean'])} | {r['gross_pixels']} | "
                f"{r['gross_pixels_max_frame']} |"
            )
    return lines


def _film_lines(report: dict[str, Any]) -> list[str]:
    lines = [
        "| case | px | setting | s (median) | x march steps=640 | coverage % | depth p99 "
        "| depth max | gross px | bar |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in report["film"]:
        ref = next((r for r in c["runs"] if r.get("time") and r["render"] == {
            "method": "march", "march": {"steps": DEFAULT_MARCH_STEPS}}), None)
        for r in c["runs"]:
            px = f"{c['width']}x{c['height']}"
            if not r.get("time"):
                lines.append(f"| {c['name']} | {px} | {r['label']} | crash: {r['crash']} |"
                             + " |" * 6)
                continue
            e, t = r["error"], r["time"]["total_s"]
            lines.append(
                f"| {c['name']} | {px} | {r['label']} | {t:.3g} | "
                f"{_x(ref['time']['total_s'] / t if ref else None)} | {_pct(e['coverage'])} | "
                f"{_g(e['depth']['p99'])} | {_g(e['depth']['max'])} | {e['gross_pixels']} | "
                f"{'yes' if e['meets_bar'] else ''}{' NON-FINITE' if e['nonfinite'] else ''} |"
            )
    return lines


def write_markdown(report: dict[str, Any], path: Path) -> None:
    m = report["meta"]
    more = (
        f" (more, up to {MAX_TIMED_RUNS}, while they add up to under {m['min_time_s']:g} s)"
        if m.get("min_time_s") else ""
    )
    timing = (
        f"{m['repeat']} timed run(s){more} after one untimed warm-up run, for every setting"
        if m["warmup"]
        else f"{m['repeat']} run(s){more} without a warm-up, for every setting (first launches "
        "include PoCL's JIT)"
    )
    start, end = m["git"], m.get("git_end", m["git"])
    changed = []
    if (start["renderer_tree"], start["renderer_dirty"]) != (
        end["renderer_tree"], end["renderer_dirty"]
    ):
        changed = [
            "**The renderer changed during this run** (server/ or kernels/ at the end: "
            f"{end['commit'][:10]}, uncommitted changes: {end['renderer_dirty']}): cases "
            "rendered after the change used the new code.",
            "",
        ]
    dirty = " with uncommitted changes in server/ or kernels/" if m["git"]["renderer_dirty"] else ""
    fams = "; ".join(f"{f['name']}: {', '.join(f['settings'])}" for f in m["families"])
    left = ("; not in the scene model yet, so left out: " + ", ".join(
        f"{f['name']} (needs {f['requires']})" for f in m["families_left_out"])
        if m["families_left_out"] else "")
    lines = [
        "# Work-precision report",
        "",
        f"{m['date']} on {m['device']} ({m['cpu_count']} CPUs, load average "
        f"{m['load_average_start']} at start); numpy {m['versions']['numpy']}, pyopencl "
        f"{m['versions']['pyopencl']}, OpenEXR {m['versions']['OpenEXR']}, python "
        f"{m['versions']['python']}; renderer at {m['git']['commit'][:10]}"
        f"{dirty}."
        f" Command: `{m['command']}` ({m['elapsed_s']:.0f} s).",
        "",
        *changed,
        f"The bar: coverage disagreement below {100 * BAR_COVERAGE:g}% of the pixels, depth "
        f"error p99 below {BAR_DEPTH_P99:g} of the case's size, and no gross pixel (a count: "
        f"coverage disagreements plus pixels both cover whose depth error is over "
        f"{GROSS_DEPTH:g} of the size; FIELD.md section 8). Times are the median `total_s` of "
        f"{timing}. The machine is shared: times carry its load.",
        "",
        f"Families of settings (the whole sweep is in each case's table): {fams}{left}.",
        "",
        "## Summary",
        "",
        "Per case and family: how many of its settings meet the bar, the fastest that does (in "
        "bold where it is the fastest of all) with its errors, or where none does the closest "
        "one (fewest gross pixels, then coverage) with its errors; 'vs fastest march' is the "
        "fastest march setting meeting the bar divided by this one, and the same extrapolated "
        "to 1280x720 (per-frame part + render_s per pixel; an estimate: the film section "
        "measures the headline cases there).",
        "",
        *_summary_lines(report),
        "",
    ]
    if report.get("flicker"):
        fm = m["flicker"]
        lines += [
            "", "## Flicker (animated cases)", "",
            f"{fm['frames']} frames of {fm['size']}, one run per frame. 'flips': pixels whose "
            "coverage changes between consecutive frames while the reference's does not, as a "
            "share of (frame pairs x pixels); temporal depth noise: per frame pair, the p99 of "
            "|dZ - dZ_ref| / size over the pixels both frames and both references cover, "
            "averaged over the pairs (and its max over all of them); coverage, depth p99 and "
            "gross pixels are each frame's against its reference.",
            "",
        ]
        for a in report["flicker"]:
            lines.append(f"- **{a['name']}**: {a['about']}; reference {a['reference_s']:.2f} s "
                         f"for the frames, {a['reference_flip_pixels']} reference coverage "
                         "flips.")
        lines += ["", *_flicker_lines(report)]
    if report.get("film"):
        lines += [
            "", "## Film: headline cases measured", "",
            f"At {m['film']['size']}, against the reference at that size: "
            f"{timing}; 'x march steps=640': the default march's time over this one's.",
            "",
        ]
        for c in report["film"]:
            lines.append(f"- **{c['name']}**: {c['about']}; {c['vertices']} vertices, "
                         f"reference {c['reference_s']:.2f} s, "
                         f"{100 * c['reference_hit_fraction']:.1f}% of pixels hit.")
        lines += ["", *_film_lines(report)]
    lines += [
        "", "## Default and auto against the fastest", "",
        "Per case, the fastest setting that meets the bar in the sweep (chosen knowing the "
        "reference), the default and `method: \"auto\"`, timed again in interleaved rounds "
        "(one run of each per round, the medians; 'rounds' says how many) so that the "
        "machine's slow spells weigh on the three alike; 'x fastest' is the time over that "
        "setting's (below 1 where the sweep's order was noise); 'auto ran' is the method auto "
        "picked. The issue's aim: auto within 1.25x on every case.", "",
        *_against_fastest_lines(report),
    ]
    flagged = [c for c in report["cases"] if c["flags"]]
    lines += ["", "## Flags", ""]
    if not flagged:
        lines.append("None: no crash, no non-finite value, no gross pixel at the defaults.")
    for c in flagged:
        lines.append(f"- **{c['name']}**")
        lines += [f"  - {f}" for f in c["flags"]]
    lines += ["", "## Cases", ""]
    for c in report["cases"]:
        lines += [
            f"### {c['name']}",
            "",
            f"{c['about']}. {c['width']}x{c['height']} pixels, {c['vertices']} vertices, "
            f"{c['falloff']}; size {c['size']:.4g}; reference {c['reference_s']:.2f} s (step "
            f"{c['reference_step']:.3g}; against itself at half the step: coverage "
            f"{100 * c['reference_self_check']['coverage']:.3f}%, depth max "
            f"{c['reference_self_check']['depth_max']:.1e}), "
            f"{100 * c['reference_hit_fraction']:.1f}% of pixels hit."
            + (f" A copy of {c['base']}." if c["base"] else ""),
            "",
            f"![{c['name']}]({c['name']}.png)",
            "",
            "| setting | s (median) | prep s | render s | coverage % | misses px | false hits px "
            "| depth p99 | depth max | gross px | depth mean | normal p99 deg | off-surface "
            "hits | bar |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        seen = set()
        for r in c["runs"]:
            if r["label"] in seen:
                continue
            seen.add(r["label"])
            if not r.get("time"):
                lines.append(f"| {r['label']} | crash: {r['crash']} |" + " |" * 12)
                continue
            t, e = r["time"], r["error"]
            lines.append(
                f"| {r['label']} | {t['total_s']:.3g} | {t['field_s'] + t['prep_s']:.3g} | "
                f"{t['render_s']:.3g} | {_pct(e['coverage'])} | {e['miss_pixels']} | "
                f"{e['false_hit_pixels']} | {_g(e['depth']['p99'])} | {_g(e['depth']['max'])} | "
                f"{e['gross_pixels']} | {_g(e['depth']['mean'])} | {_t(e['normal_deg']['p99'])} "
                f"| {e.get('off_surface_pixels', '-')} | {'yes' if e['meets_bar'] else ''}"
                f"{' NON-FINITE' if e['nonfinite'] else ''} |"
            )
        if c["skipped"]:
            lines += ["", "Skipped (over the cap): " + "; ".join(
                f"{s['label']} ({s['why']})" for s in c["skipped"])]
        lines.append("")
    path.write_text("\n".join(lines) + "\n")


def _git() -> dict[str, Any]:
    def run(*cmd: str) -> str:
        try:
            return subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True,
                                  timeout=20).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    return {
        "commit": run("git", "rev-parse", "HEAD") or "unknown",
        "renderer_dirty": bool(run("git", "status", "--porcelain", "--", "server", "kernels")),
        # the trees of server/ and kernels/: what the renderer is, whatever else was committed
        "renderer_tree": run("git", "rev-parse", "HEAD:server", "HEAD:kernels").replace("\n", " "),
    }


def meta(renderer, args) -> dict[str, Any]:
    import OpenEXR
    import pyopencl as cl

    dev = renderer.device
    section = "smoke" if args.smoke else "values"
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "device": renderer.device_name,
        "device_driver": dev.driver_version,
        "platform_version": dev.platform.version,
        "cpu_count": os.cpu_count(),
        "load_average_start": ", ".join(f"{x:.2f}" for x in os.getloadavg()),
        "versions": {
            "numpy": np.__version__,
            "pyopencl": cl.VERSION_TEXT,
            "OpenEXR": getattr(OpenEXR, "__version__", "unknown"),
            "python": platform.python_version(),
        },
        "git": _git(),
        "command": " ".join(["bench/report.py", *sys.argv[1:]]),
        "smoke": args.smoke,
        "repeat": args.repeat,
        "min_time_s": args.min_time,
        "warmup": not args.no_warmup,
        "cap_s": args.cap,
        "image": args.size,
        "bar": {"depth_p99": BAR_DEPTH_P99, "coverage": BAR_COVERAGE, "gross_pixels": BAR_GROSS,
                "gross_depth": GROSS_DEPTH},
        "families": [
            {"name": f.name, "method": f.method, "knob": f.knob, "requires": f.requires,
             "settings": [s.label for s in f.settings(section)],
             "flicker": [s.label for s in f.settings("smoke" if args.smoke else "flicker")],
             "film": [s.label for s in f.settings("film")]}
            for f in families()
        ],
        "families_left_out": [{"name": f.name, "requires": f.requires}
                              for f in FAMILIES if not f.available()],
        "flicker": None,
        "film": None,
    }


def _size(text: str) -> tuple[int, int]:
    w, h = (int(x) for x in text.lower().split("x"))
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for report.{json,md} and PNGs")
    ap.add_argument("--smoke", action="store_true",
                    help="48x27 images, one run, 2 settings per family, a subset of cases, "
                    "4-frame animations at 48x27 and the film section at 96x54 (< 2 minutes)")
    ap.add_argument("--size", default=None, help="WxH of the images (default 160x90; smoke 48x27)")
    ap.add_argument("--repeat", type=int, default=None,
                    help="timed runs per setting, every setting alike (default 3; smoke 1)")
    ap.add_argument("--min-time", type=float, default=None,
                    help="more timed runs of a setting until they add up to this many seconds, "
                    f"at most {MAX_TIMED_RUNS} (default 0.2; smoke 0)")
    ap.add_argument("--no-warmup", action="store_true",
                    help="no untimed warm-up run (smoke default; times then include PoCL's JIT)")
    ap.add_argument("--cap", type=float, default=None,
                    help="stop a line of settings once a run would take longer (s; default 8)")
    ap.add_argument("--scenes", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--no-sweep", action="store_true", help="leave out the suite's sweep")
    ap.add_argument("--flicker", action=argparse.BooleanOptionalAction, default=True,
                    help="the animated cases' flicker table (default: on)")
    ap.add_argument("--film", action=argparse.BooleanOptionalAction, default=True,
                    help="the headline cases at --film-size (default: on; a few minutes)")
    ap.add_argument("--film-size", default=None,
                    help="WxH of the film section (default 1280x720; smoke 96x54)")
    ap.add_argument("--device", default=None, help="OpenCL device (default: PoCL)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.size = args.size or "48x27"
        args.repeat = args.repeat or 1
        args.no_warmup = True
        args.cap = args.cap or 30.0  # first runs include the JIT: no cap on a few settings
        args.film_size = args.film_size or "x".join(map(str, SMOKE_FILM))
        args.min_time = 0.0 if args.min_time is None else args.min_time
    args.size = args.size or "160x90"
    args.repeat = args.repeat or 3
    args.min_time = 0.2 if args.min_time is None else args.min_time
    args.cap = args.cap or 8.0
    size = _size(args.size)

    from isomarch.server.render.engine import Renderer

    suite = load_suite()
    args.film_size = args.film_size or "x".join(map(str, suite.FILM_SIZE))
    film_size = _size(args.film_size)
    cases = [] if args.no_sweep else suite.cases(size)
    if args.scenes and not args.no_sweep:
        want = args.scenes.split(",")
        unknown = set(want) - {c.name for c in cases}
        if unknown:
            ap.error(f"unknown cases: {', '.join(sorted(unknown))}")
        cases = [c for c in cases if c.name in want]
    elif args.smoke:
        cases = [c for c in cases if c.name in suite.SMOKE]
    anims = []
    if args.flicker:
        anims = (suite.animated_cases(size, frames=4) if args.smoke
                 else suite.animated_cases())
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.0f}s] {msg}", flush=True)

    renderer = Renderer(device=args.device)
    # every timed run prepares its own field and grid, as a single frame does: the
    # renderer's prepared-field cache would time repeated renders without their prep
    renderer.prepared_entries = 0
    report: dict[str, Any] = {"meta": meta(renderer, args), "cases": [], "flicker": [],
                              "film": []}
    m = report["meta"]
    log(f"device: {renderer.device_name}; {len(cases)} cases at {args.size}; families: "
        + ", ".join(f["name"] for f in m["families"])
        + ("; left out (not in the scene model): "
           + ", ".join(f["name"] for f in m["families_left_out"])
           if m["families_left_out"] else ""))
    for case in cases:
        result = run_case(renderer, case, size, args, log)
        result["bound"] = asdict(case.bound)
        report["cases"].append(result)
        plot_case(result, args.out / f"{case.name}.png")
        s = result["summary"]
        log(f"  -> fastest meeting the bar: {s['best']} ({_t(s['best_s'])}s); march: "
            f"{s['march_best']} ({_t(s['march_best_s'])}s); speedup {_t(s['speedup'])}")
    if anims:
        a0 = anims[0].frames[0]["camera"]
        m["flicker"] = {"frames": len(anims[0].frames), "size": f"{a0['width']}x{a0['height']}"}
        for anim in anims:
            report["flicker"].append(run_flicker(renderer, anim, args, log))
    if args.film:
        m["film"] = {"size": args.film_size}
        for case in suite.film_cases(film_size):
            report["film"].append(run_film(renderer, case, film_size, args, log))
    m["elapsed_s"] = time.perf_counter() - t_start
    m["git_end"] = _git()
    m["load_average_end"] = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    (args.out / "report.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    write_markdown(report, args.out / "report.md")
    log(f"wrote {args.out}/report.json, report.md and {len(cases)} PNGs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
