"""The bounds segment tracing rests on (kernels/im_segment.cl `im_segment_bounds`): over any
segment inside one vertex bin, |F(t) - F(s)| <= L |t - s| and |F''| <= M, checked against dense
float64 samples of the true field (every falloff, noise on and off, negative strengths, far from
the origin). A bound that is too small lets a step jump over a crossing: the one way segment
tracing, and the grid's no-miss mode, can miss. Perlin's own second-derivative constants
(noise.PERLIN_CURV_AA/AB) are checked against finite differences of the float64 noise."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pyopencl as cl
import pytest
from isomarch.server.render import prep as P
from isomarch.server.render.grid import field_args
from isomarch.server.render.reference import field_value
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import BRICK, KernelSpec, kernel_dir

SRC = r"""
#include "im_entry.cl"
__kernel void t_lip(IM_FIELD_ARGS, __global const float4 *o, __global const float4 *d,
                    __global const float2 *seg, __global float2 *out, __global int *bins)
{
    int k = get_global_id(0);
    IM_FIELD_FILL(fld);
    im_ray_t r;
    r.o = o[k].xyz;
    r.d = d[k].xyz;
    int bin;
    float t_exit = im_bin_exit(&fld, r, seg[k].x, &bin);
    float t1 = fmin(seg[k].y, t_exit);
    bins[k] = t1 > seg[k].x ? bin : -1;
    out[k] = im_segment_bounds(&fld, bin, r, seg[k].x, t1);
    out[k] = t1 > seg[k].x ? out[k] : (float2)(-1.0f);
    if (t1 > seg[k].x) ((__global float2 *)seg)[k].y = t1;
}
"""

NOISE = {"amplitude": 0.4, "frequency": 2.0, "octaves": 3, "offset": [0.3, -1.2, 2.0]}
CASES = {
    "soft": ("soft", False, 0.0),
    "linear+noise": ("linear", True, 0.0),
    "wyvill@1e5": ("wyvill", False, 1e5),
    "blinn+noise@1e7": ("blinn", True, 1e7),
    "inverse_square": ("inverse_square", False, 0.0),
}


def _scene(falloff: str, noise: bool, offset: float) -> Scene:
    rng = np.random.default_rng(4)
    n = 10
    doc = {
        "mesh": {
            "vertices": (rng.uniform(-1, 1, (n, 3)) + offset).tolist(),
            "radius": rng.uniform(0.3, 0.8, n).tolist(),
            "strength": np.concatenate([rng.uniform(0.3, 1.0, n - 3), [-1.0, -0.3, 0.6]]).tolist(),
        },
        "field": {"falloff": falloff, "threshold": 0.3, "sharpness": 3.0},
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 8,
                   "height": 8},
    }
    if noise:
        doc["field"]["noise"] = NOISE
    return Scene.model_validate(doc)


@pytest.mark.parametrize("case", list(CASES))
def test_lipschitz_bound_holds_on_dense_samples(renderer, case):
    falloff, noise, offset = CASES[case]
    scene = _scene(falloff, noise, offset)
    # segment's program has im_segment.cl
    spec = replace(KernelSpec.for_scene(scene), method="segment", no_miss=False)
    prep = P.prepare_field(scene)
    lat = P.make_lattice(prep.box_hi, 32, BRICK)
    bins = P.build_bins(prep, lat)
    fargs = field_args(renderer.dev, scene, spec, prep, bins)
    prg = cl.Program(renderer.ctx, SRC).build(options=[*spec.defines(), f"-I{kernel_dir()}"])
    rng = np.random.default_rng(9)
    n = 400
    o = np.zeros((n, 4), np.float32)
    d = np.zeros((n, 4), np.float32)
    o[:, :3] = rng.uniform(0, 1, (n, 3)) * prep.box_hi
    dirs = rng.normal(size=(n, 3))
    dirs[: n // 8, 1:] = 0.0  # some along an axis
    d[:, :3] = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    seg = np.zeros((n, 2), np.float32)
    seg[:, 1] = rng.uniform(0.01, 0.4, n) * float(np.max(prep.box_hi))
    out = np.empty((n, 2), np.float32)
    binsel = np.empty(n, np.int32)
    seg_buf = cl.Buffer(renderer.ctx, cl.mem_flags.READ_WRITE | cl.mem_flags.COPY_HOST_PTR,
                        hostbuf=seg)
    ob, bb = renderer.dev.out(out.nbytes), renderer.dev.out(binsel.nbytes)
    kern = cl.Kernel(prg, "t_lip")
    buf = renderer.dev.buf
    kern(renderer.queue, (n,), None, *fargs, buf(o), buf(d), seg_buf, ob, bb)
    cl.enqueue_copy(renderer.queue, out, ob)
    cl.enqueue_copy(renderer.queue, seg, seg_buf)
    checked = curved = 0
    worst = worst2 = 0.0
    for k in range(n):
        lip, m2 = float(out[k, 0]), float(out[k, 1])
        if lip < 0:
            continue
        ts = np.linspace(seg[k, 0], seg[k, 1], 401)
        h = ts[1] - ts[0]
        pts = o[k, :3].astype(np.float64) + ts[:, None] * d[k, :3].astype(np.float64)
        f = field_value(pts + prep.origin, scene)
        slope = np.max(np.abs(np.diff(f)) / np.diff(ts))
        # float32 rounding of F (2e-5 of its scale) over one sample spacing is not a slope
        scale = max(np.abs(f).max(), 0.3)
        noise_floor = 4e-5 * scale / h
        assert slope <= lip * (1 + 1e-3) + noise_floor, (k, slope, lip)
        worst = max(worst, slope / lip) if lip > 0 else worst
        checked += 1
        if falloff == "linear":
            # no term on the segment: F = 0 there, else linear's kinks admit no such bound
            assert m2 == (np.inf if lip > 0 else 0.0), (k, lip, m2)
            continue
        if not np.isfinite(m2):
            continue
        # second differences of the float64 samples: each is F'' somewhere in its two spacings
        curv = np.max(np.abs(f[2:] - 2 * f[1:-1] + f[:-2])) / h**2
        assert curv <= m2 * (1 + 1e-3) + 1e-9 * scale / h**2, (k, curv, m2)
        worst2 = max(worst2, curv / m2) if m2 > 0 else worst2
        curved += 1
    assert checked > n // 2
    assert worst > 0.02, "the bound should not be absurdly loose either"
    if falloff != "linear":
        assert curved > n // 2
        assert worst2 > 0.01, "the second-order bound should not be absurdly loose either"


def test_perlin_curvature_constants_bound_the_noise():
    """Dense finite differences of the float64 noise stay within PERLIN_CURV_AA (one axis twice)
    and PERLIN_CURV_AB (two axes) at random points, and come within 3x and 5x of them."""
    from isomarch.server.render.noise import PERLIN_CURV_AA, PERLIN_CURV_AB, perlin

    rng = np.random.default_rng(11)
    p = rng.uniform(-20, 20, (20000, 3))
    h = 1e-4
    e = np.eye(3) * h
    worst_aa = worst_ab = 0.0
    for a in range(3):
        faa = (perlin(p + e[a]) - 2 * perlin(p) + perlin(p - e[a])) / h**2
        worst_aa = max(worst_aa, float(np.abs(faa).max()))
        for b in range(a + 1, 3):
            fab = (perlin(p + e[a] + e[b]) - perlin(p + e[a] - e[b]) - perlin(p - e[a] + e[b])
                   + perlin(p - e[a] - e[b])) / (4 * h**2)
            worst_ab = max(worst_ab, float(np.abs(fab).max()))
    assert worst_aa <= PERLIN_CURV_AA, worst_aa
    assert worst_ab <= PERLIN_CURV_AB, worst_ab
    # measured 10.1 of 16.2 and 7.1 of 28.6: the mixed bound is the loose one
    assert worst_aa > PERLIN_CURV_AA / 3 and worst_ab > PERLIN_CURV_AB / 5, (worst_aa, worst_ab)


MONO_SRC = r"""
#include "im_entry.cl"
__kernel void t_mono(__global const float4 *in, __global float4 *out)
{
    int k = get_global_id(0);
    float4 a = in[k]; /* g, slope, m2, t_seg (t = 0) */
    out[k] = (float4)(im_monotone_reach(a.x, a.y, a.z, 0.0f, a.w),
                      im_safe_step2(a.x, a.y, a.z), 0.0f, 0.0f);
}
"""


def test_monotone_reach_brackets_the_only_root(renderer):
    """im_monotone_reach's [t, b]: every function with g, its slope at t and |g''| <= m2 has
    crossed 0 by b (the model's upper bound is <= 0 there), F' keeps its sign on [t, b]
    (m2 b < |slope|), and im_safe_step2's step stays short of any root; checked on random
    admissible functions (g'' drawn in [-m2, m2]) by dense sampling: exactly one root in
    [t, b], none before the safe step."""
    rng = np.random.default_rng(5)
    n = 2000
    g = rng.choice([-1, 1], n) * 10 ** rng.uniform(-4, 0, n)
    slope = -np.sign(g) * 10 ** rng.uniform(-1, 1, n)  # heading to 0
    slope[: n // 10] *= -1  # some heading away: no bracket
    m2 = 10 ** rng.uniform(-2, 3, n)
    t_seg = 10 ** rng.uniform(-2, 1, n)
    spec = KernelSpec.for_scene(_scene("soft", False, 0.0))
    spec = replace(spec, method="segment", no_miss=False)
    prg = cl.Program(renderer.ctx, MONO_SRC).build(options=[*spec.defines(), f"-I{kernel_dir()}"])
    inp = np.stack([g, slope, m2, t_seg], axis=1).astype(np.float32)
    out = np.empty((n, 4), np.float32)
    ob = renderer.dev.out(out.nbytes)
    cl.Kernel(prg, "t_mono")(renderer.queue, (n,), None, renderer.dev.buf(inp), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    g, slope, m2, t_seg = (inp[:, i].astype(np.float64) for i in range(4))
    b, safe = out[:, 0].astype(np.float64), out[:, 1].astype(np.float64)
    leaps = b > 0
    assert leaps.sum() > n // 10 and (~leaps).sum() > n // 10
    u = np.where(g > 0, slope, -slope)
    assert np.all(u[leaps] < 0) and np.all(b[leaps] <= t_seg[leaps])
    assert np.all(m2[leaps] * b[leaps] < -u[leaps])
    assert np.all(np.abs(g) + u * b + m2 * b**2 / 2 <= 1e-6 * np.abs(g) + 1e-12, where=leaps)
    for k in np.flatnonzero(leaps)[:200]:
        h = np.linspace(0.0, b[k], 2001)
        for _ in range(3):
            # an admissible g: g'' piecewise constant in [-m2, m2]
            g2 = rng.uniform(-m2[k], m2[k], h.size - 1)
            d1 = slope[k] + np.concatenate([[0.0], np.cumsum(g2 * np.diff(h))])
            val = g[k] + np.concatenate([[0.0], np.cumsum((d1[:-1] + d1[1:]) / 2 * np.diff(h))])
            changes = np.flatnonzero(np.sign(val[1:]) != np.sign(val[:-1]))
            assert changes.size == 1, (k, changes.size)
            assert h[changes[0] + 1] >= min(safe[k], b[k]) * (1 - 1e-4), k
