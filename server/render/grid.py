"""Preparing a frame's field and grid on the device: stages 1-3 of engine.py's list.

One :class:`Preparation` per frame holds what every stage needs (device, scene, kernel spec,
built program, cancel hook) and, once stage 1 has run, the field in its local frame, the
lattice, the vertex bins and the field's kernel arguments. Its result, :class:`Prepared`, holds
everything the rays need that the camera does not change, and is what the renderer caches under
:func:`prepared_key`.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as clt

from . import prep as P
from .device import Device, RenderCancelled, i4
from .lattice import world_lattice
from .noise import PERLIN_CURV_AA, PERLIN_CURV_AB, PERLIN_SLOPE_BOUND
from .program import BuiltProgram
from .scene import Scene
from .spec import BRICK, COARSE, MASK_WORDS, SLOT_INSIDE, SLOT_OUTSIDE, KernelSpec, mask_stride

#: cells along the longest axis of the coarse lattice that tightens the surface bound
TIGHTEN_RESOLUTION = 24
#: The octree front starts at the finest level with at most this many boxes.
OCTREE_START_BOXES = 4096
#: at most this many tightening passes (each one classify launch of 24^3 boxes)
TIGHTEN_PASSES = 2


@dataclass
class GridState:
    """The prepared grid of one frame (kept for tests and benchmarks)."""

    lattice: P.Lattice
    bins: P.Bins
    table: np.ndarray  # (nbz, nby, nbx) int32 slot, or SLOT_OUTSIDE / SLOT_INSIDE
    coarse: np.ndarray  # (noz, noy, nox) uint8 coarse_occupancy(table)
    kept: np.ndarray  # (K,3) bricks whose corners were evaluated
    alive: np.ndarray  # (K,) bool
    visited: int  # boxes (octree) or bricks (vertex front) classified
    waves: int  # octree levels or breadth-first waves
    corners_dev: cl.Buffer | None
    #: per kept brick, spec.mask_stride words: alive- and inside-cell bits, and in the no-miss
    #: mode maybe-cell bits and the 2x2x2 blocks' interpolation error bounds (float32 bits)
    masks_dev: cl.Buffer | None


def coarse_occupancy(table: np.ndarray) -> np.ndarray:
    """The occupancy level above the bricks: per cell of COARSE^3 bricks (the last ones cut by
    the grid's edge), 0 when all its bricks are SLOT_OUTSIDE, 1 when all are SLOT_INSIDE, 2
    otherwise (a stored brick, or both sides: a crossing on a brick face). The render crosses a
    0 or 1 cell in one step."""
    nb = np.asarray(table.shape)
    no = -(-nb // COARSE)
    out_pad = np.full(no * COARSE, SLOT_OUTSIDE, dtype=np.int32)
    in_pad = np.full(no * COARSE, SLOT_INSIDE, dtype=np.int32)
    out_pad[: nb[0], : nb[1], : nb[2]] = table
    in_pad[: nb[0], : nb[1], : nb[2]] = table
    blocks = (no[0], COARSE, no[1], COARSE, no[2], COARSE)
    all_out = (out_pad.reshape(blocks) == SLOT_OUTSIDE).all(axis=(1, 3, 5))
    all_in = (in_pad.reshape(blocks) == SLOT_INSIDE).all(axis=(1, 3, 5))
    return np.where(all_out, 0, np.where(all_in, 1, 2)).astype(np.uint8)


@dataclass
class Prepared:
    """Everything a frame's rays need that the camera does not change: the field in its local
    frame, the lattice, the vertex bins (uploaded, with the field's kernel arguments) and, for
    the grid, the prepared grid. Frames that share mesh, field and these render settings share
    one (the renderer's cache), so a camera-only animation prepares once."""

    prep: P.FieldPrep
    lat: P.Lattice | None
    bins: P.Bins | None
    fargs: list
    grid: GridState | None
    nbytes: int  # device memory it holds

    def stats(self, scene: Scene) -> dict[str, Any]:
        """Its statistics, the same whether it was just made or cached (they go into the EXR
        header, which must be a function of the scene alone)."""
        if self.prep.empty or self.lat is None or self.bins is None:
            return {"corners_evaluated": 0, "corners_dense": 0}
        lat, bins, grid = self.lat, self.bins, self.grid
        out: dict[str, Any] = {
            "bin_entries": bins.entries,
            "bin_bricks": bins.bin_bricks,
            "vertices": int(self.prep.pos.shape[0]),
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


def bound_key(scene: Scene) -> str:
    """Content key of stage 1's bound (:meth:`Preparation.field_bound`): the mesh's arrays, the
    field and the tail cutoff; neither the camera nor any grid setting."""
    h = hashlib.sha256()
    for arr in scene.mesh.arrays():
        h.update(np.ascontiguousarray(arr).tobytes())
    h.update(scene.field.model_dump_json().encode())
    h.update(repr(scene.render.tail_cutoff).encode())
    return h.hexdigest()


def prepared_key(scene: Scene, resolution: int, bkey: str | None = None) -> str:
    """Content key of what :class:`Prepared` depends on: the bound's content (:func:`bound_key`,
    or ``bkey`` where the caller has it: it hashes every vertex) and the render settings that
    shape the grid and the bins, with the resolution the frame resolved
    (lattice.grid_resolution: 'auto' follows the camera, so two cameras of one rung share the
    grid), never the camera itself or the channels."""
    rs = scene.render
    # the lattice (and so the bins) follows the resolution whatever the method
    grid = rs.grid.model_dump(exclude={"substeps", "resolution", "cell_pixels"})
    tail = repr((rs.method == "grid", grid, resolution)).encode()
    bkey = bound_key(scene) if bkey is None else bkey
    return hashlib.sha256(bkey.encode() + tail).hexdigest()


def field_args(
    dev: Device, scene: Scene, spec: KernelSpec, prep: P.FieldPrep, bins: P.Bins
) -> list:
    """The field's kernel arguments (im_field.cl's IM_FIELD_ARGS), the bins uploaded."""
    args: list = [
        dev.buf(bins.start),
        dev.buf(bins.chunks),
        np.float32(1.0 / bins.bin_size),
        i4(bins.dims),
        np.float32(scene.field.threshold),
        np.float32(scene.field.sharpness),
    ]
    if spec.noise:
        nz = scene.field.noise
        assert nz is not None
        offs = np.zeros((2 * nz.octaves, 4), dtype=np.float32)
        for o in range(nz.octaves):
            scale = nz.frequency * nz.lacunarity**o
            # lattice coordinates of the local origin in float64, as their fraction (the
            # kernel adds f l^o p to it: a small number, rounded finely) and their cell
            # reduced by perlin's period (im_noise.cl)
            c = scale * prep.origin + np.asarray(nz.offset, dtype=np.float64)
            cell = np.floor(c)
            offs[2 * o, :3] = c - cell
            offs[2 * o, 3] = scale
            offs[2 * o + 1, :3] = np.mod(cell, 256.0)
        # the reference's slope bound of the noise factor along an axis (PERLIN_SLOPE_BOUND
        # per octave); along a direction d it is that times |d|_1. Its second derivative along
        # d is at most curv * (PERLIN_CURV_AA + PERLIN_CURV_AB (|d|_1^2 - 1)).
        slope = nz.amplitude * PERLIN_SLOPE_BOUND * sum(
            nz.gain**o * nz.frequency * nz.lacunarity**o for o in range(nz.octaves)
        )
        curv = nz.amplitude * sum(
            nz.gain**o * (nz.frequency * nz.lacunarity**o) ** 2 for o in range(nz.octaves)
        )
        args += [
            dev.buf(offs),
            np.float32(nz.amplitude),
            np.float32(nz.gain),
            np.int32(nz.octaves),
            clt.make_float4(
                max(abs(v) for v in prep.noise_range),
                slope,
                curv * PERLIN_CURV_AA,
                curv * PERLIN_CURV_AB,
            ),
        ]
    return args


class Preparation:
    """Stages 1-3 of one frame on one device; see the module docstring."""

    def __init__(
        self,
        dev: Device,
        scene: Scene,
        spec: KernelSpec,
        built: BuiltProgram,
        cancel: Callable[[], bool] | None = None,
    ) -> None:
        self.dev = dev
        self.scene = scene
        self.spec = spec
        self.built = built
        self.cancel = cancel

    # ------------------------------------------------------------ stage 1: the field's bound
    def classify(
        self, fargs: list, prep: P.FieldPrep, bricks: np.ndarray, size: float, bin_bricks: int
    ) -> np.ndarray:
        """im_classify per box (0: F < T throughout, 1: F > T throughout, 2: may cross) of the
        boxes ``bricks`` (integer corners, in units of ``size``)."""
        n = bricks.shape[0]
        b4 = np.zeros((n, 4), dtype=np.int32)
        b4[:, :3] = bricks
        out_dev = self.dev.out(n)
        self.dev.launch(
            self.built,
            "im_classify_bricks",
            (n,),
            *fargs,
            self.dev.buf(b4),
            np.int32(n),
            np.float32(size),
            np.int32(bin_bricks),
            np.float32(prep.noise_range[0]),
            np.float32(prep.noise_range[1]),
            out_dev,
        )
        return self.dev.read(np.empty(n, dtype=np.uint8), out_dev)

    def _tighten(self, prep: P.FieldPrep) -> P.FieldPrep:
        """Shrinks the bound to the coarse boxes whose conservative bound on F reaches T."""
        lat = P.make_lattice(prep.box_hi, TIGHTEN_RESOLUTION, 1)
        # bins of at least 4 boxes a side (coarser where the entry budget needs it): the same
        # bounds (a vertex that cannot reach a box adds nothing to it) from a fraction of the
        # finest binning's entries, built on the host
        bins = P.build_bins(prep, lat, min_k=4)
        fargs = field_args(self.dev, self.scene, self.spec, prep, bins)
        nb = lat.bricks
        zz, yy, xx = np.meshgrid(*(np.arange(n) for n in nb[::-1]), indexing="ij")
        boxes = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)
        cls = self.classify(fargs, prep, boxes, lat.brick_size, bins.bin_bricks)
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

    def field_bound(self, analytic: P.FieldPrep | None = None) -> P.FieldPrep:
        """Stage 1: the local frame and the bound on the surface, tightened on the device.

        The analytic box bounds the supports, not the surface: an infinite falloff's cut
        support, or a threshold near the field's maximum whose surface is a small lens in a
        large support, leave most of it empty, and the grid's cells (sized from the box) would
        be too coarse for the surface. A second pass runs when the first shrank the box a lot,
        since its coarse boxes were then large against what is left. ``analytic``: the
        host part (``prep.prepare_field`` of this scene), when the caller has it already."""
        prep = analytic if analytic is not None else P.prepare_field(self.scene)
        for _ in range(TIGHTEN_PASSES):
            if prep.empty:
                break
            before = float(np.max(prep.box_hi))
            prep = self._tighten(prep)
            if prep.empty or float(np.max(prep.box_hi)) > 0.5 * before:
                break
        return prep

    def run(self, stats: Any, bound: P.FieldPrep, resolution: int) -> Prepared:
        """Stages 1-3 from stage 1's ``bound`` (:meth:`field_bound`) on a lattice of
        ``resolution`` cells along its longest axis, timed into ``stats`` (field_s: the
        lattice and the bins, added to the bound's time there; prep_s; a FrameStats)."""
        t = time.perf_counter()
        stats.setdefault("field_s", 0.0)
        if bound.empty:
            stats["prep_s"] = 0.0
            return Prepared(bound, None, None, [], None, 0)
        prep, lat = world_lattice(bound, resolution, BRICK)
        bins = P.build_bins(prep, lat)
        fargs = field_args(self.dev, self.scene, self.spec, prep, bins)
        self.dev.finish()
        stats["field_s"] += time.perf_counter() - t
        t = time.perf_counter()
        grid = None
        if self.spec.method == "grid":
            grid = self.front(fargs, prep, lat, bins)
            self.dev.finish()
        stats["prep_s"] = time.perf_counter() - t
        nbytes = bins.nbytes
        if grid is not None:
            k = int(grid.kept.shape[0])
            nbytes += k * ((BRICK + 1) ** 3 * 4 + mask_stride(True) * 4) + grid.table.nbytes
        return Prepared(prep, lat, bins, fargs, grid, nbytes)

    # ------------------------------------------------------------ stages 2-3: the grid
    def _check_cancel(self) -> None:
        if self.cancel is not None and self.cancel():
            raise RenderCancelled("cancelled during grid preparation")

    def front(self, fargs: list, prep: P.FieldPrep, lat: P.Lattice, bins: P.Bins) -> GridState:
        """Stages 2-3: the front of ``grid.front`` ("octree" or "vertex"), then the corners."""
        if self.scene.render.grid.front == "vertex":
            return self._front_vertex(fargs, prep, lat, bins)
        return self._front_octree(fargs, prep, lat, bins)

    def _front_octree(
        self, fargs: list, prep: P.FieldPrep, lat: P.Lattice, bins: P.Bins
    ) -> GridState:
        """The front run coarse to fine: from one box holding the whole grid, each box that
        the surface may cross is split into 8 and its children tested, down to bricks. Boxes
        with F < T everywhere (empty space) and F > T everywhere (deep inside) are dropped
        whole. Complete: a box holding any point of the surface always passes the test."""
        nb = np.asarray(lat.bricks, dtype=np.int64)
        top = max(int(math.ceil(math.log2(max(int(nb.max()), 1)))), 0)
        # Start at the finest level with at most OCTREE_START_BOXES boxes, all of them in the
        # frontier: the levels above would each cost a binning of every vertex on the host
        # (0.05-0.2 s for 100k vertices) to spare the device a few thousand box bounds.
        while top > 0 and int(np.prod(-(-nb // (1 << (top - 1))))) <= OCTREE_START_BOXES:
            top -= 1
        span0 = 1 << top
        cnt = -(-nb // span0)
        zz, yy, xx = np.meshgrid(*(np.arange(c) for c in cnt[::-1]), indexing="ij")
        frontier = np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1).astype(np.int64)
        visited = 0
        levels = 0
        kept = np.zeros((0, 3), dtype=np.int64)
        inside: list[tuple[np.ndarray, int]] = []  # (boxes, bricks per box edge) with F > T
        for level in range(top, -1, -1):
            self._check_cancel()
            span = 1 << level  # bricks per box edge
            if span >= bins.bin_bricks and span > 1:
                lvl_bins = P.build_bins(prep, lat, k=span)
                lvl_args = field_args(self.dev, self.scene, self.spec, prep, lvl_bins)
                per_bin = 1
            else:
                lvl_args, per_bin = fargs, bins.bin_bricks // span
            cls = self.classify(lvl_args, prep, frontier, lat.brick_size * span, per_bin)
            visited += frontier.shape[0]
            levels += 1
            crossing = frontier[cls == 2]
            inside.append((frontier[cls == 1], span))
            if level == 0:
                kept, deep = self._split_bricks(fargs, prep, lat, bins, crossing)
                inside.append((deep, 1))
                visited += 8 * crossing.shape[0]
                levels += 1
                break
            child = (crossing[:, None, :] * 2 + P.CHILDREN[None]).reshape(-1, 3)
            frontier = child[np.all(child * (span // 2) < nb, axis=1)]
            if frontier.shape[0] == 0:
                break
        return self._corners(fargs, prep, lat, bins, kept, inside, visited, levels)

    def _split_bricks(
        self, fargs: list, prep: P.FieldPrep, lat: P.Lattice, bins: P.Bins, bricks: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """The bricks of which at least one half-size octant may hold surface, and those whose 8
        octants are all inside. A sum of per-vertex bounds over a whole brick is loose (each
        term at its own nearest point): testing the 8 octants costs 8 bound sums per brick and
        spares the (IM_BRICK+1)^3 field evaluations of bricks that only the coarse test kept
        (half of them for a dense inverse_square cloud)."""
        if bricks.shape[0] == 0:
            return bricks, bricks
        oct_ = (bricks[:, None, :] * 2 + P.CHILDREN[None]).reshape(-1, 3)
        cls = self.classify(
            fargs, prep, oct_, lat.brick_size / 2, bins.bin_bricks * 2
        ).reshape(-1, 8)
        return bricks[(cls == 2).any(axis=1)], bricks[(cls == 1).all(axis=1)]

    def _front_vertex(
        self, fargs: list, prep: P.FieldPrep, lat: P.Lattice, bins: P.Bins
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
            self._check_cancel()
            visited[lin(frontier)] = True
            n_visited += frontier.shape[0]
            waves += 1
            cls = self.classify(fargs, prep, frontier, lat.brick_size, bins.bin_bricks)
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
        return self._corners(fargs, prep, lat, bins, kept_arr, inside, n_visited, waves)

    def _corners(
        self,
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
        dev, built = self.dev, self.built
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
            b4_dev = dev.buf(b4)
            corners_dev = dev.out(4 * k * ncorn)
            dev.launch(
                built,
                "im_eval_corners",
                (k * (BRICK + 1) ** 2,),
                *fargs,
                b4_dev,
                np.int32(k),
                np.float32(lat.cell),
                np.int32(bins.bin_bricks),
                corners_dev,
            )
            alive_dev = dev.out(k)
            stride = mask_stride(self.spec.no_miss)
            masks_dev = dev.out(4 * k * stride)
            dev.launch(
                built, "im_alive_bricks", (k,), corners_dev, np.int32(k), alive_dev, masks_dev
            )
            alive8 = dev.read(np.empty(k, dtype=np.uint8), alive_dev)
            alive = alive8 == 1
            stored = alive
            if self.spec.no_miss:
                dev.launch(
                    built,
                    "im_maybe_cells",
                    (k * (BRICK // 2) ** 3,),
                    *fargs,
                    b4_dev,
                    np.int32(k),
                    np.float32(lat.cell),
                    np.int32(bins.bin_bricks),
                    np.float32(prep.noise_range[0]),
                    np.float32(prep.noise_range[1]),
                    corners_dev,
                    masks_dev,
                )
                masks = dev.read(np.empty((k, stride), dtype=np.uint32), masks_dev)
                stored = alive | masks[:, 2 * MASK_WORDS : 3 * MASK_WORDS].any(axis=1)
            ids = (kept[:, 2] * nb[1] + kept[:, 1]) * nb[0] + kept[:, 0]
            table[ids[alive8 == 2]] = SLOT_INSIDE
            table[ids[stored]] = np.nonzero(stored)[0].astype(np.int32)
        table3 = table.reshape(nb[2], nb[1], nb[0])
        return GridState(
            lattice=lat,
            bins=bins,
            table=table3,
            coarse=coarse_occupancy(table3),
            kept=kept,
            alive=alive,
            visited=n_visited,
            waves=waves,
            corners_dev=corners_dev,
            masks_dev=masks_dev,
        )
