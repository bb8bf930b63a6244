"""The ``gpu`` mark is on the non-PoCL renderer params at collection, so ``-m`` selects on it."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import _device_params

ROOT = Path(__file__).resolve().parents[1]


def test_device_params_mark_every_non_pocl_device_gpu_and_pocl_not() -> None:
    params = _device_params(["pocl", "NVIDIA H100 80GB HBM3", "gfx90a"])
    assert [p.values for p in params] == [("pocl",), ("NVIDIA H100 80GB HBM3",), ("gfx90a",)]
    marks = [[m.name for m in p.marks] for p in params]
    assert marks == [[], ["gpu"], ["gpu"]]


def test_the_renderer_param_of_this_item_carries_gpu_iff_it_is_not_pocl(
    renderer, request: pytest.FixtureRequest
) -> None:
    # The fixture no longer applies a mark itself: what is on the item came from collection.
    is_gpu = request.node.get_closest_marker("gpu") is not None
    assert is_gpu == (request.node.callspec.params["renderer"] != "pocl")


def _collected(tmp_path: Path, expr: str) -> list[str]:
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--collect-only",
            "-q",
            "-p",
            "no:cacheprovider",
            "-m",
            expr,
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert out.returncode in (0, 5), out.stdout + out.stderr  # 5: every item deselected
    return sorted(line for line in out.stdout.splitlines() if "::" in line)


def test_minus_m_gpu_selects_the_gpu_params_and_not_gpu_deselects_them(tmp_path: Path) -> None:
    (tmp_path / "pytest.ini").write_text(
        "[pytest]\naddopts = --strict-markers\nmarkers =\n    gpu: a GPU device\n"
    )
    (tmp_path / "conftest.py").write_text(
        textwrap.dedent("""
        import pytest
        from tests.conftest import _device_params

        @pytest.fixture(params=_device_params(["pocl", "FakeGPU"]))
        def device(request):
            return request.param
    """)
    )
    (tmp_path / "test_one.py").write_text("def test_it(device):\n    assert device\n")
    assert _collected(tmp_path, "gpu") == ["test_one.py::test_it[FakeGPU]"]
    assert _collected(tmp_path, "not gpu") == ["test_one.py::test_it[pocl]"]
