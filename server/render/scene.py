"""The scene document of ../shared/FIELD.md as typed, validated models.

A :class:`Scene` is what every renderer (the OpenCL grid and marching methods, the numpy
reference) takes. Validation errors name the offending field (pydantic's ``loc``) and the limit.
Render settings (quality knobs, method, channels) live in :class:`RenderSettings`, which has
defaults that give a good image of the minimal FIELD.md document.
"""

from __future__ import annotations

import math
from enum import StrEnum
from typing import Annotated, ClassVar, Literal

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    field_validator,
    model_validator,
)


def _integral(value: object) -> object:
    """A number with no fraction written as a float (32.0, 1e3) as the int it is: JSON does not
    tell 32.0 from 32 (RFC 8259) and the contract's ``integer`` (JSON Schema's: any number with
    a zero fraction) takes both, while strict validation takes only an int. Anything else
    (32.5, "32", true) is left for the int validation to refuse."""
    if isinstance(value, float) and value.is_integer() and abs(value) <= 2**53:
        return int(value)
    return value


#: what an integer member of a scene or a job document carries: 32 or 32.0, never 32.5, "32" or
#: true. Put after the member's Field constraints (Annotated[int, Field(ge=...), INTEGRAL]), so
#: that its JSON schema keeps minimum and maximum.
INTEGRAL = BeforeValidator(_integral)
Integer = Annotated[int, INTEGRAL]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = tuple[FiniteFloat, FiniteFloat, FiniteFloat]

#: Largest |coordinate| accepted (FIELD.md section 1 promises accuracy up to 1e7).
MAX_COORD = 1.0e8
#: Smallest radius accepted: 1 / R^2 must stay a finite float32 (and a normal one).
MIN_RADIUS = 1.0e-15
#: Largest radius accepted: R^2, and the local coordinates of the box it spans, stay far inside
#: float32 (and 1 / R^2 a normal float32).
MAX_RADIUS = 1.0e15
#: Largest |strength|: the kernels sum s k(q) over up to a million vertices, times the noise
#: factor, in float32 (FLT_MAX is 3.4e38).
MAX_STRENGTH = 1.0e20
#: Smallest threshold: the kernels compare F with T in float32, where anything under 1.2e-38
#: is subnormal or zero (a 5e-324 threshold would be 0 there, and every point inside).
MIN_THRESHOLD = 1.0e-30
#: Narrowest vertical field of view, degrees: the projection divides by tan(fov_y / 2), and the
#: float32 ray directions of adjacent pixels stop differing long before tan underflows.
MIN_FOV_Y_DEG = 1.0e-3
#: Most antialiasing strata per axis (render.samples): 8 x 8 = 64 sub-samples a pixel.
MAX_SAMPLES = 8


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Falloff(StrEnum):
    """The kernel k(q) of FIELD.md section 2, with q = |p - v|^2 / R^2."""

    linear = "linear"
    soft = "soft"
    wyvill = "wyvill"
    blinn = "blinn"
    inverse_square = "inverse_square"

    @property
    def compact(self) -> bool:
        """True when k(q) = 0 for q >= 1."""
        return self in (Falloff.linear, Falloff.soft, Falloff.wyvill)


class Channel(StrEnum):
    """Optional output channel groups (R, G, B, A, Z are always written)."""

    N = "N"  # world-space outward unit normal: N.X, N.Y, N.Z
    P = "P"  # world-space hit position: P.X, P.Y, P.Z
    T = "T"  # ray distance t along the unit direction (single channel "T")
    cost = "cost"  # number of field or interpolant evaluations for the pixel


def _check_vec(v: Vec3, what: str) -> Vec3:
    if max(abs(c) for c in v) > MAX_COORD:
        raise ValueError(f"{what} coordinates must satisfy |x| <= {MAX_COORD:g}")
    return v


Radius = Annotated[float, Field(ge=MIN_RADIUS, le=MAX_RADIUS, allow_inf_nan=False)]
Strength = Annotated[float, Field(ge=-MAX_STRENGTH, le=MAX_STRENGTH, allow_inf_nan=False)]


