"""Stage 4, per pixel: one work-item per pixel of the chosen method's render kernel, in bands.

:func:`trace` launches ``im_render_grid`` (the prepared grid), ``im_render_segment`` or
``im_render_march`` over the image in bands of rows, so a render can be cancelled between
launches, and unpacks the kernel's outputs into EXR channels by name.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pyopencl.cltypes as clt

from .device import Device, RenderCancelled, f4, i4
from .grid import Prepared
from .program import BuiltProgram
from .scene import Channel, Scene
from .spec import KernelSpec

FLT_MAX = float(np.finfo(np.float32).max)
#: pixels per render launch; the cancel hook is polled between launches
BAND_PIXELS = 1 << 16


def _camera_args(scene: Scene, origin: np.ndarray) -> list:
    """The camera's kernel arguments in the local frame at ``origin`` (row0 left as None)."""
    cam = scene.camera
    w, h = cam.width, cam.height
    f, r, u = cam.basis()
    tan_half = math.tan(math.radians(cam.fov_y_deg) / 2.0)
    light = -0.6 * f + 0.6 * u - 0.45 * r
    light /= np.linalg.norm(light)
    return [
        np.int32(w),
        np.int32(h),
        None,  # row0 per band
        f4(np.asarray(cam.position, dtype=np.float64) - origin),
        f4(f),
        f4(r),
        f4(u),
        clt.make_float2(tan_half * w / h, tan_half),
        np.float32(cam.near),
        np.float32(cam.far if cam.far is not None else FLT_MAX),
        f4(light),
    ]


def _method_args(dev: Device, scene: Scene, spec: KernelSpec, ready: Prepared) -> tuple[str, list]:
    """The render kernel of the scene's method and its own arguments."""
    rs = scene.render
    prep, lat = ready.prep, ready.lat
    assert lat is not None
    if spec.method == "grid":
        grid = ready.grid
        assert grid is not None
        corners = grid.corners_dev if grid.corners_dev is not None else dev.out(4)
        masks = grid.masks_dev if grid.masks_dev is not None else dev.out(4)
        return "im_render_grid", [
            np.float32(lat.cell),
            i4(lat.bricks),
            dev.buf(grid.table.ravel()),
            corners,
            masks,
            np.int32(rs.bisect_iters),
            np.int32(rs.refine_iters),
            np.float32(rs.z_background),
        ]
    if spec.method == "segment":
        h_min = float(np.max(prep.box_hi)) / rs.segment.resolution
        return "im_render_segment", [
            f4(lat.extent),
            np.float32(h_min),
            # a ray that grazes the whole box samples every h_min: resolution steps
            np.int32(2 * rs.segment.resolution + 4096),
            np.int32(max(rs.bisect_iters, 1) + rs.refine_iters),
            np.float32(rs.z_background),
        ]
    step = float(np.max(prep.box_hi)) / rs.march.steps
    return "im_render_march", [
        f4(lat.extent),
        np.float32(step),
        np.int32(rs.bisect_iters),
        np.float32(rs.z_background),
    ]


def trace(
    dev: Device,
    scene: Scene,
    spec: KernelSpec,
    built: BuiltProgram,
    ready: Prepared,
    cancel: Callable[[], bool] | None,
) -> dict[str, np.ndarray]:
    """The frame's channels, (H, W) float32 by EXR name, from the prepared field ``ready``."""
    cam = scene.camera
    w, h = cam.width, cam.height
    npix = w * h
    cam_args = _camera_args(scene, ready.prep.origin)
    kern, method_args = _method_args(dev, scene, spec, ready)
    outs = {"rgba": dev.out(16 * npix), "z": dev.out(4 * npix)}
    if spec.normals:
        outs["n"] = dev.out(16 * npix)
    if spec.positions:
        outs["p"] = dev.out(16 * npix)
    if spec.distance:
        outs["t"] = dev.out(4 * npix)
    if spec.cost:
        outs["cost"] = dev.out(4 * npix)
    rows = max(1, BAND_PIXELS // w)
    # Launches return at once, so a cancel polled between enqueues would only be seen once
    # every band had been queued. One band is kept in flight: band k+1 is enqueued, then
    # band k is waited for, so the device stays fed and a cancel stops within two bands.
    in_flight = None
    for row0 in range(0, h, rows):
        if cancel is not None and cancel():
            dev.finish()  # the band in flight still uses the buffers
            raise RenderCancelled("cancelled during rendering")
        nrows = min(rows, h - row0)
        cam_args[2] = np.int32(row0)
        ev = dev.launch(built, kern, (w, nrows), *ready.fargs, *cam_args, *method_args,
                        *outs.values())
        if in_flight is not None:
            in_flight.wait()
        in_flight = ev
    host = {}
    for name, buf in outs.items():
        comps = 4 if name in ("rgba", "n", "p") else 1
        host[name] = dev.read(
            np.empty((h, w, comps) if comps > 1 else (h, w), dtype=np.float32), buf
        )
    dev.finish()
    return _channels(host, ready.prep.origin)


def _channels(host: dict[str, np.ndarray], origin: np.ndarray) -> dict[str, np.ndarray]:
    """The kernel's outputs as EXR channels: P moved back to world space, 0 at misses."""
    rgba = host["rgba"]
    ch: dict[str, np.ndarray] = {
        "R": rgba[..., 0].copy(),
        "G": rgba[..., 1].copy(),
        "B": rgba[..., 2].copy(),
        "A": rgba[..., 3].copy(),
        "Z": host["z"],
    }
    if "n" in host:
        for k, axis in enumerate("XYZ"):
            ch[f"N.{axis}"] = host["n"][..., k].copy()
    if "p" in host:
        hitmask = host["p"][..., 3] > 0
        for k, axis in enumerate("XYZ"):
            world = host["p"][..., k].astype(np.float64) + origin[k]
            ch[f"P.{axis}"] = np.where(hitmask, world, 0.0).astype(np.float32)
    if "t" in host:
        ch["T"] = host["t"]
    if "cost" in host:
        ch["cost"] = host["cost"]
    return ch


def blank_channels(scene: Scene) -> dict[str, np.ndarray]:
    """The frame of a scene whose field never reaches T: every pixel a miss."""
    h, w = scene.camera.height, scene.camera.width
    z = np.zeros((h, w), dtype=np.float32)
    ch = {
        "R": z,
        "G": z.copy(),
        "B": z.copy(),
        "A": z.copy(),
        "Z": np.full((h, w), scene.render.z_background, dtype=np.float32),
    }
    chans = set(scene.render.channels)
    for group in (Channel.N, Channel.P):
        if group in chans:
            for axis in "XYZ":
                ch[f"{group.value}.{axis}"] = z.copy()
    if Channel.T in chans:
        ch["T"] = np.full((h, w), scene.render.z_background, dtype=np.float32)
    if Channel.cost in chans:
        ch["cost"] = z.copy()
    return ch
