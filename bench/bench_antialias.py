"""Antialiasing that costs only where it is needed (issue 12): one sample against adaptive and
fixed n x n, in time and in coverage error.

For each scene (FIELD.md's minimal document, and a denser one: bench/scenes_grid.py's
1,000-vertex soft cloud, a lumpy mass with many silhouettes in front of each other) at
640 x 480:

- time: the best of ``--repeat`` renders of 1 sample, adaptive n x n and fixed n x n (every
  pixel n x n), as ratios to the 1-sample time of the same run, after a warm-up of each (the
  program and the prepared field are cached, so these are the render passes: stats render_s);
- the refined share: pixels the adaptive frame refined, over all pixels, and the field
  evaluations a ray costs in each pass (channel cost);
- the coverage error: |A - A_ref| on the edge pixels (reference coverage strictly between 0
  and 1), mean and max, where A_ref is the float64 reference (render/reference.py) at 16 x 16
  rays per pixel, box-filtered. The reference of a whole 640 x 480 frame would be 79 million
  rays, so it is computed for a crop only: the ``--crop`` window of the 640 x 480 frame (at its
  own pixel size, not a smaller image) with the most edge pixels, the same rays the full
  frame's 16 x 16 supersampling would trace there.

    .venv/bin/python bench/bench_antialias.py                 # both scenes, grid, 4 x 4
    .venv/bin/python bench/bench_antialias.py --scene minimal --crop 48x36   # a quicker run
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from isomarch.server.render.engine import Renderer  # noqa: E402
from isomarch.server.render.reference import render_reference  # noqa: E402
from isomarch.server.render.scene import Camera, Scene  # noqa: E402
from isomarch.server.render.trace import edge_pixels  # noqa: E402
from render.helpers import MINIMAL  # noqa: E402
from scenes_grid import cloud  # noqa: E402

SUPER = 16


class CropCamera(Camera):
    """The rays of pixels [x0, x0 + w) x [y0, y0 + h) of a ``full_width`` x ``full_height``
    image, each pixel split into ``split`` x ``split`` strata through whose centres they go:
    its width and height are the crop's times ``split`` (what the reference renders)."""

    full_width: int
    full_height: int
    x0: int
    y0: int
    split: int

    def ray_directions(self) -> np.ndarray:
        f, r, u = self.basis()
        w, h = self.full_width, self.full_height
        tan_half = math.tan(math.radians(self.fov_y_deg) / 2.0)
        xs = self.x0 + (np.arange(self.width) + 0.5) / self.split
        ys = self.y0 + (np.arange(self.height) + 0.5) / self.split
        x = (2.0 * xs / w - 1.0) * tan_half * w / h
        y = (1.0 - 2.0 * ys / h) * tan_half
        d = f[None, None, :] + x[None, :, None] * r[None, None, :] + y[:, None, None] * u
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


def reference_coverage(scene: Scene, x0: int, y0: int, w: int, h: int) -> np.ndarray:
    """Covered fraction (h, w) of the crop's pixels: SUPER x SUPER reference rays each."""
    cam = scene.camera
    crop = CropCamera(
        **{**cam.model_dump(), "width": w * SUPER, "height": h * SUPER},
        full_width=cam.width, full_height=cam.height, x0=x0, y0=y0, split=SUPER,
    )
    hit = render_reference(scene.model_copy(update={"camera": crop})).hit
    return hit.reshape(h, SUPER, w, SUPER).mean(axis=(1, 3))


