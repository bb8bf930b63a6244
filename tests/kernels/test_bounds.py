"""The bounds the grid's completeness rests on, against dense float64 samples of the true field.

``im_box_bounds`` (kernels/im_grid.cl) must hold every value of D over its box, and
``im_classify`` must never close (0) a box where F exceeds T, nor call (1) one interior where F
falls below T: the octree front, the vertex front and the box tightening all drop whatever those
two rule out. The tightened box (``Preparation.field_bound``) must hold every point where F > T.

Tolerances are float32's: D within ``TOL_REL * A + TOL_ABS * (S + T)`` of [lo, hi], where A is
the float64 sum over the box's vertices of |s_i| k(q) at their nearest point of the box (the
scale of the terms summed) and S the sum of their |s_i| (k's absolute rounding near a rim).
"""

from __future__ import annotations

import zlib
from dataclasses import replace

import numpy as np
import pyopencl as cl
import pytest
from isomarch.server.render import prep as P
from isomarch.server.render.grid import field_args
from isomarch.server.render.reference import falloff_kernel, field_value
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import BRICK, MASK_WORDS, KernelSpec, kernel_dir, mask_stride

SRC = r"""
#include "im_entry.cl"
__kernel void t_bounds(IM_FIELD_ARGS, __global const float4 *blo, __global const float4 *bhi,
                       __global const int *bins, const int n, const float nlo, const float nhi,
                       __global float2 *out, __global uchar *cls)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    float2 d = im_box_bounds(&fld, bins[k], blo[k].xyz, bhi[k].xyz);
    out[k] = d;
    cls[k] = im_classify(d, nlo, nhi, threshold);
}
"""

BLOCK_SRC = r"""
#include "im_entry.cl"
__kernel void t_block(IM_FIELD_ARGS, __global const float4 *blo, __global const int *bins,
                      const int n, __global float2 *out)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    float cell = blo[k].w, lo[8], hi[8];
    im_block_cell_bounds(&fld, bins[k], blo[k].xyz, cell, lo, hi);
    for (int c = 0; c < 8; ++c) {
        float3 o = blo[k].xyz + (float3)(c & 1, (c >> 1) & 1, (c >> 2) & 1) * cell;
        out[16 * k + c] = (float2)(lo[c], hi[c]);
        out[16 * k + 8 + c] = im_box_bounds(&fld, bins[k], o, o + cell);
    }
}
"""

#: float32 slack of the D bound: relative to the terms' scale A, absolute (of S + T)
TOL_REL = 1e-5
TOL_ABS = 1e-6
#: boxes per scene, samples of the box's lattice per axis, random samples per box
BOXES = 600
LATTICE = 4
RANDOM = 24

CAMERA = {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 8, "height": 8}

_kernels: dict[tuple[int, KernelSpec, str], cl.Kernel] = {}


def make_scene(
    falloff: str,
    verts,
    radius,
    strength,
    threshold: float = 0.3,
    noise: dict | None = None,
    sharpness: float = 4.0,
) -> Scene:
    doc = {
        "mesh": {
            "vertices": np.asarray(verts, dtype=np.float64).tolist(),
            "radius": np.asarray(radius, dtype=np.float64).tolist(),
            "strength": np.asarray(strength, dtype=np.float64).tolist(),
        },
        "field": {"falloff": falloff, "threshold": threshold, "sharpness": sharpness},
        "camera": CAMERA,
    }
    if noise is not None:
        doc["field"]["noise"] = noise
    return Scene.model_validate(doc)


def cloud(
    falloff: str,
    noise: bool = False,
    *,
    seed: int = 1,
    n: int = 9,
    scale: float = 1.0,
    centre=(0.0, 0.0, 0.0),
    amplitude: float = 0.4,
    smin: float = -0.3,
) -> Scene:
    """n random vertices of radii 0.4-0.9 (times scale), strengths in [smin, 1], plus a +1 vertex
    with a -1 vertex beside it and a -0.3 vertex."""
    rng = np.random.default_rng(seed)
    c = np.asarray(centre, dtype=np.float64)
    verts = np.concatenate(
        [
            rng.uniform(-1, 1, (n, 3)),
            [[0.0, 0.0, 0.0], [0.45, 0.1, 0.0], [-0.3, 0.5, 0.2]],
        ]
    )
    verts = c + verts * scale
    radius = np.concatenate([rng.uniform(0.4, 0.9, n), [0.7, 0.6, 0.5]]) * scale
    strength = np.concatenate([rng.uniform(smin, 1.0, n), [1.0, -1.0, -0.3]])
    nz = None
    if noise:
        nz = {
            "amplitude": amplitude,
            "frequency": 2.5 / scale,
            "octaves": 2,
            "offset": [0.3, 1.7, -2.2],
        }
    return make_scene(falloff, verts, radius, strength, noise=nz)