class Mesh(_Model):
    """The base mesh: vertices with a support radius and a strength each (or one for all)."""

    vertices: list[Vec3] = Field(min_length=1, description="vertex positions, world units")
    radius: Radius | list[Radius] = Field(
        description="support radius R, 1e-15 <= R <= 1e15, one number or one per vertex"
    )
    strength: Strength | list[Strength] = Field(
        default=1.0,
        description="strength s (any sign, |s| <= 1e20), one number or one per vertex",
    )

    @field_validator("vertices")
    @classmethod
    def _vertices_in_range(cls, v: list[Vec3]) -> list[Vec3]:
        arr = np.asarray(v, dtype=np.float64)
        if np.abs(arr).max() > MAX_COORD:
            raise ValueError(f"vertex coordinates must satisfy |x| <= {MAX_COORD:g}")
        return v

    @model_validator(mode="after")
    def _per_vertex_lengths(self) -> Mesh:
        n = len(self.vertices)
        for name in ("radius", "strength"):
            val = getattr(self, name)
            if isinstance(val, list) and len(val) != n:
                raise ValueError(
                    f"{name} has {len(val)} values but the mesh has {n} vertices; "
                    "give one number or one per vertex"
                )
        return self

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(positions (N,3), radii (N,), strengths (N,)) as float64 arrays."""
        pos = np.asarray(self.vertices, dtype=np.float64).reshape(-1, 3)
        n = pos.shape[0]
        rad = np.broadcast_to(np.asarray(self.radius, dtype=np.float64), (n,)).copy()
        st = np.broadcast_to(np.asarray(self.strength, dtype=np.float64), (n,)).copy()
        return pos, rad, st


class Noise(_Model):
    """fBm of Perlin's improved noise multiplied into the density (FIELD.md section 3)."""

    amplitude: Annotated[float, Field(ge=0, le=1e3, allow_inf_nan=False)]
    frequency: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)]
    octaves: Annotated[int, Field(ge=1, le=12), INTEGRAL] = 1
    lacunarity: Annotated[float, Field(gt=0, le=16, allow_inf_nan=False)] = 2.0
    gain: Annotated[float, Field(ge=0, le=4, allow_inf_nan=False)] = 0.5
    offset: Vec3 = (0.0, 0.0, 0.0)

    #: |perlin(p)| <= PERLIN_BOUND for improved noise: the maximum over all corner gradients
    #: is about 1.0364 (Perlin's table reaches at least 1.0063), so culling stays conservative.
    PERLIN_BOUND: ClassVar[float] = 1.05

    def fbm_bound(self) -> float:
        """An upper bound on |fbm(p)| over all p."""
        return self.PERLIN_BOUND * sum(self.gain**o for o in range(self.octaves))

    def factor_range(self) -> tuple[float, float]:
        """Bounds (lo, hi) on the noise factor 1 + a * fbm(p)."""
        b = self.amplitude * self.fbm_bound()
        return 1.0 - b, 1.0 + b


class FieldSpec(_Model):
    """The density field: one falloff for all vertices, a threshold, optional noise."""

    falloff: Falloff
    threshold: Annotated[float, Field(ge=MIN_THRESHOLD, allow_inf_nan=False)] = Field(
        description="the iso-value T of the surface F = T, at least 1e-30"
    )
    sharpness: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] = Field(
        default=4.0, description="Blinn's b in exp(-b q); used by the blinn falloff only"
    )
    noise: Noise | None = None


