"""Error against run time: the work-precision report of every scene in bench/scenes/ (issue 3).

Every case of the suite (``bench/scenes/suite.py``) is rendered with plain marching at several
``render.march.steps`` and with the grid at several ``render.grid.resolution``, ``substeps``
and ``refine_iters`` 0 against the default, and each image is compared with the float64
reference (``render_reference``):

* coverage disagreement: the fraction of pixels where hit and miss differ, split into misses
  (the reference hits, the render does not) and false hits;
* depth error: ``|Z - Z_ref|`` over the pixels both hit, relative to the case's size (the
  diagonal of the vertices' support box unless the case names another length): mean, p99, max;
* normal error: the angle between the N channel and the reference normal: mean, p99, max.

Run time is the median ``total_s`` of the frame's statistics over ``--repeat`` runs after one
warm-up run (PoCL JIT-compiles a kernel at its first launch); a setting whose warm-up takes longer
than ``LONG_S`` is timed once more only. Along each line of settings (one family, from cheap to
fine) the sweep stops once a run, or the next one's predicted time, is over ``--cap`` seconds.

For each case the report names the fastest setting that meets the bar (depth p99 below 1e-4 of
the case's size and coverage disagreement below 0.1%) and compares it with the cheapest march
setting that also meets it. Images are small, so the grid's preparation (a cost per frame, not
per pixel) weighs more than it would at film sizes; the table therefore also gives the ratio
extrapolated to 1280x720 (``fixed + render_s * pixels``; an estimate, labelled as such).

Writes into ``--out``: ``report.json`` (every figure, device, library versions, date, git
state), ``report.md`` (the tables) and ``<case>.png`` (one work-precision plot per case).

    .venv/bin/python bench/report.py --out bench/results/report           # make report
    .venv/bin/python bench/report.py --smoke --out bench/results/tmp/rs    # make report-smoke
    .venv/bin/python bench/report.py --out /tmp/r --scenes cloud_1k,falloff_soft
"""

from __future__ import annotations

import argparse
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

#: the bar of issue 3: depth p99 below this fraction of the case's size ...
BAR_DEPTH_P99 = 1e-4
#: ... with coverage disagreement below this fraction of the pixels
BAR_COVERAGE = 1e-3
#: a warm-up run longer than this (seconds) is followed by one timed run only
LONG_S = 3.0
#: the image the speedup is extrapolated to
FILM = (1280, 720)
#: the settings the renderer uses when a document says nothing
DEFAULT_GRID = {"resolution": 160, "substeps": 4, "refine_iters": 8}
DEFAULT_MARCH_STEPS = 640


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
    """One point of the sweep: a render object, and the line (family) it is drawn on."""

    family: str
    render_json: str  # the render object, as canonical JSON (hashable)

    @property
    def render_doc(self) -> dict:
        return json.loads(self.render_json)

    @property
    def method(self) -> str:
        return self.render_doc["method"]

    @property
    def label(self) -> str:
        r = self.render_doc
        if r["method"] == "march":
            return f"march steps={r['march']['steps']}"
        g = r["grid"]
        return f"grid res={g['resolution']} sub={g['substeps']} refine={r['refine_iters']}"

    def key(self) -> str:
        return self.render_json


def _setting(family: str, render: dict) -> Setting:
    return Setting(family, json.dumps(render, sort_keys=True))


def _march(steps: int) -> Setting:
    return _setting("march", {"method": "march", "march": {"steps": steps}})


def _grid(family: str, res: int, sub: int, refine: int) -> Setting:
    return _setting(
        family,
        {
            "method": "grid",
            "grid": {"resolution": res, "substeps": sub},
            "refine_iters": refine,
        },
    )


def sweep(smoke: bool) -> list[list[Setting]]:
    """The families of settings, each from cheap to fine."""
    if smoke:
        return [
            [_march(n) for n in (80, 320)],
            [_grid("grid sub=4", r, 4, 8) for r in (40, 160)],
            [_grid("grid sub=4 refine=0", r, 4, 0) for r in (40, 160)],
        ]
    res = (20, 40, 80, 160, 320, 640)
    return [
        [_march(n) for n in (10, 20, 40, 80, 160, 320, 640, 1280, 2560)],
        [_grid("grid sub=4", r, 4, 8) for r in res],
        [_grid("grid sub=1", r, 1, 8) for r in res],
        [_grid("grid sub=4 refine=0", r, 4, 0) for r in res],
        [_grid("grid res=160", 160, s, 8) for s in (1, 2, 4, 8, 16)],
    ]


