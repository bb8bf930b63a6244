"""Ken Perlin's improved noise (2002) and the fBm of FIELD.md section 3, in float64 numpy.

:func:`perlin` is a vectorized transcription of Perlin's reference Java implementation
(``ImprovedNoise.java``, https://mrl.nyu.edu/~perlin/noise/): the same permutation table, the
same fade ``6t^5 - 15t^4 + 10t^3``, the same ``grad`` on ``h = hash & 15`` and the same order of
operations, so for any point with ``|coordinate| < 2**31`` it returns the very double the Java
code returns. Beyond that the Java ``(int)`` cast saturates; here the lattice index is
``floor(x) mod 256`` for every finite ``x``, the mathematically periodic continuation.

:data:`PERM` is the 512-entry doubled table (``PERM[i] == PERM[i + 256]``) exactly as the Java
code builds it; the OpenCL side uploads or compiles in the same bytes.

:func:`fbm` is ``sum_{o=0}^{O-1} g^o * perlin(f * l^o * p + offset)`` of FIELD.md section 3, with
the octave's frequency computed as ``f * l**o`` and its amplitude as ``g**o`` in float64.
:func:`perlin_gradient` and :func:`fbm_gradient` return the analytic gradients (the derivative
of the fade polynomial is ``30 t^2 (t - 1)^2``), which the reference renderer uses for normals.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .scene import Noise

# fmt: off
_PERMUTATION = (
    151, 160, 137, 91, 90, 15, 131, 13, 201, 95, 96, 53, 194, 233, 7, 225, 140, 36, 103, 30, 69,
    142, 8, 99, 37, 240, 21, 10, 23, 190, 6, 148, 247, 120, 234, 75, 0, 26, 197, 62, 94, 252, 219,
    203, 117, 35, 11, 32, 57, 177, 33, 88, 237, 149, 56, 87, 174, 20, 125, 136, 171, 168, 68, 175,
    74, 165, 71, 134, 139, 48, 27, 166, 77, 146, 158, 231, 83, 111, 229, 122, 60, 211, 133, 230,
    220, 105, 92, 41, 55, 46, 245, 40, 244, 102, 143, 54, 65, 25, 63, 161, 1, 216, 80, 73, 209, 76,
    132, 187, 208, 89, 18, 169, 200, 196, 135, 130, 116, 188, 159, 86, 164, 100, 109, 198, 173,
    186, 3, 64, 52, 217, 226, 250, 124, 123, 5, 202, 38, 147, 118, 126, 255, 82, 85, 212, 207, 206,
    59, 227, 47, 16, 58, 17, 182, 189, 28, 42, 223, 183, 170, 213, 119, 248, 152, 2, 44, 154, 163,
    70, 221, 153, 101, 155, 167, 43, 172, 9, 129, 22, 39, 253, 19, 98, 108, 110, 79, 113, 224, 232,
    178, 185, 112, 104, 218, 246, 97, 228, 251, 34, 242, 193, 238, 210, 144, 12, 191, 179, 162,
    241, 81, 51, 145, 235, 249, 14, 239, 107, 49, 192, 214, 31, 181, 199, 106, 157, 184, 84, 204,
    176, 115, 121, 50, 45, 127, 4, 150, 254, 138, 236, 205, 93, 222, 114, 67, 29, 24, 72, 243, 141,
    128, 195, 78, 66, 215, 61, 156, 180,
)
# fmt: on

#: Perlin's permutation doubled to 512 entries, uint8, read-only: ``PERM[i] == PERM[i + 256]``.
PERM: np.ndarray = np.array(_PERMUTATION + _PERMUTATION, dtype=np.uint8)
PERM.setflags(write=False)

#: Bound on |d perlin / d x_a| along each axis a, everywhere. In a cell, perlin = sum_c W_c (g_c .
#: r_c) with trilinear fade weights W_c (sum 1) and r_c = f - c, so d/dx = sum_c dW_c/dx (g_c .
#: r_c) + sum_c W_c g_c,x. The second sum is at most 1. In the first, dW_c/dx = +-fade'(f_x)
#: W^yz_c and |g_c . r_c| <= |r_x| + |r_y| + |r_z| (components of g in {0, +-1}); summed over
#: the corners with those weights, |r_x| gives f_x + (1 - f_x) = 1, and |r_y| gives
#: 2 [(1 - fade(f_y)) f_y + fade(f_y) (1 - f_y)] <= 1 (the bracket is t + fade(t)(1 - 2t) <= 1/2,
#: equal at t = 1/2), as does |r_z|. With fade' <= 15/8: |dperlin/dx| <= 15/8 * 3 + 1.
PERLIN_SLOPE_BOUND = 6.625

#: Bounds on perlin's second derivatives, everywhere: |d2 perlin / d x_a^2| <= PERLIN_CURV_AA and
#: |d2 perlin / d x_a d x_b| <= PERLIN_CURV_AB (a != b), so along a unit direction u the second
#: derivative is at most PERLIN_CURV_AA + PERLIN_CURV_AB (|u|_1^2 - 1). In a cell, d2/dx_a^2 =
#: sum_c d2W_c/dx_a^2 (g_c . r_c) + 2 sum_c dW_c/dx_a g_c,a; with |fade''| <= 5/sqrt(3) and the
#: weighted sums of |r| above (1 each for |r_x|, |r_y|, |r_z|), the first sum is at most
#: 3 * 5/sqrt(3), the second 2 * 15/8 * 2. d2/dx_a dx_b = sum_c d2W_c/dx_a dx_b (g_c . r_c) +
#: sum_c (dW_c/dx_a g_c,b + dW_c/dx_b g_c,a): |d2W_c/dx_a dx_b| = fade'(f_a) fade'(f_b) W^z_c,
#: whose sums against |r_a|, |r_b|, |r_z| are 2 each, so the first sum is at most 6 (15/8)^2, the
#: second 2 * 15/8 * 2.
PERLIN_CURV_AA = 3.0 * 5.0 / 3.0**0.5 + 7.5
PERLIN_CURV_AB = 6.0 * (15.0 / 8.0) ** 2 + 7.5

_P = PERM.astype(np.intp)  # indexing table; sums like PERM[X] + Y must not wrap at 256


def fade(t: np.ndarray) -> np.ndarray:
    """Perlin's quintic ``6t^5 - 15t^4 + 10t^3``, evaluated as ``t*t*t*(t*(t*6 - 15) + 10)``."""
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


