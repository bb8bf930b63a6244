"""The 3D DDA of kernels/im_dda.cl against a brute-force enumeration of cells (float64)."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from isomarch.server.render.spec import kernel_dir

SRC = r"""
#include "im_config.h"
#include "im_types.h"
#include "im_dda.cl"
__kernel void t_dda(__global const float4 *ro, __global const float4 *rd, const float size,
                    const int4 dims, const float tnear, const float tfar, const int maxn,
                    __global int4 *cells, __global float *tin, __global int *count)
{
    int k = get_global_id(0);
    im_ray_t r;
    r.o = ro[k].xyz;
    r.d = rd[k].xyz;
    float t0 = tnear, t1 = tfar;
    int n = 0;
    if (im_clip_box(r, (float3)(0.0f), convert_float3(dims.xyz) * size, &t0, &t1)) {
        im_dda_t s;
        int3 lo = (int3)(0), hi = dims.xyz - 1;
        im_dda_init(&s, r, t0, size, lo, hi);
        for (int g = 0; g < maxn; ++g) {
            float te = fmin(im_dda_exit(&s), t1);
            cells[k * maxn + n] = (int4)(s.cell, 0);
            tin[k * maxn + n] = s.t;
            n++;
            if (te >= t1 || !im_dda_step(&s, lo, hi)) break;
        }
    }
    count[k] = n;
}
"""

DIMS = (5, 4, 6)
SIZE = 0.5
MAXN = 64


@pytest.fixture(scope="module")
def dda(renderer):
    prg = cl.Program(renderer.ctx, SRC).build(options=[f"-I{kernel_dir()}"])
    return renderer, cl.Kernel(prg, "t_dda")


def run_dda(dda, o: np.ndarray, d: np.ndarray) -> list[tuple[list[tuple[int, int, int]], list]]:
    r, kern = dda
    n = o.shape[0]
    o4 = np.zeros((n, 4), np.float32)
    d4 = np.zeros((n, 4), np.float32)
    o4[:, :3], d4[:, :3] = o, d
    mf = cl.mem_flags
    bo = cl.Buffer(r.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=o4)
    bd = cl.Buffer(r.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=d4)
    cells = np.zeros((n * MAXN, 4), np.int32)
    tin = np.zeros(n * MAXN, np.float32)
    count = np.zeros(n, np.int32)
    bc = cl.Buffer(r.ctx, mf.WRITE_ONLY, cells.nbytes)
    bt = cl.Buffer(r.ctx, mf.WRITE_ONLY, tin.nbytes)
    bn = cl.Buffer(r.ctx, mf.WRITE_ONLY, count.nbytes)
    import pyopencl.cltypes as clt

    kern(
        r.queue,
        (n,),
        None,
        bo,
        bd,
        np.float32(SIZE),
        clt.make_int4(*DIMS, 0),
        np.float32(0),
        np.float32(1e30),
        np.int32(MAXN),
        bc,
        bt,
        bn,
    )
    cl.enqueue_copy(r.queue, cells, bc)
    cl.enqueue_copy(r.queue, tin, bt)
    cl.enqueue_copy(r.queue, count, bn)
    out = []
    for k in range(n):
        c = cells[k * MAXN : k * MAXN + count[k], :3]
        out.append(
            ([tuple(int(v) for v in x) for x in c], list(tin[k * MAXN : k * MAXN + count[k]]))
        )
    return out


def brute_force(
    o: np.ndarray, d: np.ndarray, strict: bool = False
) -> dict[tuple[int, int, int], tuple[float, float]]:
    """Every cell the ray (t >= 0) meets, with its [t_in, t_out], by slab tests in float64.
    strict: a ray parallel to an axis must lie strictly inside that slab (not on a face)."""
    o = o.astype(np.float64)
    d = d.astype(np.float64)
    found = {}
    for x in range(DIMS[0]):
        for y in range(DIMS[1]):
            for z in range(DIMS[2]):
                lo = np.array([x, y, z]) * SIZE
                hi = lo + SIZE
                t0, t1 = 0.0, np.inf
                ok = True
                for a in range(3):
                    if d[a] == 0:
                        inside = lo[a] < o[a] < hi[a] if strict else lo[a] <= o[a] <= hi[a]
                        if not inside:
                            ok = False
                        continue
                    ta, tb = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
                    t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
                if ok and t1 >= t0:
                    found[(x, y, z)] = (t0, t1)
    return found


def check(dda, o: np.ndarray, d: np.ndarray) -> None:
    d = d / np.linalg.norm(d)
    o32, d32 = o.astype(np.float32), d.astype(np.float32)
    d32[np.abs(d32) < 1e-30] = 0.0  # the kernel's IM_DIR_EPS: denormal components are +-0
    ((cells, tins),) = run_dda(dda, o32[None], d32[None])
    ref = brute_force(o32, d32)
    tol = 1e-4 * SIZE
    # A ray lying in a face plane may walk the cells on either side (the interpolant agrees on
    # the face), so only cells whose interior it crosses are required.
    must = {c for c, (a, b) in brute_force(o32, d32, strict=True).items() if b - a > tol}
    # every cell crossed with positive length is visited, and nothing outside the ray's path
    assert must <= set(cells), (must - set(cells), o32.tolist(), d32.tolist(), cells)
    # a cell off the path may only be a zero-length visit at a float32 tie of two faces (the
    # ray passing within rounding of an edge)
    for k, c in enumerate(cells):
        if c not in ref:
            assert k + 1 < len(cells) and tins[k + 1] - tins[k] < tol, (
                c,
                o32.tolist(),
                d32.tolist(),
            )
    assert len(cells) == len(set(cells)), "a cell was visited twice"
    # in increasing t
    assert all(b >= a - 1e-5 for a, b in zip(tins, tins[1:])), tins
    for c, t in zip(cells, tins):
        if c in must:
            assert abs(t - ref[c][0]) < 1e-4, (c, t, ref[c])
    # the cells visited cover the ray's whole path through the box, without gaps
    if ref:
        t_first = min(a for a, _ in ref.values())
        assert abs(tins[0] - t_first) < 1e-4


coord = st.floats(-1.0, 4.0, allow_nan=False, width=32)
comp = st.one_of(st.floats(-1, 1, allow_nan=False, width=32), st.sampled_from([0.0, -0.0]))


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(o=st.tuples(coord, coord, coord), d=st.tuples(comp, comp, comp))
def test_dda_matches_brute_force(dda, o, d):
    d = np.array(d, dtype=np.float64)
    if np.linalg.norm(d) < 1e-3:
        return
    check(dda, np.array(o), d)


@pytest.mark.parametrize("axis", [0, 1, 2])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_axis_aligned_rays_both_ways(dda, axis, sign):
    o = np.array([1.2, 1.3, 1.1])
    o[axis] = -1.0 if sign > 0 else 5.0
    d = np.zeros(3)
    d[axis] = sign
    check(dda, o, d)


def test_ray_starting_on_grid_lines_and_negative_zero(dda):
    # origin exactly on a face, an edge and a corner; direction components of -0.0
    for o in ([1.0, 0.5, 1.5], [1.0, 1.0, 0.7], [1.0, 1.0, 1.0]):
        for d in ([1, -0.0, 0.3], [-1, 0.2, -0.0], [-0.0, -0.0, 1], [0.5, 0.5, 0.5]):
            check(dda, np.array(o), np.array(d, dtype=np.float64))


def test_miss_visits_nothing(dda):
    ((cells, _),) = run_dda(
        dda, np.array([[-1, -1, -1]], np.float32), np.array([[-1, 0, 0]], np.float32)
    )
    assert cells == []
