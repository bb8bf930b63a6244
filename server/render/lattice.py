"""The world-aligned lattice of the grid method: one lattice for every frame of an animation.

A lattice sized from each frame's own box (``longest / resolution`` from the box's corner) moves
every cell when a vertex moves a little, so the corners, the interpolant and the features it
misses change from frame to frame: flicker. Here the cell edge is taken from a fixed ladder,
``2^(k / LADDER_STEPS)`` world units, the largest rung not above ``longest / resolution`` (so at
least ``resolution`` cells span the box, at most 19% more), and the lattice's origin is snapped
down to a whole number of bricks in world coordinates. Frames whose boxes stay on one rung share
every cell; only the lattice's extent follows the box.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from .prep import FieldPrep, Lattice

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
