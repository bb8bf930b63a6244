"""The float64 numpy reference of FIELD.md: slow, obvious, and far more accurate than the renderers.

Every renderer of the project is judged against this module, pixel by pixel. It evaluates the
field exactly as FIELD.md writes it (no tail cut, no grid, no float32) and finds each ray's
first hit with a bracketing search that cannot step over a crossing wider than the sampling
step.

Field
-----
:func:`field_value` is ``F(p) = D(p) * (1 + a * fbm(p))`` with ``D(p) = sum_i s_i k(q_i(p))`` and
``q_i = |p - v_i|^2 / R_i^2``; :func:`falloff_kernel` is k of the five falloffs.
:func:`field_gradient` is the analytic gradient: ``grad D * (1 + a fbm) + D * a * grad fbm``,
with the analytic gradient of the noise (:func:`~isomarch.server.render.noise.fbm_gradient`).

"No tail cut" is kept to rounding: a term is left out only where ``|s_i| k(q) <
1e-20 * T / (N * m_max)`` (``m_max`` = the largest |noise factor|), so all terms left out
together change F by less than ``1e-20 * T``, four orders of magnitude below the rounding of a
float64 sum near the threshold. Compact falloffs lose nothing at all (k = 0 for q >= 1), blinn
loses terms beyond ``q = ln(|s| N m_max / (1e-20 T)) / b``, inverse_square keeps every term of
every vertex at every point (its cost is N per evaluation).

All arithmetic is done in a local frame: the vertex bounding-box centre is subtracted in float64
before anything else, so a scene translated to 1e7 keeps its accuracy relative to the radii.
The noise is evaluated at world coordinates, as FIELD.md defines it.

Ray casting
-----------
The visible hit of a ray ``o + t d`` is the smallest ``t >= near`` (and ``<= far``) with
``F = T``, entering or leaving the surface. Per ray, :func:`render_reference`

1. keeps the vertices whose term can reach the cut above anywhere on the ray (found per 8x8
   pixel tile with a cone test, then ray by ray from the vertex's distance to the line; every
   vertex for inverse_square) and writes each term along the ray in one dimension,
   ``q_i(t) = ((t - c_i)^2 + b_i^2) / R_i^2`` with ``c_i = d . (v_i - o)`` and ``b_i`` the distance
   of ``v_i`` from the line;
2. clips ``[near, far]`` to where the surface can be. Compact falloffs: the hull of the
   ray-sphere intervals ``c_i +- sqrt(R_i^2 - b_i^2)`` of the kept vertices (outside every
   support F = 0 < T). blinn and inverse_square: the ray ends at the first ``t_end >= max_i c_i``
   where ``B(t_end) = sum_{s_i > 0} m_hi s_i k(q_i(t_end)) + sum_{s_i < 0} max(0, -m_lo) |s_i|
   k(q_i(t_end)) < T``, with ``[m_lo, m_hi] = Noise.factor_range()`` (``[1, 1]`` without noise).
   Past every ``c_i`` each term decreases along the ray, so ``F(t) <= B(t) < T`` for all
   ``t >= t_end``: no surface beyond. (The second sum only exists when a huge noise amplitude
   makes the factor negative; then subtracting vertices can raise F.)
3. walks the clipped interval with exact interval bounds: over a segment ``[t0, t1]`` each term
   lies between its values at the nearest and the farthest point of the segment from ``c_i``
   (every k decreases in q), which bounds D; the noise factor lies within ``a *
   PERLIN_SLOPE_BOUND * |d|_1 * sum_o g^o f l^o`` times the half-length of its value at the
   segment's midpoint (and within ``[m_lo, m_hi]``), which bounds F. A segment
   whose bound stays on the known side of T holds no crossing and is skipped whole (the next one
   twice as long); otherwise it is halved, down to ``h / POCKET_SPLIT`` (256), where the field
   is sampled. Far from the surface a ray costs a few bounds; near it, the segments that clear
   T shrink with the distance of F from T, as sphere tracing's steps do.
4. bisects the first bracketed sign change of ``F - T`` (``bisect_iters`` halvings of a
   bracket no longer than ``h``; with the default 52 the bracket reaches the spacing of doubles).

Only a sign change between two samples is seen: a tangential touch, or a pocket thinner than
``h / 256`` that a segment bound could not rule out, is not a hit (FIELD.md allows the first;
the second is what ``h`` controls). A grazing ray through the waist of two blobs, inside for
a few ``h`` with ``F - T`` at most 2e-5, is a hit. The default ``h`` is 1/64 of the smallest feature
length: the smallest radius (times ``min(1, 2/sqrt(b))`` for blinn, times ``min(1,
sqrt(s_min m_hi / T))`` for inverse_square, the isolated-vertex radius), and the finest noise
wavelength ``1 / (f max(1, l^(O-1)))`` when there is noise.

Normals are ``-grad F / |grad F|`` (outward: inside is ``F > T``) at the hit point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .noise import PERLIN_SLOPE_BOUND, fbm, fbm_gradient
from .scene import Falloff, Scene

#: Relative size of all terms left out together (see the module docstring).
EXACT_CUT = 1e-20
#: Default sampling steps per feature length (see the module docstring).
SAMPLES_PER_FEATURE = 64
#: A segment whose bound cannot clear T is halved down to h / POCKET_SPLIT before it is sampled.
POCKET_SPLIT = 256
#: Upper bound on vertex-ray (or vertex-point) pairs held at once; about 8 MB per temporary.
_PAIR_BUDGET = 1 << 20
_INV_SQ_FLOOR = 1e-12


# ---------------------------------------------------------------------------------------------
# Falloff kernels
# ---------------------------------------------------------------------------------------------


def falloff_kernel(falloff: Falloff, q: np.ndarray, sharpness: float = 4.0) -> np.ndarray:
    """k(q) of FIELD.md section 2, float64, for q = |p - v|^2 / R^2 >= 0.

    ``linear`` ``max(0, 1 - sqrt q)``, ``soft`` ``(1 - q)^3``, ``wyvill``
    ``1 - 4/9 q^3 + 17/9 q^2 - 22/9 q``, all 0 for ``q >= 1``; ``blinn`` ``exp(-b q)`` with
    ``b = sharpness``; ``inverse_square`` ``1 / max(q, 1e-12)``. Every k decreases in q.
    """
    q = np.asarray(q, dtype=np.float64)
    f = Falloff(falloff)
    if f is Falloff.linear:
        return np.maximum(0.0, 1.0 - np.sqrt(q))
    if f is Falloff.soft:
        return np.where(q < 1.0, (1.0 - np.minimum(q, 1.0)) ** 3, 0.0)
    if f is Falloff.wyvill:
        qc = np.minimum(q, 1.0)
        k = 1.0 + qc * (-22.0 / 9.0 + qc * (17.0 / 9.0 - (4.0 / 9.0) * qc))
        return np.where(q < 1.0, k, 0.0)
    if f is Falloff.blinn:
        return np.exp(-sharpness * q)
    return 1.0 / np.maximum(q, _INV_SQ_FLOOR)


def falloff_kernel_derivative(
    falloff: Falloff, q: np.ndarray, sharpness: float = 4.0
) -> np.ndarray:
    """dk/dq of :func:`falloff_kernel`.

    0 outside the support and on the flat part of inverse_square (``q < 1e-12``); for
    ``linear`` it is ``-1 / (2 sqrt q)``, taken as 0 at the centre (a subgradient of the cone).
    """
    q = np.asarray(q, dtype=np.float64)
    f = Falloff(falloff)
    inside = q < 1.0
    if f is Falloff.linear:
        root = np.sqrt(q)
        safe = np.where(root > 0.0, root, 1.0)
        return np.where(inside & (root > 0.0), -0.5 / safe, 0.0)
    if f is Falloff.soft:
        return np.where(inside, -3.0 * (1.0 - np.minimum(q, 1.0)) ** 2, 0.0)
    if f is Falloff.wyvill:
        qc = np.minimum(q, 1.0)
        return np.where(inside, -22.0 / 9.0 + qc * (34.0 / 9.0 - (12.0 / 9.0) * qc), 0.0)
    if f is Falloff.blinn:
        return -sharpness * np.exp(-sharpness * q)
    big = q > _INV_SQ_FLOOR
    return np.where(big, -1.0 / np.where(big, q, 1.0) ** 2, 0.0)


# ---------------------------------------------------------------------------------------------
# The field in a local frame
# ---------------------------------------------------------------------------------------------


class _Field:
    """The scene's field with vertices relative to ``origin`` (the vertex bbox centre)."""

    def __init__(self, scene: Scene) -> None:
        pos, rad, st = scene.mesh.arrays()
        self.origin = 0.5 * (pos.min(axis=0) + pos.max(axis=0))
        self.v = pos - self.origin
        self.radius = rad
        self.inv_r2 = 1.0 / rad**2
        self.s = st
        self.n = pos.shape[0]
        self.falloff = scene.field.falloff
        self.sharpness = scene.field.sharpness
        self.threshold = scene.field.threshold
        noise = scene.field.noise
        self.noise = noise if noise is not None and noise.amplitude > 0.0 else None
        self.m_lo, self.m_hi = self.noise.factor_range() if self.noise else (1.0, 1.0)
        m_max = max(1.0, abs(self.m_lo), abs(self.m_hi))
        #: absolute per-term cut: all left-out terms together stay below EXACT_CUT * T
        self.cut = EXACT_CUT * self.threshold / (self.n * m_max)
        #: per vertex, the squared distance from a line beyond which its term stays below the
        #: cut all along the line (compact: R^2; inverse_square: inf; s = 0: never kept)
        self.reach_r2 = self._reach_q_per_vertex() * rad**2
        self._tree: cKDTree | None = None

    def _reach_q_per_vertex(self) -> np.ndarray:
        mag = np.abs(self.s)
        if self.falloff.compact:
            q = np.ones(self.n)
        elif self.falloff is Falloff.blinn:
            with np.errstate(divide="ignore"):
                q = np.maximum(np.log(mag / self.cut), 0.0) / self.sharpness
        else:
            q = np.full(self.n, np.inf)
        return np.where(mag > 0, q, -1.0)

    def kernel(self, q: np.ndarray) -> np.ndarray:
        return falloff_kernel(self.falloff, q, self.sharpness)

    def kernel_dq(self, q: np.ndarray) -> np.ndarray:
        return falloff_kernel_derivative(self.falloff, q, self.sharpness)

    def reach_q(self) -> float:
        """q beyond which every term is below the cut (inf for inverse_square)."""
        if self.falloff.compact:
            return 1.0
        return float(self._reach_q_per_vertex().max())

    def noise_factor(self, p_world: np.ndarray) -> np.ndarray:
        assert self.noise is not None
        return 1.0 + self.noise.amplitude * fbm(p_world, self.noise)

    def _pairs(self, p_local: np.ndarray):
        """Yield (point slice, point index, vertex index) covering every term that matters."""
        m = p_local.shape[0]
        reach = self.reach_q()
        if math.isinf(reach):
            step = max(1, _PAIR_BUDGET // self.n)
            for lo in range(0, m, step):
                hi = min(m, lo + step)
                pi = np.repeat(np.arange(hi - lo), self.n)
                vi = np.tile(np.arange(self.n), hi - lo)
                yield slice(lo, hi), pi, vi
            return
        if reach < 0:  # every strength is 0
            return
        if self._tree is None:
            self._tree = cKDTree(self.v)
        r = float(self.radius.max()) * math.sqrt(reach)
        step = 1 << 14
        for lo in range(0, m, step):
            hi = min(m, lo + step)
            found = self._tree.query_ball_point(p_local[lo:hi], r)
            counts = np.fromiter((len(x) for x in found), dtype=np.intp, count=hi - lo)
            vi = np.fromiter((j for x in found for j in x), dtype=np.intp, count=int(counts.sum()))
            yield slice(lo, hi), np.repeat(np.arange(hi - lo), counts), vi

    def density(self, p_local: np.ndarray, with_gradient: bool = False):
        """D at local points (M,3); with_gradient also returns grad D (M,3)."""
        m = p_local.shape[0]
        d = np.zeros(m)
        g = np.zeros((m, 3)) if with_gradient else None
        for sl, pi, vi in self._pairs(p_local):
            n = sl.stop - sl.start
            diff = p_local[sl][pi] - self.v[vi]
            q = np.einsum("ij,ij->i", diff, diff) * self.inv_r2[vi]
            d[sl] += np.bincount(pi, self.s[vi] * self.kernel(q), minlength=n)
            if g is not None:
                coef = self.s[vi] * self.kernel_dq(q) * 2.0 * self.inv_r2[vi]
                for a in range(3):
                    g[sl, a] += np.bincount(pi, coef * diff[:, a], minlength=n)
        return (d, g) if with_gradient else d

    def value(self, p_local: np.ndarray, p_world: np.ndarray) -> np.ndarray:
        d = self.density(p_local)
        return d * self.noise_factor(p_world) if self.noise else d

    def gradient(self, p_local: np.ndarray, p_world: np.ndarray) -> np.ndarray:
        d, gd = self.density(p_local, with_gradient=True)
        if not self.noise:
            return gd
        nv, ng = fbm_gradient(p_world, self.noise)
        a = self.noise.amplitude
        return gd * (1.0 + a * nv)[:, None] + (d * a)[:, None] * ng

    def feature_length(self) -> float:
        """The length the default sampling step is 1/SAMPLES_PER_FEATURE of."""
        length = float(self.radius.min())
        if self.falloff is Falloff.blinn:
            length *= min(1.0, 2.0 / math.sqrt(self.sharpness))
        elif self.falloff is Falloff.inverse_square:
            pos = self.s[self.s > 0]
            s_min = float(pos.min()) if pos.size else 1.0
            length *= min(1.0, math.sqrt(s_min * self.m_hi / self.threshold))
        if self.noise:
            nz = self.noise
            top = max(nz.lacunarity ** (nz.octaves - 1) if nz.gain > 0 else 1.0, 1.0)
            length = min(length, 1.0 / (nz.frequency * top))
        return length


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


def field_value(points: np.ndarray, scene: Scene) -> np.ndarray:
    """F(p) = D(p) * (1 + a * fbm(p)) at world points (N,3); returns (N,) float64."""
    p = _as_points(points)
    f = _Field(scene)
    return f.value(p - f.origin, p)


def field_gradient(points: np.ndarray, scene: Scene) -> np.ndarray:
    """Analytic grad F at world points (N,3); returns (N,3) float64.

    ``grad F = (1 + a fbm) grad D + D a grad fbm``, with ``grad D = sum_i s_i k'(q_i) 2 (p -
    v_i) / R_i^2`` and the analytic gradient of the noise. At a linear-falloff vertex centre
    (the cone's tip) the term's gradient is taken as 0.
    """
    p = _as_points(points)
    f = _Field(scene)
    return f.gradient(p - f.origin, p)


# ---------------------------------------------------------------------------------------------
# Rays
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceImage:
    """The reference render of a scene: per-pixel arrays, row 0 at the top.

    Attributes
    ----------
    hit : numpy.ndarray, bool (H, W)
        True where the ray meets the surface within [near, far].
    t : numpy.ndarray, float64 (H, W)
        Ray distance along the unit direction to the first hit; nan where no hit.
    depth : numpy.ndarray, float64 (H, W)
        ``t * dot(d, f)``, the Z of FIELD.md section 6; nan where no hit.
    position : numpy.ndarray, float64 (H, W, 3)
        World-space hit point ``camera.position + t d``; nan where no hit.
    normal : numpy.ndarray, float64 (H, W, 3)
        Outward unit normal ``-grad F / |grad F|`` at the hit; nan where no hit (or where the
        gradient vanishes).
    evaluations : numpy.ndarray, int64 (H, W)
        Field samples plus segment bounds spent on the pixel.
    step : float
        The sampling step h used, world units.
    """

    hit: np.ndarray
    t: np.ndarray
    depth: np.ndarray
    position: np.ndarray
    normal: np.ndarray
    evaluations: np.ndarray
    step: float


def _select(
    w: np.ndarray,
    w2: np.ndarray,
    reach_r2: np.ndarray,
    radius: np.ndarray,
    compact: bool,
    d: np.ndarray,
    near: float,
    far: float | None,
) -> np.ndarray:
    """Mask (n, M) of the vertices (w = v - o, w2 = |w|^2) whose term is kept on rays d (n,3)."""
    c = d @ w.T
    # |w|^2 - c^2 cancels; shrinking b^2 by a margin keeps the selection conservative.
    keep = w2 - c * c - 1e-12 * (w2 + 1.0) < reach_r2
    if compact:
        keep &= c + radius >= near
        if far is not None:
            keep &= c - radius <= far
    return keep


_TILE = 8


def _tiled_pairs(field: _Field, w: np.ndarray, w2: np.ndarray, dirs: np.ndarray, near, far):
    """The kept (pixel, vertex) pairs of an (H, W, 3) image of rays, as CSR (start, vertices).

    Per 8x8 tile of pixels a cone around the tile's rays rejects the vertices whose reach
    sphere (radius sqrt(reach_r2)) no ray of the tile can meet: the angle between a vertex and
    any ray is at least its angle to the cone axis minus the cone's half-angle. The survivors
    get the exact test of :func:`_select`.
    """
    hgt, wid = dirs.shape[:2]
    valid = field.reach_r2 > 0
    rho = np.sqrt(np.where(valid, field.reach_r2, 0.0)) * (1 + 1e-9)
    dist = np.sqrt(w2)
    with np.errstate(divide="ignore", invalid="ignore"):
        spread = np.arcsin(np.clip(np.where(dist > 0, rho / dist, 1.0), 0.0, 1.0))
    pix_of = np.arange(hgt * wid).reshape(hgt, wid)
    pix_parts, vert_parts = [], []
    for y in range(0, hgt, _TILE):
        for x in range(0, wid, _TILE):
            d = dirs[y : y + _TILE, x : x + _TILE].reshape(-1, 3)
            pix = pix_of[y : y + _TILE, x : x + _TILE].ravel()
            axis = d.sum(axis=0)
            axis /= np.linalg.norm(axis)
            half = np.arccos(np.clip((d @ axis).min(), -1.0, 1.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                ang = np.arccos(np.clip((w @ axis) / dist, -1.0, 1.0))
            cand = np.flatnonzero(valid & ((dist <= rho) | (ang <= half + spread + 1e-7)))
            if cand.size == 0:
                continue
            keep = _select(
                w[cand],
                w2[cand],
                field.reach_r2[cand],
                field.radius[cand],
                field.falloff.compact,
                d,
                near,
                far,
            )
            r, k = np.nonzero(keep)
            pix_parts.append(pix[r])
            vert_parts.append(cand[k])
    if not pix_parts:
        return np.zeros(hgt * wid + 1, dtype=np.intp), np.zeros(0, dtype=np.intp)
    pix = np.concatenate(pix_parts)
    vert = np.concatenate(vert_parts)
    order = np.argsort(pix, kind="stable")
    counts = np.bincount(pix, minlength=hgt * wid)
    start = np.concatenate([[0], np.cumsum(counts)])
    return start, vert[order]


def _chunks(counts: np.ndarray):
    """Ray index chunks, grouped by similar term count, within the pair budget."""
    order = np.argsort(counts, kind="stable")
    sorted_counts = counts[order]
    i, n = 0, order.size
    while i < n:
        j = i + 1
        while j < n and (j + 1 - i) * max(int(sorted_counts[j]), 1) <= _PAIR_BUDGET:
            j += 1
        yield order[i:j]
        i = j


class _RayTerms:
    """The kept terms of a set of rays, padded to P per ray (padding has s = 0)."""

    def __init__(self, d: np.ndarray, p: int) -> None:
        n = d.shape[0]
        self.d = d
        self.c = np.zeros((n, p))
        self.b2 = np.ones((n, p))
        self.inv_r2 = np.ones((n, p))
        self.s = np.zeros((n, p))

    def take(self, rows: np.ndarray) -> _RayTerms:
        out = _RayTerms.__new__(_RayTerms)
        for name in ("d", "c", "b2", "inv_r2", "s"):
            setattr(out, name, np.take(getattr(self, name), rows, axis=0))
        return out


class _RayCaster:
    """First hits of the rays of one camera (steps 1 to 4 of the module docstring)."""

    def __init__(self, field: _Field, scene: Scene, step: float, max_samples: int, iters: int):
        self.f = field
        cam = scene.camera
        self.near = cam.near
        self.far = cam.far
        self.o_world = np.asarray(cam.position, dtype=np.float64)
        self.o = self.o_world - field.origin
        self.w = field.v - self.o
        self.w2 = np.einsum("ij,ij->i", self.w, self.w)
        self.h = step
        self.max_samples = max_samples
        self.iters = iters
        self.T = field.threshold
        self.all_positive = bool(np.all(field.s >= 0))
        nz = field.noise
        #: |d/dt (1 + a fbm(o + t d))| <= slope * |d|_1 (PERLIN_SLOPE_BOUND per axis and octave)
        self.noise_slope = (
            nz.amplitude
            * PERLIN_SLOPE_BOUND
            * sum(nz.gain**o * nz.frequency * nz.lacunarity**o for o in range(nz.octaves))
            if nz
            else 0.0
        )

    def terms(self, d: np.ndarray, start: np.ndarray | None, vertices: np.ndarray, pixels):
        """The terms kept along rays d (n,3) of the given pixels, and their number per ray.

        ``start`` / ``vertices``: the CSR of :func:`_tiled_pairs`; ``start`` None keeps every
        vertex on every ray (inverse_square).
        """
        f = self.f
        n = d.shape[0]
        if start is None:
            rt = _RayTerms(d, f.n)
            rt.c[:] = d @ self.w.T
            perp = self.w[None, :, :] - rt.c[:, :, None] * d[:, None, :]
            rt.b2[:] = np.einsum("ijk,ijk->ij", perp, perp)
            rt.inv_r2[:] = f.inv_r2
            rt.s[:] = f.s
            return rt, np.full(n, f.n)
        lens = start[pixels + 1] - start[pixels]
        rows = np.repeat(np.arange(n), lens)
        first = np.repeat(start[pixels] - (np.cumsum(lens) - lens), lens)
        cols = vertices[first + np.arange(rows.size)]
        cc = np.einsum("ij,ij->i", self.w[cols], d[rows])
        counts = np.bincount(rows, minlength=d.shape[0])
        starts = np.cumsum(counts) - counts
        rank = np.arange(rows.size) - starts[rows]
        rt = _RayTerms(d, max(int(counts.max(initial=0)), 1))
        perp = self.w[cols] - cc[:, None] * d[rows]
        rt.c[rows, rank] = cc
        rt.b2[rows, rank] = np.einsum("ij,ij->i", perp, perp)
        rt.inv_r2[rows, rank] = f.inv_r2[cols]
        rt.s[rows, rank] = f.s[cols]
        return rt, counts

    def value(self, rt: _RayTerms, t: np.ndarray) -> np.ndarray:
        """F at distance t (n,) along each ray of rt."""
        q = ((t[:, None] - rt.c) ** 2 + rt.b2) * rt.inv_r2
        dens = np.einsum("ij,ij->i", rt.s, self.f.kernel(q))
        if not self.f.noise:
            return dens
        return dens * self.f.noise_factor(self.o_world + t[:, None] * rt.d)

    def bounds(self, rt: _RayTerms, t0: np.ndarray, t1: np.ndarray):
        """Bounds (lo, hi) of F over [t0, t1] on each ray of rt; lo = hi = F where t0 = t1."""
        mid = 0.5 * (t0 + t1)
        half = (0.5 * (t1 - t0))[:, None]
        gap = np.abs(mid[:, None] - rt.c)
        q_near = (np.maximum(gap - half, 0.0) ** 2 + rt.b2) * rt.inv_r2
        q_far = ((gap + half) ** 2 + rt.b2) * rt.inv_r2
        k_big = self.f.kernel(q_near)
        k_small = self.f.kernel(q_far)
        if self.all_positive:
            d_lo = np.einsum("ij,ij->i", rt.s, k_small)
            d_hi = np.einsum("ij,ij->i", rt.s, k_big)
        else:
            pos = rt.s > 0
            d_hi = np.einsum("ij,ij->i", rt.s, np.where(pos, k_big, k_small))
            d_lo = np.einsum("ij,ij->i", rt.s, np.where(pos, k_small, k_big))
        if not self.f.noise:
            return d_lo, d_hi
        # The noise factor at the midpoint, widened by its slope bound over the half-length.
        m = self.f.noise_factor(self.o_world + mid[:, None] * rt.d)
        spread = self.noise_slope * np.abs(rt.d).sum(axis=1) * half[:, 0]
        m_lo = np.maximum(self.f.m_lo, m - spread)
        m_hi = np.minimum(self.f.m_hi, m + spread)
        corners = np.stack([d_lo * m_lo, d_lo * m_hi, d_hi * m_lo, d_hi * m_hi])
        return corners.min(axis=0), corners.max(axis=0)

    def interval(self, rt: _RayTerms, counts: np.ndarray):
        """[t_lo, t_hi] per ray where the surface can be (step 2 of the module docstring)."""
        n = counts.size
        has = np.arange(rt.c.shape[1])[None, :] < counts[:, None]
        far = math.inf if self.far is None else self.far
        if self.f.falloff.compact:
            half = np.sqrt(np.maximum(1.0 / rt.inv_r2 - rt.b2, 0.0))
            t_lo = np.maximum(self.near, np.where(has, rt.c - half, np.inf).min(axis=1))
            t_hi = np.minimum(far, np.where(has, rt.c + half, -np.inf).max(axis=1))
            return t_lo, t_hi
        weight = np.where(rt.s > 0, self.f.m_hi * rt.s, max(0.0, -self.f.m_lo) * -rt.s)
        start = np.maximum(np.where(has, rt.c, -np.inf).max(axis=1), self.near)
        t_end = start.copy()
        todo = np.flatnonzero(counts > 0)
        grow = float(self.f.radius.max())
        for _ in range(2100):
            if todo.size == 0:
                break
            tt = t_end[todo, None]
            q = ((tt - rt.c[todo]) ** 2 + rt.b2[todo]) * rt.inv_r2[todo]
            bound = np.einsum("ij,ij->i", weight[todo], self.f.kernel(q))
            todo = todo[bound >= self.T]
            t_end[todo] = start[todo] + grow
            grow *= 2.0
        else:
            raise RuntimeError("could not bound the surface along the rays")
        t_lo = np.full(n, float(self.near))
        t_hi = np.where(counts > 0, np.minimum(far, t_end), -np.inf)
        return t_lo, t_hi

    def cast(self, d: np.ndarray, terms: tuple) -> tuple[np.ndarray, np.ndarray]:
        """First-hit t (nan: none) and evaluation counts for unit directions d (n,3)."""
        rt, counts = self.terms(d, *terms)
        n = d.shape[0]
        h, T = self.h, self.T
        h_min = h / POCKET_SPLIT
        t_lo, t_hi = self.interval(rt, counts)
        evals = np.zeros(n, dtype=np.int64)
        t_hit = np.full(n, np.nan)
        MARCH, BRACKET, DONE = 0, 1, 2
        state = np.full(n, DONE)
        live = np.flatnonzero(t_lo <= t_hi)
        if live.size and h < 1e-13 * np.abs(t_hi[live]).max():
            raise ValueError(f"sampling step {h:g} is below the float64 resolution of t")
        ws = live  # the working set: rays whose terms are gathered in `sub`
        sub = rt.take(ws)
        f0 = self.value(sub, t_lo[ws])
        evals[ws] += 1
        exact = f0 == T
        t_hit[ws[exact]] = t_lo[ws[exact]]
        state[ws[~exact]] = MARCH
        inside = np.zeros(n, dtype=bool)
        inside[ws] = f0 > T
        t = t_lo.copy()
        length = np.maximum(np.where(t_hi > t_lo, t_hi - t_lo, 0.0), h)
        bracket = np.zeros((n, 2))
        while True:
            active = state[ws] == MARCH
            if not active.any():
                break
            if active.sum() < 0.8 * ws.size:
                keep = np.flatnonzero(active)
                ws, sub = ws[keep], sub.take(keep)
                active = np.ones(ws.size, dtype=bool)
            if active.all():
                act, rays = ws, sub
            else:
                keep = np.flatnonzero(active)
                act, rays = ws[keep], sub.take(keep)
            if evals[act].max() >= self.max_samples:
                raise RuntimeError(
                    f"a ray needed more than max_samples={self.max_samples} field evaluations; "
                    "raise max_samples or lower samples_per_unit"
                )
            t0 = t[act]
            seg = np.minimum(length[act], t_hi[act] - t0)
            t1 = np.minimum(t0 + seg, t_hi[act])
            # Segments of at most h / POCKET_SPLIT are sampled at their far end (a bound over
            # [t1, t1] is the value there); longer ones are skipped whole when their bound
            # clears T, else halved. So a pocket thinner than h is still found unless it is
            # thinner than h / POCKET_SPLIT, and a sample every h is taken only where the bound
            # cannot clear T: the step adapts to the distance from T, as sphere tracing does.
            dense = seg <= h_min
            lo, hi = self.bounds(rays, np.where(dense, t1, t0), t1)
            evals[act] += 1
            ins = inside[act]
            clear = ~dense & np.where(ins, lo > T, hi < T)
            halve = ~dense & ~clear
            on = dense & (lo == T)
            crossed = dense & ~on & ((lo > T) != ins)
            stepped = dense & ~on & ~crossed
            advance = clear | stepped
            t[act[advance]] = t1[advance]
            length[act[clear]] *= 2.0
            length[act[stepped]] = 2.0 * seg[stepped]
            length[act[halve]] = 0.5 * seg[halve]
            state[act[advance & (t1 >= t_hi[act])]] = DONE
            t_hit[act[on]] = t1[on]
            state[act[on]] = DONE
            bracket[act[crossed]] = np.stack([t0[crossed], t1[crossed]], axis=1)
            state[act[crossed]] = BRACKET
        rows = np.flatnonzero(state == BRACKET)
        rays = rt.take(rows)
        a, b = bracket[rows, 0], bracket[rows, 1]
        side = inside[rows]
        for _ in range(self.iters):
            mid = 0.5 * (a + b)
            moving = (mid > a) & (mid < b)
            if not moving.any():
                break
            fv = self.value(rays, mid)
            evals[rows[moving]] += 1
            on = moving & (fv == T)
            same = moving & ~on & ((fv > T) == side)
            other = moving & ~on & ~same
            a = np.where(on | same, mid, a)
            b = np.where(on | other, mid, b)
        t_hit[rows] = 0.5 * (a + b)
        return t_hit, evals


def _default_step(field: _Field) -> float:
    return field.feature_length() / SAMPLES_PER_FEATURE


def render_reference(
    scene: Scene,
    *,
    samples_per_unit: float | None = None,
    max_samples: int = 200_000,
    bisect_iters: int = 52,
) -> ReferenceImage:
    """Ray-cast the scene's surface in float64; see the module docstring for the method.

    Parameters
    ----------
    scene : Scene
        Mesh, field and camera; ``scene.render`` is ignored (the reference has no quality
        knobs of the renderers, and no tail cut).
    samples_per_unit : float, optional
        Field samples per world unit near the surface, i.e. the step ``h = 1 /
        samples_per_unit``. Default: 64 per feature length (module docstring).
    max_samples : int
        Most field evaluations (samples and segment bounds) one ray may spend before the hit is
        bracketed; a ray that needs more raises ``RuntimeError`` rather than return a wrong
        image.
    bisect_iters : int
        Halvings of the bracket (no longer than h) around the hit.

    Returns
    -------
    ReferenceImage
    """
    if samples_per_unit is not None and not samples_per_unit > 0:
        raise ValueError("samples_per_unit must be positive")
    field = _Field(scene)
    step = 1.0 / samples_per_unit if samples_per_unit is not None else _default_step(field)
    cam = scene.camera
    img_dirs = cam.ray_directions()
    dirs = img_dirs.reshape(-1, 3)
    caster = _RayCaster(field, scene, step, max_samples, bisect_iters)
    if math.isinf(field.reach_q()):
        start, vertices = None, np.zeros(0, dtype=np.intp)
        counts = np.full(dirs.shape[0], field.n)
    else:
        start, vertices = _tiled_pairs(field, caster.w, caster.w2, img_dirs, cam.near, cam.far)
        counts = np.diff(start)
    t = np.full(dirs.shape[0], np.nan)
    evals = np.zeros(dirs.shape[0], dtype=np.int64)
    for idx in _chunks(counts):
        t[idx], evals[idx] = caster.cast(dirs[idx], (start, vertices, idx))
    hit = np.isfinite(t)
    p_local = caster.o + t[:, None] * dirs
    position = field.origin + p_local
    normal = np.full_like(position, np.nan)
    if hit.any():
        g = field.gradient(p_local[hit], position[hit])
        norm = np.linalg.norm(g, axis=1)
        ok = norm > 0
        nrm = np.full_like(g, np.nan)
        nrm[ok] = -g[ok] / norm[ok, None]
        normal[hit] = nrm
    f_axis = cam.basis()[0]
    depth = t * (dirs @ f_axis)
    shape = (cam.height, cam.width)
    return ReferenceImage(
        hit=hit.reshape(shape),
        t=t.reshape(shape),
        depth=depth.reshape(shape),
        position=position.reshape(shape + (3,)),
        normal=normal.reshape(shape + (3,)),
        evaluations=evals.reshape(shape),
        step=step,
    )
