"""A rendered frame written as EXR and read back with the OpenEXR bindings: channels, types,
windows, header matrices and render statistics."""

from __future__ import annotations

import numpy as np
from isomarch.server.render.exr import camera_matrices, decode_exr
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL

DOC = {**MINIMAL, "camera": {**MINIMAL["camera"], "width": 64, "height": 48}}


def test_default_channels_only(renderer):
    frame = renderer.render(Scene.model_validate(DOC))
    header, ch = decode_exr(frame.to_exr())
    assert sorted(ch) == ["A", "B", "G", "R", "Z"]
    assert ch["R"].dtype == np.float16 and ch["Z"].dtype == np.float32
    assert ch["A"].shape == (48, 64)
    np.testing.assert_array_equal(ch["Z"], frame.channels["Z"])
    np.testing.assert_allclose(ch["R"].astype(np.float32), frame.channels["R"], atol=1e-3)
    lo, hi = header["dataWindow"]
    assert tuple(lo) == (0, 0) and tuple(hi) == (63, 47)
    assert tuple(header["displayWindow"][1]) == (63, 47)
    assert "ZIP" in str(header["compression"]).upper()


def test_requested_channels_and_header(renderer):
    scene = Scene.model_validate({**DOC, "render": {"channels": ["N", "P", "T", "cost"]}})
    frame = renderer.render(scene)
    header, ch = decode_exr(frame.to_exr())
    assert {"N.X", "N.Y", "N.Z", "P.X", "P.Y", "P.Z", "T", "cost"} <= set(ch)
    for name in ("N.X", "P.Y", "T", "cost"):
        assert ch[name].dtype == np.float32
    hit = ch["A"] > 0.5
    n = np.stack([ch["N.X"], ch["N.Y"], ch["N.Z"]], -1)[hit]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    w2c, w2ndc = camera_matrices(scene.camera)
    np.testing.assert_allclose(header["worldToCamera"], w2c, atol=1e-6)
    np.testing.assert_allclose(header["worldToNDC"], w2ndc, atol=1e-6)
    assert header["isomarch/method"] == "grid"
    assert header["isomarch/corners_evaluated"] == frame.stats["corners_evaluated"]


def test_a_rendered_frame_names_its_software_and_colour_space(renderer):
    header, _ = decode_exr(renderer.render(Scene.model_validate(DOC)).to_exr())
    assert header["software"].startswith("isomarch ")
    assert header["colorInteropID"] == "lin_rec709_scene"
    assert len(header["chromaticities"]) == 8
