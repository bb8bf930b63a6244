"""The float64 reference (server/render/reference.py): field, gradient and first hits."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from isomarch.server.render.reference import (
    falloff_kernel,
    falloff_kernel_derivative,
    field_gradient,
    field_value,
    render_reference,
)
from isomarch.server.render.scene import Falloff, Scene
from scipy.optimize import brentq

FALLOFFS = list(Falloff)
NOISE = {"amplitude": 0.2, "frequency": 3.0, "octaves": 2}


def make(vertices, falloff="soft", threshold=0.3, radius=1.0, strength=1.0, noise=None, **camera):
    cam = {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40, "width": 16, "height": 12}
    cam.update(camera)
    return Scene.model_validate(
        {
            "mesh": {"vertices": vertices, "radius": radius, "strength": strength},
            "field": {"falloff": falloff, "threshold": threshold, "noise": noise},
            "camera": cam,
        }
    )


# ---------------------------------------------------------------------------------------------
# Kernels


@pytest.mark.parametrize(
    "falloff, k0, k1",
    [
        ("linear", 1.0, 0.0),
        ("soft", 1.0, 0.0),
        ("wyvill", 1.0, 0.0),
        ("blinn", 1.0, math.exp(-4.0)),
        ("inverse_square", 1e12, 1.0),
    ],
)
def test_kernel_at_centre_rim_and_support(falloff, k0, k1):
    f = Falloff(falloff)
    assert falloff_kernel(f, 0.0) == pytest.approx(k0, rel=1e-15)
    assert falloff_kernel(f, 1.0) == pytest.approx(k1, rel=1e-15, abs=1e-16)
    beyond = falloff_kernel(f, np.array([1.0 + 1e-12, 1.5, 4.0, 100.0]))
    if f.compact:
        np.testing.assert_array_equal(beyond, 0.0)
        assert falloff_kernel(f, 1.0 - 1e-6) < 1e-5  # continuous at the rim
    else:
        assert np.all(beyond > 0)
    q = np.linspace(0, 3, 301)
    assert np.all(np.diff(falloff_kernel(f, q)) <= 0)  # every kernel decreases


def test_kernel_formulas():
    q = np.linspace(0.01, 0.99, 50)
    np.testing.assert_allclose(falloff_kernel("linear", q), 1 - np.sqrt(q))
    np.testing.assert_allclose(falloff_kernel("soft", q), (1 - q) ** 3)
    np.testing.assert_allclose(
        falloff_kernel("wyvill", q), 1 - 4 / 9 * q**3 + 17 / 9 * q**2 - 22 / 9 * q, atol=1e-15
    )
    np.testing.assert_allclose(falloff_kernel("blinn", q, 2.5), np.exp(-2.5 * q))
    np.testing.assert_allclose(falloff_kernel("inverse_square", q), 1 / q)
    assert falloff_kernel("inverse_square", 1e-20) == 1e12


@pytest.mark.parametrize("falloff", FALLOFFS)
def test_kernel_derivative_matches_finite_differences(falloff):
    q = np.linspace(0.02, 2.5, 200)
    q = q[np.abs(q - 1) > 0.01]
    eps = 1e-7
    fd = (falloff_kernel(falloff, q + eps, 3.0) - falloff_kernel(falloff, q - eps, 3.0)) / (2 * eps)
    np.testing.assert_allclose(falloff_kernel_derivative(falloff, q, 3.0), fd, rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# Field and gradient

vec = st.tuples(*[st.floats(-1.5, 1.5, allow_nan=False)] * 3)


@settings(max_examples=30, deadline=None)
@given(
    verts=st.lists(vec, min_size=1, max_size=6),
    data=st.data(),
    falloff=st.sampled_from(FALLOFFS),
    noisy=st.booleans(),
)
def test_field_is_the_sum_of_its_terms(verts, data, falloff, noisy):
    n = len(verts)
    radii = data.draw(st.lists(st.floats(0.1, 2.0), min_size=n, max_size=n))
    strengths = data.draw(st.lists(st.floats(-2.0, 2.0), min_size=n, max_size=n))
    noise = NOISE if noisy else None
    scene = make([list(v) for v in verts], falloff, radius=radii, strength=strengths, noise=noise)
    pts = np.random.default_rng(n).uniform(-2.5, 2.5, (64, 3))
    total = field_value(pts, scene)
    parts = sum(
        field_value(pts, make([list(v)], falloff, radius=r, strength=s, noise=noise))
        for v, r, s in zip(verts, radii, strengths, strict=True)
    )
    np.testing.assert_allclose(total, parts, rtol=1e-12, atol=1e-12)


def test_field_value_by_hand():
    scene = make([[0, 0, 0], [1, 0, 0]], "soft", radius=[1.0, 2.0], strength=[1.0, -0.5])
    p = np.array([[0.5, 0.0, 0.0]])
    expected = (1 - 0.25) ** 3 - 0.5 * (1 - 0.25 / 4) ** 3
    assert field_value(p, scene)[0] == pytest.approx(expected, rel=1e-15)
    noisy = make([[0, 0, 0]], "blinn", noise=NOISE)
    from isomarch.server.render.noise import fbm

    nz = noisy.field.noise
    assert field_value(p, noisy)[0] == pytest.approx(
        math.exp(-4 * 0.25) * (1 + 0.2 * fbm(p, nz)[0]), rel=1e-15
    )
    with pytest.raises(ValueError):
        field_value(np.zeros((3, 2)), scene)


@pytest.mark.parametrize("falloff", FALLOFFS)
@pytest.mark.parametrize("noisy", [False, True])
def test_gradient_matches_finite_differences(falloff, noisy):
    verts = np.array([[0, 0, 0], [0.7, 0.2, 0], [-0.3, 0.5, 0.4]])
    radii = np.array([1.0, 0.8, 0.6])
    scene = make(
        verts.tolist(),
        falloff,
        radius=radii.tolist(),
        strength=[1.0, 0.7, -0.4],
        noise=NOISE if noisy else None,
    )
    rng = np.random.default_rng(11)
    p = rng.uniform(-1.2, 1.2, (4000, 3))
    q = np.sum((p[:, None] - verts[None]) ** 2, -1) / radii**2
    p = p[np.all((np.abs(q - 1) > 0.02) & (q > 0.02), axis=1)][:300]  # off kinks and centres
    g = field_gradient(p, scene)
    eps = 1e-6
    fd = np.stack(
        [
            (field_value(p + eps * e, scene) - field_value(p - eps * e, scene)) / (2 * eps)
            for e in np.eye(3)
        ],
        -1,
    )
    scale = np.abs(fd).max()
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6 * scale)


# ---------------------------------------------------------------------------------------------
# First hits


def isolated_radius(falloff: str, s: float, T: float, R: float, b: float = 4.0) -> float:
    """Radius where one vertex's term s k(q) equals T."""
    ratio = T / s
    if falloff == "linear":
        return R * (1 - ratio)
    if falloff == "soft":
        return R * math.sqrt(1 - ratio ** (1 / 3))
    if falloff == "wyvill":
        q = brentq(lambda q: falloff_kernel("wyvill", q) - ratio, 0.0, 1.0, xtol=1e-16, rtol=1e-15)
        return R * math.sqrt(q)
    if falloff == "blinn":
        return R * math.sqrt(math.log(1 / ratio) / b)
    return R * math.sqrt(1 / ratio)


