"""The grid walk carries the ray's side out of an alive cell (kernels/im_entry.cl
`im_grid_brick`): when the interpolant's exit value rounds to T at the face of the next cell,
which lies wholly inside, the change of side on that face is the crossing. Forgetting the side
after an alive cell (the ray adopting the next cell's side without a crossing) loses it: the
README pixel that returned the exit surface. The brick is synthetic, so the case does not rest
on a rounding coincidence of some scene: cell A's corners are -1 at x = 0 and 1e-9 at x = 1
(1 + 1e-9 is 1 in float32, so the interpolant along the ray reaches exactly 0 at the face and
never crosses inside A), every other corner is +1."""

from __future__ import annotations

import numpy as np
import pyopencl as cl
from isomarch.server.render import prep as P
from isomarch.server.render.grid import field_args
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import BRICK, MASK_WORDS, KernelSpec, kernel_dir

SRC = r"""
#include "im_entry.cl"
__kernel void t_carry(IM_FIELD_ARGS, __global const float *corners, __global const uint *masks,
                      const float4 o, const float cell, __global float *out)
{
    IM_FIELD_FILL(fld);
    im_ray_t r;
    r.o = o.xyz;
    r.d = (float3)(1.0f, 0.0f, 0.0f);
    im_dda_t bd;
    im_dda_init(&bd, r, 0.0f, cell * IM_BRICK, (int3)(0), (int3)(0));
    int in = -1, cost = 0;
    im_seg_state_t seg;
    seg.t = -INFINITY;
    float4 gn = (float4)(0.0f);
    out[0] = im_grid_brick(&fld, r, &bd, IM_BRICK * cell - o.x, corners, masks, cell, 0.0f, 8,
                           0, &in, &seg, &gn, &cost);
}
"""


def _program(renderer):
    # a far, tiny vertex: F = 0 along the test ray, so a graze probe finds nothing
    scene = Scene.model_validate({
        "mesh": {"vertices": [[0.0, 0.0, 0.0]], "radius": 0.05},
        "field": {"falloff": "soft", "threshold": 0.3},
        "camera": {"position": [0, 0, 5], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 8,
                   "height": 8},
        "render": {"grid": {"no_miss": False}},  # the interpolant's walk, what this tests
    })
    spec = KernelSpec.for_scene(scene)
    prep = P.prepare_field(scene)
    bins = P.build_bins(prep, P.make_lattice(prep.box_hi, 16, BRICK))
    fargs = field_args(renderer.dev, scene, spec, prep, bins)
    prg = cl.Program(renderer.ctx, SRC).build(options=[*spec.defines(), f"-I{kernel_dir()}"])
    return prg, fargs


def _hit(renderer, prg, fargs, face_value: float) -> float:
    e = BRICK + 1
    c = np.ones((e, e, e), np.float32)  # [z, y, x]
    c[0:2, 0:2, 0] = -1.0
    c[0:2, 0:2, 1] = face_value
    buf = renderer.dev.buf
    masks_dev = renderer.dev.out(4 * 2 * MASK_WORDS)
    alive_dev = renderer.dev.out(1)
    corners_dev = buf(c.ravel())
    cl.Kernel(prg, "im_alive_bricks")(renderer.queue, (1,), None, corners_dev, np.int32(1),
                                      alive_dev, masks_dev)
    cell = 1.0
    out = np.empty(1, np.float32)
    ob = renderer.dev.out(4)
    o = np.array([0.5, 0.5, 0.5, 0.0], np.float32)  # in cell A, halfway to its face x = 1
    cl.Kernel(prg, "t_carry")(renderer.queue, (1,), None, *fargs, corners_dev, masks_dev,
                              o, np.float32(cell), ob)
    cl.enqueue_copy(renderer.queue, out, ob)
    return float(out[0])


def test_a_crossing_on_the_face_after_an_alive_cell_is_the_hit(renderer):
    prg, fargs = _program(renderer)
    # the interpolant reaches T exactly at the face; the next cell is inside: the hit is there
    assert abs(_hit(renderer, prg, fargs, 1e-9) - 0.5) < 1e-6
    # a face value that float32 keeps: the interpolant crosses inside A, just before the face
    t = _hit(renderer, prg, fargs, 1e-3)
    assert 0.49 < t < 0.5
