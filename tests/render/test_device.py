"""Which OpenCL device the renderer takes: the first that compiles a kernel.

A machine may hold two PoCLs, the wheel's and a system one installed because the wheel's LLVM
does not know the CPU (seen: PoCL 3.0 on LLVM 14 on an AMD EPYC of family 26, whose every build
fails with "unknown target CPU 'generic'"). The renderer must skip a device that cannot build and
say, when none can, what each one said and what to install.
"""

from __future__ import annotations

import pyopencl as cl
import pytest
from isomarch.server.cli import app
from isomarch.server.render import device as devmod
from typer.testing import CliRunner


def _pocl_devices() -> list[cl.Device]:
    return [
        d
        for p in cl.get_platforms()
        if "portable computing language" in p.name.lower()
        for d in p.get_devices()
    ]


def test_the_chosen_device_builds_a_kernel() -> None:
    dev = devmod.choose_device(None)
    assert devmod.probe(dev) is None
    prg = cl.Program(cl.Context([dev]), "__kernel void k(__global int *a) { a[0] = 1; }")
    prg.build()


def test_a_device_whose_compiler_fails_is_skipped(monkeypatch: pytest.MonkeyPatch) -> None:
    devs = _pocl_devices()
    if len(devs) < 2:
        # one PoCL only: make a second, failing candidate by failing the first one found
        first = devmod.choose_device(None)
        monkeypatch.setitem(devmod._PROBED, int(first.int_ptr), "error: unknown target CPU 'x'")
        with pytest.raises(devmod.NoUsableDevice) as info:
            devmod.choose_device("pocl")
        assert "unknown target CPU 'x'" in str(info.value)
        assert "pocl-opencl-icd" in str(info.value)
        return
    good = [d for d in devs if devmod.probe(d) is None]
    assert good, "no PoCL device compiles here"
    # fail every PoCL but the last that compiles: that one must be taken
    keep = good[-1]
    for d in devs:
        if d.int_ptr != keep.int_ptr:
            monkeypatch.setitem(devmod._PROBED, int(d.int_ptr), "error: unknown target CPU 'x'")
    assert devmod.choose_device("pocl").int_ptr == keep.int_ptr


def test_no_device_that_compiles_names_each_and_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    for p in cl.get_platforms():
        for d in p.get_devices():
            monkeypatch.setitem(devmod._PROBED, int(d.int_ptr), "error: unknown target CPU 'y'")
    with pytest.raises(devmod.NoUsableDevice) as info:
        devmod.choose_device(None)
    msg = str(info.value)
    devices = sum(len(p.get_devices()) for p in cl.get_platforms())
    assert msg.count("unknown target CPU 'y'") == devices
    assert "apt-get install pocl-opencl-icd" in msg
    result = CliRunner().invoke(app, ["devices"])
    assert result.exit_code == 1
    assert "does not compile: error: unknown target CPU 'y'" in result.output


def test_devices_command_marks_the_device_it_takes() -> None:
    result = CliRunner().invoke(app, ["devices"])
    assert result.exit_code == 0, result.output
    marked = [ln for ln in result.output.splitlines() if ln.startswith("* ")]
    assert len(marked) == 1 and marked[0].endswith(": compiles")
    assert devmod.choose_device(None).name.strip() in marked[0]


def test_a_selector_nothing_matches_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="no OpenCL device matches"):
        devmod.choose_device("no-such-device-anywhere")