def sphere_t(o, d, centre, r):
    """Analytic entry t of rays o + t d (d unit) into the sphere, nan for a miss."""
    oc = np.asarray(o, dtype=np.float64) - centre
    b = d @ oc
    disc = b * b - (oc @ oc - r * r)
    with np.errstate(invalid="ignore"):
        return np.where(disc > 0, -b - np.sqrt(disc), np.nan), disc


@pytest.mark.parametrize("falloff", FALLOFFS)
def test_single_sphere_head_on_matches_analytic_t(falloff):
    R, T = 0.9, 0.3
    scene = make([[0, 0, 0]], falloff, threshold=T, radius=R, width=32, height=24, fov_y_deg=25)
    r = isolated_radius(falloff, 1.0, T, R)
    ref = render_reference(scene)
    d = scene.camera.ray_directions()
    t, disc = sphere_t(scene.camera.position, d, np.zeros(3), r)
    clear = disc > (4 * ref.step) ** 2  # chords well longer than the sampling step
    assert clear.sum() > 100
    np.testing.assert_array_equal(ref.hit[clear], True)
    assert not ref.hit[disc < 0].any()
    np.testing.assert_allclose(ref.t[clear], t[clear], rtol=1e-9, atol=0)
    # Z, position and the outward normal of the same hits.
    f = scene.camera.basis()[0]
    np.testing.assert_allclose(ref.depth[ref.hit], (ref.t * (d @ f))[ref.hit], rtol=1e-15)
    p = ref.position[clear]
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), r, rtol=1e-9)
    np.testing.assert_allclose(ref.normal[clear], p / np.linalg.norm(p, axis=1)[:, None], atol=1e-8)
    assert np.all(np.isnan(ref.t[~ref.hit])) and np.all(np.isnan(ref.normal[~ref.hit]))


