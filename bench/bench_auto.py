"""``method: "auto"`` against the grid and segment tracing, per case and image size (issue 11).

For every case of the report's suite at a ladder of image sizes, the grid (its defaults) and
segment tracing are timed the same way (one untimed warm-up run, then the median of
``--repeat`` runs, the prepared-grid cache off, so every frame prepares); ``auto`` is what
:func:`isomarch.server.render.auto.choose` picks for the scene, and the figure that matters is
its time over the faster of the two. Both methods have no misses by construction (the grid in
its no-miss mode, the default; segment tracing by its Lipschitz steps), so auto only chooses
between them on cost; plain marching has no such guarantee and auto never picks it.

``--fit`` also prints the model's constants refitted on this run (least squares on the log of
segment's time over the grid's), next to the ones in auto.py, with how often the refitted
model lands within 1.25x of the faster method, in the fit and with each case left out of it:
the constants in auto.py come from such a run on the machine named there.

    .venv/bin/python bench/bench_auto.py                       # 80x45 to 640x360 (20-40 min)
    .venv/bin/python bench/bench_auto.py --sizes 160x90 --fit  # one size
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent / "scenes"))

from isomarch.server.render import auto  # noqa: E402
from isomarch.server.render.engine import Renderer  # noqa: E402
from isomarch.server.render.prep import prepare_field  # noqa: E402
from isomarch.server.render.scene import Scene  # noqa: E402
from suite import cases  # noqa: E402

SIZES = ((80, 45), (160, 90), (320, 180), (640, 360))
#: a setting whose time, scaled from the last size by the rays, would pass this is skipped
CAP_S = 6.0


def timed(renderer: Renderer, scene: Scene, repeat: int) -> dict:
    renderer.render(scene)  # warm-up: PoCL builds work-group functions at first launch
    runs = []
    for _ in range(repeat):
        t = time.perf_counter()
        frame = renderer.render(scene)
        runs.append(time.perf_counter() - t)
    return {"s": statistics.median(runs), "stats": frame.stats}


def with_method(doc: dict, method: str, size: tuple[int, int]) -> Scene:
    cam = {**doc["camera"], "width": size[0], "height": size[1]}
    return Scene.model_validate(
        {**doc, "camera": cam, "render": {**doc.get("render", {}), "method": method}}
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default=",".join(f"{w}x{h}" for w, h in SIZES))
    ap.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--fit", action="store_true", help="refit the cost model on this run")
    ap.add_argument("--out", default="bench/results/auto.json")
    args = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",")]
    wanted = set(filter(None, args.cases.split(",")))
    renderer = Renderer()
    renderer.prepared_entries = 0
    rows: list[dict] = []
    t0 = time.perf_counter()
    for case in cases():
        if wanted and case.name not in wanted:
            continue
        last: dict[str, tuple[float, int]] = {}
        for size in sizes:
            scale = case.image_scale
            px = (max(1, round(size[0] * scale)), max(1, round(size[1] * scale)))
            row: dict = {"case": case.name, "width": px[0], "height": px[1]}
            ascene = with_method(case.doc, "auto", px)
            choice = auto.choose(ascene, prepare_field(ascene))
            row.update(auto=choice.method, features=choice.features, reason=choice.reason)
            for method in ("grid", "segment"):
                prev = last.get(method)
                rays = px[0] * px[1]
                if prev is not None and prev[0] * rays / prev[1] > CAP_S:
                    row[method] = None
                    continue
                r = timed(renderer, with_method(case.doc, method, px), args.repeat)
                row[method] = r["s"]
                last[method] = (r["s"], rays)
            g, s = row["grid"], row["segment"]
            if g is not None and s is not None:
                best = min(g, s)
                row["auto_over_best"] = (g if choice.method == "grid" else s) / best
            rows.append(row)
            ratio = row.get("auto_over_best")
            print(
                f"{case.name:28s} {px[0]:4d}x{px[1]:<4d} grid {_s(g)} segment {_s(s)} "
                f"auto {choice.method:7s} "
                + (f"{ratio:5.2f}x the faster" if ratio is not None else "(one side skipped)"),
                flush=True,
            )
    measured = [r for r in rows if "auto_over_best" in r]
    worst = max(measured, key=lambda r: r["auto_over_best"]) if measured else None
    within = sum(r["auto_over_best"] <= 1.25 for r in measured)
    print(f"\nauto within 1.25x of the faster of grid and segment: {within}/{len(measured)}")
    if worst is not None:
        print(
            f"worst: {worst['case']} {worst['width']}x{worst['height']} "
            f"{worst['auto_over_best']:.2f}x ({worst['reason']})"
        )
    out = {
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "device": renderer.device_name,
        "seconds": time.perf_counter() - t0,
        "model": list(auto.MODEL),
        "rows": rows,
    }
    if args.fit and measured:
        out["fit"] = refit(measured)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    print(f"wrote {args.out}")


def refit(rows: list[dict]) -> dict:
    """auto.MODEL refitted on ``rows``, and how its choices fare: in the fit, and with each
    case's rows predicted by a fit on the other cases (leave one case out)."""
    model = auto.fit([r["features"] for r in rows], [r["segment"] / r["grid"] for r in rows])
    loco: dict[int, float] = {}
    for name in {r["case"] for r in rows}:
        rest = [r for r in rows if r["case"] != name]
        m = auto.fit([r["features"] for r in rest], [r["segment"] / r["grid"] for r in rest])
        for i, r in enumerate(rows):
            if r["case"] == name:
                loco[i] = auto.predict(r["features"], m)
    fitted = [auto.predict(r["features"], model) for r in rows]
    within = {
        "fit": _within(rows, fitted),
        "leave_one_case_out": _within(rows, [loco[i] for i in range(len(rows))]),
        "always_grid": _within(rows, [math.inf] * len(rows)),
    }
    resid = [math.log(r["segment"] / r["grid"]) - math.log(p) for r, p in zip(rows, fitted)]
    sd = statistics.pstdev(resid) if len(resid) > 1 else 0.0
    print(f"refitted: {tuple(round(c, 3) for c in model)} (auto.py: {auto.MODEL}), "
          f"residual sd {sd:.3f} in log")
    for k, v in within.items():
        print(f"  {k}: within 1.25x on {v}/{len(rows)}")
    return {"model": model, "residual_sd": sd, "within_1.25x": within}


def _within(rows: list[dict], ratios: list[float]) -> int:
    n = 0
    for r, q in zip(rows, ratios):
        m = "segment" if q <= auto.SEGMENT_MARGIN else "grid"
        n += r[m] <= 1.25 * min(r["grid"], r["segment"])
    return n


def _s(v: float | None) -> str:
    return "   skip " if v is None else f"{v:7.4f}"


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
