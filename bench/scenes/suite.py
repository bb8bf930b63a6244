"""The scene suite of the work-precision report and the stability tests (issue 3).

Every case is a FIELD.md scene document (no ``render`` object: the report and the tests add the
quality settings) plus what is needed to judge it: the length its depth errors are relative to,
the case it must match (translated and scaled variants), and the error bound the stability tests
hold the default settings to. :func:`cases` builds them all for one image size; the documents of
the default size are also exported as JSON next to this file (``json/<name>.json``) so they can
be rendered as they are (``isomarch-server render bench/scenes/json/smooth_blobs.json``); the
100,000-vertex cloud is left out of the export (a 5 MB document), run this module to get it::

    .venv/bin/python bench/scenes/suite.py --write bench/scenes/json             # the export
    .venv/bin/python bench/scenes/suite.py --write /tmp/s --all --size 320x180   # every case

Groups: ``smooth`` (a few soft vertices), ``cloud`` (1,000 and 100,000 vertices), ``thin``
(small radii, strong high-frequency noise), ``falloff`` (one scene per falloff), ``stiff``
(blinn sharpness 64, strengths over six orders of magnitude, thresholds 1e-6 of the field's
maximum and just below it) and ``extreme`` (translated to 1e5 and 1e7, radii 1e-4 and 1e4, a
grazing camera, a camera inside, all vertices at one point, overlapping duplicates).

Only numpy and the standard library: the scenes do not depend on the renderer.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: The image size of the exported documents and of the full report.
DEFAULT_SIZE = (160, 90)
#: Cases left out of the JSON export (their documents are megabytes).
NOT_EXPORTED = ("cloud_100k",)
#: The cases of the smoke report: one or two of each group, every code path the report has.
SMOKE = (
    "smooth_blobs",
    "cloud_1k",
    "thin_noisy_filament",
    "falloff_inverse_square",
    "stiff_blinn_sharp",
    "stiff_threshold_low_soft",
    "stiff_threshold_high",
    "extreme_small",
    "extreme_translated_1e7",
    "extreme_radius_1e-4",
    "extreme_grazing",
    "extreme_camera_inside",
    "extreme_duplicates",
)


@dataclass(frozen=True)
class Bound:
    """Error bound of the default render settings against the float64 reference.

    coverage: fraction of pixels where hit/miss disagree; depth_p99: 99th percentile of |Z -
    Z_ref| over pixels both hit, relative to the case's size; normal_p99_deg: 99th percentile of
    the angle between normals.
    """

    coverage: float = 0.005
    depth_p99: float = 2e-4
    normal_p99_deg: float = 2.0


#: The bound every stiff and extreme case is held to unless its entry says why not.
DEFAULT_BOUND = Bound()


@dataclass(frozen=True)
class Case:
    """One scene of the suite."""

    name: str
    group: str
    about: str
    doc: dict
    #: the length depth errors are relative to; None: the diagonal of the vertices' support box
    size: float | None = None
    #: the case this one is a translated or scaled copy of (same image, same error expected)
    base: str | None = None
    bound: Bound = DEFAULT_BOUND
    #: why `bound` differs from DEFAULT_BOUND, if it does
    bound_reason: str = ""
    #: the reference's samples per unit length (None: its default, 64 per feature length, which
    #: it derives from the radii and the noise, not from a surface far smaller than the radii)
    reference_samples_per_unit: float | None = None
    #: the report's image size for this case as a fraction of the report's size (big scenes)
    image_scale: float = 1.0
    tags: tuple[str, ...] = field(default_factory=tuple)

    def scene_size(self) -> float:
        """The length errors are relative to (see ``size``)."""
        if self.size is not None:
            return self.size
        return support_diagonal(self.doc)


def support_diagonal(doc: dict) -> float:
    """Diagonal of the box of every vertex's support sphere (tests/render/helpers.scene_size)."""
    pos = np.asarray(doc["mesh"]["vertices"], dtype=np.float64).reshape(-1, 3)
    rad = np.broadcast_to(np.asarray(doc["mesh"]["radius"], dtype=np.float64), (pos.shape[0],))
    lo = (pos - rad[:, None]).min(0)
    hi = (pos + rad[:, None]).max(0)
    return float(np.linalg.norm(hi - lo))


