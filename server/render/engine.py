"""The renderer: scene in, frame out, on one OpenCL device.

Stages (each timed in :attr:`Frame.stats`):

1. *field*: the local frame, the bound on where the surface can be (tightened on a coarse
   lattice with the same conservative box test the front uses), the world-aligned lattice
   (lattice.py) and the vertex bins on it (prep.py).
2. *front* (grid method): an octree descends from one box holding the lattice through the
   boxes whose conservative bound on F straddles T, down to bricks of IM_BRICK^3 cells (or, with
   ``grid.front = "vertex"``, the 2005 note's front spreads from the bricks holding vertices).
   Empty space and deep interiors are dropped whole, and recorded as outside or inside.
3. *corners*: F - T at the (IM_BRICK+1)^3 corners of each kept brick; bricks whose corners all
   share a sign leave the brick table for the side they are on; in the no-miss mode, the cells
   whose corners agree but whose bound admits a crossing are marked "maybe".
4. *render*: one work-item per pixel (antialiasing: then per sub-sample of the pixels on
   edges, trace.py), in bands so a render can be cancelled between launches: a brick DDA, a
   cell DDA in occupied bricks, one sign sequence of F - T carried through every brick and
   cell (empty bricks and cells without a crossing by their recorded side), the exact first
   root of the trilinear interpolant (a cubic along the ray) in alive cells, then Newton on
   the true F (regula falsi where Newton does not land); in the no-miss mode, alive and maybe
   cells are traced on F by segment tracing instead.

Stages 1-3 are render/grid.py's :class:`~.grid.Preparation`, stage 4 render/trace.py; both
reach the device through render/device.py. This module orchestrates them and keeps the cache.

Stages 1-3 are kept per scene content (:class:`Prepared`), so a frame that changes only the
camera or the channels skips them. The plain marching baseline (method "march") and segment
tracing (method "segment") share stage 1 and the field code, and march F through the same bins,
with a fixed step or with Lipschitz-safe ones.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyopencl as cl

from . import auto
from . import prep as P
from .device import Device, RenderCancelled, list_devices
from .estimate import FrameStats
from .grid import GridState, Preparation, Prepared, bound_key, prepared_key
from .lattice import grid_resolution
from .program import ProgramCache
from .scene import Camera, Scene
from .spec import KernelSpec
from .trace import blank_channels, trace


@dataclass
class Frame:
    """One rendered frame: (H, W) float32 channels by EXR name, and what it cost."""

    camera: Camera
    channels: dict[str, np.ndarray]
    stats: FrameStats = field(default_factory=dict)  # type: ignore[assignment]

    def to_exr(
        self, compression: str = "zip", *, job: str | None = None, frame: int | None = None
    ) -> bytes:
        """The frame as an OpenEXR file in memory (see exr.encode_exr); a job frame names its
        job and frame number in the header."""
        from .exr import encode_exr

        # Timings vary run to run; leaving them out keeps the file (and its ETag) a function of
        # the scene alone. They are in Frame.stats and the service's response headers.
        header = {
            f"isomarch/{k}": v
            for k, v in self.stats.items()
            if isinstance(v, (int, float, str))
            and not isinstance(v, bool)
            and not k.endswith("_s")
            and k not in ("program_cached", "grid_cached")
        }
        return encode_exr(
            self.channels,
            self.camera,
            compression=compression,
            extra_header=header,
            job=job,
            frame=frame,
        )


#: prepared fields kept per Renderer (least recently used first out), and their device bytes
PREPARED_ENTRIES = 8
PREPARED_BYTES = 512 << 20


class Renderer:
    """Renders scenes on one OpenCL device (device.py). Create once; programs are built once per
    KernelSpec and kept, and so are the last prepared fields (:class:`Prepared`, by content).
    One render at a time per Renderer (a lock serializes callers; render/scheduler.py is the
    service's one path to it)."""

    def __init__(self, device: str | None = None, cache_dir: str | None = None) -> None:
        self.dev = Device(device, cache_dir)
        self._lock = threading.Lock()
        self._prepared: OrderedDict[str, Prepared] = OrderedDict()
        #: stage 1's bounds by field content (host arrays; the camera picks the resolution)
        self._bounds: OrderedDict[str, P.FieldPrep] = OrderedDict()
        #: bounds of the prepared-field cache (entries 0: every frame prepares its own)
        self.prepared_entries = PREPARED_ENTRIES
        self.prepared_bytes = PREPARED_BYTES

    # the device's handles, for kernel tests and benchmarks that launch their own programs
    @property
    def device(self) -> cl.Device:
        return self.dev.device

    @property
    def ctx(self) -> cl.Context:
        return self.dev.ctx

    @property
    def queue(self) -> cl.CommandQueue:
        return self.dev.queue

    @property
    def programs(self) -> ProgramCache:
        return self.dev.programs

    @property
    def device_name(self) -> str:
        return self.dev.name

    def preparation(
        self, scene: Scene, cancel: Callable[[], bool] | None = None
    ) -> Preparation:
        """Stages 1-3 of ``scene`` on this renderer's device (not yet run)."""
        spec = KernelSpec.for_scene(scene)
        return Preparation(self.dev, scene, spec, self.dev.programs.get(spec), cancel)

    def prepare_grid(
        self, scene: Scene, cancel: Callable[[], bool] | None = None
    ) -> tuple[P.FieldPrep, GridState | None]:
        """Stages 1-3 only, with the grid method (tests and benchmarks inspect the front)."""
        with self._lock:
            scene = scene.with_method("grid")
            spec = KernelSpec.for_scene(scene)
            built = self.dev.programs.get(spec)
            stats: FrameStats = {}
            bound, res, _ = self._bound(scene, spec, built, cancel, None, stats)
            ready = Preparation(self.dev, scene, spec, built, cancel).run(stats, bound, res)
            self.dev.forget_events()
            return ready.prep, ready.grid

    def render(
        self,
        scene: Scene,
        cancel: Callable[[], bool] | None = None,
        *,
        field: P.FieldPrep | None = None,
    ) -> Frame:
        """Renders scene. ``cancel`` is polled between kernel launches; when it returns True
        the render stops with :class:`RenderCancelled`. ``field``: the scene's host-prepared
        field (:func:`estimate.estimate` made it), so stage 1 does not redo it."""
        with self._lock:
            return self._render(scene, cancel, field)

    def _render(
        self, scene: Scene, cancel: Callable[[], bool] | None, field: P.FieldPrep | None
    ) -> Frame:
        t_start = time.perf_counter()
        self.dev.forget_events()  # those of a cancelled frame, or of prepare_grid
        auto_s = 0.0
        reason = None
        if scene.render.method == "auto":
            # the host bound auto's model reads is stage 1's first half: it goes on there
            field = P.prepare_field(scene) if field is None else field
            scene, choice = auto.resolve(scene, field)
            reason = choice.reason
            auto_s = time.perf_counter() - t_start
        stats: FrameStats = {"device": self.dev.name, "method": scene.render.method}
        if reason is not None:
            stats["method_reason"] = reason
        spec = KernelSpec.for_scene(scene)
        if spec.method == "grid":
            stats["no_miss"] = spec.no_miss
        n_before = len(self.dev.programs)
        built = self.dev.programs.get(spec)
        stats["program_cached"] = len(self.dev.programs) == n_before
        stats["kernel_spec"] = ",".join(spec.defines())
        stats["build_s"] = time.perf_counter() - t_start - auto_s
        cam = scene.camera
        bound, res, bkey = self._bound(scene, spec, built, cancel, field, stats)
        stats["field_s"] += auto_s
        key = prepared_key(scene, res, bkey)
        ready = self._prepared.get(key)
        stats["grid_cached"] = ready is not None
        if ready is None:
            ready = Preparation(self.dev, scene, spec, built, cancel).run(stats, bound, res)
            self._keep(key, ready)
        else:
            self._prepared.move_to_end(key)
            stats["prep_s"] = 0.0
        stats.update(ready.stats(scene))  # type: ignore[typeddict-item]
        if ready.prep.empty:
            stats["render_s"] = 0.0
            stats["total_s"] = time.perf_counter() - t_start
            return Frame(cam, blank_channels(scene), stats)

        t = time.perf_counter()
        channels, sampling = trace(self.dev, scene, spec, built, ready, cancel)
        stats["render_s"] = time.perf_counter() - t
        if scene.render.samples > 1:  # absent at one sample: such a frame's EXR is as before
            stats["samples"] = scene.render.samples
            stats["pixels_refined"] = sampling.refined
            stats["sample_rays"] = sampling.rays
            stats["refine_s"] = sampling.seconds
        stats["kernel_s"] = self.dev.kernel_times()
        stats["total_s"] = time.perf_counter() - t_start
        stats["width"], stats["height"] = cam.width, cam.height
        return Frame(cam, channels, stats)

    def _bound(
        self,
        scene: Scene,
        spec: KernelSpec,
        built: Any,
        cancel: Callable[[], bool] | None,
        field: P.FieldPrep | None,
        stats: FrameStats,
    ) -> tuple[P.FieldPrep, int, str]:
        """Stage 1's bound on the surface (kept per field content, as many as prepared
        fields), the grid resolution this frame's camera gives on it (lattice.py's
        grid_resolution), recorded in ``stats`` (field_s: the bound's time, 0 when kept), and
        the bound's content key (grid.bound_key)."""
        t = time.perf_counter()
        bkey = bound_key(scene)
        bound = self._bounds.get(bkey)
        if bound is None:
            bound = Preparation(self.dev, scene, spec, built, cancel).field_bound(field)
            if self.prepared_entries > 0:
                self._bounds[bkey] = bound
                while len(self._bounds) > self.prepared_entries:
                    self._bounds.popitem(last=False)
        else:
            self._bounds.move_to_end(bkey)
        stats["field_s"] = time.perf_counter() - t
        res, why, px = grid_resolution(scene.render.grid, scene.camera, bound)
        stats["resolution"], stats["resolution_from"] = res, why
        if px > 0:
            stats["footprint_px"] = round(px, 1)
        return bound, res, bkey

    def _keep(self, key: str, ready: Prepared) -> None:
        """Caches a prepared field, dropping the least recently used past the bounds (the
        newest is kept even when it alone is over the byte bound)."""
        if self.prepared_entries <= 0:
            return
        self._prepared[key] = ready
        while len(self._prepared) > 1 and (
            len(self._prepared) > self.prepared_entries
            or sum(r.nbytes for r in self._prepared.values()) > self.prepared_bytes
        ):
            self._prepared.popitem(last=False)


__all__ = ["Frame", "Renderer", "RenderCancelled", "list_devices", "prepared_key"]
