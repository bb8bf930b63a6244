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
4. *render*: one work-item per pixel, in bands of rows so a render can be cancelled between
   launches: a brick DDA, a cell DDA in occupied bricks, one sign sequence of F - T carried
   through every brick and cell (empty bricks and cells without a crossing by their recorded
   side), the exact first root of the trilinear interpolant (a cubic along the ray) in alive
   cells, then regula falsi on the true F; in the no-miss mode, alive and maybe cells are
   traced on F by segment tracing instead.

Stages 1-3 are kept per scene content (:class:`Prepared`), so a frame that changes only the
camera or the channels skips them. The plain marching baseline (method "march") and segment
tracing (method "segment") share stage 1 and the field code, and march F through the same bins,
with a fixed step or with Lipschitz-safe ones.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as clt

from . import prep as P
from .lattice import LADDER_STEPS, world_lattice
from .noise import PERLIN_SLOPE_BOUND
from .program import (
    BRICK,
    MASK_WORDS,
    SLOT_INSIDE,
    SLOT_OUTSIDE,
    BuiltProgram,
    KernelSpec,
    ProgramCache,
)
from .scene import Camera, Channel, Falloff, Scene

FLT_MAX = float(np.finfo(np.float32).max)
#: cells along the longest axis of the coarse lattice that tightens the surface bound
TIGHTEN_RESOLUTION = 24
#: at most this many tightening passes (each one classify launch of 24^3 boxes)
TIGHTEN_PASSES = 2
#: pixels per render launch; the cancel hook is polled between launches
BAND_PIXELS = 1 << 16


class RenderCancelled(Exception):
    """Raised when the cancel hook of :meth:`Renderer.render` returned True."""


@dataclass
class Frame:
    """One rendered frame: (H, W) float32 channels by EXR name, and what it cost."""

    camera: Camera
    channels: dict[str, np.ndarray]
    stats: dict[str, Any] = field(default_factory=dict)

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


@dataclass
class GridState:
    """The prepared grid of one frame (kept for tests and benchmarks)."""

    lattice: P.Lattice
    bins: P.Bins
    table: np.ndarray  # (nbz, nby, nbx) int32 slot, or SLOT_OUTSIDE / SLOT_INSIDE
    kept: np.ndarray  # (K,3) bricks whose corners were evaluated
    alive: np.ndarray  # (K,) bool
    visited: int  # boxes (octree) or bricks (vertex front) classified
    waves: int  # octree levels or breadth-first waves
    corners_dev: cl.Buffer | None
    masks_dev: cl.Buffer | None  # per kept brick: alive-, inside- (and maybe-) cell bits


@dataclass
class Prepared:
    """Everything a frame's rays need that the camera does not change: the field in its local
    frame, the lattice, the vertex bins (uploaded, with the field's kernel arguments) and, for
    the grid, the prepared grid. Frames that share mesh, field and these render settings share
    one (Renderer's cache), so a camera-only animation prepares once."""

    prep: P.FieldPrep
    lat: P.Lattice | None
    bins: P.Bins | None
    fargs: list
    grid: GridState | None
    nbytes: int  # device memory it holds


#: prepared fields kept per Renderer (least recently used first out), and their device bytes
PREPARED_ENTRIES = 8
PREPARED_BYTES = 512 << 20


def prepared_key(scene: Scene) -> str:
    """Content key of what :class:`Prepared` depends on: the mesh's arrays, the field, and the
    render settings that shape the grid and the bins (never the camera or the channels)."""
    h = hashlib.sha256()
    for arr in scene.mesh.arrays():
        h.update(np.ascontiguousarray(arr).tobytes())
    rs = scene.render
    # the lattice (and so the bins) follows grid.resolution whatever the method
    grid = rs.grid.model_dump(exclude={"substeps"})
    h.update(scene.field.model_dump_json().encode())
    h.update(repr((rs.method == "grid", grid, rs.tail_cutoff)).encode())
    return h.hexdigest()


def list_devices() -> list[dict[str, str | bool]]:
    """Every OpenCL device of every platform, with the one :class:`Renderer` picks by default."""
    out: list[dict[str, str | bool]] = []
    default = _choose_device(None)
    for plat in cl.get_platforms():
        for dev in plat.get_devices():
            out.append(
                {
                    "platform": plat.name,
                    "device": dev.name.strip(),
                    "type": cl.device_type.to_string(dev.type),
                    "version": dev.version,
                    "compute_units": str(dev.max_compute_units),
                    "global_mem_bytes": str(dev.global_mem_size),
                    "selected": dev.int_ptr == default.int_ptr,
                }
            )
    return out


