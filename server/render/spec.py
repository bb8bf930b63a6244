"""Kernel specialization, pure: a scene's code-selecting facts become -D defines of one program.

:class:`KernelSpec` is frozen and hashable, and this module imports no OpenCL, so the job code
(which keys a job's frames on it) and the HTTP layer can use it in a process that never makes a
renderer. program.py builds and caches one program per spec.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import isomarch.kernels

from .scene import Channel, Falloff, Scene

FALLOFF_IDS = {
    Falloff.linear: 0,
    Falloff.soft: 1,
    Falloff.wyvill: 2,
    Falloff.blinn: 3,
    Falloff.inverse_square: 4,
}

METHOD_IDS = {"grid": 0, "march": 1, "segment": 2}

#: Cells along each edge of a brick (IM_BRICK), and the words of its alive-cell mask.
BRICK = 8
#: Bricks along each edge of a coarse cell (IM_COARSE): the occupancy level above the bricks.
COARSE = 4
MASK_WORDS = (BRICK**3 + 31) // 32
#: 2x2x2 blocks of cells per brick (IM_BLOCKS): in the no-miss mode each gets two floats after
#: the brick's masks, its one-sided interpolation error bounds.
MASK_BLOCKS = (BRICK // 2) ** 3


def mask_stride(no_miss: bool) -> int:
    """32-bit words per stored brick of the grid's masks buffer (IM_MASK_STRIDE): the alive
    and inside masks, and in the no-miss mode the maybe mask and the blocks' two error
    bounds."""
    return (3 * MASK_WORDS + 2 * MASK_BLOCKS) if no_miss else 2 * MASK_WORDS


#: Vertices per chunk of a bin (IM_LANES): a point's field sums a chunk in vector arithmetic,
#: so build_bins pads each bin's list to a multiple of it.
LANES = 8
#: Brick table entries of bricks without stored corners: the side of T the whole brick is on
#: (IM_SLOT_OUTSIDE / IM_SLOT_INSIDE of im_config.h).
SLOT_OUTSIDE = -1
SLOT_INSIDE = -2


def kernel_dir() -> Path:
    """The folder holding the OpenCL sources (works for editable and wheel installs)."""
    for entry in isomarch.kernels.__path__:
        p = Path(entry)
        if (p / "im_entry.cl").is_file():
            return p
    raise FileNotFoundError("OpenCL sources (im_entry.cl) not found in isomarch.kernels")


@dataclass(frozen=True)
class KernelSpec:
    """Everything about a scene that selects code. Per-frame values are kernel arguments."""

    falloff: Falloff
    noise: bool
    method: str
    no_miss: bool = False
    normals: bool = False
    positions: bool = False
    distance: bool = False
    cost: bool = False

    @classmethod
    def for_scene(cls, scene: Scene) -> KernelSpec:
        ch = set(scene.render.channels)
        return cls(
            falloff=scene.field.falloff,
            noise=scene.field.noise is not None and scene.field.noise.amplitude > 0,
            method=scene.render.method,
            no_miss=scene.no_miss,
            normals=Channel.N in ch,
            positions=Channel.P in ch,
            distance=Channel.T in ch,
            cost=Channel.cost in ch,
        )

    def defines(self) -> list[str]:
        """The -D options of this spec, in a stable order."""
        return [
            f"-DIM_FALLOFF={FALLOFF_IDS[self.falloff]}",
            f"-DIM_NOISE={int(self.noise)}",
            f"-DIM_METHOD={METHOD_IDS[self.method]}",
            f"-DIM_NO_MISS={int(self.no_miss)}",
            f"-DIM_WANT_N={int(self.normals)}",
            f"-DIM_WANT_P={int(self.positions)}",
            f"-DIM_WANT_T={int(self.distance)}",
            f"-DIM_WANT_COST={int(self.cost)}",
            f"-DIM_BRICK={BRICK}",
            f"-DIM_COARSE={COARSE}",
            f"-DIM_LANES={LANES}",
        ]

    def key(self) -> str:
        """The spec as one line of text (the defines joined), for stores and logs."""
        return " ".join(self.defines())

    def as_dict(self) -> dict[str, str | bool]:
        d = asdict(self)
        d["falloff"] = self.falloff.value
        return d
