"""Antialiasing (render.samples, render.adaptive; docs/field.md "Samples"): n x n strata-centre
sub-samples in the pixels whose 3x3 neighbourhood shows an edge, resolved into fractional
coverage, against a 16 x 16 supersampled float64 reference of coverage."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from isomarch.server.render import trace as T
from isomarch.server.render.device import RenderCancelled
from isomarch.server.render.estimate import SAMPLE_BAND, estimate
from isomarch.server.render.reference import render_reference
from isomarch.server.render.scene import Scene
from isomarch.server.render.spec import KernelSpec
from pydantic import ValidationError

from .helpers import MINIMAL

METHODS = ["grid", "march", "segment"]
ALL_CHANNELS = ["N", "P", "T", "cost"]
#: the reference's supersampling per axis
SUPER = 16


def _doc(width: int = 48, height: int = 36, fov: float = 20.0, **render) -> dict:
    """FIELD.md's minimal document, small, the camera closer in (more edge pixels)."""
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=width, height=height, fov_y_deg=fov)
    doc["render"] = render
    return doc


def _scene(**kw) -> Scene:
    size = {k: kw.pop(k) for k in ("width", "height", "fov") if k in kw}
    return Scene.model_validate(_doc(**size, **kw))


def test_samples_are_validated():
    for bad in (0, 9, 2.5):
        with pytest.raises(ValidationError) as exc:
            _scene(samples=bad)
        assert exc.value.errors()[0]["loc"] == ("render", "samples")
    s = _scene()
    assert s.render.samples == 1 and s.render.adaptive is True


@pytest.mark.parametrize("method", METHODS)
def test_one_sample_frame_is_the_pixel_pass_alone(renderer, method):
    """samples = 1 traces the pixel centres once and nothing else: no antialiasing stats, so
    the frame's EXR header (and its ETag) is what it was before render.samples existed, and A
    is 0 or 1."""
    one = renderer.render(_scene(method=method, channels=ALL_CHANNELS))
    assert not {"samples", "pixels_refined", "sample_rays", "refine_s"} & set(one.stats)
    assert (one.channels["A"] == 0).any() and (one.channels["A"] == 1).any()
    assert set(np.unique(one.channels["A"])) <= {0.0, 1.0}


