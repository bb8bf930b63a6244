"""``render.method = "auto"``: the grid or segment tracing, whichever a cost model predicts is
faster for the scene (issue 11).

Both candidates miss nothing wider than their smallest step: the grid in its no-miss mode
(``grid.no_miss``, on by default except for inverse_square with more than 16 vertices, where
it renders on the interpolant) and segment tracing by construction. Plain marching samples at fixed
steps and misses what falls between them (the report's cloud_1k at 1280x720: 15 gross pixels at
640 steps), so auto never picks it; a scene that wants it says ``method: "march"``.

The model (:func:`predict`) predicts the ratio of the two methods' times from features known
before any kernel runs, from the host's analytic bound (prep.prepare_field) and the camera:

- ``rays``: camera pixels (one ray each; antialiasing's extra rays are not counted);
- ``terms``: the field terms one evaluation sums near the surface: the supports' volume in the
  box over the box's volume, between 1 and the vertex count (every vertex for inverse_square,
  whose support is the whole box), plus NOISE_OCTAVE_TERMS per noise octave;
- ``vertices``: the vertex count (the bins both methods build);
- ``resolution``: lattice.grid_resolution on the host's box, before the device tightens it
  (the frame's own, from the tightened box's footprint, may be a step of the ladder below).

log(segment / grid) = c0 + c1 log rays + c2 log terms + c3 log vertices + c4 log resolution:
the grid pays its preparation once per frame and few evaluations per ray, segment tracing
nothing up front and an evaluation of F and its bound at every step of every ray, so more rays
and costlier evaluations favour the grid. Segment tracing is chosen where the predicted ratio
is at most SEGMENT_MARGIN: the fit's residuals are about 0.34 in log (40%), and the grid is
the method the report checks most (its no-miss mode had no gross pixel on any case; segment
tracing one, on stiff_threshold_high).

MODEL is fitted with ``bench/bench_auto.py --fit`` (least squares on the log ratio over the
suite's cases at 80x45 to 640x360; the bench prints how often auto lands within 1.25x of the
faster method, and the same with each case left out of the fit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .lattice import grid_resolution
from .prep import FieldPrep
from .scene import Scene

#: one noise octave costs about this many falloff terms of an evaluation (a Perlin lattice
#: gradient blend against a distance and a polynomial)
NOISE_OCTAVE_TERMS = 4.0
#: segment tracing is chosen only where predicted at most this share of the grid's time
SEGMENT_MARGIN = 0.8

#: the features of the log-ratio model, in MODEL's order after the constant
MODEL_FEATURES = ("rays", "terms", "vertices", "resolution")
#: c0..c4 of log(segment / grid), fitted by bench/bench_auto.py --fit on PoCL, AMD EPYC (2
#: cores), 2026-12-22: 95 case-size pairs, residual sd 0.335; auto within 1.25x of the faster
#: method on 85 of them (84 with each case left out of the fit), always-grid on 79. A second
#: run with these constants (stop 20, at its commit e5df344 of this code): 90 of 96,
#: always-grid 87; its refit (-1.772, 0.217, 0.279, -0.011, -0.13), residual sd 0.289. A third
#: (530d6fb's code, an AMD EPYC of family 26 with Debian's PoCL 3.1; bench/results/auto.json):
#: 92 of 96, always-grid 86; refit (-1.648, 0.165, 0.317, -0.001, -0.044), residual sd 0.322
MODEL: tuple[float, ...] = (-1.77, 0.174, 0.274, -0.001, -0.028)


@dataclass(frozen=True)
class Choice:
    """What auto picked, the model's figures, and why, in words."""

    method: str
    #: predicted segment tracing time over the grid's (nan where nothing was predicted)
    ratio: float
    features: dict[str, float]
    reason: str


def features(scene: Scene, prep: FieldPrep) -> dict[str, float]:
    """The model's inputs for ``scene`` (see the module docstring), from the host's bound."""
    cam = scene.camera
    res, _, _ = grid_resolution(scene.render.grid, cam, prep)
    n = int(prep.pos.shape[0])
    vol = float(np.prod(np.maximum(prep.box_hi, 1e-30)))
    ball = 4.0 / 3.0 * math.pi * prep.support.astype(np.float64) ** 3
    terms = float(np.minimum(ball, vol).sum() / vol) if n else 0.0
    terms = min(max(terms, 1.0), max(n, 1))
    noise = scene.field.noise
    if noise is not None and noise.amplitude > 0:
        terms += NOISE_OCTAVE_TERMS * noise.octaves
    return {
        "rays": float(cam.width * cam.height),
        "terms": terms,
        "vertices": float(n),
        "resolution": float(res),
    }


def _row(f: dict[str, float]) -> list[float]:
    return [1.0] + [math.log(max(f[k], 1.0)) for k in MODEL_FEATURES]


def predict(f: dict[str, float], model: tuple[float, ...] = MODEL) -> float:
    """Predicted segment tracing time over the grid's for features ``f``."""
    return math.exp(sum(c * x for c, x in zip(model, _row(f))))


def choose(scene: Scene, prep: FieldPrep) -> Choice:
    """The method ``auto`` resolves to for ``scene`` whose host bound is ``prep``. A scene
    whose method is set is returned as it is (reason 'set')."""
    if scene.render.method != "auto":
        return Choice(scene.render.method, math.nan, {}, "set")
    if prep.empty:
        return Choice("grid", math.nan, {}, "grid: the field never reaches T, nothing to trace")
    f = features(scene, prep)
    ratio = predict(f)
    method = "segment" if ratio <= SEGMENT_MARGIN else "grid"
    reason = (
        f"{method}: segment tracing predicted at {ratio:.2f}x the grid's time "
        f"({f['rays']:.0f} rays, field terms per evaluation about {f['terms']:.3g}, "
        f"{f['vertices']:.0f} vertices, grid resolution {f['resolution']:.0f} on the host's "
        f"untightened box; segment at or below {SEGMENT_MARGIN}x)"
    )
    return Choice(method, ratio, f, reason)


def resolve(scene: Scene, prep: FieldPrep) -> tuple[Scene, Choice]:
    """``scene`` with ``render.method`` set to what :func:`choose` picks, and the choice."""
    choice = choose(scene, prep)
    if scene.render.method != "auto":
        return scene, choice
    return scene.with_method(choice.method), choice


def fit(rows: list[dict[str, float]], ratios: list[float]) -> tuple[float, ...]:
    """MODEL's constants by least squares on log ``ratios`` (measured segment / grid times)
    against the features ``rows``."""
    a = np.array([_row(f) for f in rows], dtype=np.float64)
    y = np.log(np.asarray(ratios, dtype=np.float64))
    x, *_ = np.linalg.lstsq(a, y, rcond=None)
    return tuple(float(v) for v in x)
