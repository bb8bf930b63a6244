"""The job queue's throughput and overhead, measured in one run (issue 5, embedded mode).

A 100-frame job of FIELD.md's minimal document at 160x120 (the camera moves along an arc of
frames) goes through the whole embedded path: submission (every frame validated and stored),
the SQLite store and event log, dispatch, LocalBackend worker threads, the EXR written
atomically per frame. It runs with one worker and with two (two Renderer objects on PoCL), and
the same 100 frames are rendered in a plain loop on one renderer doing the same work per frame
(``backend.run_task``: scene validation, render, EXR encoding, atomic write), so that the ratios
printed are against a loop measured in the same run, on the same machine state.

Every renderer is warmed up first (PoCL compiles work-group functions at first launch); each
configuration is run ``--repeat`` times on a fresh data directory and the fastest run is kept.

    .venv/bin/python bench/bench_jobs.py                 # 100 frames, 3 repeats
    .venv/bin/python bench/bench_jobs.py --frames 20     # a smoke run
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from datetime import date
from pathlib import Path

from isomarch.server.jobs.backend import FrameTask, frame_output, run_task
from isomarch.server.jobs.embedded import LocalBackend
from isomarch.server.jobs.manager import JobManager
from isomarch.server.jobs.model import JobDocument
from isomarch.server.render.engine import RenderCancelled, Renderer
from isomarch.server.render.scene import Scene


def job_document(frames: int, width: int, height: int, resolution: int) -> JobDocument:
    scene = {
        "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
        "field": {
            "falloff": "soft",
            "threshold": 0.3,
            "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2},
        },
        "camera": {
            "position": [0, 0, 4],
            "look_at": [0, 0, 0],
            "fov_y_deg": 40,
            "width": width,
            "height": height,
        },
        "render": {"grid": {"resolution": resolution}},
    }
    return JobDocument.model_validate(
        {
            "name": "bench",
            "scene": scene,
            "animate": {
                "count": frames,
                "tracks": [
                    {"path": "/camera/position", "from": [-3.0, 1.0, 3.0], "to": [3.0, 0.5, 3.0]},
                    {"path": "/field/noise/offset", "from": [0, 0, 0], "to": [1.0, 0.0, 0.5]},
                ],
            },
        }
    )


def run_loop(renderer: Renderer, doc: JobDocument, root: Path) -> float:
    """Seconds to render every frame of ``doc`` one after the other, doing per frame what a
    worker does (run_task), without the queue."""
    docs = doc.frame_documents()
    t = time.perf_counter()
    for k, scene in enumerate(docs):
        task = FrameTask("loop", k, 1, 0, scene, frame_output("loop", k))
        run_task(renderer, task, root)
    return time.perf_counter() - t


def run_job(renderers: list[Renderer], doc: JobDocument, data: Path) -> tuple[float, dict]:
    """Seconds from submit() until the job is done, through the manager and LocalBackend."""
    backend = LocalBackend(renderers, data / "frames", cancelled=RenderCancelled)
    manager = JobManager(data / "jobs.sqlite3", data / "frames", backend)
    manager.start()
    try:
        t = time.perf_counter()
        view, _ = manager.submit(doc)
        submit_s = time.perf_counter() - t
        after = 0
        while True:
            events = manager.wait(view.id, after, 60.0)
            if not events:
                raise RuntimeError("no progress in 60 s")
            after = events[-1].id
            if events[-1].type == "job" and events[-1].data["state"] in ("done", "failed"):
                break
        elapsed = time.perf_counter() - t
        job = manager.get(view.id)
    finally:
        manager.stop()
    if job.state.value != "done":
        raise RuntimeError(f"the job ended {job.state.value}")
    render_s = [f.render_s for f in job.frames if f.render_s is not None]
    workers = sorted({f.worker for f in job.frames if f.worker})
    info = {
        "submit_s": submit_s,  # validating and storing every frame, within seconds
        # seconds workers spent in run_task, summed: with one worker, seconds minus this is
        # the time the queue itself took (submission, store, dispatch, reports, events)
        "in_task_s": sum(f.total_s for f in job.frames if f.total_s is not None),
        "mean_render_s": sum(render_s) / len(render_s),
        "frames_per_worker": {w: sum(f.worker == w for f in job.frames) for w in workers},
        "program_cached_frames": sum(
            bool(f.stats and f.stats["program_cached"]) for f in job.frames
        ),
    }
    return elapsed, info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--resolution", type=int, default=48, help="grid cells on the longest axis")
    ap.add_argument("--repeat", type=int, default=3, help="runs per configuration; best kept")
    ap.add_argument("--device", default="pocl")
    ap.add_argument("--out", type=Path, default=Path("bench/results/jobs.json"))
    args = ap.parse_args()

    doc = job_document(args.frames, args.width, args.height, args.resolution)
    renderers = [Renderer(device=args.device), Renderer(device=args.device)]
    docs = doc.frame_documents()
    warm = [Scene.model_validate(docs[k]) for k in (0, len(docs) // 2, -1)]
    for r in renderers:  # builds the program and lets PoCL compile at first launch
        for scene in warm + warm:
            r.render(scene).to_exr()

    best: dict[str, float] = {}
    info: dict[str, dict] = {}
    for rep in range(args.repeat):
        this: dict[str, float] = {}
        with tempfile.TemporaryDirectory(prefix="bench-jobs-") as tmp:
            root = Path(tmp)
            this["loop"] = run_loop(renderers[0], doc, root / "loop")
            for n in (1, 2):
                key = f"job_{n}_worker{'s' if n > 1 else ''}"
                this[key], i = run_job(renderers[:n], doc, root / f"job{n}")
                if this[key] < best.get(key, float("inf")):
                    info[key] = i
        for key, s in this.items():
            best[key] = min(best.get(key, s), s)
        print(
            f"run {rep + 1}/{args.repeat}: " + ", ".join(f"{k} {v:.3f} s" for k, v in this.items())
        )

    loop_s = best["loop"]
    rows = {}
    for key, s in best.items():
        rows[key] = {
            "seconds": s,
            "frames_per_s": args.frames / s,
            "fps_vs_loop": loop_s / s,
            **({"overhead_vs_loop": s / loop_s - 1.0} if key == "job_1_worker" else {}),
            **info.get(key, {}),
        }
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    result = {
        "device": renderers[0].device_name,
        "date": date.today().isoformat(),
        "commit": commit,
        "frames": args.frames,
        "size": f"{args.width}x{args.height}",
        "grid_resolution": args.resolution,
        "repeat": args.repeat,
        "runs": rows,
    }

    print(
        f"\n{args.frames} frames at {args.width}x{args.height}, grid {args.resolution}, "
        f"{result['device']} (best of {args.repeat})"
    )
    print(f"{'':16} {'seconds':>8} {'frames/s':>9} {'x loop':>7}")
    for key, row in rows.items():
        print(
            f"{key:16} {row['seconds']:8.3f} {row['frames_per_s']:9.1f} {row['fps_vs_loop']:7.3f}"
        )
    one = rows["job_1_worker"]
    one["queue_s_per_frame"] = (one["seconds"] - one["in_task_s"]) / args.frames
    overhead = one["overhead_vs_loop"]
    print(
        f"queue overhead, 1 worker against the loop: {overhead:+.1%} (of which submission, "
        f"every frame validated and stored: {rows['job_1_worker']['submit_s']:.3f} s)"
    )
    print(
        f"time outside rendering, 1 worker: {one['queue_s_per_frame'] * 1e3:.2f} ms a frame "
        f"(the job's seconds less its frames' run_task seconds; render times vary run to run "
        f"on shared cores, this does not)"
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
