"""Comparison of a rendered Frame with the float64 reference, shared by the render tests."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from isomarch.server.render.engine import Frame
from isomarch.server.render.reference import ReferenceImage

#: The minimal document of FIELD.md section 7, as the tests render it.
MINIMAL = {
    "mesh": {"vertices": [[-0.4, 0, 0], [0.4, 0, 0]], "radius": 0.7, "strength": 1.0},
    "field": {
        "falloff": "soft",
        "threshold": 0.3,
        "noise": {"amplitude": 0.2, "frequency": 3.0, "octaves": 2},
    },
    "camera": {
        "position": [0, 0, 4],
        "look_at": [0, 0, 0],
        "fov_y_deg": 40,
        "width": 640,
        "height": 480,
    },
}


@dataclass
class Comparison:
    coverage_disagree: float  # fraction of pixels
    misses: int  # reference hit, frame missed
    false_hits: int
    depth_mean: float  # |Z - Z_ref| over pixels both hit, relative to `size`
    depth_p99: float
    depth_max: float
    normal_p99_deg: float | None
    #: FIELD.md section 8: coverage disagreements plus covered pixels off by > 1e-3 of the size
    gross: int
    wrong_depth: int  # the second part: both cover, depth off by more than GROSS_DEPTH


#: depth error (relative to the scene size) beyond which a covered pixel is gross
GROSS_DEPTH = 1e-3


def compare(frame: Frame, ref: ReferenceImage, size: float) -> Comparison:
    a = frame.channels["A"] > 0.5
    both = a & ref.hit
    derr = np.abs(frame.channels["Z"][both].astype(np.float64) - ref.depth[both]) / size
    wrong_depth = int(np.sum(derr > GROSS_DEPTH))
    nerr = None
    if "N.X" in frame.channels and both.any():
        n = np.stack([frame.channels[f"N.{c}"] for c in "XYZ"], -1)[both].astype(np.float64)
        nr = ref.normal[both]
        ok = np.all(np.isfinite(nr), axis=1)
        cos = np.clip(np.sum(n[ok] * nr[ok], axis=1), -1, 1)
        nerr = float(np.percentile(np.degrees(np.arccos(cos)), 99)) if ok.any() else None
    return Comparison(
        coverage_disagree=float(np.mean(a != ref.hit)),
        misses=int(np.sum(ref.hit & ~a)),
        false_hits=int(np.sum(a & ~ref.hit)),
        depth_mean=float(derr.mean()) if derr.size else 0.0,
        depth_p99=float(np.percentile(derr, 99)) if derr.size else 0.0,
        depth_max=float(derr.max()) if derr.size else 0.0,
        normal_p99_deg=nerr,
        gross=int(np.sum(a != ref.hit)) + wrong_depth,
        wrong_depth=wrong_depth,
    )


def scene_size(scene) -> float:
    """The scale depth errors are relative to: the diagonal of the vertices' support box."""
    pos, rad, _ = scene.mesh.arrays()
    lo = (pos - rad[:, None]).min(0)
    hi = (pos + rad[:, None]).max(0)
    return float(np.linalg.norm(hi - lo))