@pytest.mark.parametrize("method", METHODS)
def test_sample_rays_at_the_pixel_centres_are_the_pixel_rays(renderer, method, monkeypatch):
    """The second pass told to put every sample at its pixel's centre reproduces the one-sample
    frame bit for bit: the kernels' list-of-positions prologue computes the very same ray."""
    def centres(pixels, width, n):
        xy = np.stack([pixels % width + 0.5, pixels // width + 0.5], axis=1)
        return np.repeat(xy, n * n, axis=0).astype(np.float32)

    one = renderer.render(_scene(method=method, channels=ALL_CHANNELS))
    monkeypatch.setattr(T, "sample_positions", centres)
    fixed = renderer.render(_scene(method=method, channels=ALL_CHANNELS, samples=2,
                                   adaptive=False))
    assert fixed.stats["pixels_refined"] == 48 * 36
    for name, ch in one.channels.items():
        want = 4 * ch if name == "cost" else ch  # four identical rays, their cost summed
        np.testing.assert_array_equal(fixed.channels[name], want, err_msg=name)


@pytest.mark.parametrize("method", METHODS)
def test_edges_get_fractional_coverage_and_the_rest_keeps_one_sample_values(renderer, method):
    one = renderer.render(_scene(method=method, channels=ALL_CHANNELS))
    aa = renderer.render(_scene(method=method, channels=ALL_CHANNELS, samples=4))
    a = aa.channels["A"]
    assert ((a > 0) & (a < 1)).sum() >= 20
    # coverage is a count of 16 samples
    np.testing.assert_array_equal(a * 16, np.round(a * 16))
    refined = T.edge_pixels(one.channels, _scene(method=method))
    assert aa.stats["pixels_refined"] == refined.sum() > 0
    assert aa.stats["sample_rays"] == 16 * refined.sum()
    assert refined.mean() < 0.5  # the point: most pixels are not refined
    for name in one.channels:
        np.testing.assert_array_equal(aa.channels[name][~refined], one.channels[name][~refined],
                                      err_msg=name)
    # every fractional pixel was refined; a refined one costs its first ray and its samples
    assert not ((a > 0) & (a < 1) & ~refined).any()
    extra = aa.channels["cost"][refined] - one.channels["cost"][refined]
    assert (extra >= 0).all() and extra.sum() > 0  # (a grid ray that misses the box costs 0)
    # premultiplied colour: RGB of a partly covered pixel is at most A times the brightest
    assert (aa.channels["R"] <= a * one.channels["R"].max() + 1e-6).all()
    # Z, T, N and P are one covered sample's: N a unit vector, Z the nearest of the samples
    cov = a > 0
    n = np.stack([aa.channels[f"N.{c}"] for c in "XYZ"], axis=-1)[cov]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-4)
    z_bg = _scene().render.z_background
    assert (aa.channels["Z"][~cov] == z_bg).all() and (aa.channels["Z"][cov] < z_bg).all()


def test_resolve_takes_the_nearest_covered_sample():
    """Four samples: a miss, a far hit, a near hit, a miss."""
    bg = 1e10
    samples = {
        "rgba": np.array([[0, 0, 0, 0], [0.8, 0.8, 0.8, 1], [0.4, 0.4, 0.4, 1], [0, 0, 0, 0]],
                         dtype=np.float32),
        "z": np.array([bg, 3.0, 2.0, bg], dtype=np.float32),
        "t": np.array([bg, 3.1, 2.1, bg], dtype=np.float32),
        "n": np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]], np.float32),
        "cost": np.array([5, 6, 7, 8], dtype=np.float32),
    }
    out = T.resolve(samples, 4)
    np.testing.assert_allclose(out["rgba"][0], [0.3, 0.3, 0.3, 0.5])
    assert out["z"][0] == 2.0 and out["t"][0] == np.float32(2.1)
    np.testing.assert_array_equal(out["n"][0], [0, 1, 0, 0])
    assert out["cost"][0] == 26
    miss = T.resolve({k: v[[0, 3, 0, 3]] for k, v in samples.items()}, 4)
    assert miss["rgba"][0, 3] == 0 and miss["z"][0] == bg and miss["t"][0] == bg


def test_sample_positions_are_the_strata_centres():
    xy = T.sample_positions(np.array([0, 7]), 5, 2)  # pixels (0, 0) and (2, 1)
    np.testing.assert_array_equal(
        xy,
        [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75],
         [2.25, 1.25], [2.75, 1.25], [2.25, 1.75], [2.75, 1.75]],
    )


@pytest.fixture(scope="module")
def supersampled() -> np.ndarray:
    """Covered fraction per pixel of the 32 x 24 test image: the float64 reference at 16x the
    resolution, box-filtered over 16 x 16 blocks (the image's pixels, split into strata whose
    centres the reference's rays go through)."""
    w, h = 32, 24
    big = Scene.model_validate(_doc(SUPER * w, SUPER * h))
    hit = render_reference(big).hit
    return hit.reshape(h, SUPER, w, SUPER).mean(axis=(1, 3))


