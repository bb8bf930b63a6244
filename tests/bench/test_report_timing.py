"""The report's timing rule (bench/report.py `timed`): the same warm-up and at least --repeat
runs for every setting, and more while they add up to under --min-time, up to MAX_TIMED_RUNS."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _report():
    name = "isomarch_bench_report"
    if name not in sys.modules:
        sys.path.insert(0, str(BENCH))
        spec = importlib.util.spec_from_file_location(name, BENCH / "report.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


class FakeRenderer:
    """Frames whose statistics say they took `secs` each."""

    def __init__(self, secs: float) -> None:
        self.secs = secs
        self.calls = 0

    def render(self, scene):
        self.calls += 1
        stats = {"total_s": self.secs, "field_s": 0.0, "prep_s": 0.0, "render_s": self.secs,
                 "build_s": 0.0}
        return SimpleNamespace(stats=stats)


@pytest.mark.parametrize(
    ("secs", "repeat", "min_s", "runs"),
    [
        (1.0, 3, 0.2, 3),  # long frames: --repeat alone
        (0.03, 3, 0.2, 7),  # 7 x 0.03 s is the first sum at or over 0.2 s
        (0.001, 3, 0.2, 15),  # capped at MAX_TIMED_RUNS
        (0.001, 3, 0.0, 3),  # --min-time 0: --repeat alone
        (0.001, 20, 0.2, 20),  # --repeat above the cap is kept
    ],
)
def test_runs_until_min_time(secs, repeat, min_s, runs):
    report = _report()
    assert report.MAX_TIMED_RUNS == 15
    fake = FakeRenderer(secs)
    _, tm = report.timed(fake, None, repeat, True, min_s)
    assert tm["runs"] == runs and len(tm["all_total_s"]) == runs
    assert fake.calls == runs + 1  # and the one warm-up
    assert tm["warmup_runs"] == 1 and tm["total_s"] == secs
