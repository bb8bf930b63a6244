"""An interactive render behind a job, with the real renderer (issue 10): how long it waits.

A 100-frame job of FIELD.md's minimal document (640x480 frames, the camera on an arc; the radius
changes per frame so no frame reuses the prepared grid) keeps the one PoCL device busy through
the service's app (embedded mode). While it runs, ``--renders`` interactive POST /v1/render
requests of the same scene at 320x240 are sent one after the other; each response's
X-Isomarch-Queue-Seconds is its wait for a device. Printed: the mean and longest job frame's
device time (task start to EXR written, from the job's frames), each render's wait, and their
ratios: a wait of at most the frame in flight (worst wait / longest frame <= 1) is the
scheduler's promise. The baseline is the frame time measured in the same run.

    .venv/bin/python bench/bench_interactive.py            # make bench-interactive
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import httpx
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from isomarch.server.app import create_app  # noqa: E402
from isomarch.server.render.engine import Renderer  # noqa: E402
from isomarch.server.settings import Settings  # noqa: E402
from render.helpers import MINIMAL  # noqa: E402


def base_scene(width: int, height: int) -> dict:
    """FIELD.md's minimal document at ``width`` x ``height`` (the service's default grid)."""
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=width, height=height)
    return doc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--renders", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("bench/results/interactive.json"))
    args = ap.parse_args()

    renderer = Renderer()
    with tempfile.TemporaryDirectory() as data:
        settings = Settings(data_dir=Path(data), warmup=True, max_job_frames=max(args.frames, 1),
                            render_timeout_s=120.0, queue_timeout_s=120.0, token=None)
        job = {
            "scene": base_scene(640, 480),
            "animate": {"count": args.frames, "tracks": [
                {"path": "/camera/position", "from": [-3.0, 1.0, 3.0], "to": [3.0, 0.5, 3.0]},
                # a changing field: every frame prepares its own grid, as a simulation's would
                {"path": "/mesh/radius", "from": 0.7, "to": 0.75},
            ]},
        }
        waits: list[float] = []
        with TestClient(create_app(settings, renderers=[renderer])) as c:
            r = c.post("/v1/jobs", json=job)
            if r.status_code != 201:
                raise SystemExit(f"the job was refused: {r.text}")
            job_id = r.json()["id"]
            t0 = time.monotonic()
            while c.get(f"/v1/jobs/{job_id}").json()["counts"]["done"] < 2:
                time.sleep(0.05)
                if time.monotonic() - t0 > 300:
                    raise SystemExit("the job did not start")
            for k in range(args.renders):
                doc = base_scene(320, 240)
                doc["camera"]["position"] = [0.1 * k, 0.2, 4]
                resp = c.post("/v1/render", json=doc, timeout=httpx.Timeout(300))
                resp.raise_for_status()
                waits.append(float(resp.headers["x-isomarch-queue-seconds"]))
                time.sleep(0.2)  # let a job frame take the device again
            info = c.get(f"/v1/jobs/{job_id}").json()
            c.post(f"/v1/jobs/{job_id}/cancel")
    # a frame holds the device from its task's start to its file written (total_s)
    times = [f["total_s"] for f in info["frames"] if f.get("total_s")]
    frame_s = sum(times) / len(times) if times else float("nan")
    worst = max(waits) if waits else float("nan")
    print(f"job frames done while measuring: {info['counts']['done']} of {args.frames}")
    print(f"mean job frame (640x480, task start to file written): {frame_s:.3f} s over "
          f"{len(times)} frames")
    print("interactive waits for a device (s): " + ", ".join(f"{w:.3f}" for w in waits))
    longest = max(times) if times else float("nan")
    print(f"worst wait / mean frame: {worst / frame_s:.2f}; worst wait / longest frame "
          f"({longest:.3f} s): {worst / longest:.2f}  (the scheduler's bound: the frame in "
          "flight, <= 1 frame)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "date": date.today().isoformat(), "frames": args.frames, "frame_s": frame_s,
        "waits_s": waits, "worst_over_frame": worst / frame_s,
        "longest_frame_s": longest, "worst_over_longest": worst / longest,
    }, indent=2) + "\n")


if __name__ == "__main__":
    main()
