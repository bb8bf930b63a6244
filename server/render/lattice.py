"""The world-aligned lattice of the grid method: one lattice for every frame of an animation.

A lattice sized from each frame's own box (``longest / resolution`` from the box's corner) moves
every cell when a vertex moves a little, so the corners, the interpolant and the features it
misses change from frame to frame: flicker. Here the cell edge is taken from a fixed ladder,
``2^(k / LADDER_STEPS)`` world units, the largest rung not above ``longest / resolution`` (so at
least ``resolution`` cells span the box, at most 19% more), and the lattice's origin is snapped
down to a whole number of bricks in world coordinates. Frames whose boxes stay on one rung share
every cell; only the lattice's extent follows the box.

``grid.resolution = "auto"`` (:func:`grid_resolution`) takes the number of cells from the image
footprint instead: the box's bounding sphere as the camera sees it, over the size a cell should
have on screen. The choice is on octave rungs (GridSettings.AUTO_RESOLUTIONS), so a dolly or a
zoom changes the lattice only when the footprint has changed by about 2x, and a camera-only
animation keeps its prepared grid in between.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .prep import FieldPrep, Lattice
from .scene import Camera, GridSettings

#: rungs of the cell-size ladder per octave
LADDER_STEPS = 4


def ladder_cell(longest: float, resolution: int) -> float:
    """The largest cell edge ``2^(k / LADDER_STEPS)`` not above ``longest / resolution``."""
    if not longest > 0:
        return 1.0
    k = math.floor(math.log2(longest / resolution) * LADDER_STEPS + 1e-9)
    return 2.0 ** (k / LADDER_STEPS)


def world_lattice(prep: FieldPrep, resolution: int, brick: int) -> tuple[FieldPrep, Lattice]:
    """The lattice of ``resolution`` cells along the box's longest axis on the world-aligned
    ladder, and ``prep`` moved to its origin (a whole number of bricks in world coordinates,
    at or below the box's corner; positions and the box follow in the local frame)."""
    cell = ladder_cell(float(np.max(prep.box_hi)), resolution)
    bsize = cell * brick
    origin = np.floor(prep.origin / bsize) * bsize
    shift = prep.origin - origin  # >= 0, below one brick per axis
    box_hi = prep.box_hi + shift
    cells = np.maximum(np.ceil(box_hi / cell - 1e-9), 1).astype(np.int64)
    bricks = tuple(int(x) for x in np.ceil(cells / brick).astype(np.int64))
    moved = replace(
        prep, origin=origin, pos=prep.pos + shift, seeds=prep.seeds + shift, box_hi=box_hi
    )
    return moved, Lattice(cell=cell, bricks=bricks, brick=brick)  # type: ignore[arg-type]


def footprint_pixels(camera: Camera, prep: FieldPrep) -> float:
    """The diameter in pixels of the box's bounding sphere as ``camera`` sees it (the disk it
    projects to, measured through the image centre), at most the image's diagonal: a box
    larger than the image (a close-up, a camera inside it) is charged the image, since rays
    only walk the part in view."""
    diag = math.hypot(camera.width, camera.height)
    centre = prep.origin + prep.box_hi / 2.0
    radius = float(np.linalg.norm(prep.box_hi)) / 2.0
    dist = float(np.linalg.norm(centre - np.asarray(camera.position, dtype=np.float64)))
    if not dist > radius * (1.0 + 1e-9):
        return diag
    focal = camera.height / (2.0 * math.tan(math.radians(camera.fov_y_deg) / 2.0))
    return min(2.0 * focal * radius / math.sqrt(dist * dist - radius * radius), diag)


def grid_resolution(
    grid: GridSettings, camera: Camera, prep: FieldPrep
) -> tuple[int, str, float]:
    """Cells along the box's longest axis, what chose them ('set', 'footprint' or 'support')
    and the footprint in pixels (:func:`footprint_pixels`; 0.0 for a resolution set in the
    scene).

    'auto' takes the finer of two: a cell of about ``grid.cell_pixels`` pixels on screen (the
    footprint times the box's longest extent over its diagonal, over cell_pixels), and a cell
    no larger than the vertices' median support radius (larger cells gather, in the brick's bin
    every field evaluation walks, vertices that do not reach most of it: a dense cloud seen
    small would sum thousands of terms per step). Then the nearest rung of
    GridSettings.AUTO_RESOLUTIONS on a log scale."""
    if grid.resolution != "auto":
        return grid.resolution, "set", 0.0
    px = footprint_pixels(camera, prep)
    longest = float(np.max(prep.box_hi))
    diag = float(np.linalg.norm(prep.box_hi))
    by_screen = px * longest / diag / grid.cell_pixels if diag > 0 else 1.0
    by_support = longest / float(np.median(prep.support)) if prep.support.size else 0.0
    want, why = (by_screen, "footprint") if by_screen >= by_support else (by_support, "support")
    rungs = GridSettings.AUTO_RESOLUTIONS
    best = min(rungs, key=lambda r: abs(math.log2(r / max(want, 1e-9))))
    return best, why, px
