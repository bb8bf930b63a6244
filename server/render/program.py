"""Kernel specialization: a scene's code-selecting facts become -D defines of one OpenCL program.

:class:`KernelSpec` is frozen and hashable; :class:`ProgramCache` builds one program per
(context, spec), keeps its :class:`pyopencl.Kernel` objects, and lets pyopencl keep built
binaries on disk, so a second process (or a second frame of an animation) reuses them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import isomarch.kernels
import pyopencl as cl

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
MASK_WORDS = (BRICK**3 + 31) // 32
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
            no_miss=scene.render.method == "grid" and scene.render.grid.no_miss,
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
        ]

    def as_dict(self) -> dict[str, str | bool]:
        d = asdict(self)
        d["falloff"] = self.falloff.value
        return d


@dataclass
class BuiltProgram:
    """A built program and its kernels, fetched once."""

    spec: KernelSpec
    program: cl.Program
    kernels: dict[str, cl.Kernel]
    build_s: float


class ProgramCache:
    """One built program per KernelSpec for one context; thread-safe."""

    #: kernels per method
    KERNELS = {
        "grid": ("im_classify_bricks", "im_eval_corners", "im_alive_bricks", "im_render_grid"),
        "march": ("im_classify_bricks", "im_render_march"),
        "segment": ("im_classify_bricks", "im_render_segment"),
    }

    def __init__(self, ctx: cl.Context, cache_dir: str | None = None) -> None:
        self.ctx = ctx
        self.cache_dir = cache_dir
        self._lock = threading.Lock()
        self._programs: dict[KernelSpec, BuiltProgram] = {}
        src_dir = kernel_dir()
        self._include = str(src_dir)
        self._source = (src_dir / "im_entry.cl").read_text()

    def get(self, spec: KernelSpec) -> BuiltProgram:
        """The program for spec, built on first use."""
        with self._lock:
            built = self._programs.get(spec)
            if built is None:
                built = self._build(spec)
                self._programs[spec] = built
            return built

    def _build(self, spec: KernelSpec) -> BuiltProgram:
        t = time.perf_counter()
        options = [
            *spec.defines(),
            f"-I{self._include}",
            "-cl-kernel-arg-info",
        ]
        prg = cl.Program(self.ctx, self._source).build(options=options, cache_dir=self.cache_dir)
        names = self.KERNELS[spec.method] + (("im_maybe_cells",) if spec.no_miss else ())
        kernels = {name: cl.Kernel(prg, name) for name in names}
        return BuiltProgram(spec, prg, kernels, time.perf_counter() - t)

    def __len__(self) -> int:
        return len(self._programs)