FALLOFFS = ["linear", "soft", "wyvill", "blinn", "inverse_square"]

SCENES = {
    **{
        f"{f}-{'noise' if nz else 'plain'}": (lambda f=f, nz=nz: cloud(f, nz))
        for f in FALLOFFS
        for nz in (False, True)
    },
    "soft-tiny-radii": lambda: cloud("soft", scale=1e-3, seed=2),
    "inverse_square-tiny-radii-noise": lambda: cloud("inverse_square", True, scale=1e-3, seed=3),
    "linear-huge-radii": lambda: cloud("linear", scale=1e3, seed=4),
    "blinn-huge-radii-noise": lambda: cloud("blinn", True, scale=1e3, seed=5),
    "wyvill-at-1e5-noise": lambda: cloud("wyvill", True, centre=(1e5, -2e5, 3e5), seed=6),
    "soft-tiny-radii-at-1e5": lambda: cloud("soft", scale=1e-3, centre=(-1e5, 1e5, 2e5), seed=7),
    "blinn-at-1e7": lambda: cloud("blinn", centre=(1e7, -3e6, 2.5e6), seed=8),
    "inverse_square-at-1e7-noise": lambda: cloud(
        "inverse_square", True, centre=(-1e7, 4e6, 1e7), seed=9
    ),
    # a noise factor that can turn negative: a negative D times it is positive
    "soft-negative-noise-factor": lambda: cloud("soft", True, amplitude=1.3, seed=10),
    "wyvill-mostly-negative": lambda: cloud("wyvill", seed=11, smin=-1.0, n=12),
}


def bounds_kernel(renderer, spec: KernelSpec, src: str = SRC, name: str = "t_bounds"):
    """The test kernel ``name`` of ``src`` built for ``spec``, once per context."""
    key = (id(renderer.ctx), spec, name)
    if key not in _kernels:
        prg = cl.Program(renderer.ctx, src).build(options=[*spec.defines(), f"-I{kernel_dir()}"])
        _kernels[key] = cl.Kernel(prg, name)
    return _kernels[key]


def sampled_field(scene: Scene, prep: P.FieldPrep, pts: np.ndarray, noise: bool) -> np.ndarray:
    """float64 values at local points ``pts`` (n, m, 3) of the scene as the kernels see it:
    F, or with ``noise`` false the density D (the field without its noise)."""
    n, m, _ = pts.shape
    seen = as_the_kernel_sees_it(scene, prep)
    if not noise:
        seen = seen.model_copy(update={"field": seen.field.model_copy(update={"noise": None})})
    return field_value(pts.reshape(-1, 3) + prep.origin, seen).reshape(n, m)


def as_the_kernel_sees_it(scene: Scene, prep: P.FieldPrep) -> Scene:
    """The scene with each vertex where the kernels have it: its local position rounded to
    float32, back in world coordinates. That rounding is the input's, not the bound's: next to
    an inverse_square centre it moves D by far more than float32 arithmetic does (5e-4 relative
    at 2e-3 R from a centre of R = 1e-3 held at local coordinates ~5e-3)."""
    pos = prep.pos.astype(np.float32).astype(np.float64) + prep.origin
    mesh = {
        "vertices": pos.tolist(),
        "radius": (1.0 / np.sqrt(prep.inv_r2)).tolist(),
        "strength": prep.strength.tolist(),
    }
    return scene.model_copy(update={"mesh": type(scene.mesh).model_validate(mesh)})


def k64(prep: P.FieldPrep, scene: Scene, q: np.ndarray) -> np.ndarray:
    """Each term's k (float64) at q (..., N), 0 outside the kernel's (cut) support."""
    k = falloff_kernel(scene.field.falloff, q, scene.field.sharpness)
    return np.where(q < prep.q_cut, k, 0.0)