def _render_object(setting: Setting) -> dict:
    r = setting.render_doc
    if r["method"] == "march":
        return {"method": "march", "march": r["march"], "channels": ["N", "T"]}
    return {**r, "channels": ["N", "T"]}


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

    a = channels["A"] > 0.5
    if not a.any():
        return 0
    d = scene.camera.ray_directions()[a]
    p = np.asarray(scene.camera.position) + channels["T"][a].astype(np.float64)[:, None] * d
    with np.errstate(divide="ignore", invalid="ignore"):
        dist = np.abs(field_value(p, scene) - scene.field.threshold) / np.linalg.norm(
            field_gradient(p, scene), axis=1
        )
    return int(np.sum(~(dist <= OFF_SURFACE * size)))


def errors(channels: dict[str, np.ndarray], ref, size: float) -> dict[str, Any]:
    """Coverage, depth and normal errors of a frame's channels against a ReferenceImage."""
    nonfinite = sorted(k for k, v in channels.items() if not np.all(np.isfinite(v)))
    a = channels["A"] > 0.5
    npix = a.size
    both = a & ref.hit
    z = channels["Z"][both].astype(np.float64)
    dz = np.abs(z - ref.depth[both]) / size
    dz = np.where(np.isfinite(dz), dz, np.inf)
    out: dict[str, Any] = {
        "pixels": int(npix),
        "reference_hits": int(ref.hit.sum()),
        "coverage": float(np.mean(a != ref.hit)),
        "misses": float(np.sum(ref.hit & ~a) / npix),
        "false_hits": float(np.sum(a & ~ref.hit) / npix),
        "miss_pixels": int(np.sum(ref.hit & ~a)),
        "false_hit_pixels": int(np.sum(a & ~ref.hit)),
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
    d99 = out["depth"]["p99"]
    depth_ok = (d99 is not None and d99 < BAR_DEPTH_P99) or (d99 is None and not ref.hit.any())
    out["meets_bar"] = bool(depth_ok and out["coverage"] < BAR_COVERAGE and not nonfinite)
    return out


# ---------------------------------------------------------------------------------------------
# Timing
# ---------------------------------------------------------------------------------------------


def timed(renderer, scene, repeat: int, warmup: bool) -> tuple[Any, dict[str, Any]]:
    """Renders `scene` (one warm-up run unless told not to, then `repeat` timed runs) and
    returns the last frame and the medians of its statistics' times."""
    runs = []
    frame = renderer.render(scene)
    if not warmup:
        runs.append(frame.stats)
    else:
        n = 1 if frame.stats["total_s"] > LONG_S else repeat
        for _ in range(n):
            frame = renderer.render(scene)
            runs.append(frame.stats)
    med = {
        k: statistics.median(float(r.get(k, 0.0)) for r in runs)
        for k in ("total_s", "field_s", "prep_s", "render_s", "build_s")
    }
    med["runs"] = len(runs)
    med["all_total_s"] = [float(r["total_s"]) for r in runs]
    med["corners_evaluated"] = int(frame.stats.get("corners_evaluated", 0))
    return frame, med


def film_time(t: dict[str, Any], pixels: int) -> float:
    """The frame's time extrapolated to FILM: the per-frame part plus render_s per pixel."""
    fixed = t["total_s"] - t["render_s"]
    return fixed + t["render_s"] * (FILM[0] * FILM[1]) / pixels


# ---------------------------------------------------------------------------------------------
# One case
# ---------------------------------------------------------------------------------------------


def run_case(renderer, case, size: tuple[int, int], args, log) -> dict[str, Any]:
    from isomarch.server.render.reference import render_reference
    from isomarch.server.render.scene import Scene

    w = max(8, round(size[0] * case.image_scale))
    h = max(8, round(size[1] * case.image_scale))
    doc = {**case.doc, "camera": {**case.doc["camera"], "width": w, "height": h}}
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
                row = {**done[key], "family": setting.family}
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
                frame, tm = timed(renderer, scene, args.repeat, not args.no_warmup)
                row["time"] = tm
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
            log(f"  {setting.label:34s} {tm['total_s']:7.3f}s  cov {100 * e['coverage']:.3f}% "
                f"(miss {e['miss_pixels']}, false {e['false_hit_pixels']})  depth p99 "
                f"{_g(e['depth']['p99'])} max {_g(e['depth']['max'])}  normal p99 "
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
    return out


def _g(x: float | None) -> str:
    return "-" if x is None else f"{x:.2e}"


def _best(rows: list[dict]) -> dict | None:
    ok = [r for r in rows if r.get("time") and r["error"]["meets_bar"]]
    return min(ok, key=lambda r: r["time"]["total_s"]) if ok else None


def summarize(case: dict[str, Any]) -> None:
    """Adds the fastest settings meeting the bar, speedups and flags to a case's result."""
    runs = {r["label"]: r for r in case["runs"]}.values()  # one row per setting
    runs = list(runs)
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
    }
    if best and mbest:
        s["speedup"] = mbest["time"]["total_s"] / best["time"]["total_s"]
    if gbest and mbest:
        s["grid_speedup"] = mbest["time"]["total_s"] / gbest["time"]["total_s"]
        s["grid_speedup_film"] = film_time(mbest["time"], pixels) / film_time(gbest["time"], pixels)
    finest = max((r for r in march if r.get("time")), key=lambda r: r["render"]["march"]["steps"],
                 default=None)
    if finest is not None and mbest is None:
        s["march_finest"] = finest["label"]
        s["march_finest_error"] = {
            "coverage": finest["error"]["coverage"],
            "depth_p99": finest["error"]["depth"]["p99"],
        }
    case["summary"] = s
    flags = []
    for r in case["runs"]:
        if r.get("crash"):
            flags.append(f"{r['label']}: crash: {r['crash']}")
        elif r["error"]["nonfinite"]:
            flags.append(f"{r['label']}: non-finite values in {', '.join(r['error']['nonfinite'])}")
    # A p99 bar lets 1% of the pixels be wrong by any amount: flag wrong roots (depth errors
    # over 1e-2 of the size) at the defaults and at the fastest setting meeting the bar.
    watch = {best and best["label"], _march(DEFAULT_MARCH_STEPS).label,
             _grid("", DEFAULT_GRID["resolution"], DEFAULT_GRID["substeps"],
                   DEFAULT_GRID["refine_iters"]).label}
    for r in runs:
        if not r.get("time") or r["label"] not in watch:
            continue
        e = r["error"]
        dmax = e["depth"]["max"]
        if dmax is not None and dmax > 1e-2:
            n = int(round(e["depth_over_1e-2"] * e["pixels"]))
            flags.append(f"{r['label']}: depth max {dmax:.3g} of the size (p99 "
                         f"{_g(e['depth']['p99'])}): {n} pixels off by more than 1e-2")
        if e.get("off_surface_pixels"):
            flags.append(f"{r['label']}: {e['off_surface_pixels']} hits off the surface "
                         f"(|F - T| / |grad F| over {OFF_SURFACE:g} of the size)")
    sc = case["reference_self_check"]
    if sc["coverage"] > BAR_COVERAGE / 2 or sc["depth_max"] > BAR_DEPTH_P99 / 10:
        flags.append(f"the reference at h and h/2 disagree: coverage {100 * sc['coverage']:.3f}%, "
                     f"depth max {sc['depth_max']:.2e}: errors here are partly the reference's")
    case["flags"] = sorted(set(flags))


# ---------------------------------------------------------------------------------------------
# Outputs
# ---------------------------------------------------------------------------------------------


def plot_case(case: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    npix = case["width"] * case["height"]
    floors = {"depth": 1e-9, "coverage": 50.0 / npix, "normal": 1e-3}
    panels = [
        ("depth", "depth error p99 / size", lambda e: e["depth"]["p99"], BAR_DEPTH_P99),
        ("coverage", "coverage disagreement (% pixels)", lambda e: 100 * e["coverage"],
         100 * BAR_COVERAGE),
        ("normal", "normal error p99 (degrees)", lambda e: e["normal_deg"]["p99"], None),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.4))
    families: dict[str, list[dict]] = {}
    for r in case["runs"]:
        if r.get("time"):
            families.setdefault(r["family"], []).append(r)
    styles = ["o-", "s-", "^-", "v-", "D-", "x-"]
    best = case["summary"]["best"]
    for ax, (key, title, get, bar) in zip(axes, panels):
        for k, (fam, rows) in enumerate(families.items()):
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


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.3f}"


