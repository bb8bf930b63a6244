"""Grid method against plain ray marching, matched on every error the report uses (issue 2).

For a 1,000-vertex ``soft`` cloud at 1280x720, the same cloud with 3-octave noise, and with the
``inverse_square`` falloff: the grid's time at its defaults (prep and render separately)
against the cheapest plain-marching setting whose errors are all at or below the grid's, as a
ratio; and the front's evaluated corners against the dense grid's, including a scene of
scattered blobs.

Errors are FIELD.md section 8's, against the float64 reference, as in bench/report.py:
coverage disagreement, depth p99 (over the pixels both cover, relative to the support
diagonal) and gross pixels (a count: coverage disagreements plus depth errors over 1e-3 of the
size). March is swept from coarse to fine steps and the first setting whose coverage, depth p99
and gross pixels are each no larger than the grid's is the one compared; if none within the
sweep reaches them all, the last one measured is reported and the ratio is marked as a lower
bound.

Segment tracing (``method: "segment"``, no misses by construction) is timed on the same
scenes, with its errors, as the direct-ray-tracing peer the grid must also beat.

Every figure is counted on the full frame against the float64 reference (a sampled frame can
hide a wrong pixel). The reference of a scene is kept in ``bench/results/tmp/references``,
keyed by the scene document and the reference's code, so only the first run pays for it (the
inverse_square cloud's takes minutes). ``--ref-budget S`` instead compares on every s-th pixel
of every s-th row, with the smallest s whose reference is estimated (from every 16th and every
8th pixel) to fit S seconds; the output says how many pixels each figure rests on.

Timing is the same for both methods: one untimed warm-up run (PoCL builds work-group functions
at first launch), then ``--repeat`` timed runs, median wall time. A scene whose grid warm-up
takes over ``LONG_S`` seconds gets one timed run, for both methods alike. Both methods evaluate
the field through the same vertex bins, clip rays to the same bound on the surface, and run on
the same OpenCL device.

    .venv/bin/python bench/bench_grid.py            # full size (15-25 minutes on 2 cores)
    .venv/bin/python bench/bench_grid.py --quick    # 320x180, one timed run: a smoke run
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import ClassVar

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import report  # noqa: E402  (bench/report.py: the errors of FIELD.md section 8)
from isomarch.server.render.engine import Renderer  # noqa: E402
from isomarch.server.render.reference import render_reference  # noqa: E402
from isomarch.server.render.scene import Camera, Scene  # noqa: E402
from scenes_grid import cloud, scattered  # noqa: E402

#: the reference's cost is probed on every PROBE-th pixel of every PROBE-th row
PROBE = 16
#: a scene whose grid warm-up run is longer than this gets one timed run (both methods)
LONG_S = 10.0
STEPS = [40, 80, 160, 320, 640, 1280, 2560]


class StridedCamera(Camera):
    """The rays of a camera of full_width x full_height at every `stride`-th pixel of every
    `stride`-th row, starting at pixel (stride // 2, stride // 2): width and height count the
    pixels kept. The reference takes its rays from ``camera.ray_directions()``; `calls` counts
    the calls, so a reference that stops doing so is caught rather than compared with the
    wrong pixels."""

    full_width: int
    full_height: int
    stride: int
    calls: ClassVar[int] = 0

    def full(self) -> Camera:
        fields = {k: getattr(self, k) for k in Camera.model_fields}
        return Camera(**{**fields, "width": self.full_width, "height": self.full_height})

    def ray_directions(self) -> np.ndarray:
        o = self.stride // 2
        d = self.full().ray_directions()[o :: self.stride, o :: self.stride]
        assert d.shape[:2] == (self.height, self.width), d.shape
        type(self).calls += 1
        return d


def nth(n: int) -> str:
    return f"{n}{'th' if 10 <= n % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(n % 10, 'th')}"


def strided(arr: np.ndarray, stride: int) -> np.ndarray:
    o = stride // 2
    return arr[o::stride, o::stride]


#: full-frame references kept between runs (gitignored), keyed by the scene and the code that
#: renders them
REF_CACHE = Path(__file__).resolve().parent / "results" / "tmp" / "references"


def _reference_key(doc: dict) -> str:
    here = Path(__file__).resolve().parent.parent / "server" / "render"
    h = hashlib.sha256(json.dumps(doc, sort_keys=True).encode())
    for name in ("reference.py", "scene.py", "noise.py"):
        h.update((here / name).read_bytes())
    return h.hexdigest()[:24]


def full_reference(doc: dict):
    """The full-frame reference and the seconds it took to render (0.0 when it came from
    REF_CACHE: a rerun of the bench does not pay for it again)."""
    path = REF_CACHE / f"{_reference_key(doc)}.npz"
    if path.exists():
        z = np.load(path)
        return SimpleNamespace(hit=z["hit"], t=z["t"], depth=z["depth"]), 0.0
    ref, secs = reference(doc, 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, hit=ref.hit, t=ref.t, depth=ref.depth)
    tmp.replace(path)
    return ref, secs


def reference(doc: dict, stride: int):
    """The reference on every stride-th pixel (the full frame for stride 1) and its time."""
    if stride == 1:
        scene = Scene.model_validate(doc)
    else:
        cam = doc["camera"]
        w, h = cam["width"], cam["height"]
        o = stride // 2
        sub = StridedCamera(**{**cam, "width": len(range(o, w, stride)),
                                 "height": len(range(o, h, stride))},
                            full_width=w, full_height=h, stride=stride)
        scene = Scene.model_validate({**doc, "camera": sub})
        assert scene.camera is sub or isinstance(scene.camera, StridedCamera)
    before = StridedCamera.calls
    t = time.perf_counter()
    ref = render_reference(scene)
    secs = time.perf_counter() - t
    if stride > 1 and StridedCamera.calls == before:
        raise RuntimeError("render_reference no longer takes its rays from "
                           "camera.ray_directions(): the strided comparison would be wrong")
    return ref, secs


def _count(w: int, h: int, stride: int) -> int:
    return len(range(stride // 2, w, stride)) * len(range(stride // 2, h, stride))


def choose_stride(doc: dict, budget_s: float) -> tuple[int, dict]:
    """The smallest stride whose reference is estimated to fit budget_s: the reference is
    timed at strides PROBE and PROBE / 2 and its cost fitted as a fixed part plus a cost per
    pixel (the marginal one: a sparse probe's own overheads would overstate it)."""
    w, h = doc["camera"]["width"], doc["camera"]["height"]
    (_, t1), (_, t2) = reference(doc, PROBE), reference(doc, PROBE // 2)
    n1, n2 = _count(w, h, PROBE), _count(w, h, PROBE // 2)
    per_px = max((t2 - t1) / (n2 - n1), t2 / n2 / 4) if n2 > n1 else t2 / n2
    fixed = max(t2 - per_px * n2, 0.0)

    def estimate(stride: int) -> float:
        return fixed + per_px * _count(w, h, stride)

    stride = 1
    while estimate(stride) > budget_s and stride < PROBE // 2:
        stride += 1
    return stride, {"probe_strides": [PROBE, PROBE // 2], "probe_pixels": [n1, n2],
                    "probe_s": [t1, t2], "estimated_full_s": estimate(1),
                    "estimated_s": estimate(stride)}


def with_render(doc: dict, **render) -> Scene:
    return Scene.model_validate({**doc, "render": {**doc.get("render", {}), **render}})


def warm_up(renderer: Renderer, scene: Scene) -> float:
    t = time.perf_counter()
    renderer.render(scene)
    return time.perf_counter() - t


def timed_runs(renderer: Renderer, scene: Scene, repeat: int):
    """`repeat` timed runs (after a warm-up the caller did): the last frame and the medians of
    wall time, prep_s and render_s."""
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        frame = renderer.render(scene)
        runs.append((time.perf_counter() - t, frame.stats["prep_s"], frame.stats["render_s"]))
    return frame, {
        "total_s": statistics.median(r[0] for r in runs),
        "prep_s": statistics.median(r[1] for r in runs),
        "render_s": statistics.median(r[2] for r in runs),
        "runs": repeat,
        "all_total_s": [r[0] for r in runs],
    }


def frame_errors(frame, ref, stride: int, size: float) -> dict:
    channels = {k: strided(v, stride) for k, v in frame.channels.items()}
    return report.errors(channels, ref, size)


def _p99(e: dict) -> float:
    return e["depth"]["p99"] if e["depth"]["p99"] is not None else 0.0


def matches(m: dict, g: dict) -> bool:
    """March's errors each at or below the grid's: coverage, depth p99 and gross pixels."""
    return (m["coverage"] <= g["coverage"] and _p99(m) <= _p99(g)
            and m["gross_pixels"] <= g["gross_pixels"])


def _e(e: dict) -> str:
    return (f"coverage {100 * e['coverage']:.4f}% ({e['miss_pixels'] + e['false_hit_pixels']} px)"
            f", depth p99 {report._g(e['depth']['p99'])} max {report._g(e['depth']['max'])}, "
            f"gross {e['gross_pixels']}")


def bench_scene(renderer: Renderer, name: str, doc: dict, args) -> dict:
    w, h = doc["camera"]["width"], doc["camera"]["height"]
    size = report.load_suite().support_diagonal(doc)
    if args.ref_budget is None:
        stride, probe = 1, {}
        ref, ref_s = full_reference(doc)
    else:
        stride, probe = choose_stride(doc, args.ref_budget)
        ref, ref_s = reference(doc, stride)
    npx = int(ref.hit.size)
    if stride == 1:
        where = f"full frame ({npx} pixels{'; kept from an earlier run' if not ref_s else ''})"
    else:
        where = (f"every {nth(stride)} pixel of every {nth(stride)} row ({npx} of {w * h} pixels): "
                 f"the full-frame reference is estimated at {probe['estimated_full_s']:.0f} s, "
                 f"over the {args.ref_budget:g} s budget")
    est = f" (estimated {probe['estimated_s']:.1f}s)" if probe else ""
    print(f"  {name}: reference {ref_s:.1f}s{est} on the {where}", flush=True)

    grid_scene = with_render(doc, method="grid")
    gwarm = warm_up(renderer, grid_scene)
    repeat = 1 if gwarm > LONG_S else args.repeat
    if repeat != args.repeat:
        print(f"  {name}: grid warm-up {gwarm:.1f}s > {LONG_S:g}s: one timed run per setting "
              "for both methods", flush=True)
    gframe, gt = timed_runs(renderer, grid_scene, repeat)
    gerr = frame_errors(gframe, ref, stride, size)
    print(f"  {name}: grid prep {gt['prep_s']:.2f}s render {gt['render_s']:.2f}s total "
          f"{gt['total_s']:.2f}s; {_e(gerr)}", flush=True)
    row = {
        "scene": name,
        "pixels": f"{w}x{h}",
        "vertices": gframe.stats["vertices"],
        "size": size,
        "reference": {"stride": stride, "pixels": npx, "of_pixels": w * h,
                      "full_frame": stride == 1, "s": ref_s, "budget_s": args.ref_budget,
                      **probe},
        "timing": {"warmup_runs": 1, "repeat": repeat},
        "grid": {
            "resolution": gframe.stats.get("resolution"),
            "resolution_setting": grid_scene.render.grid.resolution,
            "no_miss": gframe.stats.get("no_miss"),
            "refine_iters": grid_scene.render.refine_iters,
            "warmup_s": gwarm,
            **gt,
            "error": gerr,
            "coverage_error": gerr["coverage"],
            "corners_evaluated": gframe.stats["corners_evaluated"],
            "corners_dense": gframe.stats["corners_dense"],
        },
        "march": [],
        "match_on": ["coverage", "depth_p99", "gross_pixels"],
    }
    sscene = with_render(doc, method="segment")
    swarm = warm_up(renderer, sscene)
    sframe, st = timed_runs(renderer, sscene, repeat)
    serr = frame_errors(sframe, ref, stride, size)
    row["segment"] = {"warmup_s": swarm, **st, "error": serr,
                      "grid_errors_at_or_below": matches(gerr, serr)}
    row["segment_over_grid"] = st["total_s"] / gt["total_s"]
    print(f"  {name}: segment {st['total_s']:.2f}s ({row['segment_over_grid']:.2f}x the grid); "
          f"{_e(serr)}", flush=True)
    chosen, prev, last = None, None, None
    for n in STEPS:
        if prev is not None and last is not None:
            growth = min(max(last / prev, 1.5), 4.0) if prev > 0 else 2.0
            if last * growth > args.cap:
                print(f"  {name}: march steps={n} skipped: predicted {last * growth:.0f}s per "
                      f"run > cap {args.cap:g}s", flush=True)
                break
        mscene = with_render(doc, method="march", march={"steps": n})
        mwarm = warm_up(renderer, mscene)
        mframe, mt = timed_runs(renderer, mscene, repeat)
        merr = frame_errors(mframe, ref, stride, size)
        prev, last = last, mt["total_s"]
        ok = matches(merr, gerr)
        row["march"].append({"steps": n, "warmup_s": mwarm, **mt, "error": merr,
                             "coverage_error": merr["coverage"], "matches_grid": ok})
        print(f"  {name}: march steps={n} {mt['total_s']:.2f}s; {_e(merr)}"
              f"{'  <- matches the grid' if ok else ''}", flush=True)
        if ok:
            chosen = row["march"][-1]
            break
    matched = chosen is not None
    chosen = chosen or row["march"][-1]
    row["march_matched"] = chosen
    row["march_reaches_grid_error"] = matched
    row["speedup"] = chosen["total_s"] / gt["total_s"]
    row["speedup_is_lower_bound"] = not matched
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="320x180 images, one timed run")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per setting (both methods)")
    ap.add_argument("--cap", type=float, default=100.0,
                    help="stop the march sweep before a run predicted to take longer (seconds)")
    ap.add_argument("--ref-budget", type=float, default=None,
                    help="seconds the reference may take per scene before it is sub-sampled "
                    "(default: the full frame, kept in bench/results/tmp/references for the "
                    "next run; the inverse_square cloud's takes about 16 minutes on 2 cores, once)")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON output (default bench/results/grid.json; --quick: "
                    "bench/results/tmp/grid-quick.json)")
    args = ap.parse_args()
    w, h = (320, 180) if args.quick else (1280, 720)
    if args.quick:
        args.repeat = 1
    out = args.out or Path("bench/results/tmp/grid-quick.json" if args.quick
                           else "bench/results/grid.json")
    renderer = Renderer()
    # every timed run prepares its own field and grid, as a single frame does: the
    # renderer's prepared-field cache would time repeated renders without their prep
    renderer.prepared_entries = 0
    print(f"device: {renderer.device_name}; {w}x{h}; {args.repeat} timed run(s) after one "
          "warm-up run, both methods", flush=True)
    scenes = [
        ("soft", cloud(width=w, height=h)),
        ("soft+noise3", cloud(noise=True, width=w, height=h)),
        ("inverse_square", cloud(falloff="inverse_square", width=w, height=h)),
    ]
    rows = []
    t0 = time.perf_counter()
    for name, doc in scenes:
        print(f"{name} ...", flush=True)
        rows.append(bench_scene(renderer, name, doc, args))
    sc = Scene.model_validate(scattered())
    sframe = renderer.render(sc)
    scattered_row = {
        "scene": "scattered blobs (60 soft, 10-unit box, resolution 256)",
        "corners_evaluated": sframe.stats["corners_evaluated"],
        "corners_dense": sframe.stats["corners_dense"],
    }

    print()
    print("March is matched to the grid on coverage, depth p99 and gross pixels, all at or "
          "below the grid's.")
    print()
    print(
        "| scene | reference pixels | grid prep s | grid render s | grid total s | grid cov % "
        "| grid depth p99 | grid gross px | march steps | march s | march cov % "
        "| march depth p99 | march gross px | march/grid | segment s | segment gross px "
        "| segment/grid |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        g, m = r["grid"], r["march_matched"]
        ge, me = g["error"], m["error"]
        rp = r["reference"]
        px = (f"{rp['pixels']} (full frame)" if rp["full_frame"]
              else f"{rp['pixels']} of {rp['of_pixels']} (every {nth(rp['stride'])})")
        flag = "" if r["march_reaches_grid_error"] else " (lower bound: march never matched)"
        print(
            f"| {r['scene']} | {px} | {g['prep_s']:.3f} | {g['render_s']:.3f} | "
            f"{g['total_s']:.3f} | {100 * ge['coverage']:.4f} | {report._g(ge['depth']['p99'])} "
            f"| {ge['gross_pixels']} | {m['steps']} | {m['total_s']:.3f} | "
            f"{100 * me['coverage']:.4f} | {report._g(me['depth']['p99'])} | "
            f"{me['gross_pixels']} | {r['speedup']:.2f}x{flag} | {r['segment']['total_s']:.3f} "
            f"| {r['segment']['error']['gross_pixels']} | {r['segment_over_grid']:.2f}x |"
        )
    print()
    print("| scene | corners evaluated | dense corners | fraction |")
    print("|---|---|---|---|")
    for r in [*({"scene": x["scene"], **x["grid"]} for x in rows), scattered_row]:
        frac = r["corners_evaluated"] / max(r["corners_dense"], 1)
        print(
            f"| {r['scene']} | {r['corners_evaluated']} | {r['corners_dense']} | "
            f"{100 * frac:.1f}% |"
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "device": renderer.device_name,
                "date": time.strftime("%Y-%m-%d"),
                "size": f"{w}x{h}",
                "repeat": args.repeat,
                "warmup_runs": 1,
                "match_on": ["coverage", "depth_p99", "gross_pixels"],
                "elapsed_s": time.perf_counter() - t0,
                "rows": rows,
                "scattered": scattered_row,
            },
            indent=2,
        )
    )
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