def busiest_window(mask: np.ndarray, w: int, h: int, stride: int = 8) -> tuple[int, int]:
    """The (x0, y0) of the w x h window holding the most True pixels of mask."""
    c = np.pad(mask.astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    best, at = -1, (0, 0)
    for y0 in range(0, mask.shape[0] - h + 1, stride):
        for x0 in range(0, mask.shape[1] - w + 1, stride):
            n = c[y0 + h, x0 + w] - c[y0, x0 + w] - c[y0 + h, x0] + c[y0, x0]
            if n > best:
                best, at = n, (x0, y0)
    return at


def with_render(doc: dict, **render) -> Scene:
    d = copy.deepcopy(doc)
    d["render"] = {**d.get("render", {}), **render}
    return Scene.model_validate(d)


def bench_scene(renderer: Renderer, name: str, doc: dict, args) -> None:
    n = args.samples
    variants = {
        "1 sample": {"samples": 1},
        f"adaptive {n}x{n}": {"samples": n, "adaptive": True},
        f"fixed {n}x{n}": {"samples": n, "adaptive": False},
    }
    scenes = {k: with_render(doc, method=args.method, **v) for k, v in variants.items()}
    frames, times = {}, {}
    for key, scene in scenes.items():
        renderer.render(scene)  # warm-up: program, prepared field, the launches' sizes
        times[key] = math.inf
        for _ in range(args.repeat):
            t = time.perf_counter()
            frame = renderer.render(scene)
            dt = time.perf_counter() - t
            if dt < times[key]:
                times[key], frames[key] = dt, frame
    one = frames["1 sample"]
    cam = scenes["1 sample"].camera
    npix = cam.width * cam.height
    ad = frames[f"adaptive {n}x{n}"]
    print(f"\n## {name}: {cam.width} x {cam.height}, method {args.method}, {renderer.device_name}")
    print(f"refined share (adaptive): {ad.stats['pixels_refined'] / npix:.2%} "
          f"({ad.stats['pixels_refined']} pixels, {ad.stats['sample_rays']} sample rays, "
          f"{(npix + ad.stats['sample_rays']) / npix:.2f} rays a pixel)")
    print("| variant | time (s) | vs 1 sample | render_s | refine_s |")
    print("|---|---|---|---|---|")
    for key, f in frames.items():
        print(f"| {key} | {times[key]:.3f} | {times[key] / times['1 sample']:.2f}x | "
              f"{f.stats['render_s']:.3f} | {f.stats.get('refine_s', 0.0):.3f} |")

    # why a few percent more rays cost more than a few percent more time: the rays an edge
    # gets are the costly ones (grazing a silhouette, through the cells along it)
    c1 = renderer.render(with_render(doc, method=args.method, channels=["cost"]))
    cn = renderer.render(with_render(doc, method=args.method, channels=["cost"], samples=n))
    first = c1.channels["cost"]
    extra = float(cn.channels["cost"].sum() - first.sum())
    print(f"field evaluations a ray: first pass {first.mean():.2f} (covered pixels "
          f"{first[c1.channels['A'] > 0].mean():.2f}), adaptive second pass "
          f"{extra / max(cn.stats['sample_rays'], 1):.2f}")

    cw, ch = args.crop
    x0, y0 = busiest_window(edge_pixels(one.channels, scenes["1 sample"]), cw, ch)
    t = time.perf_counter()
    cov = reference_coverage(scenes["1 sample"], x0, y0, cw, ch)
    ref_s = time.perf_counter() - t
    edge = (cov > 0) & (cov < 1)
    print(f"\ncoverage error on the {int(edge.sum())} edge pixels of the {cw} x {ch} crop at "
          f"({x0}, {y0}) of the {cam.width} x {cam.height} frame (reference: {SUPER} x {SUPER} "
          f"rays a pixel, {ref_s:.0f} s):")
    print("| variant | mean | max | max, every crop pixel |")
    print("|---|---|---|---|")
    for key, f in frames.items():
        err = np.abs(f.channels["A"][y0 : y0 + ch, x0 : x0 + cw] - cov)
        print(f"| {key} | {err[edge].mean():.4f} | {err[edge].max():.4f} | {err.max():.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", choices=["minimal", "cloud", "both"], default="both")
    ap.add_argument("--method", choices=["grid", "march", "segment"], default="grid")
    ap.add_argument("--samples", type=int, default=4, help="n: n x n sub-samples")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--crop", type=lambda s: tuple(int(v) for v in s.split("x")),
                    default=(64, 48), help="reference crop, WxH pixels of the frame")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--device", default=None, help="OpenCL device (default PoCL)")
    args = ap.parse_args()
    renderer = Renderer(device=args.device)
    docs = {"minimal": copy.deepcopy(MINIMAL), "cloud": cloud(width=args.width, height=args.height)}
    docs["minimal"]["camera"].update(width=args.width, height=args.height)
    for name, doc in docs.items():
        if args.scene in (name, "both"):
            bench_scene(renderer, name, doc, args)


if __name__ == "__main__":
    main()
