"""Built programs: one per (context, :class:`~.spec.KernelSpec`), with their kernels.

:class:`ProgramCache` builds one program per spec, keeps its :class:`pyopencl.Kernel` objects,
and lets pyopencl keep built binaries on disk, so a second process (or a second frame of an
animation) reuses them.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import pyopencl as cl

from .spec import KernelSpec, kernel_dir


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