class Camera(_Model):
    """Pinhole camera of FIELD.md section 5."""

    position: Vec3
    look_at: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)
    fov_y_deg: Annotated[float, Field(ge=MIN_FOV_Y_DEG, lt=180, allow_inf_nan=False)] = Field(
        description="vertical field of view in degrees, 0.001 <= fov_y_deg < 180"
    )
    width: Annotated[int, Field(ge=1, le=65536), INTEGRAL]
    height: Annotated[int, Field(ge=1, le=65536), INTEGRAL]
    near: Annotated[float, Field(ge=0, allow_inf_nan=False)] = 0.0
    far: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _geometry(self) -> Camera:
        _check_vec(self.position, "camera.position")
        _check_vec(self.look_at, "camera.look_at")
        f = np.subtract(self.look_at, self.position)
        if np.linalg.norm(f) <= 1e-12 * max(1.0, np.abs(self.position).max()):
            raise ValueError("camera.look_at must differ from camera.position")
        up = np.asarray(self.up, dtype=np.float64)
        if np.linalg.norm(up) == 0:
            raise ValueError("camera.up must be a non-zero vector")
        fn = f / np.linalg.norm(f)
        un = up / np.linalg.norm(up)
        if np.linalg.norm(np.cross(fn, un)) < 1e-9:
            raise ValueError("camera.up must not be parallel to the view direction")
        if self.far is not None and self.far <= self.near:
            raise ValueError("camera.far must be greater than camera.near")
        return self

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The orthonormal (f, r, u) of FIELD.md section 5, float64."""
        f = np.subtract(self.look_at, self.position).astype(np.float64)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, dtype=np.float64))
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def ray_directions(self) -> np.ndarray:
        """Unit ray directions (H, W, 3) float64 for every pixel centre, row 0 at the top."""
        f, r, u = self.basis()
        w, h = self.width, self.height
        tan_half = math.tan(math.radians(self.fov_y_deg) / 2.0)
        x = (2.0 * (np.arange(w) + 0.5) / w - 1.0) * tan_half * w / h
        y = (1.0 - 2.0 * (np.arange(h) + 0.5) / h) * tan_half
        d = f[None, None, :] + x[None, :, None] * r[None, None, :] + y[:, None, None] * u
        return d / np.linalg.norm(d, axis=-1, keepdims=True)


class GridSettings(_Model):
    """Quality knobs of the grid method (the 2005 note's method)."""

    resolution: Annotated[int, Field(ge=4, le=4096), INTEGRAL] | Literal["auto"] = Field(
        default="auto",
        description="cells along the longest axis of the surface's bounding box; 'auto': "
        "so that a cell covers about cell_pixels pixels on screen (the box's bounding sphere "
        "as the camera sees it, at most the image's diagonal) and is no larger than the "
        "vertices' median support radius, rounded to the nearest of 20, 40, 80 and 160 (the "
        "frame's stats give the choice: resolution, resolution_from, footprint_px)",
    )
    cell_pixels: Annotated[float, Field(ge=1, le=64, allow_inf_nan=False)] = Field(
        default=4.0,
        description="with resolution 'auto': the size of a cell on screen, in pixels (smaller: "
        "a finer grid, more preparation, fewer cells for a ray to walk)",
    )
    substeps: Annotated[int, Field(ge=1, le=64), INTEGRAL] = Field(
        default=4,
        deprecated=True,
        description="no effect: the grid finds the exact first root of the trilinear "
        "interpolant in each cell it crosses (accepted so that older documents still validate)",
    )
    no_miss: bool | Literal["auto"] = Field(
        default="auto",
        description="trace the cells whose corners agree but whose conservative bound on F "
        "admits a crossing ('maybe' cells: sub-cell features, grazing rims) on the true field "
        "with Lipschitz-safe steps (segment tracing), so no crossing wider than the smallest "
        "step is missed (false: only the corners' interpolant, faster where sub-cell features "
        "do not matter, and it misses them). 'auto': on, except for inverse_square with more "
        "than 16 vertices, where every vertex reaches every point and each safe step's bounds "
        "sum them all (on a 1,000-vertex cloud at 1280x720, 2.3-3x the interpolant's render time)",
    )
    front: Literal["octree", "vertex"] = Field(
        default="octree",
        description="how bricks are found: 'octree' descends from the whole box through boxes "
        "whose bound on F straddles T (complete); 'vertex' spreads from the bricks holding "
        "vertices while the bound reaches T (the 2005 note's front; misses surfaces that rise "
        "between weak vertices once cells are small)",
    )

    #: the rungs resolution 'auto' chooses from (the report's sweep measures each)
    AUTO_RESOLUTIONS: ClassVar[tuple[int, ...]] = (20, 40, 80, 160)
    #: no_miss 'auto': inverse_square scenes of more vertices than this go without
    NO_MISS_INVERSE_SQUARE_VERTICES: ClassVar[int] = 16

    @property
    def resolution_bound(self) -> int:
        """The most cells along the box's longest axis this setting can give (what the
        service's limits and memory bounds are checked against, before any camera is seen)."""
        return self.AUTO_RESOLUTIONS[-1] if self.resolution == "auto" else self.resolution


class MarchSettings(_Model):
    """Quality knobs of the plain ray-marching baseline."""

    steps: Annotated[int, Field(ge=4, le=65536), INTEGRAL] = Field(
        default=640,
        description="fixed steps across the longest axis of the surface's bounding box "
        "(step = longest extent / steps)",
    )


class SegmentSettings(_Model):
    """Segment tracing (Galin et al. 2020): Lipschitz-safe steps on F along the ray."""

    resolution: Annotated[int, Field(ge=64, le=1 << 24), INTEGRAL] = Field(
        default=1 << 16,
        description="the smallest step is the longest extent of the surface's bounding box "
        "divided by this; where the bound asks for less (a ray grazing the surface) the ray "
        "samples at that step, so only a pocket thinner than it can be missed",
    )


class RenderSettings(_Model):
    """How to render: method, quality and output channels."""

    method: Literal["grid", "march", "segment", "auto"] = Field(
        default="grid",
        description="grid: the 2005 note's grid (prepared corners, DDA, the interpolant's "
        "first root refined on F); march: plain ray marching at fixed steps (the baseline; "
        "misses what falls between steps); segment: segment tracing, Lipschitz-safe steps on "
        "F; auto: the grid or segment tracing, whichever a cost model predicts faster for "
        "the scene (never march), stated with its reason in the frame's stats "
        "(method_reason)",
    )
    grid: GridSettings = GridSettings()
    march: MarchSettings = MarchSettings()
    segment: SegmentSettings = SegmentSettings()
    bisect_iters: Annotated[int, Field(ge=0, le=60), INTEGRAL] = Field(
        default=10, description="bisection steps on a bracketed sign change"
    )
    refine_iters: Annotated[int, Field(ge=0, le=32), INTEGRAL] = Field(
        default=8,
        description="grid method: regula-falsi steps on the true field F around the root "
        "found on the interpolant (0: keep the interpolant's root)",
    )
    tail_cutoff: Annotated[float, Field(gt=0, le=1e-2, allow_inf_nan=False)] = Field(
        default=1e-9,
        description="blinn and inverse_square: a vertex's term is dropped where it is below "
        "tail_cutoff * threshold",
    )
    channels: list[Channel] = Field(default_factory=list)
    samples: Annotated[int, Field(ge=1, le=MAX_SAMPLES), INTEGRAL] = Field(
        default=1,
        description="antialiasing: n x n stratified sub-samples per pixel, 1 <= n <= 8 (1: one "
        "ray through each pixel centre). A is then the covered fraction of the samples, R, G, B "
        "their mean (premultiplied), Z, T, N and P those of the nearest covered sample, cost "
        "their sum (docs/field.md, Samples)",
    )
    adaptive: bool = Field(
        default=True,
        description="with samples > 1: trace one ray per pixel first, then the n x n samples "
        "only of pixels whose 3x3 neighbourhood shows an edge (coverage, a depth jump, a sharp "
        "turn of N); false: every pixel gets n x n samples",
    )
    z_background: FiniteFloat = Field(
        default=1.0e10, description="Z written where A = 0 (finite, so no Inf reaches a file)"
    )

    @field_validator("channels")
    @classmethod
    def _unique(cls, v: list[Channel]) -> list[Channel]:
        return sorted(set(v), key=lambda c: c.value)


class Scene(_Model):
    """A whole render request: mesh, field, camera and render settings."""

    mesh: Mesh
    field: FieldSpec
    camera: Camera
    render: RenderSettings = RenderSettings()

    def with_method(self, method: str) -> Scene:
        """This scene with ``render.method`` set to ``method`` (a copy; the rest shared)."""
        render = self.render.model_copy(update={"method": method})
        return self.model_copy(update={"render": render})

    @property
    def no_miss(self) -> bool:
        """Whether the grid method runs in the no-miss mode (``grid.no_miss``, 'auto' resolved
        for this scene's falloff and vertex count); False for the other methods."""
        if self.render.method != "grid":
            return False
        setting = self.render.grid.no_miss
        if setting != "auto":
            return setting
        return not (
            self.field.falloff is Falloff.inverse_square
            and len(self.mesh.vertices) > GridSettings.NO_MISS_INVERSE_SQUARE_VERTICES
        )
