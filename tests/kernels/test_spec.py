"""Kernel specialization: a feature the scene does not use is not compiled in."""

from __future__ import annotations

import pyopencl as cl
from isomarch.server.render.scene import Channel, Falloff, Scene
from isomarch.server.render.spec import KernelSpec

DOC = {
    "mesh": {"vertices": [[0, 0, 0]], "radius": 1.0},
    "field": {"falloff": "soft", "threshold": 0.3},
    "camera": {
        "position": [0, 0, 4],
        "look_at": [0, 0, 0],
        "fov_y_deg": 40,
        "width": 8,
        "height": 8,
    },
}


def arg_names(kernel: cl.Kernel) -> list[str]:
    return [kernel.get_arg_info(i, cl.kernel_arg_info.NAME) for i in range(kernel.num_args)]


def test_spec_from_scene():
    s = Scene.model_validate(DOC)
    spec = KernelSpec.for_scene(s)
    assert spec == KernelSpec(falloff=Falloff.soft, noise=False, method="grid", no_miss=True)
    noisy = Scene.model_validate(
        {
            **DOC,
            "field": {**DOC["field"], "noise": {"amplitude": 0.2, "frequency": 2}},
            "render": {"channels": ["N", "P"]},
        }
    )
    ns = KernelSpec.for_scene(noisy)
    assert ns.noise and ns.normals and ns.positions and not ns.cost
    assert hash(ns) != hash(spec)
    # zero amplitude multiplies by exactly 1: no noise code either
    flat = Scene.model_validate(
        {**DOC, "field": {**DOC["field"], "noise": {"amplitude": 0.0, "frequency": 2}}}
    )
    assert not KernelSpec.for_scene(flat).noise


def test_no_miss_auto_is_on_except_for_inverse_square_clouds():
    def spec(falloff: str, n: int, **grid) -> KernelSpec:
        verts = [[0.1 * i, 0.0, 0.0] for i in range(n)]
        doc = {**DOC, "mesh": {**DOC["mesh"], "vertices": verts, "radius": 0.5},
               "field": {**DOC["field"], "falloff": falloff}, "render": {"grid": grid}}
        return KernelSpec.for_scene(Scene.model_validate(doc))

    assert spec("soft", 1000).no_miss and spec("blinn", 1000).no_miss
    assert spec("inverse_square", 16).no_miss and not spec("inverse_square", 17).no_miss
    assert spec("inverse_square", 1000, no_miss=True).no_miss
    assert not spec("soft", 3, no_miss=False).no_miss
    march = Scene.model_validate({**DOC, "render": {"method": "march"}})
    assert not march.no_miss and not KernelSpec.for_scene(march).no_miss


def test_unused_noise_and_channels_are_absent(renderer):
    bare = renderer.programs.get(KernelSpec(falloff=Falloff.soft, noise=False, method="grid"))
    full = renderer.programs.get(
        KernelSpec(
            falloff=Falloff.soft,
            noise=True,
            method="grid",
            normals=True,
            positions=True,
            distance=True,
            cost=True,
        )
    )
    bare_args = arg_names(bare.kernels["im_render_grid"])
    full_args = arg_names(full.kernels["im_render_grid"])
    for name in ("noise_off", "noise_amp", "out_n", "out_p", "out_t", "out_cost"):
        assert name not in bare_args
        assert name in full_args


def test_methods_compile_only_their_kernels(renderer):
    march = renderer.programs.get(KernelSpec(falloff=Falloff.blinn, noise=False, method="march"))
    names = march.program.get_info(cl.program_info.KERNEL_NAMES).split(";")
    assert "im_render_march" in names and "im_render_grid" not in names
    assert "im_eval_corners" not in names


def test_programs_are_built_once(renderer):
    spec = KernelSpec(falloff=Falloff.wyvill, noise=False, method="grid")
    a = renderer.programs.get(spec)
    b = renderer.programs.get(spec)
    assert a is b
    assert a.kernels["im_render_grid"] is b.kernels["im_render_grid"]


def test_channels_select_code():
    s = Scene.model_validate({**DOC, "render": {"channels": ["cost", "N", "N"]}})
    assert s.render.channels == [Channel.N, Channel.cost]