def fade_derivative(t: np.ndarray) -> np.ndarray:
    """``d fade / dt = 30 t^2 (t - 1)^2``."""
    return t * t * (t * (t * 30.0 - 60.0) + 30.0)


def grad(h: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Perlin's ``grad(hash, x, y, z)``: the dot product of one of 12 cube-edge vectors with
    ``(x, y, z)``, chosen by ``hash & 15`` exactly as in the Java reference."""
    h = np.asarray(h) & 15
    u = np.where(h < 8, x, y)
    v = np.where(h < 4, y, np.where((h == 12) | (h == 14), x, z))
    return np.where((h & 1) == 0, u, -u) + np.where((h & 2) == 0, v, -v)


#: GRAD_VECTORS[h] is the gradient vector that :func:`grad` dots with ``(x, y, z)`` for h in 0..15.
GRAD_VECTORS: np.ndarray = (
    np.stack([grad(np.arange(16), *(np.full(16, e) for e in axis)) for axis in np.eye(3)], axis=1)
    + 0.0
)  # no negative zeros
GRAD_VECTORS.setflags(write=False)


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., 3), got {p.shape}")
    return p


def _lattice(p: np.ndarray) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
    """Cell indices mod 256 and the position inside the cell, per axis."""
    cells, fracs = [], []
    for axis in range(3):
        c = p[..., axis]
        fl = np.floor(c)
        cells.append(np.mod(fl, 256.0).astype(np.intp))
        fracs.append(c - fl)  # exact in binary floating point
    return tuple(cells), tuple(fracs)


def _corner_hashes(cells: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    X, Y, Z = cells
    A = _P[X] + Y
    AA = _P[A] + Z
    AB = _P[A + 1] + Z
    B = _P[X + 1] + Y
    BA = _P[B] + Z
    BB = _P[B + 1] + Z
    # Corners in the order (dx, dy, dz) = 000, 100, 010, 110, 001, 101, 011, 111.
    return (_P[AA], _P[BA], _P[AB], _P[BB], _P[AA + 1], _P[BA + 1], _P[AB + 1], _P[BB + 1])


def _lerp(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a + t * (b - a)


def perlin(points: np.ndarray) -> np.ndarray:
    """Improved noise at each point.

    Parameters
    ----------
    points : array_like, shape (..., 3)
        Noise-space coordinates (no frequency applied).

    Returns
    -------
    numpy.ndarray, shape (...)
        ``noise(x, y, z)`` of the Java reference, float64; 0 at every integer lattice point and
        within about [-1, 1] everywhere (see ``Noise.PERLIN_BOUND``).
    """
    p = _as_points(points)
    cells, (x, y, z) = _lattice(p)
    u, v, w = fade(x), fade(y), fade(z)
    h = _corner_hashes(cells)
    x1, y1, z1 = x - 1, y - 1, z - 1
    return _lerp(
        w,
        _lerp(
            v,
            _lerp(u, grad(h[0], x, y, z), grad(h[1], x1, y, z)),
            _lerp(u, grad(h[2], x, y1, z), grad(h[3], x1, y1, z)),
        ),
        _lerp(
            v,
            _lerp(u, grad(h[4], x, y, z1), grad(h[5], x1, y, z1)),
            _lerp(u, grad(h[6], x, y1, z1), grad(h[7], x1, y1, z1)),
        ),
    )


def perlin_gradient(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Improved noise and its analytic gradient.

    Returns
    -------
    (value, gradient) : (numpy.ndarray (...), numpy.ndarray (..., 3))
        ``value`` equals :func:`perlin` to rounding; ``gradient`` is d noise / d point, exact
        for the piecewise polynomial (it is continuous, the fade having zero slope at the cell
        faces).
    """
    p = _as_points(points)
    cells, frac = _lattice(p)
    s = [fade(c) for c in frac]
    ds = [fade_derivative(c) for c in frac]
    h = _corner_hashes(cells)
    value = np.zeros(p.shape[:-1])
    gradient = np.zeros(p.shape)
    for corner in range(8):
        offs = ((corner >> 0) & 1, (corner >> 1) & 1, (corner >> 2) & 1)
        rel = [frac[a] - offs[a] for a in range(3)]
        g = GRAD_VECTORS[h[corner] & 15]
        dot = g[..., 0] * rel[0] + g[..., 1] * rel[1] + g[..., 2] * rel[2]
        wts = [s[a] if offs[a] else 1.0 - s[a] for a in range(3)]
        dwts = [ds[a] if offs[a] else -ds[a] for a in range(3)]
        weight = wts[0] * wts[1] * wts[2]
        value += weight * dot
        gradient += weight[..., None] * g
        gradient[..., 0] += dwts[0] * wts[1] * wts[2] * dot
        gradient[..., 1] += wts[0] * dwts[1] * wts[2] * dot
        gradient[..., 2] += wts[0] * wts[1] * dwts[2] * dot
    return value, gradient


def _octaves(noise: Noise) -> list[tuple[float, float]]:
    """(frequency, amplitude) of each octave: ``(f * l**o, g**o)``."""
    return [(noise.frequency * noise.lacunarity**o, noise.gain**o) for o in range(noise.octaves)]


def fbm(points: np.ndarray, noise: Noise) -> np.ndarray:
    """Fractional Brownian motion of FIELD.md section 3.

    ``fbm(p) = sum_{o=0}^{O-1} g^o * perlin(f * l^o * p + offset)``, accumulated in octave
    order; |fbm| <= ``noise.fbm_bound()``.

    Parameters
    ----------
    points : array_like, shape (..., 3)
        World-space points.
    noise : Noise
        Frequency f, octaves O, lacunarity l, gain g and offset; the amplitude is not applied.
    """
    p = _as_points(points)
    offset = np.asarray(noise.offset, dtype=np.float64)
    total = np.zeros(p.shape[:-1])
    for freq, amp in _octaves(noise):
        total += amp * perlin(freq * p + offset)
    return total


def fbm_gradient(points: np.ndarray, noise: Noise) -> tuple[np.ndarray, np.ndarray]:
    """:func:`fbm` and its analytic gradient with respect to the world-space point.

    Returns
    -------
    (value, gradient) : (numpy.ndarray (...), numpy.ndarray (..., 3))
    """
    p = _as_points(points)
    offset = np.asarray(noise.offset, dtype=np.float64)
    value = np.zeros(p.shape[:-1])
    gradient = np.zeros(p.shape)
    for freq, amp in _octaves(noise):
        v, g = perlin_gradient(freq * p + offset)
        value += amp * v
        gradient += (amp * freq) * g
    return value, gradient
