"""Prepare once, render many: a camera-only job with the renderer's prepared-field cache
against the same job re-preparing every frame (issue "The grid earns its place").

A 100-frame job whose camera orbits a 1,000-vertex soft cloud (bench/scenes_grid.py) goes
through the embedded job queue (JobManager + LocalBackend, one worker, EXRs written) twice on
the same renderer: with the cache (the default: frame 1 prepares, frames 2..100 reuse it) and
with it off (``Renderer.prepared_entries = 0``). Both runs are preceded by the same warm-up
and repeated ``--repeat`` times; the best of each is kept and their ratio printed.

    .venv/bin/python bench/bench_cache.py                # make bench-cache
    .venv/bin/python bench/bench_cache.py --frames 10    # a smoke run
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_jobs import run_job  # noqa: E402
from isomarch.server.jobs.model import JobDocument  # noqa: E402
from isomarch.server.render.engine import PREPARED_ENTRIES, Renderer  # noqa: E402
from isomarch.server.render.scene import Scene  # noqa: E402
from scenes_grid import cloud  # noqa: E402


def orbit_job(frames: int, width: int, height: int) -> JobDocument:
    """The cloud seen from a camera on a quarter circle around it: only the camera moves."""
    scene = cloud(width=width, height=height)
    a0, a1 = 0.2, 0.2 + math.pi / 2
    r = 7.8
    return JobDocument.model_validate(
        {
            "name": "bench-cache",
            "scene": scene,
            "animate": {
                "count": frames,
                "tracks": [
                    {
                        "path": "/camera/position",
                        "from": [r * math.sin(a0), 2.0, r * math.cos(a0)],
                        "to": [r * math.sin(a1), 2.0, r * math.cos(a1)],
                    }
                ],
            },
        }
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=320)
    ap.add_argument("--height", type=int, default=180)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--device", default="pocl")
    ap.add_argument("--out", type=Path, default=Path("bench/results/cache.json"))
    args = ap.parse_args()

    doc = orbit_job(args.frames, args.width, args.height)
    renderer = Renderer(device=args.device)
    docs = doc.frame_documents()
    for k in (0, len(docs) // 2, -1):  # program build and PoCL's first-launch compiles
        renderer.render(Scene.model_validate(docs[k])).to_exr()

    best: dict[str, float] = {}
    info: dict[str, dict] = {}
    for rep in range(args.repeat):
        for name, entries in (("reprepare", 0), ("cached", PREPARED_ENTRIES)):
            renderer.prepared_entries = entries
            renderer._prepared.clear()
            with tempfile.TemporaryDirectory(prefix="bench-cache-") as tmp:
                s, i = run_job([renderer], doc, Path(tmp))
            if s < best.get(name, math.inf):
                best[name], info[name] = s, i
            print(f"run {rep + 1}/{args.repeat}: {name} {s:.3f} s", flush=True)

    ratio = best["reprepare"] / best["cached"]
    result = {
        "device": renderer.device_name,
        "date": date.today().isoformat(),
        "frames": args.frames,
        "size": f"{args.width}x{args.height}",
        "scene": "1,000-vertex soft cloud, camera orbit",
        "repeat": args.repeat,
        "seconds": best,
        "frames_per_s": {k: args.frames / v for k, v in best.items()},
        "fps_cached_vs_reprepare": ratio,
        "mean_render_s": {k: v["mean_render_s"] for k, v in info.items()},
    }
    size = f"{args.width}x{args.height}"
    print(f"\n{args.frames} camera-only frames at {size}, {renderer.device_name}")
    for k, v in best.items():
        print(f"  {k:10} {v:8.3f} s  {args.frames / v:7.1f} frames/s")
    print(f"  cached / re-prepared frames per second: {ratio:.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