def test_hits_lie_on_the_surface_with_noise_and_negative_strengths():
    rng = np.random.default_rng(3)
    verts = rng.normal(scale=0.5, size=(12, 3))
    strengths = np.where(rng.random(12) < 0.25, -0.6, 1.0)
    scene = make(
        verts.tolist(),
        "wyvill",
        radius=0.7,
        strength=strengths.tolist(),
        noise=NOISE,
        width=40,
        height=30,
    )
    ref = render_reference(scene)
    assert 100 < ref.hit.sum() < ref.hit.size
    f = field_value(ref.position[ref.hit], scene)
    np.testing.assert_allclose(f, 0.3, rtol=1e-11)
    assert np.all(ref.evaluations[ref.hit] > 0)


@pytest.mark.parametrize("falloff", FALLOFFS)
def test_first_hit_agrees_with_brute_force_sampling(falloff):
    rng = np.random.default_rng(5)
    verts = rng.uniform(-0.6, 0.6, (5, 3))
    scene = make(
        verts.tolist(),
        falloff,
        threshold=0.5,
        radius=0.5,
        strength=[1, 1, 1, 1, -0.3],
        noise=NOISE,
        position=[0.3, 0.2, 2.5],
        width=8,
        height=6,
    )
    ref = render_reference(scene)
    o = np.asarray(scene.camera.position)
    ts = np.arange(0.0, 5.0, 2e-3)
    for j, i in np.ndindex(ref.hit.shape):
        d = scene.camera.ray_directions()[j, i]
        g = field_value(o + ts[:, None] * d, scene) - 0.5
        cross = np.flatnonzero(np.sign(g[1:]) != np.sign(g[:-1]))
        if cross.size == 0:
            assert not ref.hit[j, i]
            continue
        k = cross[0]
        t = brentq(
            lambda t, d=d: field_value((o + t * d)[None], scene)[0] - 0.5,
            ts[k],
            ts[k + 1],
            xtol=1e-14,
        )
        assert ref.hit[j, i]
        assert ref.t[j, i] == pytest.approx(t, rel=1e-10)


def test_camera_inside_sees_the_inside():
    R, T = 1.0, 0.3
    r = isolated_radius("soft", 1.0, T, R)
    scene = make([[0, 0, 0]], "soft", threshold=T, radius=R, position=[0, 0, 0.05])
    ref = render_reference(scene)
    assert ref.hit.all()
    d = scene.camera.ray_directions()
    oc = np.array([0, 0, 0.05])
    b = d @ oc
    t_exit = -b + np.sqrt(b * b - (oc @ oc - r * r))
    np.testing.assert_allclose(ref.t, t_exit, rtol=1e-9)
    # Leaving the surface, the outward normal points along the ray.
    assert np.all(np.sum(ref.normal * d, axis=-1) > 0)