def random_boxes(rng, prep: P.FieldPrep, bins: P.Bins, n: int) -> np.ndarray:
    """(n, 2, 3) float32 local boxes inside one bin each: small boxes within a support, boxes
    straddling a support's rim, boxes holding a vertex, and large ones."""
    ext = np.asarray(bins.dims, dtype=np.float64) * bins.bin_size
    nv = prep.pos.shape[0]
    rad = 1.0 / np.sqrt(prep.inv_r2)
    sup = np.minimum(prep.support, 4.0 * rad)  # an infinite falloff's cut support is huge
    kind = rng.integers(0, 4, n)
    i = rng.integers(0, nv, n)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    size = np.empty((n, 3))
    centre = np.empty((n, 3))
    r = rad[i, None]
    small, rim, vert, large = (kind == 0), (kind == 1), (kind == 2), (kind == 3)
    size[small] = r[small] * rng.uniform(0.01, 0.2, (small.sum(), 3))
    centre[small] = prep.pos[i[small]] + u[small] * sup[i[small], None] * rng.uniform(
        0, 1, (small.sum(), 1)
    )
    size[rim] = r[rim] * rng.uniform(0.05, 0.6, (rim.sum(), 3))
    centre[rim] = prep.pos[i[rim]] + u[rim] * sup[i[rim], None]
    size[vert] = r[vert] * rng.uniform(0.02, 1.0, (vert.sum(), 3))
    centre[vert] = prep.pos[i[vert]] + size[vert] * rng.uniform(-0.45, 0.45, (vert.sum(), 3))
    size[large] = bins.bin_size * rng.uniform(0.1, 1.0, (large.sum(), 3))
    centre[large] = rng.uniform(0, 1, (large.sum(), 3)) * ext
    lo, hi = centre - size / 2, centre + size / 2
    # clip to the bin holding the centre (a bin lists every vertex whose support meets it)
    b = np.clip(np.floor(centre / bins.bin_size), 0, np.asarray(bins.dims) - 1)
    lo = np.maximum(lo, b * bins.bin_size)
    hi = np.minimum(hi, (b + 1) * bins.bin_size)
    boxes = np.stack([lo, hi], axis=1).astype(np.float32)
    ok = np.all(boxes[:, 1] > boxes[:, 0], axis=1)
    return boxes[ok]


def box_bins(bins: P.Bins, boxes: np.ndarray) -> np.ndarray:
    mid = (boxes[:, 0].astype(np.float64) + boxes[:, 1]) / 2
    c = np.clip(np.floor(mid / bins.bin_size).astype(np.int64), 0, np.asarray(bins.dims) - 1)
    d = bins.dims
    return ((c[:, 2] * d[1] + c[:, 1]) * d[0] + c[:, 0]).astype(np.int32)


def run_bounds(renderer, scene: Scene, prep: P.FieldPrep, bins: P.Bins, boxes: np.ndarray):
    """Kernel (lo, hi) of D and the verdict of im_classify for each box."""
    spec = KernelSpec.for_scene(scene)
    kern = bounds_kernel(renderer, spec)
    fargs = field_args(renderer.dev, scene, spec, prep, bins)
    n = boxes.shape[0]
    b4 = np.zeros((2, n, 4), np.float32)
    b4[0, :, :3], b4[1, :, :3] = boxes[:, 0], boxes[:, 1]
    out = np.empty((n, 2), np.float32)
    cls = np.empty(n, np.uint8)
    ob, cb = renderer.dev.out(out.nbytes), renderer.dev.out(cls.nbytes)
    nlo, nhi = prep.noise_range
    kern(
        renderer.queue,
        (n,),
        None,
        *fargs,
        renderer.dev.buf(b4[0]),
        renderer.dev.buf(b4[1]),
        renderer.dev.buf(box_bins(bins, boxes)),
        np.int32(n),
        np.float32(nlo),
        np.float32(nhi),
        ob,
        cb,
    )
    cl.enqueue_copy(renderer.queue, out, ob)
    cl.enqueue_copy(renderer.queue, cls, cb)
    return out.astype(np.float64), cls


