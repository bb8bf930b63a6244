"""Stage 4, per pixel: one work-item per pixel of the chosen method's render kernel, in bands.

:func:`trace` launches ``im_render_grid`` (the prepared grid), ``im_render_segment`` or
``im_render_march`` over the image in bands of rows, so a render can be cancelled between
launches, and unpacks the kernel's outputs into EXR channels by name.

Antialiasing (``render.samples`` = n > 1, docs/field.md "Samples"): the first pass above traces
one ray per pixel centre; :func:`edge_pixels` marks the pixels whose 3x3 neighbourhood shows an
edge (coverage, a depth jump, a sharp turn of N); a second pass traces n x n stratified rays of
those pixels only (:func:`sample_positions`, the strata centres) through the same kernels,
given a list of pixel-space positions (``sample_xy`` and ``n_samples`` of IM_CAMERA_ARGS), in
bands of SAMPLE_BAND rays; :func:`resolve` turns each pixel's samples into its values. With
``render.adaptive`` false there is no first pass: every pixel gets n x n samples.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as clt

from .device import Device, RenderCancelled, f4, i4
from .estimate import SAMPLE_BAND  # sample rays per launch, whole pixels' worth
from .grid import Prepared
from .program import BuiltProgram
from .scene import Channel, Scene
from .spec import KernelSpec

FLT_MAX = float(np.finfo(np.float32).max)
#: pixels per render launch; the cancel hook is polled between launches
BAND_PIXELS = 1 << 16
#: edge test, depth: neighbours both covered whose Z differ by more than this many times what a
#: surface seen at 45 degrees changes over the distance between their centres (the pixels'
#: footprint at that Z): a surface tilted beyond about 83 degrees from the view, or a jump to
#: another layer
AA_DEPTH_SLOPE = 8.0
#: edge test, normals (when N is rendered): neighbours both covered whose N turn by more than
#: this angle
AA_NORMAL_DEG = 30.0


#: where sample_xy and n_samples are in _camera_args' list
_SAMPLE_XY, _N_SAMPLES = 11, 12


def _camera_args(scene: Scene, origin: np.ndarray) -> list:
    """The camera's kernel arguments in the local frame at ``origin`` (sample_xy left as None:
    the caller's buffer)."""
    cam = scene.camera
    w, h = cam.width, cam.height
    f, r, u = cam.basis()
    tan_half = math.tan(math.radians(cam.fov_y_deg) / 2.0)
    light = -0.6 * f + 0.6 * u - 0.45 * r
    light /= np.linalg.norm(light)
    return [
        np.int32(w),
        np.int32(h),
        np.int32(0),  # row0, per band
        f4(np.asarray(cam.position, dtype=np.float64) - origin),
        f4(f),
        f4(r),
        f4(u),
        clt.make_float2(tan_half * w / h, tan_half),
        np.float32(cam.near),
        np.float32(cam.far if cam.far is not None else FLT_MAX),
        f4(light),
        None,  # sample_xy: a placeholder buffer for the pixel pass
        np.int32(0),  # n_samples: 0, the pixel centres
    ]


