"""One OpenCL device: its context, a profiling queue, built programs, buffers and launches.

The stages of a frame (grid.py, trace.py) reach the device only through :class:`Device`, which
keeps the profiling event of every launch so a frame's stats can say how long each kernel ran.
"""

from __future__ import annotations

import numpy as np
import pyopencl as cl
import pyopencl.cltypes as clt

from .program import BuiltProgram, ProgramCache
from .scheduler import RenderCancelled

__all__ = [
    "Device",
    "NoUsableDevice",
    "RenderCancelled",
    "choose_device",
    "describe",
    "f4",
    "i4",
    "list_devices",
    "probe",
]


def list_devices() -> list[dict[str, str | bool]]:
    """Every OpenCL device of every platform, with the one :class:`Device` picks by default."""
    out: list[dict[str, str | bool]] = []
    default = choose_device(None)
    for plat in cl.get_platforms():
        for dev in plat.get_devices():
            out.append(
                {
                    "platform": plat.name,
                    "device": dev.name.strip(),
                    "type": cl.device_type.to_string(dev.type),
                    "version": dev.version,
                    "compute_units": str(dev.max_compute_units),
                    "global_mem_bytes": str(dev.global_mem_size),
                    "selected": dev.int_ptr == default.int_ptr,
                }
            )
    return out


class NoUsableDevice(RuntimeError):
    """No OpenCL device that the selection names can compile a kernel."""


#: a kernel every OpenCL C compiler builds: what "usable" means for a device
_PROBE_SOURCE = "__kernel void im_probe(__global float *a) { a[get_global_id(0)] = sqrt(a[0]); }"
#: per device (int_ptr), None where the probe built, else the compiler's complaint
_PROBED: dict[int, str | None] = {}

#: what to do where PoCL's compiler does not know the CPU (seen: pocl-binary-distribution 3.0,
#: PoCL 3.0 on LLVM 14, on an AMD EPYC of family 26, Zen 5: "unknown target CPU 'generic'")
FIX_HINT = (
    "the OpenCL compiler cannot build for this machine; where PoCL's LLVM is older than the "
    "CPU, install a newer PoCL beside the wheel's, e.g. Debian's: apt-get install "
    "pocl-opencl-icd (make venv and .ci/run do this when they can)"
)


def describe(dev: cl.Device) -> str:
    """A device as its messages name it: platform (its version): device."""
    plat = dev.platform
    return f"{plat.name} ({plat.version.strip()}): {dev.name.strip()}"


def probe(dev: cl.Device) -> str | None:
    """None if ``dev`` compiles a trivial kernel, else the first line of the compiler's error
    (checked once per device and process)."""
    key = int(dev.int_ptr)
    if key not in _PROBED:
        try:
            cl.Program(cl.Context([dev]), _PROBE_SOURCE).build()
            _PROBED[key] = None
        except cl.Error as exc:
            lines = [ln.strip() for ln in str(exc).splitlines()]
            why = [ln for ln in lines if ln.startswith("error:")] or [ln for ln in lines if ln]
            _PROBED[key] = why[0] if why else type(exc).__name__
    return _PROBED[key]


def choose_device(device: str | None) -> cl.Device:
    """The first device whose platform, name or type contains ``device`` (case-insensitive,
    e.g. "nvidia", "pocl", "cuda", "gpu") and that compiles a kernel (:func:`probe`); by
    default PoCL's CPU device, else any device that compiles. A machine may hold two PoCLs
    (the wheel's and a system one, for a CPU the wheel's LLVM does not know): the first that
    compiles is taken. :class:`NoUsableDevice` names every candidate and its compiler's
    complaint when none compiles; ValueError when none matches ``device``."""
    plats = cl.get_platforms()
    if not plats:
        raise NoUsableDevice("no OpenCL platform found (is pocl-binary-distribution installed?)")
    want = (device or "pocl").lower()
    matches: list[cl.Device] = []
    others: list[cl.Device] = []
    for plat in plats:
        for dev in plat.get_devices():
            names = f"{plat.name} {dev.name} {cl.device_type.to_string(dev.type)}".lower()
            if want in names or (want == "pocl" and "portable computing language" in names):
                matches.append(dev)
            else:
                others.append(dev)
    if device is None:
        matches += others
    elif not matches:
        raise ValueError(f"no OpenCL device matches {device!r}")
    failed = []
    for dev in matches:
        why = probe(dev)
        if why is None:
            return dev
        failed.append(f"{describe(dev)}: {why}")
    raise NoUsableDevice(
        "no OpenCL device"
        + ("" if device is None else f" matching {device!r}")
        + " compiles a kernel ("
        + "; ".join(failed)
        + "): "
        + FIX_HINT
    )


def f4(v: np.ndarray | tuple[float, ...], w: float = 0.0) -> np.ndarray:
    """A float4 kernel argument from three coordinates (and w)."""
    return clt.make_float4(float(v[0]), float(v[1]), float(v[2]), float(w))


def i4(v: tuple[int, ...] | np.ndarray) -> np.ndarray:
    """An int4 kernel argument from three integers."""
    return clt.make_int4(int(v[0]), int(v[1]), int(v[2]), 0)


class Device:
    """An OpenCL context and in-order profiling queue on one device, and its program cache."""

    def __init__(self, selector: str | None = None, cache_dir: str | None = None) -> None:
        self.device = choose_device(selector)
        self.ctx = cl.Context([self.device])
        # profiling events time each kernel of a frame (stats["kernel_s"]); PoCL's cost is a
        # pair of timestamps per launch
        self.queue = cl.CommandQueue(
            self.ctx, properties=cl.command_queue_properties.PROFILING_ENABLE
        )
        self.programs = ProgramCache(self.ctx, cache_dir)
        self.name = f"{self.device.platform.name}: {self.device.name.strip()}"
        self._events: list[tuple[str, cl.Event]] = []

    def buf(self, arr: np.ndarray) -> cl.Buffer:
        """A read-only device copy of ``arr`` (one element when it is empty)."""
        arr = np.ascontiguousarray(arr)
        if arr.nbytes == 0:
            arr = np.zeros(1, dtype=arr.dtype)
        return cl.Buffer(self.ctx, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=arr)

    def out(self, nbytes: int) -> cl.Buffer:
        """A read-write device buffer of ``nbytes`` (at least 4)."""
        return cl.Buffer(self.ctx, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))

    def read(self, host: np.ndarray, buf: cl.Buffer) -> np.ndarray:
        """Copies ``buf`` into ``host`` (blocking) and returns it."""
        cl.enqueue_copy(self.queue, host, buf)
        return host

    def launch(self, built: BuiltProgram, name: str, size: tuple[int, ...], *args) -> cl.Event:
        """Enqueues kernel ``name`` over ``size`` work-items; its event is kept for the frame's
        per-kernel times."""
        ev = built.kernels[name](self.queue, size, None, *args)
        self._events.append((name, ev))
        return ev

    def finish(self) -> None:
        self.queue.finish()

    def forget_events(self) -> None:
        """Drops the kept events (those of a cancelled frame, or of a preparation only)."""
        self._events.clear()

    def kernel_times(self) -> dict[str, float]:
        """Seconds each kernel ran since the last call (from the profiling events), by kernel
        name; the events are then dropped."""
        out: dict[str, float] = {}
        for name, ev in self._events:
            try:
                s = (ev.profile.end - ev.profile.start) * 1e-9
            except cl.Error:  # a device that does not profile: no time rather than a failure
                continue
            out[name] = out.get(name, 0.0) + s
        self._events.clear()
        return out