def box_samples(rng, prep: P.FieldPrep, boxes: np.ndarray) -> np.ndarray:
    """(n, m, 3) local float64 points of each (float32) box: a lattice with its corners, random
    points, and each vertex's nearest point of the box (where its term peaks)."""
    lo, hi = boxes[:, 0].astype(np.float64), boxes[:, 1].astype(np.float64)
    g = np.linspace(0.0, 1.0, LATTICE)
    lat = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    rnd = rng.uniform(0, 1, (boxes.shape[0], RANDOM, 3))
    frac = np.concatenate([np.broadcast_to(lat, (boxes.shape[0], *lat.shape)), rnd], axis=1)
    pts = lo[:, None] + frac * (hi - lo)[:, None]
    near = np.clip(prep.pos[None], lo[:, None], hi[:, None])
    return np.concatenate([pts, near], axis=1)


def term_scales(prep: P.FieldPrep, scene: Scene, boxes: np.ndarray) -> tuple[np.ndarray, ...]:
    """Per box, A = sum |s_i| k(q at the nearest point) and S = sum |s_i| over the vertices
    whose support meets the box (float64)."""
    lo, hi = boxes[:, 0].astype(np.float64), boxes[:, 1].astype(np.float64)
    e = np.maximum(np.maximum(lo[:, None] - prep.pos[None], prep.pos[None] - hi[:, None]), 0.0)
    qn = (e**2).sum(-1) * prep.inv_r2[None]
    s = np.abs(prep.strength)[None]
    a = (s * k64(prep, scene, qn)).sum(1)
    meets = (s * (qn < prep.q_cut[None])).sum(1)
    return a, meets


def box_case(name: str, tag: bytes, count: int):
    """Scene `name` of SCENES, its threshold, field and bins of 16 cells a side, a generator
    seeded by `tag` and the name, and `count` random boxes (random_boxes) from it."""
    scene = SCENES[name]()
    prep = P.prepare_field(scene)
    assert not prep.empty
    bins = P.build_bins(prep, P.make_lattice(prep.box_hi, 16, 1))
    rng = np.random.default_rng(zlib.crc32(tag + name.encode()))
    return scene, scene.field.threshold, prep, bins, rng, random_boxes(rng, prep, bins, count)


@pytest.mark.parametrize("name", list(SCENES))
def test_box_bounds_and_classify_hold_every_sample(renderer, name):
    scene, T, prep, bins, rng, boxes = box_case(name, b"", BOXES)
    bounds, cls = run_bounds(renderer, scene, prep, bins, boxes)
    pts = box_samples(rng, prep, boxes)
    n = pts.shape[0]
    d = sampled_field(scene, prep, pts, noise=False)
    f = sampled_field(scene, prep, pts, noise=True) if scene.field.noise is not None else d
    a, s = term_scales(prep, scene, boxes)
    tol = TOL_REL * a + TOL_ABS * (s + T)
    lo, hi = bounds[:, 0], bounds[:, 1]
    over = d.max(1) - hi
    under = lo - d.min(1)
    bad = np.nonzero((over > tol) | (under > tol))[0]
    assert bad.size == 0, (
        f"{bad.size} of {n} boxes do not hold D; first: box {boxes[bad[0]].tolist()}, "
        f"[lo, hi] = {bounds[bad[0]].tolist()}, samples in [{d[bad[0]].min()}, {d[bad[0]].max()}]"
    )
    amax = max(abs(prep.noise_range[0]), abs(prep.noise_range[1]))
    margin = amax * tol + TOL_ABS * T
    closed_wrongly = np.nonzero((cls == 0) & (f.max(1) > T + margin))[0]
    inside_wrongly = np.nonzero((cls == 1) & (f.min(1) < T - margin))[0]
    assert closed_wrongly.size == 0, (
        f"{closed_wrongly.size} boxes closed (0) where F > T: first max F - T = "
        f"{f[closed_wrongly[0]].max() - T}, bounds {bounds[closed_wrongly[0]].tolist()}"
    )
    assert inside_wrongly.size == 0, (
        f"{inside_wrongly.size} boxes called interior (1) where F < T: first min F - T = "
        f"{f[inside_wrongly[0]].min() - T}, bounds {bounds[inside_wrongly[0]].tolist()}"
    )
    # the boxes exercise both sides of the test, and the bounds are not vacuous
    assert np.any(cls == 2) and np.any(cls != 2), np.bincount(cls, minlength=3)
    assert np.all(np.isfinite(bounds))


