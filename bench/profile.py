"""Where a frame's time goes: `make profile SCENE=scene.json [ARGS="--method segment"]`.

Renders the scene once to warm up (program build, PoCL's first-launch compiles), then once
preparing everything (the prepared-field cache cleared) and once more from the cache, and
prints for each the stages (field, grid preparation, render), the time of every kernel from
OpenCL profiling events, the grid's corners evaluated against the dense lattice's, and the
field or interpolant evaluations per ray from the cost channel (hit and missed pixels apart).

    .venv/bin/python bench/profile.py scene.json
    .venv/bin/python bench/profile.py scene.json --method grid --no-miss --width 1280 --height 720
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from isomarch.server.render.engine import Frame, Renderer
from isomarch.server.render.scene import Scene


def describe(title: str, frame: Frame) -> None:
    st = frame.stats
    if "method_reason" in st:
        print(f"\nauto: {st['method_reason']}")
    print(f"\n{title}: total {st['total_s']:.4f} s  (build {st.get('build_s', 0):.4f}, field "
          f"{st.get('field_s', 0):.4f}, grid prep {st.get('prep_s', 0):.4f}, render "
          f"{st.get('render_s', 0):.4f}; prepared field from the cache: {st['grid_cached']})")
    for name, s in sorted(st.get("kernel_s", {}).items(), key=lambda kv: -kv[1]):
        print(f"  kernel {name:22} {s:9.4f} s")
    if st.get("corners_dense"):
        share = st["corners_evaluated"] / st["corners_dense"]
        print(f"  grid {st.get('grid_shape')} cells, {st.get('bricks_alive')} bricks alive of "
              f"{st.get('bricks_kept')} kept; corners {st['corners_evaluated']:,} of "
              f"{st['corners_dense']:,} dense ({share:.1%})")
    cost = frame.channels["cost"]
    hit = frame.channels["A"] > 0.5
    for label, sel in (("hit", hit), ("missed", ~hit)):
        if sel.any():
            c = cost[sel]
            print(f"  evaluations per {label} ray ({int(sel.sum()):,} pixels): mean "
                  f"{c.mean():.1f}, median {np.median(c):.0f}, p99 {np.percentile(c, 99):.0f}, "
                  f"max {c.max():.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--method", choices=["grid", "march", "segment", "auto"])
    # two flags for one setting: argparse's BooleanOptionalAction reads any flag spelled
    # "--no-..." as False, so "--no-miss" itself would turn the mode off
    ap.add_argument("--no-miss", dest="no_miss", action="store_const", const=True, default=None,
                    help="grid: the no-miss mode (default: the scene's, 'auto' unless it says "
                    "otherwise)")
    ap.add_argument("--interpolant-only", dest="no_miss", action="store_const", const=False,
                    help="grid: without the no-miss mode (the corners' interpolant alone)")
    ap.add_argument("--resolution", type=int)
    ap.add_argument("--width", type=int)
    ap.add_argument("--height", type=int)
    ap.add_argument("--device", default="pocl")
    args = ap.parse_args()
    doc = json.loads(args.scene.read_text())
    render = doc.setdefault("render", {})
    render["channels"] = sorted(set(render.get("channels", [])) | {"cost"})
    if args.method:
        render["method"] = args.method
    if args.no_miss is not None or args.resolution:
        grid = render.setdefault("grid", {})
        if args.no_miss is not None:
            grid["no_miss"] = args.no_miss
        if args.resolution:
            grid["resolution"] = args.resolution
    for key in ("width", "height"):
        if getattr(args, key):
            doc["camera"][key] = getattr(args, key)
    try:
        scene = Scene.model_validate(doc)
    except ValueError as exc:
        sys.exit(f"profile: invalid scene {args.scene}: {exc}")
    renderer = Renderer(device=args.device)
    print(f"{args.scene}: {len(scene.mesh.vertices)} vertices, {scene.field.falloff.value}, "
          f"noise {'on' if scene.field.noise else 'off'}, {scene.camera.width}x"
          f"{scene.camera.height}, method {scene.render.method}, on {renderer.device_name}")
    renderer.render(scene)  # warm-up
    renderer._prepared.clear()
    describe("prepared", renderer.render(scene))
    describe("from the cache", renderer.render(scene))


if __name__ == "__main__":
    main()
