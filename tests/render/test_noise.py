"""Improved noise and fBm (server/render/noise.py) against Perlin's Java reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from isomarch.server.render.noise import (
    GRAD_VECTORS,
    PERLIN_SLOPE_BOUND,
    PERM,
    fade,
    fbm,
    fbm_gradient,
    grad,
    perlin,
    perlin_gradient,
)
from isomarch.server.render.scene import Noise
from scipy.optimize import minimize

# The table as printed in ImprovedNoise.java (https://mrl.nyu.edu/~perlin/noise/), typed apart
# from the module's copy so that a slip in either shows.
JAVA_PERMUTATION = """
151,160,137,91,90,15,131,13,201,95,96,53,194,233,7,225,140,36,103,30,69,142,8,99,37,240,21,10,23,
190, 6,148,247,120,234,75,0,26,197,62,94,252,219,203,117,35,11,32,57,177,33,88,237,149,56,87,174,
20,125,136,171,168, 68,175,74,165,71,134,139,48,27,166,77,146,158,231,83,111,229,122,60,211,133,
230,220,105,92,41,55,46,245,40,244,102,143,54, 65,25,63,161, 1,216,80,73,209,76,132,187,208, 89,
18,169,200,196,135,130,116,188,159,86,164,100,109,198,173,186, 3,64,52,217,226,250,124,123,5,202,
38,147,118,126,255,82,85,212,207,206,59,227,47,16,58,17,182,189,28,42,223,183,170,213,119,248,152,
2,44,154,163, 70,221,153,101,155,167, 43,172,9,129,22,39,253, 19,98,108,110,79,113,224,232,178,
185, 112,104,218,246,97,228,251,34,242,193,238,210,144,12,191,179,162,241, 81,51,145,235,249,14,
239,107,49,192,214, 31,181,199,106,157,184, 84,204,176,115,121,50,45,127, 4,150,254,138,236,205,
93,222,114,67,29,24,72,243,141,128,195,78,66,215,61,156,180
"""
_JP = [int(x) for x in JAVA_PERMUTATION.replace("\n", "").split(",")]
_JP = _JP + _JP


def java_noise(x: float, y: float, z: float) -> float:
    """Line-by-line transcription of ImprovedNoise.noise (scalar, Python floats and ints)."""

    def fade(t: float) -> float:
        return t * t * t * (t * (t * 6 - 15) + 10)

    def lerp(t: float, a: float, b: float) -> float:
        return a + t * (b - a)

    def grad_(hash_: int, x: float, y: float, z: float) -> float:
        h = hash_ & 15
        u = x if h < 8 else y
        v = y if h < 4 else (x if h == 12 or h == 14 else z)
        return (u if (h & 1) == 0 else -u) + (v if (h & 2) == 0 else -v)

    p = _JP
    X = math.floor(x) & 255
    Y = math.floor(y) & 255
    Z = math.floor(z) & 255
    x -= math.floor(x)
    y -= math.floor(y)
    z -= math.floor(z)
    u, v, w = fade(x), fade(y), fade(z)
    A = p[X] + Y
    AA = p[A] + Z
    AB = p[A + 1] + Z
    B = p[X + 1] + Y
    BA = p[B] + Z
    BB = p[B + 1] + Z
    return lerp(
        w,
        lerp(
            v,
            lerp(u, grad_(p[AA], x, y, z), grad_(p[BA], x - 1, y, z)),
            lerp(u, grad_(p[AB], x, y - 1, z), grad_(p[BB], x - 1, y - 1, z)),
        ),
        lerp(
            v,
            lerp(u, grad_(p[AA + 1], x, y, z - 1), grad_(p[BA + 1], x - 1, y, z - 1)),
            lerp(u, grad_(p[AB + 1], x, y - 1, z - 1), grad_(p[BB + 1], x - 1, y - 1, z - 1)),
        ),
    )


def test_perm_is_the_doubled_reference_table():
    assert PERM.shape == (512,)
    assert PERM.tolist() == _JP
    assert sorted(PERM[:256].tolist()) == list(range(256))
    assert not PERM.flags.writeable


def test_known_value_of_the_java_reference():
    # The value ImprovedNoise.noise(3.14, 42, 7) prints in Java.
    assert perlin(np.array([3.14, 42.0, 7.0])) == 0.13691995878400012
    assert java_noise(3.14, 42.0, 7.0) == 0.13691995878400012


def test_matches_scalar_transcription_bit_for_bit():
    rng = np.random.default_rng(7)
    pts = np.concatenate(
        [
            rng.uniform(-300, 300, (200, 3)),
            rng.uniform(-2, 2, (200, 3)),
            [[0.5, 0.5, 0.5], [-0.25, 255.75, 256.5], [1e6 + 0.3, -1e6 - 0.7, 12345.678]],
        ]
    )
    ours = perlin(pts)
    ref = np.array([java_noise(*p) for p in pts.tolist()])
    np.testing.assert_array_equal(ours, ref)


def test_zero_at_integer_lattice_points():
    rng = np.random.default_rng(1)
    pts = rng.integers(-100_000, 100_000, (500, 3)).astype(np.float64)
    np.testing.assert_array_equal(perlin(pts), 0.0)


def test_range_over_many_points():
    rng = np.random.default_rng(2)
    v = perlin(rng.uniform(-1000, 1000, (200_000, 3)))
    assert np.all(np.abs(v) <= Noise.PERLIN_BOUND)
    assert v.max() > 0.7 and v.min() < -0.7  # not degenerate


def test_periodic_with_period_256():
    rng = np.random.default_rng(3)
    p = rng.integers(-4000, 4000, (300, 3)) / 16.0  # exact in binary, so p + 256 k is too
    k = rng.integers(-3, 4, (300, 3)) * 256.0
    np.testing.assert_array_equal(perlin(p + k), perlin(p))


def test_shape_is_preserved():
    assert perlin(np.zeros((4, 5, 3))).shape == (4, 5)
    assert perlin(np.zeros(3)).shape == ()
    with pytest.raises(ValueError):
        perlin(np.zeros((4, 2)))


def test_grad_vectors_are_the_twelve_edges():
    h = np.arange(16)
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(3, 16))
    np.testing.assert_allclose(grad(h, *xyz), np.einsum("ij,ji->i", GRAD_VECTORS, xyz))
    assert np.all(np.sum(np.abs(GRAD_VECTORS), axis=1) == 2)
    assert len({tuple(g) for g in GRAD_VECTORS.tolist()}) == 12


def test_gradient_matches_finite_differences_and_the_slope_bound():
    rng = np.random.default_rng(5)
    p = rng.uniform(-50, 50, (2000, 3))
    v, g = perlin_gradient(p)
    np.testing.assert_allclose(v, perlin(p), rtol=0, atol=1e-15)
    eps = 1e-6
    fd = np.stack([(perlin(p + eps * e) - perlin(p - eps * e)) / (2 * eps) for e in np.eye(3)], -1)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-7)
    dense = rng.uniform(-50, 50, (100_000, 3))
    assert np.abs(perlin_gradient(dense)[1]).max() <= PERLIN_SLOPE_BOUND


NOISE = Noise(
    amplitude=0.3, frequency=1.7, octaves=3, lacunarity=2.1, gain=0.45, offset=(0.1, -2, 3)
)


def test_fbm_is_the_octave_sum():
    rng = np.random.default_rng(6)
    p = rng.uniform(-5, 5, (500, 3))
    off = np.array(NOISE.offset)
    expected = sum(
        NOISE.gain**o * perlin(NOISE.frequency * NOISE.lacunarity**o * p + off)
        for o in range(NOISE.octaves)
    )
    np.testing.assert_allclose(fbm(p, NOISE), expected, rtol=0, atol=1e-15)
    one = NOISE.model_copy(update={"octaves": 1})
    np.testing.assert_array_equal(fbm(p, one), perlin(NOISE.frequency * p + off))
    # Adding an octave adds exactly its term.
    two = NOISE.model_copy(update={"octaves": 2})
    top = NOISE.gain**2 * perlin(NOISE.frequency * NOISE.lacunarity**2 * p + off)
    np.testing.assert_allclose(fbm(p, NOISE) - fbm(p, two), top, rtol=0, atol=1e-15)
    assert np.all(np.abs(fbm(rng.uniform(-50, 50, (20_000, 3)), NOISE)) <= NOISE.fbm_bound())


def test_fbm_gradient_matches_finite_differences():
    rng = np.random.default_rng(8)
    p = rng.uniform(-5, 5, (1000, 3))
    v, g = fbm_gradient(p, NOISE)
    np.testing.assert_allclose(v, fbm(p, NOISE), rtol=0, atol=1e-14)
    eps = 1e-6
    fd = np.stack(
        [(fbm(p + eps * e, NOISE) - fbm(p - eps * e, NOISE)) / (2 * eps) for e in np.eye(3)], -1
    )
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-6)


def test_perlin_bound_holds_for_every_gradient_choice():
    # At a point of a cell, noise is at most sum_c W_c max_g g . (r - c) over any hash table;
    # its maximum (about 1.0364 at (0.5, 0.48, 0.36)) must stay under the bound culling uses.
    edges = np.unique(GRAD_VECTORS, axis=0)
    corners = np.array([[(c >> a) & 1 for a in range(3)] for c in range(8)])

    def worst(r: np.ndarray) -> float:
        r = np.clip(r, 0.0, 1.0)
        s = fade(r)
        weights = np.prod(np.where(corners == 1, s, 1 - s), axis=1)
        return float(weights @ np.max((r - corners) @ edges.T, axis=1))

    grid = np.stack(np.meshgrid(*[np.linspace(0, 1, 9)] * 3), -1).reshape(-1, 3)
    start = grid[np.argmax([worst(r) for r in grid])]
    best = -minimize(lambda r: -worst(r), start, method="Nelder-Mead").fun
    assert 1.0 < best < Noise.PERLIN_BOUND