def test_near_and_far_clip_the_search():
    R, T = 1.0, 0.3
    r = isolated_radius("soft", 1.0, T, R)
    front = make([[0, 0, 0]], "soft", threshold=T, radius=R, width=3, height=3, near=4.0)
    ref = render_reference(front)
    # The front face (t = 4 - r) is before near: the first hit at or after near is the back.
    assert ref.t[1, 1] == pytest.approx(4 + r, rel=1e-10)
    before = make([[0, 0, 0]], "soft", threshold=T, radius=R, width=3, height=3, far=4 - r - 1e-3)
    assert not render_reference(before).hit.any()


def test_translation_to_1e7_keeps_accuracy():
    verts = np.array([[-0.4, 0, 0], [0.4, 0, 0], [0.1, 0.3, -0.2]])
    shift = np.array([1e7, -3e6, 1e7])
    kw = dict(falloff="soft", radius=0.7, width=24, height=18)
    a = render_reference(make(verts.tolist(), **kw))
    b = render_reference(
        make(
            (verts + shift).tolist(),
            position=(np.array([0, 0, 4.0]) + shift).tolist(),
            look_at=shift.tolist(),
            **kw,
        )
    )
    np.testing.assert_array_equal(a.hit, b.hit)
    np.testing.assert_allclose(b.t[b.hit], a.t[a.hit], rtol=0, atol=1e-6 * 0.7)
    np.testing.assert_allclose(b.position[b.hit] - shift, a.position[a.hit], atol=1e-6 * 0.7)


def test_pixel_centres_and_row_zero_at_top():
    W, H = 5, 4
    fov = 50.0
    o = np.array([0.0, 0.0, 6.0])
    # Pixel (i, j) = (0, 0) by FIELD.md section 5, computed by hand (f = -z, r = +x, u = +y).
    tan_half = math.tan(math.radians(fov) / 2)
    x = (2 * 0.5 / W - 1) * tan_half * W / H
    y = (1 - 2 * 0.5 / H) * tan_half
    d = np.array([x, y, -1.0]) / math.sqrt(x * x + y * y + 1)
    centre = o + 5.0 * d
    rad = 0.05  # well inside the pixel's footprint at distance 5
    scene = make(
        [centre.tolist()],
        "soft",
        threshold=0.3,
        radius=rad,
        position=o.tolist(),
        fov_y_deg=fov,
        width=W,
        height=H,
    )
    ref = render_reference(scene)
    expected = np.zeros((H, W), dtype=bool)
    expected[0, 0] = True
    np.testing.assert_array_equal(ref.hit, expected)
    r = isolated_radius("soft", 1.0, 0.3, rad)
    assert ref.t[0, 0] == pytest.approx(5.0 - r, rel=1e-9)
    assert centre[0] < 0 < centre[1]  # top-left of the image is -x, +y in this view


def test_parameters():
    scene = make([[0, 0, 0]], "soft", width=4, height=3)
    assert render_reference(scene, samples_per_unit=100).step == pytest.approx(0.01)
    assert render_reference(scene).step == pytest.approx(1.0 / 64)
    with pytest.raises(ValueError):
        render_reference(scene, samples_per_unit=0)
    with pytest.raises(RuntimeError, match="max_samples"):
        render_reference(scene, samples_per_unit=1e5, max_samples=5)


def test_nothing_to_see():
    neg = make([[0, 0, 0]], "blinn", strength=-1.0, width=4, height=3)
    assert not render_reference(neg).hit.any()
    behind = make([[0, 0, 8]], "soft", width=4, height=3)
    assert not render_reference(behind).hit.any()


@pytest.mark.slow
@pytest.mark.parametrize("falloff", ["soft", "blinn", "inverse_square"])
def test_thousand_vertices_at_160x90(falloff):
    rng = np.random.default_rng(1)
    verts = rng.normal(size=(1000, 3))
    T = 15.0 if falloff == "inverse_square" else 0.3
    scene = make(
        verts.tolist(),
        falloff,
        threshold=T,
        radius=0.2,
        noise=NOISE,
        position=[0, 0, 8],
        width=160,
        height=90,
    )
    ref = render_reference(scene)
    assert ref.hit.any()
    np.testing.assert_allclose(field_value(ref.position[ref.hit], scene), T, rtol=1e-11)
