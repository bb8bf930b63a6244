"""What a frame will cost and what it cost: :class:`Estimate` before, :class:`FrameStats` after.

Both are pure (no OpenCL), so the HTTP layer and the job code use them in a process that has
not made a renderer. :func:`estimate` runs no kernel: it prepares the field on the host (the
analytic bound, prep.py), lays the world-aligned lattice on it and bounds the device memory;
the route hands its prepared field to the render (``Renderer.render(field=...)``), so a
request prepares its field once.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, TypedDict

import numpy as np

from . import auto
from . import prep as P
from .lattice import LADDER_STEPS, world_lattice
from .scene import Scene
from .spec import BRICK, LANES, KernelSpec, mask_stride


@dataclass(frozen=True)
class Estimate:
    """What rendering a scene would cost, known before any kernel runs."""

    kernel_spec: KernelSpec
    #: the field never reaches T: every pixel a miss, nothing to prepare
    empty: bool
    #: vertices that carry a field (strength 0 dropped)
    vertices: int
    #: cells of the world-aligned lattice per axis, and their product (the dense grid)
    grid_shape: tuple[int, int, int]
    cells_dense: int
    #: corners a dense grid would evaluate
    corners_dense: int
    bricks_dense: int
    #: edge of one cell (world units); None for an empty field
    cell_size: float | None
    #: an upper bound on the device memory the frame holds at once (:func:`memory_bound`)
    memory_bytes: int
    #: the host part of stage 1, for the render to reuse
    field: P.FieldPrep = field(repr=False, compare=False)
    #: method 'auto': what it resolves to and why (auto.choose); None for a method set
    method_reason: str | None = None

    @property
    def method(self) -> str:
        """The method the frame runs (kernel_spec's: 'auto' resolved)."""
        return self.kernel_spec.method

    def as_dict(self) -> dict[str, Any]:
        """JSON-able, by the names of POST /v1/render/check (no prepared field)."""
        d = {k: v for k, v in asdict(self).items() if k not in ("field", "kernel_spec")}
        d["kernel_spec"] = self.kernel_spec.as_dict()
        d["grid_shape"] = list(self.grid_shape)
        return d


def estimate(scene: Scene) -> Estimate:
    """The cost of ``scene``: kernel spec, grid shape, dense cell count and a memory bound,
    for the method it would run (``method: "auto"`` resolved as the renderer resolves it)."""
    prep = P.prepare_field(scene)
    scene, choice = auto.resolve(scene, prep)
    reason = None if choice.reason == "set" else choice.reason
    spec = KernelSpec.for_scene(scene)
    n = int(prep.pos.shape[0])
    if prep.empty:
        return Estimate(spec, True, n, (0, 0, 0), 0, 0, 0, None, 0, prep, reason)
    _, lat = world_lattice(prep, scene.render.grid.resolution_bound, BRICK)
    cells = tuple(int(c) for c in lat.cells)
    return Estimate(
        kernel_spec=spec,
        empty=False,
        vertices=n,
        grid_shape=(cells[0], cells[1], cells[2]),
        cells_dense=int(np.prod(cells)),
        corners_dense=lat.dense_corners(),
        bricks_dense=int(np.prod(lat.bricks)),
        cell_size=lat.cell,
        memory_bytes=memory_bound(scene, spec, n),
        field=prep,
        method_reason=reason,
    )


#: sample rays per antialiasing launch (trace.py holds two bands of per-sample buffers); here
#: so that this pure module can bound them
SAMPLE_BAND = 1 << 16


def memory_bound(scene: Scene, spec: KernelSpec, vertices: int) -> int:
    """An upper bound on the device memory one frame of ``scene`` holds at once, known before
    any kernel runs. The lattice is sized on the box the device tightens, which may be more
    cubic than the analytic one, so bricks are bounded per axis by what ``resolution`` cells on
    the ladder (at most 2^(1/4) more) and the snapped origin (one more brick) can give; vertex
    bin entries by both vertices x bins and the bins' entry budget (build_bins never exceeds
    it, or uses one bin); every brick may be kept. Antialiasing adds two bands of sample
    positions and per-sample outputs, whatever the samples and the share refined."""
    res = scene.render.grid.resolution_bound
    per_axis = math.ceil((math.floor(res * 2.0 ** (1.0 / LADDER_STEPS)) + 1) / BRICK) + 1
    bricks = per_axis**3
    # with each bin's padding to whole chunks (at most LANES - 1 columns a bin)
    entries = min((vertices + LANES - 1) * bricks, max(P.MAX_BIN_ENTRIES, vertices + LANES - 1))
    # brick table, bin offsets, and twice the bins: the front's coarser levels have their own
    mem = bricks * 4 + (bricks + 1) * 4 + 2 * entries * 24
    if spec.method == "grid":
        mem += bricks * ((BRICK + 1) ** 3 * 4 + mask_stride(True) * 4 + 1 + 16)
    w, h = scene.camera.width, scene.camera.height
    per_ray = 4 * (4 + 1 + 4 * (spec.normals + spec.positions) + spec.distance + spec.cost)
    mem += w * h * per_ray + 8  # the pixel pass's outputs and its placeholder sample list
    if scene.render.samples > 1:
        # antialiasing: two bands of sample positions and per-sample outputs (trace.py)
        mem += 2 * SAMPLE_BAND * (8 + per_ray)
    return int(mem)


class FrameStats(TypedDict, total=False):
    """What a frame cost, by the names every layer uses: the renderer's ``Frame.stats``, the
    X-Isomarch-* headers and X-Isomarch-Stats (api/render.py), the EXR header (isomarch/<name>,
    timings and cache flags left out), a job frame's ``stats`` in the job store and the API,
    and the CLI. Timings are seconds, named ``<stage>_s``. A job frame's API fields
    ``render_s`` and ``total_s`` are this ``total_s`` and the worker's ``wall_s``."""

    device: str  #: 'platform: device'
    method: str  #: grid, march or segment (what ran: 'auto' resolved)
    method_reason: str  #: method 'auto': what it chose and why (auto.choose)
    no_miss: bool  #: grid: the no-miss mode ran (grid.no_miss, 'auto' resolved: Scene.no_miss)
    kernel_spec: str  #: the -D defines of the program, comma-separated
    program_cached: bool  #: the program was built by an earlier frame
    grid_cached: bool  #: stages 1-3 came from the prepared-field cache
    build_s: float  #: program lookup (and build, the first time)
    field_s: float  #: stage 1: the field's bound, lattice and bins
    prep_s: float  #: stages 2-3: front and corners (grid method)
    render_s: float  #: stage 4: the per-pixel kernels
    # antialiasing (render.samples > 1 only; trace.py)
    samples: int  #: strata per axis, n: n x n sub-samples in a refined pixel
    pixels_refined: int  #: pixels that got them (all with render.adaptive false)
    sample_rays: int  #: sub-sample rays of the second pass (pixels_refined * n * n)
    refine_s: float  #: the second pass, included in render_s
    total_s: float  #: the renderer's whole time for the frame
    kernel_s: dict[str, float]  #: device time per kernel name, from profiling events
    width: int
    height: int
    vertices: int
    bin_entries: int
    bin_bricks: int
    grid_shape: str  #: 'X x Y x Z' cells
    cell_size: float
    bricks_dense: int
    front_boxes_tested: int
    bricks_kept: int
    bricks_alive: int
    front_levels: int
    front: str  #: octree or vertex
    corners_evaluated: int
    corners_dense: int
    grid_bytes: int
    resolution: int  #: cells along the box's longest axis (resolution 'auto': the one chosen)
    resolution_from: str  #: set (in the scene), footprint or support (lattice.grid_resolution)
    footprint_px: float  #: resolution 'auto': the box's size on screen, in pixels
    # added by a job worker (jobs/backend.py run_task)
    bytes: int  #: the EXR file's size
    sha256: str  #: the EXR file's content hash
    wall_s: float  #: render, encode and write of the frame
