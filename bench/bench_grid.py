"""Grid method against plain ray marching, measured in one run (issue 2).

For a 1,000-vertex ``soft`` cloud at 1280x720, the same cloud with 3-octave noise, and with the
``inverse_square`` falloff: the grid's time (prep and render separately) against plain marching
at equal or smaller coverage error, as ratios; and the front's evaluated corners against the
dense grid's, including a scene of scattered blobs.

Coverage error is measured against the float64 reference on every 5th pixel in each direction
(the reference renders a camera of W/5 x H/5 whose pixel centres are exactly those pixels), so
the reference stays affordable at 1280x720. Plain marching is swept from coarse to fine steps and
the cheapest setting whose coverage error is no larger than the grid's is the one compared; if
none within the sweep reaches it, the finest is reported and the ratio is marked as such.

Both methods evaluate the field through the same vertex bins, clip rays to the same bound on
the surface, and run on the same OpenCL device; times are medians of ``--repeat`` warm runs.

    .venv/bin/python bench/bench_grid.py            # full size (several minutes on 2 cores)
    .venv/bin/python bench/bench_grid.py --quick    # 320x180, a smoke run
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from isomarch.server.render.engine import Renderer  # noqa: E402
from isomarch.server.render.reference import render_reference  # noqa: E402
from isomarch.server.render.scene import Scene  # noqa: E402
from scenes_grid import cloud, scattered  # noqa: E402

SUB = 5  # reference on every 5th pixel: odd, so sub-camera pixel centres coincide


def with_render(doc: dict, **render) -> Scene:
    return Scene.model_validate({**doc, "render": {**doc.get("render", {}), **render}})


def timed(renderer: Renderer, scene: Scene, repeat: int, long_s: float = 20.0):
    """Median (total, prep, render) seconds of warm runs. The first run warms up (PoCL builds
    work-group functions at first launch); a first run over long_s is kept as the only one,
    since the warm-up is then a small part of it."""
    t = time.perf_counter()
    frame = renderer.render(scene)
    first = time.perf_counter() - t
    runs = []
    if first > long_s:
        runs.append((first, frame.stats["prep_s"], frame.stats["render_s"]))
        repeat = 0
    for _ in range(repeat):
        t = time.perf_counter()
        frame = renderer.render(scene)
        runs.append((time.perf_counter() - t, frame.stats["prep_s"], frame.stats["render_s"]))
    total = statistics.median(r[0] for r in runs)
    prep = statistics.median(r[1] for r in runs)
    render = statistics.median(r[2] for r in runs)
    return frame, total, prep, render


def coverage_error(frame, ref_hit: np.ndarray) -> float:
    a = frame.channels["A"][SUB // 2 :: SUB, SUB // 2 :: SUB] > 0.5
    a = a[: ref_hit.shape[0], : ref_hit.shape[1]]
    return float(np.mean(a != ref_hit))


def bench_scene(
    renderer: Renderer, name: str, doc: dict, repeat: int, steps: list[int], cap_s: float
) -> dict:
    w, h = doc["camera"]["width"], doc["camera"]["height"]
    sub = {**doc, "camera": {**doc["camera"], "width": w // SUB, "height": h // SUB}}
    t = time.perf_counter()
    ref = render_reference(Scene.model_validate(sub))
    ref_s = time.perf_counter() - t
    grid_scene = with_render(doc, method="grid")
    gframe, gtotal, gprep, grender = timed(renderer, grid_scene, repeat)
    gerr = coverage_error(gframe, ref.hit)
    print(
        f"  {name}: reference {ref_s:.1f}s; grid prep {gprep:.2f}s render {grender:.2f}s "
        f"coverage error {100 * gerr:.4f}%",
        flush=True,
    )
    row = {
        "scene": name,
        "pixels": f"{w}x{h}",
        "vertices": gframe.stats["vertices"],
        "reference_s": ref_s,
        "grid": {
            "resolution": grid_scene.render.grid.resolution,
            "substeps": grid_scene.render.grid.substeps,
            "total_s": gtotal,
            "prep_s": gprep,
            "render_s": grender,
            "coverage_error": gerr,
            "corners_evaluated": gframe.stats["corners_evaluated"],
            "corners_dense": gframe.stats["corners_dense"],
        },
        "march": [],
    }
    chosen = None
    for n in steps:
        mscene = with_render(doc, method="march", march={"steps": n})
        mframe, mtotal, _, mrender = timed(renderer, mscene, 1 if n > steps[0] else repeat)
        merr = coverage_error(mframe, ref.hit)
        row["march"].append({"steps": n, "total_s": mtotal, "coverage_error": merr})
        print(
            f"  {name}: march steps={n} {mtotal:.2f}s coverage error {100 * merr:.4f}%", flush=True
        )
        if merr <= gerr:
            chosen = row["march"][-1]
            break
        if mtotal > cap_s:
            break
    matched = chosen is not None
    chosen = chosen or row["march"][-1]
    row["march_matched"] = chosen
    row["march_reaches_grid_error"] = matched
    row["speedup"] = chosen["total_s"] / gtotal
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="320x180 images, one repetition")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument(
        "--cap",
        type=float,
        default=100.0,
        help="stop the march sweep once a run takes longer (seconds)",
    )
    ap.add_argument("--out", type=Path, default=Path("bench/results/grid.json"))
    args = ap.parse_args()
    w, h = (320, 180) if args.quick else (1280, 720)
    repeat = 1 if args.quick else args.repeat
    renderer = Renderer()
    print(f"device: {renderer.device_name}", flush=True)
    scenes = [
        ("soft", cloud(width=w, height=h)),
        ("soft+noise3", cloud(noise=True, width=w, height=h)),
        ("inverse_square", cloud(falloff="inverse_square", width=w, height=h)),
    ]
    rows = []
    for name, doc in scenes:
        print(f"{name} ...", flush=True)
        rows.append(
            bench_scene(renderer, name, doc, repeat, [40, 80, 160, 320, 640, 1280], args.cap)
        )
    sc = Scene.model_validate(scattered())
    sframe = renderer.render(sc)
    scattered_row = {
        "scene": "scattered blobs (60 soft, 10-unit box, resolution 256)",
        "corners_evaluated": sframe.stats["corners_evaluated"],
        "corners_dense": sframe.stats["corners_dense"],
    }

    print()
    print(
        "| scene | grid prep s | grid render s | grid total s | grid cov err | "
        "march steps | march s | march cov err | march/grid |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        g, m = r["grid"], r["march_matched"]
        flag = "" if r["march_reaches_grid_error"] else " (march never reached grid's error)"
        print(
            f"| {r['scene']} | {g['prep_s']:.3f} | {g['render_s']:.3f} | {g['total_s']:.3f} | "
            f"{100 * g['coverage_error']:.4f}% | {m['steps']} | {m['total_s']:.3f} | "
            f"{100 * m['coverage_error']:.4f}% | {r['speedup']:.2f}x{flag} |"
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
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "device": renderer.device_name,
                "date": time.strftime("%Y-%m-%d"),
                "size": f"{w}x{h}",
                "rows": rows,
                "scattered": scattered_row,
            },
            indent=2,
        )
    )
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