def _t(x: float | None) -> str:
    return "-" if x is None else f"{x:.3g}"


def write_markdown(report: dict[str, Any], path: Path) -> None:
    m = report["meta"]
    timing = (
        f"{m['repeat']} runs after a warm-up (one run after it where the warm-up took over "
        f"{LONG_S:g} s)"
        if m["warmup"]
        else f"{m['repeat']} run(s) without a warm-up (first launches include PoCL's JIT)"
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
        f"The bar: depth error p99 below {BAR_DEPTH_P99:g} of the case's size and coverage "
        f"disagreement below {100 * BAR_COVERAGE:g}% of the pixels. Times are the median "
        f"`total_s` of {timing}. 'vs march' is the cheapest march setting meeting the bar "
        "divided by the fastest setting meeting it; 'grid at 1280x720' extrapolates both "
        "(per-frame part + render_s per pixel), an estimate. The machine is shared: times carry "
        "its load.",
        "",
        "| case | px | fastest meeting the bar | s | cheapest march meeting it | s | vs march "
        "| fastest grid meeting it | s | grid vs march | grid vs march at 1280x720 (est.) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in report["cases"]:
        s = c["summary"]
        march = s["march_best"] or (
            f"none up to {s.get('march_finest', '-')}" if s.get("march_finest") else "none")
        lines.append(
            f"| {c['name']} | {c['width']}x{c['height']} | {s['best'] or 'none'} | "
            f"{_t(s['best_s'])} | {march} | {_t(s['march_best_s'])} | "
            f"{_t(s['speedup'])}{'x' if s['speedup'] else ''} | {s['grid_best'] or 'none'} | "
            f"{_t(s['grid_best_s'])} | {_t(s['grid_speedup'])}{'x' if s['grid_speedup'] else ''} "
            f"| {_t(s['grid_speedup_film'])}{'x' if s['grid_speedup_film'] else ''} |"
        )
    flagged = [c for c in report["cases"] if c["flags"]]
    lines += ["", "## Flags", ""]
    if not flagged:
        lines.append("None: no crash, no non-finite value, no depth error over 1e-2 of the size.")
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
            "| setting | s (median) | prep s | render s | coverage % | misses % | false hits % "
            "| depth mean | depth p99 | depth max | normal p99 deg | normal max deg | off-surface "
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
                f"{t['render_s']:.3g} | {_pct(e['coverage'])} | {_pct(e['misses'])} | "
                f"{_pct(e['false_hits'])} | {_g(e['depth']['mean'])} | {_g(e['depth']['p99'])} | "
                f"{_g(e['depth']['max'])} | {_t(e['normal_deg']['p99'])} | "
                f"{_t(e['normal_deg']['max'])} | {e.get('off_surface_pixels', '-')} | "
                f"{'yes' if e['meets_bar'] else ''}"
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
        "warmup": not args.no_warmup,
        "cap_s": args.cap,
        "image": args.size,
        "bar": {"depth_p99": BAR_DEPTH_P99, "coverage": BAR_COVERAGE},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="folder for report.{json,md} and PNGs")
    ap.add_argument("--smoke", action="store_true",
                    help="48x27 images, one run, a subset of settings and cases (< 2 minutes)")
    ap.add_argument("--size", default=None, help="WxH of the images (default 160x90; smoke 48x27)")
    ap.add_argument("--repeat", type=int, default=None, help="timed runs per setting (default 3)")
    ap.add_argument("--no-warmup", action="store_true", help="time the first run (smoke default)")
    ap.add_argument("--cap", type=float, default=None,
                    help="stop a line of settings once a run would take longer (s; default 8)")
    ap.add_argument("--scenes", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--device", default=None, help="OpenCL device (default: PoCL)")
    args = ap.parse_args(argv)
    if args.smoke:
        args.size = args.size or "48x27"
        args.repeat = args.repeat or 1
        args.no_warmup = True
        args.cap = args.cap or 30.0  # first runs include the JIT: no cap on a few settings
    args.size = args.size or "160x90"
    args.repeat = args.repeat or 3
    args.cap = args.cap or 8.0
    size = tuple(int(x) for x in args.size.split("x"))

    from isomarch.server.render.engine import Renderer

    suite = load_suite()
    cases = suite.cases(size)
    if args.scenes:
        want = args.scenes.split(",")
        unknown = set(want) - {c.name for c in cases}
        if unknown:
            ap.error(f"unknown cases: {', '.join(sorted(unknown))}")
        cases = [c for c in cases if c.name in want]
    elif args.smoke:
        cases = [c for c in cases if c.name in suite.SMOKE]
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.0f}s] {msg}", flush=True)

    renderer = Renderer(device=args.device)
    report: dict[str, Any] = {"meta": meta(renderer, args), "cases": []}
    log(f"device: {renderer.device_name}; {len(cases)} cases at {args.size}")
    for case in cases:
        result = run_case(renderer, case, size, args, log)
        result["bound"] = asdict(case.bound)
        report["cases"].append(result)
        plot_case(result, args.out / f"{case.name}.png")
        s = result["summary"]
        log(f"  -> fastest meeting the bar: {s['best']} ({_t(s['best_s'])}s); march: "
            f"{s['march_best']} ({_t(s['march_best_s'])}s); speedup {_t(s['speedup'])}")
    report["meta"]["elapsed_s"] = time.perf_counter() - t_start
    report["meta"]["git_end"] = _git()
    report["meta"]["load_average_end"] = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    (args.out / "report.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    write_markdown(report, args.out / "report.md")
    log(f"wrote {args.out}/report.json, report.md and {len(cases)} PNGs")
    return 0


if __name__ == "__main__":
    sys.exit(main())
