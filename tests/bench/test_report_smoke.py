"""The smoke run of the work-precision report (bench/report.py --smoke), as `make report-smoke`
runs it: every output is written and the JSON has the fields the report promises."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_smoke_report_writes_png_md_json(tmp_path):
    out = tmp_path / "report"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "report.py"), "--smoke", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    report = json.loads((out / "report.json").read_text())
    md = (out / "report.md").read_text()

    meta = report["meta"]
    for key in ("date", "device", "versions", "git", "bar", "elapsed_s", "smoke"):
        assert key in meta, key
    assert set(meta["versions"]) == {"numpy", "pyopencl", "OpenEXR", "python"}
    assert meta["smoke"] is True and meta["bar"] == {"depth_p99": 1e-4, "coverage": 1e-3}

    assert report["cases"], "no case was rendered"
    for case in report["cases"]:
        name = case["name"]
        png = out / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"### {name}" in md and f"| {name} |" in md
        assert case["reference_s"] > 0 and case["size"] > 0
        assert {"coverage", "depth_max"} <= set(case["reference_self_check"])
        methods = {r["method"] for r in case["runs"]}
        assert methods == {"grid", "march"}, name
        refine = {r["render"].get("refine_iters") for r in case["runs"] if r["method"] == "grid"}
        assert {0, 8} <= refine, name
        for run in case["runs"]:
            assert "crash" in run or {"time", "error"} <= set(run), run
            if "crash" in run:
                continue
            assert run["time"]["total_s"] > 0 and run["time"]["runs"] >= 1
            e = run["error"]
            for key in ("coverage", "misses", "false_hits", "meets_bar", "nonfinite",
                        "off_surface_pixels"):
                assert key in e, key
            assert abs(e["coverage"] - e["misses"] - e["false_hits"]) < 1e-12
            assert set(e["depth"]) == {"mean", "p99", "max"}
            assert set(e["normal_deg"]) == {"mean", "p99", "max"}
        s = case["summary"]
        for key in ("best", "best_s", "march_best", "march_best_s", "speedup", "grid_best",
                    "grid_speedup", "grid_speedup_film"):
            assert key in s, key
        _check_summary(case, meta["bar"])


def _check_summary(case: dict, bar: dict) -> None:
    """The summary recomputed from the case's runs: each run's meets_bar from its errors and
    the bar in meta, the fastest runs meeting it (overall, march, grid) and the speedups."""
    name, s = case["name"], case["summary"]
    rows = list({r["label"]: r for r in case["runs"]}.values())  # the last row per setting
    for r in rows:
        if "crash" in r:
            continue
        e = r["error"]
        p99 = e["depth"]["p99"]
        depth_ok = p99 < bar["depth_p99"] if p99 is not None else e["reference_hits"] == 0
        meets = depth_ok and e["coverage"] < bar["coverage"] and not e["nonfinite"]
        assert e["meets_bar"] == meets, (name, r["label"], e)
    ok = [r for r in rows if "crash" not in r and r["error"]["meets_bar"]]

    def fastest(method: str | None) -> dict | None:
        cands = [r for r in ok if method is None or r["method"] == method]
        return min(cands, key=lambda r: r["time"]["total_s"]) if cands else None

    by_label = {r["label"]: r for r in rows}
    for key, method in (("best", None), ("march_best", "march"), ("grid_best", "grid")):
        want = fastest(method)
        if want is None:
            assert s[key] is None, (name, key, s)
            continue
        assert s[key] in by_label, (name, key, s[key])
        named = by_label[s[key]]
        assert named["error"]["meets_bar"], (name, key, s[key])
        assert method is None or named["method"] == method, (name, key, s[key])
        assert s[f"{key}_s"] == named["time"]["total_s"] == want["time"]["total_s"], (name, key)
    if s["best"] and s["march_best"]:
        assert s["speedup"] == pytest.approx(s["march_best_s"] / s["best_s"], rel=1e-12), name
    else:
        assert s["speedup"] is None, (name, s)
    if s["grid_best"] and s["march_best"]:
        assert s["grid_speedup"] == pytest.approx(s["march_best_s"] / s["grid_best_s"], rel=1e-12)
    else:
        assert s["grid_speedup"] is None, (name, s)