def _choose_device(device: str | None) -> cl.Device:
    """PoCL's CPU device by default; else the first device whose platform or name contains
    ``device`` (case-insensitive), e.g. "nvidia", "pocl", "cuda", "gpu"."""
    plats = cl.get_platforms()
    if not plats:
        raise RuntimeError("no OpenCL platform found (is pocl-binary-distribution installed?)")
    want = (device or "pocl").lower()
    for plat in plats:
        for dev in plat.get_devices():
            names = f"{plat.name} {dev.name} {cl.device_type.to_string(dev.type)}".lower()
            if want in names or (want == "pocl" and "portable computing language" in names):
                return dev
    if device is None:
        return plats[0].get_devices()[0]
    raise ValueError(f"no OpenCL device matches {device!r}")


def _f4(v: np.ndarray | tuple[float, ...], w: float = 0.0) -> np.ndarray:
    return clt.make_float4(float(v[0]), float(v[1]), float(v[2]), float(w))


def _i4(v: tuple[int, ...] | np.ndarray) -> np.ndarray:
    return clt.make_int4(int(v[0]), int(v[1]), int(v[2]), 0)


class Renderer:
    """Renders scenes on one OpenCL device. Create once; programs are built once per KernelSpec
    and kept. One render at a time per Renderer (a lock serializes callers)."""

    def __init__(self, device: str | None = None, cache_dir: str | None = None) -> None:
        self.device = _choose_device(device)
        self.ctx = cl.Context([self.device])
        # profiling events time each kernel of a frame (stats["kernel_s"]); PoCL's cost is a
        # pair of timestamps per launch
        self.queue = cl.CommandQueue(
            self.ctx, properties=cl.command_queue_properties.PROFILING_ENABLE
        )
        self._events: list[tuple[str, cl.Event]] = []
        self.programs = ProgramCache(self.ctx, cache_dir)
        self._lock = threading.Lock()
        self.device_name = f"{self.device.platform.name}: {self.device.name.strip()}"
        self._prepared: OrderedDict[str, Prepared] = OrderedDict()
        #: bounds of the prepared-field cache (entries 0: every frame prepares its own)
        self.prepared_entries = PREPARED_ENTRIES
        self.prepared_bytes = PREPARED_BYTES

    # ---------------------------------------------------------------- buffers and arguments
    def _buf(self, arr: np.ndarray) -> cl.Buffer:
        arr = np.ascontiguousarray(arr)
        if arr.nbytes == 0:
            arr = np.zeros(1, dtype=arr.dtype)
        return cl.Buffer(self.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=arr)

    def _out(self, nbytes: int) -> cl.Buffer:
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))

    def _field_args(self, scene: Scene, spec: KernelSpec, prep: P.FieldPrep, bins: P.Bins) -> list:
        args: list = [
            self._buf(bins.start),
            self._buf(bins.vtx),
            self._buf(bins.vsq),
            np.float32(1.0 / bins.bin_size),
            _i4(bins.dims),
            np.float32(scene.field.threshold),
            np.float32(scene.field.sharpness),
        ]
        if spec.noise:
            nz = scene.field.noise
            assert nz is not None
            offs = np.zeros((nz.octaves, 4), dtype=np.float32)
            for o in range(nz.octaves):
                scale = nz.frequency * nz.lacunarity**o
                # lattice coordinates of the local origin, reduced by perlin's period in float64
                offs[o, :3] = np.mod(scale * prep.origin + np.asarray(nz.offset), 256.0)
                offs[o, 3] = scale
            # the reference's slope bound of the noise factor along an axis (PERLIN_SLOPE_BOUND
            # per octave); along a direction d it is that times |d|_1
            slope = nz.amplitude * PERLIN_SLOPE_BOUND * sum(
                nz.gain**o * nz.frequency * nz.lacunarity**o for o in range(nz.octaves)
            )
            args += [
                self._buf(offs),
                np.float32(nz.amplitude),
                np.float32(nz.gain),
                np.int32(nz.octaves),
                clt.make_float2(max(abs(v) for v in prep.noise_range), slope),
            ]
        return args

    def _launch(self, built: BuiltProgram, name: str, size: tuple[int, ...], *args) -> cl.Event:
        """Enqueues kernel ``name`` over ``size`` work-items; its event is kept for the frame's
        per-kernel times."""
        ev = built.kernels[name](self.queue, size, None, *args)
        self._events.append((name, ev))
        return ev

    def _kernel_times(self) -> dict[str, float]:
        """Seconds each kernel ran since the last call (from the profiling events), and the
        number of launches, by kernel name; the events are then dropped."""
        out: dict[str, float] = {}
        for name, ev in self._events:
            try:
                s = (ev.profile.end - ev.profile.start) * 1e-9
            except cl.Error:  # a device that does not profile: no time rather than a failure
                continue
            out[name] = out.get(name, 0.0) + s
        self._events.clear()
        return out

    # ---------------------------------------------------------------- stage 1: field bounds
    def _classify(
        self,
        built: BuiltProgram,
        fargs: list,
        bricks: np.ndarray,
        brick_size: float,
        bin_bricks: int,
        noise_range: tuple[float, float],
    ) -> np.ndarray:
        n = bricks.shape[0]
        b4 = np.zeros((n, 4), dtype=np.int32)
        b4[:, :3] = bricks
        out = np.empty(n, dtype=np.uint8)
        out_dev = self._out(n)
        self._launch(
            built,
            "im_classify_bricks",
            (n,),
            *fargs,
            self._buf(b4),
            np.int32(n),
            np.float32(brick_size),
            np.int32(bin_bricks),
            np.float32(noise_range[0]),
            np.float32(noise_range[1]),
            out_dev,
        )
        cl.enqueue_copy(self.queue, out, out_dev)
        return out

    def _tighten(
        self, scene: Scene, spec: KernelSpec, built: BuiltProgram, prep: P.FieldPrep
    ) -> P.FieldPrep:
        """Shrinks the bound to the coarse boxes whose conservative bound on F reaches T."""
        lat = P.make_lattice(prep.box_hi, TIGHTEN_RESOLUTION, 1)
        bins = P.build_bins(prep, lat)
        fargs = self._field_args(scene, spec, prep, bins)
        nb = lat.bricks
        zz, yy, xx = np.meshgrid(*(np.arange(n) for n in nb[::-1]), indexing="ij")
        boxes = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
        cls = self._classify(built, fargs, boxes, lat.brick_size, bins.bin_bricks, prep.noise_range)
        hot = boxes[cls >= 1]
        if hot.shape[0] == 0:
            return replace(prep, empty=True)
        lo = hot.min(axis=0) * lat.brick_size
        hi = np.minimum((hot.max(axis=0) + 1) * lat.brick_size, prep.box_hi)
        return replace(
            prep,
            origin=prep.origin + lo,
            pos=prep.pos - lo,
            seeds=prep.seeds - lo,
            box_hi=hi - lo,
        )

    def field_prep(self, scene: Scene, spec: KernelSpec, built: BuiltProgram) -> P.FieldPrep:
        """Stage 1: the local frame and the bound on the surface, tightened on the device.

        The analytic box bounds the supports, not the surface: an infinite falloff's cut
        support, or a threshold near the field's maximum whose surface is a small lens in a
        large support, leave most of it empty, and the grid's cells (sized from the box) would
        be too coarse for the surface. A second pass runs when the first shrank the box a lot,
        since its coarse boxes were then large against what is left."""
        prep = P.prepare_field(scene)
        for _ in range(TIGHTEN_PASSES):
            if prep.empty:
                break
            before = float(np.max(prep.box_hi))
            prep = self._tighten(scene, spec, built, prep)
            if prep.empty or float(np.max(prep.box_hi)) > 0.5 * before:
                break
        return prep

    def _grid_inputs(
        self, scene: Scene, spec: KernelSpec, prep: P.FieldPrep
    ) -> tuple[P.FieldPrep, P.Lattice, P.Bins, list]:
        """The world-aligned lattice (lattice.py), prep moved to its origin, the vertex bins on
        it, and the field's kernel arguments (uploaded)."""
        prep, lat = world_lattice(prep, scene.render.grid.resolution, BRICK)
        bins = P.build_bins(prep, lat)
        return prep, lat, bins, self._field_args(scene, spec, prep, bins)

    # ---------------------------------------------------------------- stages 2-3: the grid
    def _front(
        self,
        scene: Scene,
        spec: KernelSpec,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        bins: P.Bins,
        cancel: Callable[[], bool] | None,
    ) -> GridState:
        if scene.render.grid.front == "vertex":
            return self._front_vertex(built, fargs, prep, lat, bins, cancel)
        return self._front_octree(scene, spec, built, fargs, prep, lat, bins, cancel)

    def _front_octree(
        self,
        scene: Scene,
        spec: KernelSpec,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        bins: P.Bins,
        cancel: Callable[[], bool] | None,
    ) -> GridState:
        """The front run coarse to fine: from one box holding the whole grid, each box that
        the surface may cross is split into 8 and its children tested, down to bricks. Boxes
        with F < T everywhere (empty space) and F > T everywhere (deep inside) are dropped
        whole. Complete: a box holding any point of the surface always passes the test."""
        nb = np.asarray(lat.bricks, dtype=np.int64)
        top = max(int(math.ceil(math.log2(max(int(nb.max()), 1)))), 0)
        frontier = np.zeros((1, 3), dtype=np.int64)
        visited = 0
        levels = 0
        kept = np.zeros((0, 3), dtype=np.int64)
        inside: list[tuple[np.ndarray, int]] = []  # (boxes, bricks per box edge) with F > T
        for level in range(top, -1, -1):
            if cancel is not None and cancel():
                raise RenderCancelled("cancelled during grid preparation")
            span = 1 << level  # bricks per box edge
            if span >= bins.bin_bricks and span > 1:
                lvl_bins = P.build_bins(prep, lat, k=span)
                lvl_args = self._field_args(scene, spec, prep, lvl_bins)
                per_bin = 1
            else:
                lvl_args, per_bin = fargs, bins.bin_bricks // span
            cls = self._classify(
                built, lvl_args, frontier, lat.brick_size * span, per_bin, prep.noise_range
            )
            visited += frontier.shape[0]
            levels += 1
            crossing = frontier[cls == 2]
            inside.append((frontier[cls == 1], span))
            if level == 0:
                kept, deep = self._split_bricks(built, fargs, prep, lat, bins, crossing)
                inside.append((deep, 1))
                visited += 8 * crossing.shape[0]
                levels += 1
                break
            child = (crossing[:, None, :] * 2 + P.CHILDREN[None]).reshape(-1, 3)
            frontier = child[np.all(child * (span // 2) < nb, axis=1)]
            if frontier.shape[0] == 0:
                break
        return self._corners(built, fargs, prep, lat, bins, kept, inside, visited, levels)

    def _split_bricks(
        self,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        bins: P.Bins,
        bricks: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The bricks of which at least one half-size octant may hold surface, and those whose 8
        octants are all inside. A sum of per-vertex bounds over a whole brick is loose (each
        term at its own nearest point): testing the 8 octants costs 8 bound sums per brick and
        spares the (IM_BRICK+1)^3 field evaluations of bricks that only the coarse test kept
        (half of them for a dense inverse_square cloud)."""
        if bricks.shape[0] == 0:
            return bricks, bricks
        oct_ = (bricks[:, None, :] * 2 + P.CHILDREN[None]).reshape(-1, 3)
        cls = self._classify(
            built, fargs, oct_, lat.brick_size / 2, bins.bin_bricks * 2, prep.noise_range
        ).reshape(-1, 8)
        return bricks[(cls == 2).any(axis=1)], bricks[(cls == 1).all(axis=1)]

    def _front_vertex(
        self,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        bins: P.Bins,
        cancel: Callable[[], bool] | None,
    ) -> GridState:
        """The 2005 note's front: breadth-first from the bricks holding vertices, through
        bricks whose bound on F reaches T."""
        nb = np.asarray(lat.bricks, dtype=np.int64)
        visited = np.zeros(int(np.prod(nb)), dtype=bool)

        def lin(b: np.ndarray) -> np.ndarray:
            return (b[:, 2] * nb[1] + b[:, 1]) * nb[0] + b[:, 0]

        frontier = P.seed_bricks(prep, lat)
        kept: list[np.ndarray] = []
        inside: list[tuple[np.ndarray, int]] = []
        waves = 0
        n_visited = 0
        while frontier.shape[0]:
            if cancel is not None and cancel():
                raise RenderCancelled("cancelled during grid preparation")
            visited[lin(frontier)] = True
            n_visited += frontier.shape[0]
            waves += 1
            cls = self._classify(
                built, fargs, frontier, lat.brick_size, bins.bin_bricks, prep.noise_range
            )
            kept.append(frontier[cls == 2])
            inside.append((frontier[cls == 1], 1))
            opened = frontier[cls >= 1]
            nxt = (opened[:, None, :] + P.NEIGHBOURS[None, :, :]).reshape(-1, 3)
            nxt = nxt[np.all((nxt >= 0) & (nxt < nb), axis=1)]
            ids = np.unique(lin(nxt))
            ids = ids[~visited[ids]]
            frontier = np.stack(
                [ids % nb[0], (ids // nb[0]) % nb[1], ids // (nb[0] * nb[1])], axis=1
            )
        kept_arr = np.concatenate(kept) if kept else np.zeros((0, 3), dtype=np.int64)
        return self._corners(built, fargs, prep, lat, bins, kept_arr, inside, n_visited, waves)

    def _corners(
        self,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        bins: P.Bins,
        kept: np.ndarray,
        inside: list[tuple[np.ndarray, int]],
        n_visited: int,
        waves: int,
    ) -> GridState:
        """Corner values of the kept bricks, and the brick table the render walks: a slot for
        each brick with an alive cell (or, in the no-miss mode, a maybe cell), else the side of
        T the whole brick is on (the front's interior boxes and kept bricks whose corners are
        all > 0 are SLOT_INSIDE)."""
        nb = lat.bricks
        nbv = np.asarray(nb, dtype=np.int64)
        table = np.full(nb[2] * nb[1] * nb[0], SLOT_OUTSIDE, dtype=np.int32)
        for boxes, span in inside:
            if boxes.shape[0] == 0:
                continue
            offs = np.stack(
                np.meshgrid(*(np.arange(span),) * 3, indexing="ij"), axis=-1
            ).reshape(-1, 3)
            b = (boxes[:, None, :] * span + offs[None]).reshape(-1, 3)
            b = b[np.all(b < nbv, axis=1)]
            table[(b[:, 2] * nb[1] + b[:, 1]) * nb[0] + b[:, 0]] = SLOT_INSIDE
        k = kept.shape[0]
        corners_dev = masks_dev = None
        alive = np.zeros(k, dtype=bool)
        if k:
            ncorn = (BRICK + 1) ** 3
            b4 = np.zeros((k, 4), dtype=np.int32)
            b4[:, :3] = kept
            corners_dev = self._out(4 * k * ncorn)
            self._launch(
                built,
                "im_eval_corners",
                (k * ncorn,),
                *fargs,
                self._buf(b4),
                np.int32(k),
                np.float32(lat.cell),
                corners_dev,
            )
            alive_dev = self._out(k)
            sets = 3 if built.spec.no_miss else 2
            masks_dev = self._out(4 * k * sets * MASK_WORDS)
            self._launch(
                built, "im_alive_bricks", (k,), corners_dev, np.int32(k), alive_dev, masks_dev
            )
            alive8 = np.empty(k, dtype=np.uint8)
            cl.enqueue_copy(self.queue, alive8, alive_dev)
            alive = alive8 == 1
            stored = alive
            if built.spec.no_miss:
                self._launch(
                    built,
                    "im_maybe_cells",
                    (k * BRICK**3,),
                    *fargs,
                    self._buf(b4),
                    np.int32(k),
                    np.float32(lat.cell),
                    np.int32(bins.bin_bricks),
                    np.float32(prep.noise_range[0]),
                    np.float32(prep.noise_range[1]),
                    masks_dev,
                )
                masks = np.empty((k, sets, MASK_WORDS), dtype=np.uint32)
                cl.enqueue_copy(self.queue, masks, masks_dev)
                stored = alive | masks[:, 2, :].any(axis=1)
            ids = (kept[:, 2] * nb[1] + kept[:, 1]) * nb[0] + kept[:, 0]
            table[ids[alive8 == 2]] = SLOT_INSIDE
            table[ids[stored]] = np.nonzero(stored)[0].astype(np.int32)
        return GridState(
            lattice=lat,
            bins=bins,
            table=table.reshape(nb[2], nb[1], nb[0]),
            kept=kept,
            alive=alive,
            visited=n_visited,
            waves=waves,
            corners_dev=corners_dev,
            masks_dev=masks_dev,
        )

    # ---------------------------------------------------------------- public API
    def prepare_grid(
        self, scene: Scene, cancel: Callable[[], bool] | None = None
    ) -> tuple[P.FieldPrep, GridState | None]:
        """Stages 1-3 only (tests and benchmarks inspect the front with it)."""
        with self._lock:
            scene = scene.model_copy(
                update={"render": scene.render.model_copy(update={"method": "grid"})}
            )
            spec = KernelSpec.for_scene(scene)
            built = self.programs.get(spec)
            prep = self.field_prep(scene, spec, built)
            if prep.empty:
                return prep, None
            prep, lat, bins, fargs = self._grid_inputs(scene, spec, prep)
            grid = self._front(scene, spec, built, fargs, prep, lat, bins, cancel)
            self.queue.finish()
            self._events.clear()
            return prep, grid

    def estimate(self, scene: Scene) -> dict[str, Any]:
        """What rendering would cost, without running a kernel: kernel spec, grid shape, dense
        cell count and an upper bound on device memory."""
        spec = KernelSpec.for_scene(scene)
        prep = P.prepare_field(scene)
        out: dict[str, Any] = {
            "kernel_spec": spec.as_dict(),
            "empty": prep.empty,
            "vertices": int(prep.pos.shape[0]),
        }
        if prep.empty:
            out.update(
                grid_shape=[0, 0, 0], cells_dense=0, corners_dense=0, memory_bytes_estimate=0
            )
            return out
        prep, lat = world_lattice(prep, scene.render.grid.resolution, BRICK)
        cells = lat.cells
        nbricks = int(np.prod(lat.bricks))
        mem = memory_bound(scene, spec, int(prep.pos.shape[0]))
        out.update(
            grid_shape=list(cells),
            cells_dense=int(np.prod(cells)),
            corners_dense=lat.dense_corners(),
            cell_size=lat.cell,
            bricks_dense=nbricks,
            memory_bytes_estimate=int(mem),
        )
        return out

    def render(self, scene: Scene, cancel: Callable[[], bool] | None = None) -> Frame:
        """Renders scene. ``cancel`` is polled between kernel launches; when it returns True
        the render stops with :class:`RenderCancelled`."""
        with self._lock:
            return self._render(scene, cancel)

    def _render(self, scene: Scene, cancel: Callable[[], bool] | None) -> Frame:
        t_start = time.perf_counter()
        self._events.clear()  # those of a cancelled frame, or of prepare_grid
        stats: dict[str, Any] = {"device": self.device_name, "method": scene.render.method}
        spec = KernelSpec.for_scene(scene)
        n_before = len(self.programs)
        built = self.programs.get(spec)
        stats["program_cached"] = len(self.programs) == n_before
        stats["kernel_spec"] = ",".join(spec.defines())
        t = time.perf_counter()
        stats["build_s"] = t - t_start
        cam = scene.camera
        w, h = cam.width, cam.height
        key = prepared_key(scene)
        ready = self._prepared.get(key)
        stats["grid_cached"] = ready is not None
        if ready is None:
            ready = self._prepare(scene, spec, built, cancel, stats)
            self._keep(key, ready)
        else:
            self._prepared.move_to_end(key)
            stats.update(ready_stats(ready, scene), field_s=0.0, prep_s=0.0)
        prep, lat, fargs, grid = ready.prep, ready.lat, ready.fargs, ready.grid
        if prep.empty:
            stats.update(render_s=0.0, total_s=time.perf_counter() - t_start)
            return Frame(cam, _blank_channels(scene), stats)
        assert lat is not None

        t = time.perf_counter()
        channels = self._trace(scene, spec, built, fargs, prep, lat, grid, cancel)
        stats["render_s"] = time.perf_counter() - t
        stats["kernel_s"] = self._kernel_times()
        stats["total_s"] = time.perf_counter() - t_start
        stats["width"], stats["height"] = w, h
        return Frame(cam, channels, stats)

    def _prepare(
        self,
        scene: Scene,
        spec: KernelSpec,
        built: BuiltProgram,
        cancel: Callable[[], bool] | None,
        stats: dict[str, Any],
    ) -> Prepared:
        """Stages 1-3 of one frame, timed into stats (field_s, prep_s)."""
        t = time.perf_counter()
        prep = self.field_prep(scene, spec, built)
        if prep.empty:
            stats.update(field_s=time.perf_counter() - t, prep_s=0.0)
            ready = Prepared(prep, None, None, [], None, 0)
            stats.update(ready_stats(ready, scene))
            return ready
        prep, lat, bins, fargs = self._grid_inputs(scene, spec, prep)
        self.queue.finish()
        stats["field_s"] = time.perf_counter() - t
        t = time.perf_counter()
        grid = None
        if spec.method == "grid":
            grid = self._front(scene, spec, built, fargs, prep, lat, bins, cancel)
            self.queue.finish()
        stats["prep_s"] = time.perf_counter() - t
        nbytes = bins.start.nbytes + bins.vtx.nbytes + bins.vsq.nbytes
        if grid is not None:
            k = int(grid.kept.shape[0])
            nbytes += k * ((BRICK + 1) ** 3 * 4 + 3 * MASK_WORDS * 4) + grid.table.nbytes
        ready = Prepared(prep, lat, bins, fargs, grid, nbytes)
        stats.update(ready_stats(ready, scene))
        return ready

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

    # ---------------------------------------------------------------- stage 4: per pixel
    def _trace(
        self,
        scene: Scene,
        spec: KernelSpec,
        built: BuiltProgram,
        fargs: list,
        prep: P.FieldPrep,
        lat: P.Lattice,
        grid: GridState | None,
        cancel: Callable[[], bool] | None,
    ) -> dict[str, np.ndarray]:
        cam = scene.camera
        w, h = cam.width, cam.height
        npix = w * h
        f, r, u = cam.basis()
        tan_half = math.tan(math.radians(cam.fov_y_deg) / 2.0)
        light = -0.6 * f + 0.6 * u - 0.45 * r
        light /= np.linalg.norm(light)
        cam_args = [
            np.int32(w),
            np.int32(h),
            None,  # row0 per band
            _f4(np.asarray(cam.position, dtype=np.float64) - prep.origin),
            _f4(f),
            _f4(r),
            _f4(u),
            clt.make_float2(tan_half * w / h, tan_half),
            np.float32(cam.near),
            np.float32(cam.far if cam.far is not None else FLT_MAX),
            _f4(light),
        ]
        rs = scene.render
        outs = {"rgba": self._out(16 * npix), "z": self._out(4 * npix)}
        if spec.normals:
            outs["n"] = self._out(16 * npix)
        if spec.positions:
            outs["p"] = self._out(16 * npix)
        if spec.distance:
            outs["t"] = self._out(4 * npix)
        if spec.cost:
            outs["cost"] = self._out(4 * npix)
        if spec.method == "grid":
            assert grid is not None
            kern = "im_render_grid"
            corners = grid.corners_dev if grid.corners_dev is not None else self._out(4)
            masks = grid.masks_dev if grid.masks_dev is not None else self._out(4)
            method_args = [
                np.float32(lat.cell),
                _i4(lat.bricks),
                self._buf(grid.table.ravel()),
                corners,
                masks,
                np.int32(rs.bisect_iters),
                np.int32(rs.refine_iters),
                np.float32(rs.z_background),
            ]
        elif spec.method == "segment":
            kern = "im_render_segment"
            h_min = float(np.max(prep.box_hi)) / rs.segment.resolution
            method_args = [
                _f4(lat.extent),
                np.float32(h_min),
                # a ray that grazes the whole box samples every h_min: resolution steps
                np.int32(2 * rs.segment.resolution + 4096),
                np.int32(max(rs.bisect_iters, 1) + rs.refine_iters),
                np.float32(rs.z_background),
            ]
        else:
            kern = "im_render_march"
            step = float(np.max(prep.box_hi)) / rs.march.steps
            method_args = [
                _f4(lat.extent),
                np.float32(step),
                np.int32(rs.bisect_iters),
                np.float32(rs.z_background),
            ]
        rows = max(1, BAND_PIXELS // w)
        # Launches return at once, so a cancel polled between enqueues would only be seen once
        # every band had been queued. One band is kept in flight: band k+1 is enqueued, then
        # band k is waited for, so the device stays fed and a cancel stops within two bands.
        in_flight: cl.Event | None = None
        for row0 in range(0, h, rows):
            if cancel is not None and cancel():
                self.queue.finish()  # the band in flight still uses the buffers
                raise RenderCancelled("cancelled during rendering")
            nrows = min(rows, h - row0)
            cam_args[2] = np.int32(row0)
            ev = self._launch(built, kern, (w, nrows), *fargs, *cam_args, *method_args,
                              *outs.values())
            if in_flight is not None:
                in_flight.wait()
            in_flight = ev
        host = {}
        for name, buf in outs.items():
            comps = 4 if name in ("rgba", "n", "p") else 1
            arr = np.empty((h, w, comps) if comps > 1 else (h, w), dtype=np.float32)
            cl.enqueue_copy(self.queue, arr, buf)
            host[name] = arr
        self.queue.finish()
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
                world = host["p"][..., k].astype(np.float64) + prep.origin[k]
                ch[f"P.{axis}"] = np.where(hitmask, world, 0.0).astype(np.float32)
        if "t" in host:
            ch["T"] = host["t"]
        if "cost" in host:
            ch["cost"] = host["cost"]
        return ch


def memory_bound(scene: Scene, spec: KernelSpec, vertices: int) -> int:
    """An upper bound on the device memory one frame of ``scene`` holds at once, known before
    any kernel runs. The lattice is sized on the box the device tightens, which may be more
    cubic than the analytic one, so bricks are bounded per axis by what ``resolution`` cells on
    the ladder (at most 2^(1/4) more) and the snapped origin (one more brick) can give; vertex
    bin entries by both vertices x bins and the bins' entry budget (build_bins never exceeds
    it, or uses one bin); every brick may be kept."""
    res = scene.render.grid.resolution
    per_axis = math.ceil((math.floor(res * 2.0 ** (1.0 / LADDER_STEPS)) + 1) / BRICK) + 1
    bricks = per_axis**3
    entries = min(vertices * bricks, max(P.MAX_BIN_ENTRIES, vertices))
    # brick table, bin offsets, and twice the bins: the front's coarser levels have their own
    mem = bricks * 4 + (bricks + 1) * 4 + 2 * entries * 24
    if spec.method == "grid":
        mem += bricks * ((BRICK + 1) ** 3 * 4 + 3 * MASK_WORDS * 4 + 1 + 16)
    w, h = scene.camera.width, scene.camera.height
    mem += w * h * 4 * (4 + 1 + 4 * (spec.normals + spec.positions) + spec.distance + spec.cost)
    return int(mem)


def ready_stats(ready: Prepared, scene: Scene) -> dict[str, Any]:
    """The statistics of a prepared field, the same whether it was just made or cached (they
    go into the EXR header, which must be a function of the scene alone)."""
    if ready.prep.empty or ready.lat is None or ready.bins is None:
        return {"corners_evaluated": 0, "corners_dense": 0}
    lat, bins, grid = ready.lat, ready.bins, ready.grid
    out: dict[str, Any] = {
        "bin_entries": bins.entries,
        "bin_bricks": bins.bin_bricks,
        "vertices": int(ready.prep.pos.shape[0]),
    }
    if grid is None:
        out.update(corners_evaluated=0, corners_dense=0)
        return out
    out.update(
        grid_shape="x".join(str(c) for c in lat.cells),
        cell_size=lat.cell,
        bricks_dense=int(np.prod(lat.bricks)),
        front_boxes_tested=grid.visited,
        bricks_kept=int(grid.kept.shape[0]),
        bricks_alive=int(grid.alive.sum()),
        front_levels=grid.waves,
        front=scene.render.grid.front,
        corners_evaluated=int(grid.kept.shape[0]) * (BRICK + 1) ** 3,
        corners_dense=lat.dense_corners(),
        grid_bytes=int(grid.kept.shape[0]) * (BRICK + 1) ** 3 * 4 + grid.table.nbytes,
    )
    return out


def _blank_channels(scene: Scene) -> dict[str, np.ndarray]:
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


__all__ = ["Frame", "Renderer", "RenderCancelled", "list_devices", "Falloff"]
