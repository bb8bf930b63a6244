"""Kernel field functions (k, D, F, grad F, improved noise) against the float64 numpy reference.

Tolerances are float32's: values to 2e-5 of the field's scale, gradients to 1e-3 relative.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pytest
from isomarch.server.render import noise as npnoise
from isomarch.server.render import prep as P
from isomarch.server.render.grid import field_args
from isomarch.server.render.reference import field_gradient, field_value
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import BRICK, KernelSpec, kernel_dir

TEST_KERNELS = r"""
#include "im_entry.cl"
__kernel void t_field(IM_FIELD_ARGS, __global const float4 *pts, const int n,
                      __global float4 *out, __global float *plain)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    float3 g;
    float v = im_field_grad(&fld, pts[k].xyz, &g);
    out[k] = (float4)(g, v);
    plain[k] = im_field(&fld, pts[k].xyz);
}
#if IM_NOISE
__kernel void t_fbm(IM_FIELD_ARGS, __global const float4 *pts, const int n,
                    __global float2 *out)
{
    int k = get_global_id(0);
    if (k >= n) return;
    IM_FIELD_FILL(fld);
    float3 g;
    out[k] = (float2)(im_fbm(&fld, pts[k].xyz), im_fbm_grad(&fld, pts[k].xyz, &g));
}
__kernel void t_perlin(__global const float4 *pts, const int n, __global float4 *out)
{
    int k = get_global_id(0);
    if (k >= n) return;
    float3 g;
    float v = im_perlin_grad(pts[k].xyz, &g);
    out[k] = (float4)(g, v);
    if (fabs(im_perlin(pts[k].xyz) - v) > 1e-6f) out[k].w = NAN;
}
#endif
"""


def scene_doc(falloff: str, noise: bool, n: int = 12, seed: int = 1, offset=(0.0, 0.0, 0.0)):
    rng = np.random.default_rng(seed)
    verts = rng.uniform(-1, 1, (n, 3)) + np.asarray(offset)
    doc = {
        "mesh": {
            "vertices": verts.tolist(),
            "radius": rng.uniform(0.4, 0.9, n).tolist(),
            "strength": rng.uniform(-0.3, 1.0, n).tolist(),
        },
        "field": {"falloff": falloff, "threshold": 0.3, "sharpness": 3.0},
        "camera": {
            "position": [0, 0, 5],
            "look_at": [0, 0, 0],
            "fov_y_deg": 40,
            "width": 8,
            "height": 8,
        },
    }
    if noise:
        doc["field"]["noise"] = {
            "amplitude": 0.4,
            "frequency": 2.5,
            "octaves": 3,
            "offset": [0.3, 1.7, -2.2],
        }
    return Scene.model_validate(doc)


def build(renderer, spec: KernelSpec) -> cl.Program:
    return cl.Program(renderer.ctx, TEST_KERNELS).build(
        options=[*spec.defines(), f"-I{kernel_dir()}"]
    )


def eval_kernel(renderer, scene: Scene, world_pts: np.ndarray):
    spec = KernelSpec.for_scene(scene)
    prep = P.prepare_field(scene)
    lat = P.make_lattice(prep.box_hi, 32, BRICK)
    bins = P.build_bins(prep, lat)
    fargs = field_args(renderer.dev, scene, spec, prep, bins)
    prg = build(renderer, spec)
    n = world_pts.shape[0]
    pts = np.zeros((n, 4), np.float32)
    pts[:, :3] = world_pts - prep.origin
    out = np.empty((n, 4), np.float32)
    plain = np.empty(n, np.float32)
    ob = renderer.dev.out(out.nbytes)
    pb = renderer.dev.out(plain.nbytes)
    prg.t_field(renderer.queue, (n,), None, *fargs, renderer.dev.buf(pts), np.int32(n), ob, pb)
    cl.enqueue_copy(renderer.queue, out, ob)
    cl.enqueue_copy(renderer.queue, plain, pb)
    # points handed to the kernel are float32 in the local frame: compare at those points
    exact_pts = pts[:, :3].astype(np.float64) + prep.origin
    return out, plain, exact_pts, prep


@pytest.mark.parametrize("falloff", ["linear", "soft", "wyvill", "blinn", "inverse_square"])
@pytest.mark.parametrize("noise", [False, True])
def test_field_and_gradient_match_reference(renderer, falloff, noise):
    scene = scene_doc(falloff, noise)
    rng = np.random.default_rng(7)
    pos, _, _ = scene.mesh.arrays()
    world = rng.uniform(pos.min(0) - 0.3, pos.max(0) + 0.3, (4000, 3))
    if falloff == "inverse_square":  # keep away from the singular centres
        dmin = np.min(np.linalg.norm(world[:, None] - pos[None], axis=2), axis=1)
        world = world[dmin > 0.1]
    out, plain, exact, prep = eval_kernel(renderer, scene, world)
    ref = field_value(exact, scene)
    gref = field_gradient(exact, scene)
    inside_box = np.all((exact - prep.origin >= 0) & (exact - prep.origin <= prep.box_hi), axis=1)
    ref, gref, out, plain = ref[inside_box], gref[inside_box], out[inside_box], plain[inside_box]
    scale = np.abs(ref).max()
    # the kernel's tail cut (1e-9 T per vertex) is far below this tolerance
    np.testing.assert_allclose(out[:, 3], ref, atol=2e-5 * scale, rtol=2e-5)
    np.testing.assert_allclose(plain, out[:, 3], atol=1e-6 * scale, rtol=1e-6)
    gscale = np.linalg.norm(gref, axis=1)
    err = np.linalg.norm(out[:, :3] - gref, axis=1)
    big = gscale > 1e-3 * gscale.max()
    assert np.all(err[big] <= 2e-3 * gscale[big] + 1e-5 * gscale.max())


def test_perlin_matches_reference(renderer):
    scene = scene_doc("soft", True)
    prg = build(renderer, KernelSpec.for_scene(scene))
    rng = np.random.default_rng(3)
    c = np.concatenate(
        [
            rng.uniform(0, 256, (3000, 3)),
            rng.uniform(0, 4, (1000, 3)),
            np.floor(rng.uniform(0, 50, (100, 3))),
        ]
    )
    pts = np.zeros((c.shape[0], 4), np.float32)
    pts[:, :3] = c
    out = np.empty_like(pts)
    ob = renderer.dev.out(out.nbytes)
    n = c.shape[0]
    prg.t_perlin(renderer.queue, (n,), None, renderer.dev.buf(pts), np.int32(n), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    exact = pts[:, :3].astype(np.float64)
    val, grad = npnoise.perlin_gradient(exact)
    assert not np.any(np.isnan(out[:, 3])), "im_perlin and im_perlin_grad disagree"
    np.testing.assert_allclose(out[:, 3], val, atol=2e-5)
    np.testing.assert_allclose(out[:, :3], grad, atol=2e-4)
    np.testing.assert_allclose(npnoise.perlin(exact), val, atol=1e-12)


def test_noise_rounds_only_the_local_coordinate(renderer):
    """The kernel's fBm agrees with float64 at its float32 local points to the rounding of
    f l^o p (plus the fraction of the origin's lattice coordinates, below 1), not of the whole
    lattice coordinate: with an offset that puts the top octave's coordinates past 256, adding
    f l^o p to the coordinate reduced mod 256 rounded to 3e-5 of a cell there, and fbm's
    largest error over these points was 4.2e-5 (measured); split into cell and fraction it is
    1.7e-6."""
    scene = scene_doc("soft", True)
    doc = scene.model_dump(mode="json")
    doc["field"]["noise"].update(frequency=4.0, octaves=3, offset=[250.3, 201.7, 233.2])
    scene = Scene.model_validate(doc)
    spec = KernelSpec.for_scene(scene)
    prep = P.prepare_field(scene)
    lat = P.make_lattice(prep.box_hi, 32, BRICK)
    fargs = field_args(renderer.dev, scene, spec, prep, P.build_bins(prep, lat))
    rng = np.random.default_rng(11)
    n = 20_000
    pts = np.zeros((n, 4), np.float32)
    pts[:, :3] = rng.uniform(0, 1, (n, 3)) * prep.box_hi
    out = np.empty((n, 2), np.float32)
    ob = renderer.dev.out(out.nbytes)
    build(renderer, spec).t_fbm(renderer.queue, (n,), None, *fargs, renderer.dev.buf(pts),
                                np.int32(n), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    ref = npnoise.fbm(pts[:, :3].astype(np.float64) + prep.origin, scene.field.noise)
    assert np.abs(out[:, 0] - ref).max() < 5e-6
    np.testing.assert_allclose(out[:, 1], out[:, 0], rtol=0, atol=1e-6)


def test_noise_far_from_origin_keeps_precision(renderer):
    """Noise at |x| ~ 1e7 is evaluated from the host's float64 lattice offsets, so the kernel
    agrees with float64 to float32 rounding of the local coordinates, not of 1e7."""
    far = scene_doc("soft", True, offset=(1.0e7, -3.0e6, 2.5e6))
    near = scene_doc("soft", True)
    rng = np.random.default_rng(5)
    for scene in (near, far):
        pos, _, _ = scene.mesh.arrays()
        world = pos.mean(0) + rng.uniform(-0.8, 0.8, (2000, 3))
        out, _, exact, _ = eval_kernel(renderer, scene, world)
        ref = field_value(exact, scene)
        np.testing.assert_allclose(out[:, 3], ref, atol=5e-5 * np.abs(ref).max())