@pytest.mark.parametrize("method", METHODS)
def test_adaptive_4x4_coverage_error_on_edges_is_far_below_one_samples(
    renderer, supersampled, method
):
    """Mean |A - A_ref| over the edge pixels (reference coverage strictly between 0 and 1, 88
    of the 32 x 24 image): measured on PoCL 0.209 with one sample, 0.022 to 0.023 with
    adaptive 4x4 (a ratio of 9.3 to 9.5 across grid, march and segment); asserted: a ratio of
    at least 5 and an error under 0.04. Adaptive and fixed 4x4 differ only off the edges: the
    same coverage everywhere (the refined pixels' samples are the same ones), colour within
    0.05 (a pixel inside the surface: its centre's shading against its 16 samples' mean)."""
    cov = supersampled
    edge = (cov > 0) & (cov < 1)
    assert edge.sum() >= 60
    frames = {
        key: renderer.render(_scene(width=32, height=24, method=method, samples=n, adaptive=ad))
        for key, (n, ad) in {"one": (1, True), "adaptive": (4, True), "fixed": (4, False)}.items()
    }
    err = {k: np.abs(f.channels["A"] - cov)[edge].mean() for k, f in frames.items()}
    assert err["one"] > 0.15
    assert err["adaptive"] < 0.04 and err["one"] / err["adaptive"] >= 5.0, err
    # no edge pixel went unrefined: the worst pixel anywhere is within 1/8 of the reference
    assert np.abs(frames["adaptive"].channels["A"] - cov).max() <= 0.125
    ad, fx = frames["adaptive"].channels, frames["fixed"].channels
    np.testing.assert_array_equal(ad["A"], fx["A"])
    for c in "RGB":
        assert np.abs(ad[c] - fx[c]).max() < 0.05, c
    assert frames["fixed"].stats["sample_rays"] == 16 * 32 * 24
    assert frames["adaptive"].stats["sample_rays"] < 0.4 * 16 * 32 * 24


def test_antialiased_frames_are_deterministic(renderer):
    scene = _scene(samples=4, channels=ALL_CHANNELS)
    a = renderer.render(scene)
    b = renderer.render(scene)
    for name in a.channels:
        np.testing.assert_array_equal(a.channels[name], b.channels[name], err_msg=name)
    assert a.to_exr() == b.to_exr()


def test_a_cancel_stops_the_antialiasing_pass(renderer):
    polls = []

    def cancel() -> bool:  # the pixel pass polls once (one band), then the second pass
        polls.append(1)
        return len(polls) >= 2

    with pytest.raises(RenderCancelled, match="antialiasing"):
        renderer.render(_scene(samples=4), cancel=cancel)


@pytest.mark.parametrize("adaptive", [True, False])
@pytest.mark.parametrize("method", ["grid", "march"])
def test_the_estimate_bounds_an_antialiased_frame(renderer, method, adaptive, monkeypatch):
    """The device memory the frame's render pass allocates (every buffer trace.py makes or
    uploads, counted as the device hands them out), with the prepared field it keeps, stays
    under the estimate's bound; 8 x 8 samples at 96 x 72, fixed, are seven bands of rays."""
    scene = _scene(width=96, height=72, method=method, channels=["N", "T"], samples=8,
                   adaptive=adaptive, march={"steps": 64})
    bound = estimate(scene).memory_bytes
    renderer._prepared.clear()
    renderer.render(scene)  # prepares the field (kept)
    (ready,) = renderer._prepared.values()
    dev = renderer.dev
    taken: list[int] = []
    out, buf = dev.out, dev.buf
    monkeypatch.setattr(dev, "out", lambda n: (taken.append(max(int(n), 4)), out(n))[1])
    monkeypatch.setattr(dev, "buf", lambda a: (taken.append(max(np.asarray(a).nbytes, 4)),
                                               buf(a))[1])
    frame = renderer.render(scene)  # the render pass alone: the field comes from the cache
    assert frame.stats["grid_cached"]
    assert frame.stats["sample_rays"] > (SAMPLE_BAND if not adaptive else 0)
    assert ready.nbytes + sum(taken) <= bound, (ready.nbytes, sum(taken), bound)


def test_samples_select_no_code(renderer):
    """The second pass runs the frame's own program: samples and adaptive are arguments."""
    scene = _scene(samples=4, adaptive=False)
    assert KernelSpec.for_scene(scene) == KernelSpec.for_scene(_scene())
    renderer.render(_scene())
    built = len(renderer.programs)
    renderer.render(scene)
    assert len(renderer.programs) == built