@pytest.mark.parametrize("name", list(SCENES))
def test_block_bounds_hold_every_sample_of_each_cell(renderer, name):
    """im_block_cell_bounds (the no-miss test's one pass for the 8 cells of a 2x2x2 block)
    holds D over each of its cells, as im_box_bounds does over a box (same samples, same
    slack), and is as tight: within that slack of im_box_bounds of the cell's box."""
    scene, T, prep, bins, rng, boxes = box_case(name, b"block", BOXES // 4)
    # blocks of two cells a side at the random boxes' corners, inside the same bins
    cell = (np.min(boxes[:, 1] - boxes[:, 0], axis=1) / 2).astype(np.float32)
    blo = np.zeros((boxes.shape[0], 4), np.float32)
    blo[:, :3], blo[:, 3] = boxes[:, 0], cell
    spec = KernelSpec.for_scene(scene)
    kern = bounds_kernel(renderer, spec, BLOCK_SRC, "t_block")
    n = blo.shape[0]
    out = np.empty((n, 16, 2), np.float32)
    ob = renderer.dev.out(out.nbytes)
    kern(renderer.queue, (n,), None, *field_args(renderer.dev, scene, spec, prep, bins),
         renderer.dev.buf(blo), renderer.dev.buf(box_bins(bins, boxes)), np.int32(n), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    block = out[:, :8].reshape(-1, 2).astype(np.float64)
    single = out[:, 8:].reshape(-1, 2).astype(np.float64)
    bits = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], np.float32)
    lo = blo[:, None, :3] + bits[None] * cell[:, None, None]
    cells = np.stack([lo, lo + cell[:, None, None]], axis=2).reshape(-1, 2, 3)
    d = sampled_field(scene, prep, box_samples(rng, prep, cells), noise=False)
    a, s_ = term_scales(prep, scene, cells)
    tol = TOL_REL * a + TOL_ABS * (s_ + T)
    bad = np.nonzero((d.max(1) - block[:, 1] > tol) | (block[:, 0] - d.min(1) > tol))[0]
    assert bad.size == 0, (f"{bad.size} of {len(cells)} cells do not hold D; first: "
                           f"{cells[bad[0]].tolist()}, [lo, hi] = {block[bad[0]].tolist()}, "
                           f"samples in [{d[bad[0]].min()}, {d[bad[0]].max()}]")
    loose = np.nonzero(np.abs(block - single).max(1) > tol)[0]
    assert loose.size <= len(cells) // 100, (loose.size, block[loose[:3]], single[loose[:3]])
    assert np.all(np.isfinite(block)) and np.mean(np.abs(block).max(1) > 0) > 0.5


def single_vertex_bounds(renderer, falloff: str, threshold: float, box: np.ndarray):
    """Kernel bounds and verdict of one box around one vertex (R = 1, s = 1) at world (0.3, -0.2,
    0.1), and the local frame's origin."""
    scene = make_scene(falloff, [[0.3, -0.2, 0.1]], [1.0], [1.0], threshold=threshold)
    prep = P.prepare_field(scene)
    lat = P.make_lattice(prep.box_hi, 16, 1)
    bins = P.build_bins(prep, lat, k=16)  # one bin
    assert bins.dims == (1, 1, 1)
    local = (box - prep.origin).astype(np.float32)
    bounds, cls = run_bounds(renderer, scene, prep, bins, local[None])
    return scene, prep, local, bounds[0], int(cls[0])


#: how far past T the field goes in the near-threshold tests: above float32 rounding, below
#: im_classify's relative slack of 1e-4
NEAR = 5e-5


@pytest.mark.parametrize("falloff", FALLOFFS)
def test_a_peak_just_above_threshold_is_not_closed(renderer, falloff):
    """The box's bound is exact at the vertex it holds (k at q = 0): with F(v) = T (1 + 5e-5) the
    box must stay open (2), however close the peak is to T (the slack widens, never narrows)."""
    v = np.array([0.3, -0.2, 0.1])
    peak = float(falloff_kernel(falloff, np.zeros(1), 4.0)[0])
    T = peak / (1.0 + NEAR)
    box = np.stack([v - [0.1, 0.2, 0.05], v + [0.25, 0.1, 0.15]])
    scene, prep, local, bounds, cls = single_vertex_bounds(renderer, falloff, T, box)
    assert field_value(v[None], scene)[0] > T * (1 + 0.9 * NEAR)
    assert cls == 2, (cls, bounds.tolist(), T)