def _camera(position, look_at, fov, size, **extra) -> dict:
    w, h = size
    return {
        "position": [float(c) for c in position],
        "look_at": [float(c) for c in look_at],
        "fov_y_deg": fov,
        "width": int(w),
        "height": int(h),
        **extra,
    }


def _doc(vertices, radius, strength, field_: dict, camera: dict) -> dict:
    def lst(x):
        return np.asarray(x, dtype=np.float64).tolist() if np.ndim(x) else float(x)

    return {
        "mesh": {
            "vertices": np.asarray(vertices, dtype=np.float64).reshape(-1, 3).tolist(),
            "radius": lst(radius),
            "strength": lst(strength),
        },
        "field": field_,
        "camera": camera,
    }


# ---------------------------------------------------------------------------------------------
# The field in float64 numpy (to place thresholds relative to the field's maximum)
# ---------------------------------------------------------------------------------------------


def _k(falloff: str, q: np.ndarray, sharpness: float) -> np.ndarray:
    if falloff == "soft":
        return np.where(q < 1, (1 - np.minimum(q, 1)) ** 3, 0.0)
    if falloff == "blinn":
        return np.exp(-sharpness * q)
    raise ValueError(falloff)


def _density(points: np.ndarray, pos, rad, st, falloff: str, sharpness: float = 4.0):
    d = points[:, None, :] - pos[None]
    q = np.einsum("ijk,ijk->ij", d, d) / rad[None] ** 2
    return (st[None] * _k(falloff, q, sharpness)).sum(axis=1)


