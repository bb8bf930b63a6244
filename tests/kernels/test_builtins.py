"""kernels/im_builtins.h: the inline forms of fmin, fmax, fabs, sqrt, select, dot, clamp, min,
max and all give the OpenCL library's results, bit for bit, on special values (zeros of both
signs, denormals, infinities, NaNs, the float32 extremes) and random ones."""

from __future__ import annotations

import itertools

import numpy as np
import pyopencl as cl
import pytest
from isomarch.server.render.spec import kernel_dir

SRC = r"""
#include "im_config.h"
__kernel void t_ops(__global const float4 *a, __global const float4 *b,
                    __global const int4 *ia, __global const int4 *ib,
                    __global float *f, __global int *k, __global int *inline_on)
{
    int i = get_global_id(0);
    float4 x = a[i], y = b[i];
    int4 u = ia[i], v = ib[i];
    __global float *o = f + (size_t)i * 24;
    __global int *p = k + (size_t)i * 8;
    float3 m3 = fmin(x.xyz, y.xyz), M3 = fmax(x.xyz, y.xyz), a3 = fabs(x.xyz);
    float3 s3 = select(x.xyz, y.xyz, x.xyz < y.xyz);
    float3 c3 = clamp(x.xyz, 0.0f, 1.0f);
    o[0] = fmin(x.x, y.x); o[1] = fmax(x.x, y.x); o[2] = fabs(x.x); o[3] = sqrt(x.x);
    o[4] = m3.x; o[5] = m3.y; o[6] = m3.z; o[7] = M3.x; o[8] = M3.y; o[9] = M3.z;
    o[10] = a3.x; o[11] = a3.y; o[12] = a3.z; o[13] = s3.x; o[14] = s3.y; o[15] = s3.z;
    o[16] = dot(x.xyz, y.xyz); o[17] = clamp(x.x, fmin(y.x, y.y), fmax(y.x, y.y));
    o[18] = c3.x; o[19] = c3.y; o[20] = c3.z; o[21] = select(x.w, y.w, (int)(x.w < y.w));
    o[22] = fmin(x.w, 2.0f); o[23] = fmax(0.0f, x.w);
    int3 ci = clamp(u.xyz, min(v.xyz, u.www), max(v.xyz, u.www));
    int3 mi = min(u.xyz, v.xyz), Mi = max(u.xyz, v.xyz);
    p[0] = ci.x; p[1] = ci.y; p[2] = ci.z; p[3] = mi.x; p[4] = Mi.y;
    p[5] = all(u.xyz < v.xyz); p[6] = all(u.xyz >= (int3)(0)); p[7] = max(u.w, 1);
#ifdef IM_INLINE_BUILTINS
    if (i == 0) *inline_on = 1;
#else
    if (i == 0) *inline_on = 0;
#endif
}
"""

SPECIAL = np.array(
    [0.0, -0.0, 1.0, -1.0, 0.5, 1e-40, -1e-40, 1.4e-45, 3.4028235e38, -3.4028235e38,
     np.inf, -np.inf, np.nan, 1e-30, 2.0, 0.999999940],
    dtype=np.float32,
)


def inputs() -> tuple[np.ndarray, ...]:
    """Every ordered pair of special values in each lane, and random values."""
    pairs = np.array(list(itertools.product(SPECIAL, SPECIAL)), dtype=np.float32)
    rng = np.random.default_rng(7)
    n_rand = 1024
    a = np.empty((pairs.shape[0] + n_rand, 4), np.float32)
    b = np.empty_like(a)
    for lane in range(4):
        # each lane its own shuffle of the pairs, so the lanes' specials meet in every mix
        perm = rng.permutation(pairs.shape[0])
        a[: pairs.shape[0], lane], b[: pairs.shape[0], lane] = pairs[perm, 0], pairs[perm, 1]
    a[pairs.shape[0]:] = rng.normal(0, 10, (n_rand, 4)) * 10.0 ** rng.integers(-30, 30, (n_rand, 4))
    b[pairs.shape[0]:] = rng.normal(0, 10, (n_rand, 4))
    ia = rng.integers(-2**31, 2**31 - 1, a.shape, dtype=np.int64).astype(np.int32)
    ib = rng.integers(-100, 100, a.shape).astype(np.int32)
    ia[:64] = rng.integers(-3, 3, (64, 4))
    return a, b, ia, ib


def run(renderer, options: list[str], data) -> tuple[np.ndarray, np.ndarray, int]:
    prg = cl.Program(renderer.ctx, SRC).build(options=[f"-I{kernel_dir()}", *options])
    a, b, ia, ib = data
    n = a.shape[0]
    mf = cl.mem_flags
    bufs = [cl.Buffer(renderer.ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=x)
            for x in (a, b, ia, ib)]
    f = np.zeros(n * 24, np.float32)
    k = np.zeros(n * 8, np.int32)
    flag = np.full(1, -1, np.int32)
    bf, bk = (cl.Buffer(renderer.ctx, mf.WRITE_ONLY, x.nbytes) for x in (f, k))
    bflag = cl.Buffer(renderer.ctx, mf.READ_WRITE | mf.COPY_HOST_PTR, hostbuf=flag)
    cl.Kernel(prg, "t_ops")(renderer.queue, (n,), None, *bufs, bf, bk, bflag)
    for host, dev in ((f, bf), (k, bk), (flag, bflag)):
        cl.enqueue_copy(renderer.queue, host, dev)
    return f.reshape(n, 24), k.reshape(n, 8), int(flag[0])


@pytest.fixture(scope="module")
def both(renderer):
    data = inputs()
    return run(renderer, [], data), run(renderer, ["-DIM_LIBRARY_BUILTINS=1"], data)


def test_pocl_takes_the_inline_forms(pocl):
    """On PoCL the kernels get the inline forms (otherwise this file tests nothing there)."""
    assert run(pocl, [], inputs())[2] == 1


def test_library_option_keeps_the_library(renderer):
    assert run(renderer, ["-DIM_LIBRARY_BUILTINS=1"], inputs())[2] == 0


def test_float_results_bit_for_bit(both):
    (fi, _, _), (fl, _, _) = both
    nan_i, nan_l = np.isnan(fi), np.isnan(fl)
    assert np.array_equal(nan_i, nan_l), np.argwhere(nan_i != nan_l)[:10]
    bits_i, bits_l = fi.view(np.uint32), fl.view(np.uint32)
    differ = (bits_i != bits_l) & ~nan_i
    assert not differ.any(), [
        (int(r), int(c), float(fi[r, c]), float(fl[r, c])) for r, c in np.argwhere(differ)[:10]
    ]


def test_int_results(both):
    (_, ki, _), (_, kl, _) = both
    assert np.array_equal(ki, kl), np.argwhere(ki != kl)[:10]