def _method_args(dev: Device, scene: Scene, spec: KernelSpec, ready: Prepared) -> tuple[str, list]:
    """The render kernel of the scene's method and its own arguments."""
    rs = scene.render
    prep, lat = ready.prep, ready.lat
    assert lat is not None
    if spec.method == "grid":
        grid = ready.grid
        assert grid is not None
        occ = grid.coarse
        corners = grid.corners_dev if grid.corners_dev is not None else dev.out(4)
        masks = grid.masks_dev if grid.masks_dev is not None else dev.out(4)
        return "im_render_grid", [
            np.float32(lat.cell),
            i4(lat.bricks),
            dev.buf(grid.table.ravel()),
            i4(occ.shape[::-1]),
            dev.buf(occ.ravel()),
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


@dataclass(frozen=True)
class Sampling:
    """What the antialiasing pass did (all 0 when it did not run)."""

    #: pixels that got n x n sub-samples (every pixel when render.adaptive is false)
    refined: int = 0
    #: sub-sample rays traced by the second pass
    rays: int = 0
    #: seconds the second pass took (launches, read-back and resolve)
    seconds: float = 0.0


def trace(
    dev: Device,
    scene: Scene,
    spec: KernelSpec,
    built: BuiltProgram,
    ready: Prepared,
    cancel: Callable[[], bool] | None,
) -> tuple[dict[str, np.ndarray], Sampling]:
    """The frame's channels, (H, W) float32 by EXR name, from the prepared field ``ready``, and
    what the antialiasing pass did (``render.samples`` > 1)."""
    cam, rs = scene.camera, scene.render
    run = _Launcher(dev, spec, built, ready, cancel, _camera_args(scene, ready.prep.origin),
                    *_method_args(dev, scene, spec, ready))
    run.cam_args[_SAMPLE_XY] = dev.out(8)  # unread with n_samples = 0
    if rs.samples > 1 and not rs.adaptive:
        host = _host_arrays(spec, (cam.height, cam.width), np.zeros)
        pixels = np.arange(cam.width * cam.height, dtype=np.int64)
    else:
        host = _pixel_pass(run, cam.width, cam.height)
        if rs.samples == 1:
            return _channels(host, ready.prep.origin), Sampling()
        pixels = np.flatnonzero(edge_pixels(_channels(host, ready.prep.origin), scene))
    t = time.perf_counter()
    # a refined pixel's cost adds its samples' to its first-pass ray's: what it cost in all
    rays = _sample_pass(run, host, pixels, rs.samples, cam.width, add_cost=rs.adaptive)
    return _channels(host, ready.prep.origin), Sampling(pixels.size, rays, time.perf_counter() - t)


@dataclass
class _Launcher:
    """What every render launch of a frame shares: the kernel and its arguments but the
    outputs (cam_args' row0, sample_xy and n_samples are set per launch)."""

    dev: Device
    spec: KernelSpec
    built: BuiltProgram
    ready: Prepared
    cancel: Callable[[], bool] | None
    cam_args: list
    kern: str
    method_args: list

    def poll(self, what: str) -> None:
        """Raises RenderCancelled when the cancel hook says so (the device finished first: the
        launch in flight still uses the buffers)."""
        if self.cancel is not None and self.cancel():
            self.dev.finish()
            raise RenderCancelled(f"cancelled during {what}")

    def launch(self, size: tuple[int, int], outs: dict[str, cl.Buffer]) -> cl.Event:
        return self.dev.launch(self.built, self.kern, size, *self.ready.fargs, *self.cam_args,
                               *self.method_args, *outs.values())


def _out_buffers(dev: Device, spec: KernelSpec, n: int) -> dict[str, cl.Buffer]:
    """The kernel's output buffers for n pixels or samples, in IM_OUT_ARGS order."""
    outs = {"rgba": dev.out(16 * n), "z": dev.out(4 * n)}
    if spec.normals:
        outs["n"] = dev.out(16 * n)
    if spec.positions:
        outs["p"] = dev.out(16 * n)
    if spec.distance:
        outs["t"] = dev.out(4 * n)
    if spec.cost:
        outs["cost"] = dev.out(4 * n)
    return outs


def _host_arrays(spec: KernelSpec, shape: tuple[int, ...], make=np.empty) -> dict[str, np.ndarray]:
    """Host arrays for the outputs of ``shape`` pixels or samples, by output name (float4
    outputs get a last axis of 4)."""
    names = ["rgba", "z"] + [
        name
        for name, on in (("n", spec.normals), ("p", spec.positions), ("t", spec.distance),
                         ("cost", spec.cost))
        if on
    ]
    return {
        name: make(shape + ((4,) if name in ("rgba", "n", "p") else ()), dtype=np.float32)
        for name in names
    }


def _pixel_pass(run: _Launcher, w: int, h: int) -> dict[str, np.ndarray]:
    """The first pass: one ray through each pixel centre, in bands of rows; the outputs as
    (H, W[, 4]) host arrays by output name."""
    outs = _out_buffers(run.dev, run.spec, w * h)
    rows = max(1, BAND_PIXELS // w)
    # Launches return at once, so a cancel polled between enqueues would only be seen once
    # every band had been queued. One band is kept in flight: band k+1 is enqueued, then
    # band k is waited for, so the device stays fed and a cancel stops within two bands.
    in_flight = None
    for row0 in range(0, h, rows):
        run.poll("rendering")
        run.cam_args[2] = np.int32(row0)
        ev = run.launch((w, min(rows, h - row0)), outs)
        if in_flight is not None:
            in_flight.wait()
        in_flight = ev
    host = _host_arrays(run.spec, (h, w))
    for name, buf in outs.items():
        run.dev.read(host[name], buf)
    run.dev.finish()
    return host


class _SampleBand:
    """One band of the sample pass: device buffers for SAMPLE_BAND rays (their positions and
    outputs), the host arrays the outputs come back to, and the band's pixels."""

    def __init__(self, dev: Device, spec: KernelSpec) -> None:
        self.xy = dev.out(8 * SAMPLE_BAND)
        self.outs = _out_buffers(dev, spec, SAMPLE_BAND)
        self.host = _host_arrays(spec, (SAMPLE_BAND,))
        self.xy_host = np.empty((0, 2), dtype=np.float32)  # kept alive until it is uploaded
        self.reads: list[cl.Event] = []
        self.pixels = np.empty(0, dtype=np.int64)


def _sample_pass(
    run: _Launcher, host: dict[str, np.ndarray], pixels: np.ndarray, n: int, w: int, *,
    add_cost: bool
) -> int:
    """Traces n x n sub-samples of each of ``pixels`` (flat indices, whole pixels per band)
    and writes their resolved values into ``host`` (H, W[, 4]); returns the rays traced. Two
    bands alternate: band k+1 is launched before band k is read back and resolved on the host
    (the queue is in order, so a band's buffers are free again once its read-back is done),
    and the cancel hook is polled before each launch."""
    nn = n * n
    per_band = SAMPLE_BAND // nn
    flat = {name: arr.reshape((-1,) + arr.shape[2:]) for name, arr in host.items()}
    bands: list[_SampleBand] = []
    pending: _SampleBand | None = None
    for k, first in enumerate(range(0, pixels.size, per_band)):
        run.poll("antialiasing")
        if len(bands) < 2:
            bands.append(_SampleBand(run.dev, run.spec))
        band = bands[k % 2]
        band.pixels = pixels[first : first + per_band]
        band.xy_host = sample_positions(band.pixels, w, n)
        count = band.xy_host.shape[0]
        cl.enqueue_copy(run.dev.queue, band.xy, band.xy_host, is_blocking=False)
        run.cam_args[_SAMPLE_XY], run.cam_args[_N_SAMPLES] = band.xy, np.int32(count)
        # every launch is a whole band (the work-items past count return at once): one global
        # size, so the driver picks one work-group size and PoCL specializes the kernel once,
        # not once per sample count a frame happens to have
        run.launch((SAMPLE_BAND, 1), band.outs)
        band.reads = [
            cl.enqueue_copy(run.dev.queue, band.host[name][:count], buf, is_blocking=False)
            for name, buf in band.outs.items()
        ]
        if pending is not None:
            _resolve_band(pending, flat, nn, add_cost)
        pending = band
    if pending is not None:
        _resolve_band(pending, flat, nn, add_cost)
    return int(pixels.size) * nn


def _resolve_band(band: _SampleBand, flat: dict[str, np.ndarray], nn: int, add_cost: bool) -> None:
    """Waits for a band's read-back and writes its pixels' resolved values into ``flat``."""
    cl.wait_for_events(band.reads)
    count = band.pixels.size * nn
    res = resolve({name: arr[:count] for name, arr in band.host.items()}, nn)
    for name, vals in res.items():
        if name == "cost" and add_cost:
            flat[name][band.pixels] += vals
        else:
            flat[name][band.pixels] = vals


def resolve(samples: dict[str, np.ndarray], nn: int) -> dict[str, np.ndarray]:
    """Each pixel's values from its ``nn`` consecutive samples (kernel output names, arrays of
    P * nn samples): rgba the mean (RGB premultiplied, A the covered fraction); z, n, p and t
    those of the nearest covered sample (least Z; a pixel no sample covers takes its first
    sample's, the miss values); cost the sum."""
    rgba = samples["rgba"].reshape(-1, nn, 4)
    z = samples["z"].reshape(-1, nn)
    hit = rgba[..., 3] > 0.0
    nearest = np.argmin(np.where(hit, z, np.inf), axis=1)
    rows = np.arange(z.shape[0])
    out = {"rgba": rgba.mean(axis=1, dtype=np.float64).astype(np.float32), "z": z[rows, nearest]}
    for name in ("n", "p", "t"):
        if name in samples:
            v = samples[name].reshape((z.shape[0], nn) + samples[name].shape[1:])
            out[name] = v[rows, nearest]
    if "cost" in samples:
        cost = samples["cost"].reshape(-1, nn).sum(axis=1, dtype=np.float64)
        out["cost"] = cost.astype(np.float32)
    return out


def sample_positions(pixels: np.ndarray, width: int, n: int) -> np.ndarray:
    """Pixel-space positions (len(pixels) * n * n, 2) float32 of the sub-samples of ``pixels``
    (flat indices j * width + i), each pixel's n * n consecutive: sample s is the centre of
    stratum (s % n, s // n) of the pixel's n x n grid, x from the left and y from the top, so
    pixel (i, j) samples (i + (s % n + 0.5) / n, j + (s // n + 0.5) / n). Strata centres, not
    jittered ones: against a 16 x 16 supersampled reference they gave a lower coverage error
    on edges (bench/bench_antialias.py), and the same samples every time by construction."""
    i = (pixels % width)[:, None].astype(np.float64)
    j = (pixels // width)[:, None].astype(np.float64)
    s = np.arange(n * n)[None, :]
    x = i + ((s % n) + 0.5) / n
    y = j + ((s // n) + 0.5) / n
    return np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float32)


def edge_pixels(ch: dict[str, np.ndarray], scene: Scene) -> np.ndarray:
    """(H, W) bool: the pixels of a one-ray-per-pixel frame (EXR channels) whose 3x3
    neighbourhood shows an edge. A pixel and one of its 8 neighbours differ in coverage, or
    both are covered and their Z differ by more than AA_DEPTH_SLOPE times the pixels'
    footprint at that depth (2 tan(fov_y / 2) / H per pixel of distance, times Z), or N is
    rendered and their normals turn by more than AA_NORMAL_DEG: both are marked."""
    covered = ch["A"] > 0.0
    h, w = covered.shape
    edge = np.zeros((h, w), dtype=bool)
    rows, cols = np.flatnonzero(covered.any(axis=1)), np.flatnonzero(covered.any(axis=0))
    if rows.size == 0:
        return edge
    # every marked pixel is covered or next to a covered one: the work is done on that window
    win = (slice(max(rows[0] - 1, 0), rows[-1] + 2), slice(max(cols[0] - 1, 0), cols[-1] + 2))
    a, z, out = covered[win], ch["Z"][win], edge[win]
    normals = (
        np.stack([ch[f"N.{c}"][win] for c in "XYZ"], axis=-1) if "N.X" in ch else None
    )
    foot = 2.0 * math.tan(math.radians(scene.camera.fov_y_deg) / 2.0) / h
    cos_max = math.cos(math.radians(AA_NORMAL_DEG))
    wh, ww = a.shape
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        # pairs (p, q = p + (dy, dx)), each pair once; both ends are marked
        ps = (slice(0, wh - dy), slice(max(0, -dx), ww - max(0, dx)))
        qs = (slice(dy, wh), slice(max(0, dx), ww + min(0, dx)))
        ap, aq = a[ps], a[qs]
        both = ap & aq
        # Z > 0 wherever covered (t >= 0 along a ray within 90 degrees of the view axis)
        reach = np.float32(AA_DEPTH_SLOPE * foot * math.hypot(dx, dy))
        e = np.abs(z[ps] - z[qs]) > reach * np.minimum(z[ps], z[qs])
        if normals is not None:
            e |= np.einsum("...k,...k->...", normals[ps], normals[qs]) < cos_max
        e &= both
        e |= ap != aq
        out[ps] |= e
        out[qs] |= e
    return edge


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