def _field_max(pos, rad, st, falloff: str, sharpness: float = 4.0) -> tuple[float, np.ndarray]:
    """max D (no noise) and where, by a coarse lattice then shrinking local searches."""
    lo = (pos - rad[:, None]).min(0)
    hi = (pos + rad[:, None]).max(0)
    axes = [np.linspace(lo[a], hi[a], 41) for a in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    pts = np.concatenate([pts, pos])
    vals = _density(pts, pos, rad, st, falloff, sharpness)
    best = pts[np.argmax(vals)]
    step = float(np.max(hi - lo)) / 40
    offs = np.stack(np.meshgrid(*[np.linspace(-1, 1, 5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for _ in range(60):
        cand = best + step * offs
        v = _density(cand, pos, rad, st, falloff, sharpness)
        best = cand[np.argmax(v)]
        step *= 0.6
    return float(_density(best[None], pos, rad, st, falloff, sharpness)[0]), best


# ---------------------------------------------------------------------------------------------
# Building blocks
# ---------------------------------------------------------------------------------------------


def _cloud(n: int, seed: int, ball: float, radius: tuple[float, float]):
    """n vertices uniform in a ball, radii uniform in `radius` (the grid benchmark's recipe)."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = d * ball * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    return pos, rng.uniform(*radius, n)


#: The small scene the translated and scaled cases are copies of: three soft vertices (one
#: negative) with two octaves of noise. frequency * lacunarity^o * translation is a whole
#: multiple of Perlin's period 256 for every octave, so translated copies show the same noise.
SMALL = {
    "vertices": [[-0.45, 0.0, 0.0], [0.45, 0.1, 0.0], [0.0, 0.5, -0.2]],
    "radius": 0.8,
    "strength": [1.0, 0.8, -0.3],
    "field": {
        "falloff": "soft",
        "threshold": 0.3,
        "noise": {"amplitude": 0.25, "frequency": 2.0, "octaves": 2},
    },
    "camera": ((0.3, 0.4, 3.0), (0.0, 0.1, 0.0), 35),
}
#: translations are whole multiples of this (256 / frequency)
_PERIOD = 128.0
_DIRECTION = np.array([0.8, -0.36, 0.48])  # unit length


def _small(size, offset=(0.0, 0.0, 0.0), scale: float = 1.0) -> dict:
    """SMALL moved by `offset` and scaled by `scale` about the origin (noise scaled with it)."""
    fld = copy.deepcopy(SMALL["field"])
    fld["noise"]["frequency"] /= scale
    pos, look, fov = SMALL["camera"]
    offset = np.asarray(offset, dtype=np.float64)
    return _doc(
        np.asarray(SMALL["vertices"]) * scale + offset,
        SMALL["radius"] * scale,
        SMALL["strength"],
        fld,
        _camera(np.asarray(pos) * scale + offset, np.asarray(look) * scale + offset, fov, size),
    )


def _translation(distance: float) -> np.ndarray:
    return np.round(_DIRECTION * distance / _PERIOD) * _PERIOD


#: A lumpy arrangement used by every falloff case: five vertices, one of them negative.
FALLOFF_VERTICES = [[-0.5, 0.0, 0.0], [0.45, 0.1, 0.0], [0.0, 0.55, -0.2], [0.1, -0.4, 0.3],
                    [0.05, 0.1, 0.55]]
FALLOFF_STRENGTHS = [1.0, 0.9, 0.8, 0.7, -0.35]
FALLOFF_PARAMS = {
    "linear": {"radius": 0.95, "threshold": 0.3},
    "soft": {"radius": 0.8, "threshold": 0.3},
    "wyvill": {"radius": 0.8, "threshold": 0.3},
    "blinn": {"radius": 0.7, "threshold": 0.3},
    "inverse_square": {"radius": 0.22, "threshold": 0.5},
}


# ---------------------------------------------------------------------------------------------
# The suite
# ---------------------------------------------------------------------------------------------


def cases(size: tuple[int, int] = DEFAULT_SIZE) -> list[Case]:
    """Every case of the suite, with cameras of `size` = (width, height) pixels."""
    out: list[Case] = []

    # smooth: a few soft vertices ----------------------------------------------------------
    out.append(
        Case(
            "smooth_blobs",
            "smooth",
            "four overlapping soft vertices: the easy case every method should get right",
            _doc(
                [[-0.6, 0.0, 0.0], [0.5, 0.15, 0.1], [0.0, 0.6, -0.3], [0.1, -0.5, 0.4]],
                [0.9, 0.8, 0.7, 0.75],
                1.0,
                {"falloff": "soft", "threshold": 0.3},
                _camera((0.5, 0.6, 4.5), (0.0, 0.05, 0.0), 35, size),
            ),
        )
    )

    # clouds ---------------------------------------------------------------------------------
    pos, rad = _cloud(1000, 2, 2.0, (0.2, 0.35))
    cam_cloud = _camera((1.5, 2.0, 7.5), (0, 0, 0), 40, size)
    out.append(
        Case(
            "cloud_1k",
            "cloud",
            "1,000 soft vertices in a ball of radius 2 (the grid benchmark's cloud)",
            _doc(pos, rad, 1.0, {"falloff": "soft", "threshold": 0.3}, cam_cloud),
        )
    )
    out.append(
        Case(
            "cloud_1k_inverse_square",
            "cloud",
            "the 1,000-vertex cloud with inverse_square (radii x0.2, T = 1): every term reaches "
            "everywhere, so marching and the reference pay N per evaluation",
            _doc(pos, rad * 0.2, 1.0, {"falloff": "inverse_square", "threshold": 1.0},
                 cam_cloud),
            image_scale=0.5,
        )
    )
    pos, rad = _cloud(100_000, 5, 2.0, (0.09, 0.12))
    out.append(
        Case(
            "cloud_100k",
            "cloud",
            "100,000 soft vertices (a particle cache): radii about 1.5x the mean spacing",
            _doc(pos, rad, 1.0, {"falloff": "soft", "threshold": 0.3}, cam_cloud),
            image_scale=0.75,
        )
    )

    # thin features ------------------------------------------------------------------------
    s = np.linspace(0, 1, 48)
    curve = np.stack(
        [1.6 * (s - 0.5), 0.35 * np.sin(2 * math.pi * s), 0.3 * np.cos(3 * math.pi * s)], 1
    )
    out.append(
        Case(
            "thin_noisy_filament",
            "thin",
            "a filament of 48 soft vertices of radius 0.06 (a tube about 0.07 across) with "
            "3 octaves of noise of amplitude 0.6 from frequency 12 (finest wavelength 0.02)",
            _doc(
                curve,
                0.06,
                1.0,
                {
                    "falloff": "soft",
                    "threshold": 0.3,
                    "noise": {"amplitude": 0.6, "frequency": 12.0, "octaves": 3},
                },
                _camera((0.15, 0.2, 1.6), (0.0, 0.0, 0.0), 40, size),
            ),
        )
    )

    # one case per falloff ------------------------------------------------------------------
    for fall, p in FALLOFF_PARAMS.items():
        out.append(
            Case(
                f"falloff_{fall}",
                "falloff",
                f"five {fall} vertices, one negative",
                _doc(
                    FALLOFF_VERTICES,
                    p["radius"],
                    FALLOFF_STRENGTHS,
                    {"falloff": fall, "threshold": p["threshold"]},
                    _camera((0.4, 0.5, 4.0), (0.0, 0.1, 0.05), 35, size),
                ),
            )
        )

    # stiff -------------------------------------------------------------------------------
    zig = np.array([[-0.6, 0, 0], [-0.3, 0.12, 0.05], [0.0, 0, -0.05], [0.3, 0.12, 0.0],
                    [0.6, 0, 0.05], [0.0, 0.3, 0.1], [0.0, -0.28, 0.0]])
    out.append(
        Case(
            "stiff_blinn_sharp",
            "stiff",
            "blinn with sharpness 64: each term falls by e^-64 across its radius; the seven "
            "blobs (surface radius 0.14 R) meet in narrow necks",
            _doc(zig, 0.85, 1.0, {"falloff": "blinn", "threshold": 0.3, "sharpness": 64.0},
                 _camera((0.3, 0.4, 2.6), (0.0, 0.05, 0.0), 35, size)),
        )
    )
    ring = np.array(
        [[0.55 * math.cos(a), 0.55 * math.sin(a), 0.15 * math.sin(2 * a)]
         for a in np.linspace(0, 2 * math.pi, 7, endpoint=False)]
    )
    out.append(
        Case(
            "stiff_strengths_6_orders",
            "stiff",
            "seven soft vertices with strengths 1e-3 ... 1e3 and T = 5e-4: F spans 1e-7 T to "
            "2e6 T; the strong vertices' surfaces sit at q = 0.99 where (1 - q)^3 is tiny",
            _doc(ring, 0.45, [10.0**k for k in range(-3, 4)],
                 {"falloff": "soft", "threshold": 5e-4},
                 _camera((0.3, 0.5, 3.4), (0, 0, 0), 40, size)),
        )
    )
    tri_pos = np.array([[-0.35, 0.0, 0.0], [0.35, 0.05, 0.0], [0.0, 0.45, 0.1]])
    tri_st = np.array([1.0, 0.8, 0.6])
    for fall, rad_, sharp in (("soft", 0.7, 4.0), ("blinn", 0.6, 4.0)):
        fmax, _ = _field_max(tri_pos, np.full(3, rad_), tri_st, fall, sharp)
        thr = 1e-6 * fmax
        out.append(
            Case(
                f"stiff_threshold_low_{fall}",
                "stiff",
                f"three {fall} vertices, T = 1e-6 of the field's maximum ({fmax:.4g}): "
                + ("the surface hugs the support rims, where F has a triple zero"
                   if fall == "soft" else "the surface lies far out in the tails (q ~ 3.5)"),
                _doc(tri_pos, rad_, tri_st.tolist(), {"falloff": fall, "threshold": thr},
                     _camera((0.4, 0.5, 5.5 if fall == "soft" else 7.0), (0.0, 0.15, 0.0),
                             35, size)),
            )
        )
    # Just below the maximum: a small lens around the maximum of three overlapping vertices.
    rad_hi = np.full(3, 0.7)
    fmax, where = _field_max(tri_pos, rad_hi, tri_st, "soft")
    thr = fmax * (1 - 1e-3)
    # its extent: where F = T along the axes from the maximum (a lens, so a few directions)
    dirs = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    reach = []
    for d in dirs:
        lo_, hi_ = 0.0, 0.5
        for _ in range(60):
            mid = 0.5 * (lo_ + hi_)
            if _density((where + mid * d)[None], tri_pos, rad_hi, tri_st, "soft")[0] > thr:
                lo_ = mid
            else:
                hi_ = mid
        reach.append(lo_)
    lens = 2 * float(max(reach))
    out.append(
        Case(
            "stiff_threshold_high",
            "stiff",
            f"three soft vertices, T = (1 - 1e-3) of the field's maximum: a lens about "
            f"{lens:.3g} across (errors relative to it) inside a support box 2.6 across",
            _doc(tri_pos, rad_hi, tri_st.tolist(), {"falloff": "soft", "threshold": thr},
                 _camera(where + np.array([0.1, 0.15, 1.0]) * 4 * lens, where, 30, size)),
            size=lens,
            reference_samples_per_unit=640 / lens,
        )
    )

    # extreme -------------------------------------------------------------------------------
    out.append(
        Case(
            "extreme_small",
            "extreme",
            "the small scene the translated and scaled cases copy: three soft vertices (one "
            "negative), two octaves of noise",
            _small(size),
        )
    )
    for dist, tag in ((1e5, "1e5"), (1e7, "1e7")):
        off = _translation(dist)
        out.append(
            Case(
                f"extreme_translated_{tag}",
                "extreme",
                f"extreme_small moved by {off.tolist()} ({np.linalg.norm(off):.4g} from the "
                "origin; whole noise periods, so the same image)",
                _small(size, offset=off),
                base="extreme_small",
            )
        )
    for radius, tag in ((1e-4, "1e-4"), (1e4, "1e4")):
        scale = radius / SMALL["radius"]
        out.append(
            Case(
                f"extreme_radius_{tag}",
                "extreme",
                f"extreme_small scaled by {scale:g} (radius {radius:g}, camera and noise "
                "frequency scaled with it)",
                _small(size, scale=scale),
                base="extreme_small",
            )
        )
    # grazing: a slab of soft vertices on a jittered 16 x 16 lattice; the camera sits just
    # above its top and looks along it
    rng = np.random.default_rng(7)
    gx, gz = np.meshgrid(np.linspace(-3, 3, 16), np.linspace(-3, 3, 16))
    slab = np.stack([gx.ravel(), 0.03 * rng.normal(size=gx.size), gz.ravel()], 1)
    top = _slab_top(slab, 0.6, 0.3)
    out.append(
        Case(
            "extreme_grazing",
            "extreme",
            f"a flat-ish slab (256 soft vertices, top at y = {top:.4f}); the camera 0.04 above "
            "it looks along it: rays meet the surface at a few degrees",
            _doc(slab, 0.6, 1.0, {"falloff": "soft", "threshold": 0.3},
                 _camera((-2.6, top + 0.04, -1.9), (2.0, top - 0.05, 1.2), 40, size)),
        )
    )
    out.append(
        Case(
            "extreme_camera_inside",
            "extreme",
            "the smooth blobs seen from inside the largest one, looking through its far wall",
            _doc(
                [[-0.6, 0.0, 0.0], [0.5, 0.15, 0.1], [0.0, 0.6, -0.3], [0.1, -0.5, 0.4]],
                [0.9, 0.8, 0.7, 0.75],
                1.0,
                {"falloff": "soft", "threshold": 0.3},
                _camera((-0.55, 0.05, 0.05), (0.6, 0.2, -0.2), 70, size),
            ),
        )
    )
    n_one = 24
    out.append(
        Case(
            "extreme_one_point",
            "extreme",
            f"{n_one} vertices at one point with radii 0.3 ... 1.0 and strengths 0.1 ... 1 "
            "(some negative): a sphere-like surface from coincident centres",
            _doc(
                np.tile([[0.3, -0.2, 0.1]], (n_one, 1)),
                np.linspace(0.3, 1.0, n_one).tolist(),
                [(-0.5 if i % 5 == 4 else 1.0) * (0.1 + 0.9 * i / (n_one - 1))
                 for i in range(n_one)],
                {"falloff": "wyvill", "threshold": 1.5},
                _camera((0.6, 0.2, 3.4), (0.3, -0.2, 0.1), 35, size),
            ),
        )
    )
    blob_pos = np.array([[-0.6, 0.0, 0.0], [0.5, 0.15, 0.1], [0.0, 0.6, -0.3],
                         [0.1, -0.5, 0.4]])
    blob_rad = np.array([0.9, 0.8, 0.7, 0.75])
    out.append(
        Case(
            "extreme_duplicates",
            "extreme",
            "smooth_blobs with every vertex given three times at a third of the strength (one "
            "copy nudged by 1e-7): the same field, so the same image as smooth_blobs",
            _doc(
                np.concatenate([blob_pos, blob_pos, blob_pos + 1e-7]),
                np.tile(blob_rad, 3),
                1.0 / 3.0,
                {"falloff": "soft", "threshold": 0.3},
                _camera((0.5, 0.6, 4.5), (0.0, 0.05, 0.0), 35, size),
            ),
            base="smooth_blobs",
        )
    )
    return out


# ---------------------------------------------------------------------------------------------
# Headline cases at film size, and animated cases (not part of `cases()` nor of the export)
# ---------------------------------------------------------------------------------------------

#: The image size of the report's film section.
FILM_SIZE = (1280, 720)
#: FIELD.md section 7's minimal document (without its camera's size).
MINIMAL = {
    "mesh": {"vertices": [[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0]], "radius": 0.7, "strength": 1.0},
    "field": {"falloff": "soft", "threshold": 0.3,
              "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2}},
    "camera": {"position": [0.0, 0.0, 4.0], "look_at": [0.0, 0.0, 0.0], "fov_y_deg": 40},
}


def minimal(size: tuple[int, int] = DEFAULT_SIZE, noise: bool = True) -> dict:
    """FIELD.md's minimal document with a camera of `size` pixels, with or without its noise."""
    doc = copy.deepcopy(MINIMAL)
    if not noise:
        del doc["field"]["noise"]
    doc["camera"].update(width=int(size[0]), height=int(size[1]))
    return doc


def film_cases(size: tuple[int, int] = FILM_SIZE) -> list[Case]:
    """The report's headline cases, rendered at film size: the minimal document's two balls
    without and with its noise, smooth_blobs and the 1,000-vertex cloud."""
    named = by_name(size)
    return [
        Case("minimal_two_balls", "film", "FIELD.md's minimal document without its noise: "
             "two soft balls of radius 0.7 merged at a waist", minimal(size, noise=False)),
        named["smooth_blobs"],
        named["cloud_1k"],
        Case("minimal_noise", "film", "FIELD.md's minimal document as it is: the two balls "
             "with 2 octaves of noise of amplitude 0.2 from frequency 3", minimal(size)),
    ]


@dataclass(frozen=True)
class Animation:
    """A short sequence of scene documents (one per frame) for the report's flicker table.
    Depth errors are relative to the first frame's size (the support diagonal)."""

    name: str
    about: str
    frames: tuple[dict, ...]

    def scene_size(self) -> float:
        return support_diagonal(self.frames[0])


#: The animated cases' frame count and image size.
ANIMATION_FRAMES = 8
ANIMATION_SIZE = DEFAULT_SIZE
#: Per-frame drift of the two balls' vertices, world units: about 1/7 of a cell of the default
#: grid (resolution 160: cells of 0.0093 on this scene).
BALL_DRIFT = 0.0013
#: Per-frame move of the noise offset, in noise coordinates (f p + offset; f = 3, so 0.0067
#: world units at the first octave).
NOISE_OFFSET_STEP = (0.02, 0.01, 0.0)


def animated_cases(size: tuple[int, int] = ANIMATION_SIZE,
                   frames: int = ANIMATION_FRAMES) -> list[Animation]:
    """Two animations of the minimal document: its balls drifting by a small fraction of a
    cell per frame (no noise), and its noise offset moving (vertices fixed)."""
    drift = []
    for k in range(frames):
        doc = minimal(size, noise=False)
        d = BALL_DRIFT * k
        doc["mesh"]["vertices"] = [[-0.4 + d, 0.5 * d, 0.0], [0.4 - 0.5 * d, 0.0, 0.7 * d]]
        drift.append(doc)
    moving_noise = []
    for k in range(frames):
        doc = minimal(size)
        doc["field"]["noise"]["offset"] = [c * k for c in NOISE_OFFSET_STEP]
        moving_noise.append(doc)
    return [
        Animation("anim_balls_drift", "the minimal document's two balls (no noise) drifting "
                  f"by (d, d/2, 0) and (-d/2, 0, 0.7 d) per frame, d = {BALL_DRIFT:g} (about 1/7 "
                  "of a default grid cell)", tuple(drift)),
        Animation("anim_noise_offset", "the minimal document with its noise offset moving by "
                  f"{list(NOISE_OFFSET_STEP)} per frame (noise coordinates)", tuple(moving_noise)),
    ]


def _slab_top(pos: np.ndarray, radius: float, threshold: float) -> float:
    """Height of the slab's surface above the middle of the lattice (soft falloff)."""
    ys = np.linspace(0, radius, 4001)
    pts = np.stack([np.zeros_like(ys), ys, np.zeros_like(ys)], 1)
    d = _density(pts, pos, np.full(pos.shape[0], radius), np.ones(pos.shape[0]), "soft")
    return float(ys[np.nonzero(d > threshold)[0].max()])


def by_name(size: tuple[int, int] = DEFAULT_SIZE) -> dict[str, Case]:
    return {c.name: c for c in cases(size)}


def write_json(folder: Path, size: tuple[int, int] = DEFAULT_SIZE, every: bool = False) -> None:
    """Writes each case's document as ``<name>.json`` (without NOT_EXPORTED unless `every`)."""
    folder.mkdir(parents=True, exist_ok=True)
    for c in cases(size):
        if c.name in NOT_EXPORTED and not every:
            continue
        (folder / f"{c.name}.json").write_text(dumps(c.doc))


def dumps(doc: dict) -> str:
    """A document as JSON with one line per object member, arrays on one line."""
    def member(key: str, value, indent: str) -> str:
        if isinstance(value, dict):
            inner = ",\n".join(member(k, v, indent + "  ") for k, v in value.items())
            return f'{indent}"{key}": {{\n{inner}\n{indent}}}'
        return f'{indent}"{key}": {json.dumps(value)}'

    body = ",\n".join(member(k, v, "  ") for k, v in doc.items())
    return "{\n" + body + "\n}\n"


def main() -> None:
    ap = argparse.ArgumentParser(description="write the suite's scene documents as JSON")
    ap.add_argument("--write", type=Path, required=True, help="folder to write into")
    ap.add_argument("--size", default="x".join(map(str, DEFAULT_SIZE)), help="WxH pixels")
    ap.add_argument("--all", action="store_true", help="also the cases left out by default")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.split("x"))
    write_json(args.write, (w, h), every=args.all)


if __name__ == "__main__":
    main()