@pytest.mark.parametrize("falloff", FALLOFFS)
def test_a_minimum_just_below_threshold_is_not_interior(renderer, falloff):
    """A box centred on the vertex has its minimum at its corners, where the bound's far-point
    term is exact: with F(corner) = T (1 - 5e-5) the box is not interior (1) but 2."""
    v = np.array([0.3, -0.2, 0.1])
    h = 0.3
    box = np.stack([v - h, v + h])
    scene0, prep, local, _, _ = single_vertex_bounds(renderer, falloff, 0.01, box)
    # q at the far corner of the float32 box the kernel sees, from the float32 vertex
    vl = prep.pos[0].astype(np.float32).astype(np.float64)
    far = np.maximum(np.abs(vl - local[0]), np.abs(vl - local[1]))
    fmin = float(falloff_kernel(falloff, np.array([far @ far]), 4.0)[0])
    T = fmin / (1.0 - NEAR)
    scene, prep, local, bounds, cls = single_vertex_bounds(renderer, falloff, T, box)
    corner = prep.origin + np.where(vl - local[0] > local[1] - vl, local[0], local[1])
    seen = as_the_kernel_sees_it(scene, prep)
    assert field_value(corner[None].astype(np.float64), seen)[0] < T * (1 - 0.9 * NEAR)
    assert cls == 2, (cls, bounds.tolist(), T)


def lens(falloff: str, centre=(0.0, 0.0, 0.0), noise: bool = False) -> Scene:
    """Two vertices whose summed peak is 1.185 (soft) against T = 1.1: the surface is a small
    lens in the middle of two large supports."""
    c = np.asarray(centre)
    nz = {"amplitude": 0.02, "frequency": 3.0, "octaves": 2} if noise else None
    return make_scene(
        falloff, c + [[-0.4, 0, 0], [0.4, 0, 0]], [1.0, 1.0], [1.0, 1.0], threshold=1.1, noise=nz
    )


TIGHT_SCENES = {
    "blinn": lambda: cloud("blinn", seed=21),
    "blinn-noise": lambda: cloud("blinn", True, seed=22),
    "inverse_square": lambda: cloud("inverse_square", seed=23),
    "inverse_square-noise-at-1e5": lambda: cloud(
        "inverse_square", True, seed=24, centre=(1e5, 0, -1e5)
    ),
    "soft-lens": lambda: lens("soft"),
    "wyvill-lens-noise-at-1e7": lambda: make_scene(
        "wyvill",
        [[1e7 - 0.3, 2e6, 0], [1e7 + 0.3, 2e6, 0]],
        [1.0, 1.0],
        [1.0, 1.0],
        threshold=1.5,
        noise={"amplitude": 0.02, "frequency": 3.0},
    ),
}

#: samples of the untightened box per axis
SCAN = 64


@pytest.mark.parametrize("name", list(TIGHT_SCENES))
def test_tightened_box_holds_every_point_above_threshold(renderer, name):
    """Preparation.field_bound shrinks the analytic box to the coarse boxes whose bound reaches T:
    over a dense scan of the analytic box, every sample with F > T lies in the tightened one."""
    scene = TIGHT_SCENES[name]()
    T = scene.field.threshold
    prep0 = P.prepare_field(scene)
    tight = renderer.preparation(scene).field_bound()
    assert not prep0.empty and not tight.empty
    g = [np.linspace(0.0, hi, SCAN) for hi in prep0.box_hi]
    local = np.stack(np.meshgrid(*g, indexing="ij"), -1).reshape(-1, 3)
    world = local + prep0.origin
    f = field_value(world, scene)
    hot = world[f > T * (1 + 1e-5)]
    assert hot.shape[0] > 0, "the scan found no point with F > T"
    lo, hi = tight.origin, tight.origin + tight.box_hi
    eps = 1e-9 * float(np.max(prep0.box_hi)) + 1e-15 * float(np.max(np.abs(prep0.origin)))
    outside = np.any((hot < lo - eps) | (hot > hi + eps), axis=1)
    assert not outside.any(), (
        f"{outside.sum()} of {hot.shape[0]} points with F > T outside the tightened box "
        f"[{lo.tolist()}, {hi.tolist()}]; first {hot[outside][0].tolist()}"
    )
    # and it did tighten (else the test shows nothing about the tightening)
    assert np.prod(tight.box_hi) < 0.9 * np.prod(prep0.box_hi)


