"""Root finding of kernels/im_trace.cl: the interpolant's cubic along a ray, its first root, and
the true-field search around an interpolant root, against float64 numpy."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as clt
import pytest
from isomarch.server.render import prep as P
from isomarch.server.render.grid import field_args
from isomarch.server.render.scene import Falloff, Scene
from isomarch.server.render.spec import BRICK, KernelSpec, kernel_dir

SRC = r"""
#include "im_entry.cl"
/* per case: 8 corners, segment ends ua, ub; out: cubic at 5 points and trilerp there */
__kernel void t_cubic(__global const float *corners, __global const float4 *ua,
                      __global const float4 *ub, __global float *cub, __global float *tri)
{
    int k = get_global_id(0);
    float c[8];
    for (int q = 0; q < 8; ++q) c[q] = corners[8 * k + q];
    float4 poly = im_cell_cubic(c, ua[k].xyz, ub[k].xyz);
    for (int s = 0; s < 5; ++s) {
        float x = 0.25f * s;
        cub[5 * k + s] = im_cubic_at(poly, x);
        tri[5 * k + s] = im_trilerp(c, mix(ua[k].xyz, ub[k].xyz, x));
    }
}
__kernel void t_first_root(__global const float4 *poly, __global const int *in,
                           __global float *root, __global float *after)
{
    int k = get_global_id(0);
    float a, near, gap;
    root[k] = im_cubic_first_root(poly[k], in[k], 0.0f, 30, &a, &near, &gap);
    after[k] = a;
}
__kernel void t_refine(IM_FIELD_ARGS, const float4 o, const float4 d, __global const float *t,
                       const int before, const float cell, __global float *out)
{
    int k = get_global_id(0);
    IM_FIELD_FILL(fld);
    im_ray_t r;
    r.o = o.xyz;
    r.d = d.xyz;
    int cost = 0;
    float4 gn = (float4)(0.0f);
    out[k] = im_grid_hit(&fld, r, t[k], before, cell, 0.0f, 8, &gn, &cost);
}
"""


@pytest.fixture(scope="module")
def program(renderer):
    spec = KernelSpec(falloff=Falloff.soft, noise=False, method="grid")
    prg = cl.Program(renderer.ctx, SRC).build(options=[*spec.defines(), f"-I{kernel_dir()}"])
    names = ("t_cubic", "t_first_root", "t_refine")
    return renderer, {name: cl.Kernel(prg, name) for name in names}


def _f4(v) -> np.ndarray:
    return clt.make_float4(float(v[0]), float(v[1]), float(v[2]), 0.0)


def _run(renderer, kern, n, *args):
    kern(renderer.queue, (n,), None, *args)
    renderer.queue.finish()


def test_cell_cubic_is_the_trilinear_interpolant_along_the_segment(program):
    renderer, prg = program
    rng = np.random.default_rng(1)
    n = 4000
    corners = rng.uniform(-1, 1, (n, 8)).astype(np.float32)
    ua = np.zeros((n, 4), np.float32)
    ub = np.zeros((n, 4), np.float32)
    ua[:, :3] = rng.uniform(0, 1, (n, 3))
    ub[:, :3] = rng.uniform(0, 1, (n, 3))
    # segments along faces and edges too: some coordinates exactly 0 or 1 at both ends
    face = rng.random((n, 3)) < 0.2
    ua[:, :3][face] = ub[:, :3][face] = rng.integers(0, 2, face.sum())
    cub = np.empty((n, 5), np.float32)
    tri = np.empty((n, 5), np.float32)
    bufs = [renderer.dev.buf(corners.ravel()), renderer.dev.buf(ua), renderer.dev.buf(ub)]
    ob, tb = renderer.dev.out(cub.nbytes), renderer.dev.out(tri.nbytes)
    _run(renderer, prg["t_cubic"], n, *bufs, ob, tb)
    cl.enqueue_copy(renderer.queue, cub, ob)
    cl.enqueue_copy(renderer.queue, tri, tb)
    # float64 trilinear interpolation at the same points
    x = np.linspace(0, 1, 5)
    u = ua[:, None, :3].astype(np.float64) + x[None, :, None] * (ub - ua)[:, None, :3]
    c = corners.astype(np.float64).reshape(n, 1, 2, 2, 2)  # [z][y][x]
    ux, uy, uz = u[..., 0], u[..., 1], u[..., 2]
    exact = sum(
        c[:, :, k, j, i]
        * np.where(i, ux, 1 - ux)
        * np.where(j, uy, 1 - uy)
        * np.where(k, uz, 1 - uz)
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    )
    np.testing.assert_allclose(cub, exact, atol=2e-6)
    np.testing.assert_allclose(tri, exact, atol=2e-6)


def test_first_root_is_the_smallest_real_root_in_the_cell(program):
    """Cubics with 0-3 roots in [0, 1], including two roots between end values of one sign
    (a dip across T inside a cell whose corners along the ray agree)."""
    renderer, prg = program
    rng = np.random.default_rng(2)
    n = 6000
    roots = rng.uniform(-0.5, 1.5, (n, 3))
    scale = rng.choice([-1.0, 1.0], n) * rng.uniform(0.1, 10, n)
    # (x - r0)(x - r1)(x - r2) * scale, some with a double root pair close together
    close = rng.random(n) < 0.3
    roots[close, 1] = roots[close, 0] + rng.uniform(0.01, 0.05, close.sum())
    coef = np.zeros((n, 4))
    for k in range(n):
        p = np.poly(roots[k]) * scale[k]  # highest power first
        coef[k] = p[::-1]
    poly = coef.astype(np.float32)
    f0 = poly[:, 0].astype(np.float64)
    inside = (f0 > 0).astype(np.int32)
    out = np.empty(n, np.float32)
    after = np.empty(n, np.float32)
    ob, ab = renderer.dev.out(out.nbytes), renderer.dev.out(after.nbytes)
    _run(renderer, prg["t_first_root"], n, renderer.dev.buf(poly), renderer.dev.buf(inside), ob, ab)
    cl.enqueue_copy(renderer.queue, out, ob)
    cl.enqueue_copy(renderer.queue, after, ab)
    checked = 0
    for k in range(n):
        p = poly[k].astype(np.float64)
        xs = np.linspace(0, 1, 20001)
        vals = p[0] + xs * (p[1] + xs * (p[2] + xs * p[3]))
        # where float32 resolves the side: a dip across T shallower than the rounding of the
        # coefficients is a touch (FIELD.md: need not count), so it is not required
        tol = 1e-5 * np.abs(p).max()
        clear = np.abs(vals) > tol
        side = vals > 0
        if abs(p[0]) <= tol:
            continue
        flips = np.flatnonzero(clear & (side != bool(inside[k])))
        if flips.size == 0:
            assert out[k] == -1.0 or abs(vals[int(out[k] * 20000)]) <= 10 * tol, (k, out[k])
            continue
        # a root (residual within float32's rounding of the coefficients; near a multiple
        # root that is all float32 can promise), at or before the first clear change of side,
        # so no clear change comes before it (an unresolvable dip may or may not be taken)
        x = float(out[k])
        assert abs(p[0] + x * (p[1] + x * (p[2] + x * p[3]))) <= 10 * tol, (k, roots[k], x)
        assert 0.0 <= x <= xs[flips[0]] + 1e-4, (k, roots[k], x)
        # the point to resume from lies just past the root (its side is float32's to say)
        assert out[k] - 1e-7 <= after[k] <= out[k] + 1e-4, (k, out[k], after[k])
        checked += 1
    assert checked > n // 2


def sphere_scene() -> Scene:
    """One soft vertex at the origin: F = (1 - r^2)^3, T = 1/8 at r = sqrt(1/2)."""
    return Scene.model_validate(
        {
            "mesh": {"vertices": [[0, 0, 0]], "radius": 1.0},
            "field": {"falloff": "soft", "threshold": 0.125},
            "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y_deg": 30,
                       "width": 8, "height": 8},
        }
    )


def _sphere_field(renderer):
    """sphere_scene's local frame, its 40-cell lattice and the field's kernel arguments."""
    scene = sphere_scene()
    prep = P.prepare_field(scene)
    lat = P.make_lattice(prep.box_hi, 40, BRICK)
    bins = P.build_bins(prep, lat)
    return prep, lat, field_args(renderer.dev, scene, KernelSpec.for_scene(scene), prep, bins)


@pytest.mark.parametrize("offset_cells", [-3.5, -1.0, -0.3, 0.0, 0.3, 1.0, 3.5])
def test_refinement_finds_the_true_root_up_to_cells_away(program, offset_cells):
    """The true-field search is sized in cells, not from the ray's segment in the cell: an
    interpolant root several cells from F's root (a ray that clipped a cell's corner, a coarse
    grid) is moved to F's root, never declared spurious."""
    renderer, prg = program
    prep, lat, fargs = _sphere_field(renderer)
    o = np.array([0.0, 0.0, 5.0]) - prep.origin
    d = np.array([0.0, 0.0, -1.0])
    t_true = 5.0 - np.sqrt(0.5)
    t = np.array([t_true + offset_cells * lat.cell], np.float32)
    out = np.empty(1, np.float32)
    ob = renderer.dev.out(4)
    _run(renderer, prg["t_refine"], 1, *fargs, _f4(o), _f4(d), renderer.dev.buf(t), np.int32(0),
         np.float32(lat.cell), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    # 8 safeguarded regula falsi steps from a bracket up to 2 cells long: within 1/500 of a
    # cell (measured: 1.5e-3 cells, 2e-5 of the scene size, from 3.5 cells away)
    assert abs(out[0] - t_true) < 2e-3 * lat.cell, (out[0], t_true)



@pytest.mark.parametrize("z0", [0.003, 0.005, 0.01])
def test_refinement_declares_a_crossing_that_f_only_grazes_spurious(program, z0):
    """A ray that passes the sphere where F peaks 2e-6 below T: an interpolant root placed just
    before the peak is spurious, and the refinement says so (-1). Newton from there lands
    within its reach, next to the peak, on the outside: only the sign change that must confirm
    its root keeps it from being taken for a hit (bench/mutants.py newton-unconfirmed)."""
    renderer, prg = program
    prep, lat, fargs = _sphere_field(renderer)
    peak = 0.125 - 2e-6  # F's largest value along the ray: (1 - b^2)^3
    b = np.sqrt(1.0 - peak ** (1.0 / 3.0))
    o = np.array([b, 0.0, 5.0]) - prep.origin
    d = np.array([0.0, 0.0, -1.0])
    t = np.array([5.0 - z0], np.float32)
    out = np.empty(1, np.float32)
    ob = renderer.dev.out(4)
    _run(renderer, prg["t_refine"], 1, *fargs, _f4(o), _f4(d), renderer.dev.buf(t), np.int32(0),
         np.float32(lat.cell), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    assert out[0] == -1.0, out[0]