CURV_SRC = r"""
#include "im_entry.cl"
__kernel void t_curv(IM_FIELD_ARGS, __global const float4 *blo, __global const float4 *bhi,
                     __global const int *bins, const int n, const float nlo, const float nhi,
                     __global float2 *out)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    out[k] = im_box_curvature(&fld, bins[k], blo[k].xyz, bhi[k].xyz, nlo, nhi);
}
"""

#: samples per axis line and lines per box of the curvature test
CURV_SAMPLES = 65
CURV_LINES = 6


@pytest.mark.parametrize("name", [n for n in SCENES if not n.startswith("linear")])
def test_axis_curvature_bounds_hold_every_second_difference(renderer, name):
    """im_box_curvature's (lo, hi) holds d2F/dx_a^2 over its box for every axis a: second
    differences of dense float64 samples of F along axis lines through random points of each
    box (each one is F_aa somewhere in its two spacings) lie in [lo, hi], within F's float64
    rounding over the spacing squared. The no-miss mode's second-order tests rest on it."""
    scene, T, prep, bins, rng, boxes = box_case(name, b"curv", BOXES // 3)
    spec = replace(KernelSpec.for_scene(scene), no_miss=True)
    kern = bounds_kernel(renderer, spec, CURV_SRC, "t_curv")
    n = boxes.shape[0]
    b4 = np.zeros((2, n, 4), np.float32)
    b4[0, :, :3], b4[1, :, :3] = boxes[:, 0], boxes[:, 1]
    out = np.empty((n, 2), np.float32)
    ob = renderer.dev.out(out.nbytes)
    nlo, nhi = prep.noise_range
    kern(renderer.queue, (n,), None, *field_args(renderer.dev, scene, spec, prep, bins),
         renderer.dev.buf(b4[0]), renderer.dev.buf(b4[1]), renderer.dev.buf(box_bins(bins, boxes)),
         np.int32(n), np.float32(nlo), np.float32(nhi), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    lo_b, hi_b = out[:, 0].astype(np.float64), out[:, 1].astype(np.float64)
    seen = as_the_kernel_sees_it(scene, prep)
    lo, hi = boxes[:, 0].astype(np.float64), boxes[:, 1].astype(np.float64)
    checked = 0
    worst = 0.0
    for axis in range(3):
        start = lo[:, None] + rng.uniform(0, 1, (n, CURV_LINES, 3)) * (hi - lo)[:, None]
        g = np.linspace(0.0, 1.0, CURV_SAMPLES)
        pts = np.repeat(start[:, :, None, :], CURV_SAMPLES, axis=2)
        pts[..., axis] = lo[:, None, None, axis] + g * (hi - lo)[:, None, None, axis]
        f = field_value(pts.reshape(-1, 3) + prep.origin, seen).reshape(n, CURV_LINES, -1)
        h = (hi - lo)[:, axis] / (CURV_SAMPLES - 1)
        d2 = (f[..., 2:] - 2 * f[..., 1:-1] + f[..., :-2]) / h[:, None, None] ** 2
        slack = 1e-12 * (np.abs(f).max(axis=(1, 2)) + T) / h**2
        dmin, dmax = d2.min(axis=(1, 2)), d2.max(axis=(1, 2))
        finite = np.isfinite(lo_b) & np.isfinite(hi_b)
        bad = finite & ((dmin < lo_b - slack - 1e-6 * np.abs(lo_b))
                        | (dmax > hi_b + slack + 1e-6 * np.abs(hi_b)))
        assert not bad.any(), (
            f"axis {axis}: {bad.sum()} of {n} boxes; first {boxes[bad][0].tolist()}: F_aa in "
            f"[{dmin[bad][0]}, {dmax[bad][0]}], bounds [{lo_b[bad][0]}, {hi_b[bad][0]}]")
        checked += int(finite.sum())
        span = np.maximum(dmax - dmin, 0)[finite]
        worst = max(worst, float(np.max(span / np.maximum(hi_b - lo_b, 1e-30)[finite])))
    assert checked > n, "most boxes should have a finite bound"
    assert worst > 0.01, "the bounds should not be absurdly loose either"

#: scenes of the no-miss test's cleared cells (linear has no second-order bound: no such test)
CLEARED_SCENES = [n for n in SCENES if not n.startswith("linear")]
#: near-surface cells checked per scene, and samples per cell: a lattice and random points
CLEARED_CELLS = 600
CLEARED_RANDOM = 40


@pytest.mark.parametrize("name", CLEARED_SCENES)
def test_no_miss_cleared_cells_keep_their_sign(renderer, name):
    """im_maybe_cells leaves a cell that is not alive unmarked only when F provably keeps its
    corners' side of T over the whole cell: its box bound, or the second-order test (the
    corners' margin against the trilinear interpolation error of the block's curvature bound).
    Dense float64 samples of the cells next to the surface (those sharing a corner with an
    alive cell, where the second-order test does the clearing) never leave that side."""
    base = SCENES[name]()
    T = base.field.threshold
    scene = base.model_copy(update={"render": base.render.model_copy(update={
        "grid": base.render.grid.model_copy(update={"resolution": 40, "no_miss": True})})})
    prep, grid = renderer.prepare_grid(scene)
    assert grid is not None and grid.masks_dev is not None
    k = grid.kept.shape[0]
    E = BRICK + 1
    corners = np.empty((k, E, E, E), np.float32)  # z, y, x
    cl.enqueue_copy(renderer.queue, corners, grid.corners_dev)
    words = np.empty((k, mask_stride(True)), np.uint32)
    cl.enqueue_copy(renderer.queue, words, grid.masks_dev)
    masks = np.ascontiguousarray(words[:, : 3 * MASK_WORDS]).reshape(k, 3, MASK_WORDS)
    ncell = BRICK**3
    bits = np.unpackbits(masks.view(np.uint8), axis=-1, bitorder="little")[..., :ncell]
    alive = bits[:, 0].reshape(k, BRICK, BRICK, BRICK).astype(bool)  # z, y, x
    maybe = bits[:, 2].reshape(k, BRICK, BRICK, BRICK).astype(bool)
    # cells sharing a corner with an alive cell of the same brick
    pad = np.pad(alive, ((0, 0), (1, 1), (1, 1), (1, 1)))
    near = np.zeros_like(alive)
    for dz in range(3):
        for dy in range(3):
            for dx in range(3):
                near |= pad[:, dz:dz + BRICK, dy:dy + BRICK, dx:dx + BRICK]
    cleared = np.argwhere(near & ~alive & ~maybe)
    assert cleared.shape[0] > 20, f"only {cleared.shape[0]} cleared cells next to the surface"
    rng = np.random.default_rng(zlib.crc32(b"cleared" + name.encode()))
    pick = cleared[rng.choice(cleared.shape[0], min(CLEARED_CELLS, cleared.shape[0]),
                              replace=False)]
    kb, z, y, x = pick.T
    cell = grid.lattice.cell
    lo = (grid.kept[kb] * BRICK + np.stack([x, y, z], 1)).astype(np.float64) * cell
    g = np.linspace(0.0, 1.0, 5)
    lat = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    frac = np.concatenate([np.broadcast_to(lat, (len(pick), *lat.shape)),
                           rng.uniform(0, 1, (len(pick), CLEARED_RANDOM, 3))], axis=1)
    pts = lo[:, None] + frac * cell
    f = sampled_field(scene, prep, pts, noise=scene.field.noise is not None)
    inside = corners[kb, z, y, x] > 0.0
    tol = 2e-5 * np.abs(f).max(1) + 1e-4 * T
    wrong = np.where(inside, T - f.min(1), f.max(1) - T) > tol
    assert not wrong.any(), (
        f"{wrong.sum()} of {len(pick)} cleared cells cross T; first: brick "
        f"{grid.kept[kb[wrong][0]].tolist()} cell {[x[wrong][0], y[wrong][0], z[wrong][0]]}, "
        f"inside {inside[wrong][0]}, samples F - T in [{f[wrong][0].min() - T}, "
        f"{f[wrong][0].max() - T}]")
