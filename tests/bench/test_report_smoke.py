"""The smoke run of the work-precision report (bench/report.py --smoke), as `make report-smoke`
runs it: every output is written, the JSON has the fields the report promises, and its summary,
bar (with gross pixels) and flicker figures follow from the runs it records."""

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
    assert meta["smoke"] is True
    assert meta["bar"] == {"depth_p99": 1e-4, "coverage": 1e-3, "gross_pixels": 0,
                           "gross_depth": 1e-3}
    assert meta["warmup"] is False and meta["repeat"] == 1 and meta["min_time_s"] == 0.0
    _check_families(meta)

    assert report["cases"], "no case was rendered"
    for case in report["cases"]:
        name = case["name"]
        png = out / f"{name}.png"
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"### {name}" in md and f"| {name} |" in md
        assert case["reference_s"] > 0 and case["size"] > 0
        assert {"coverage", "depth_max"} <= set(case["reference_self_check"])
        methods = {r["method"] for r in case["runs"]}
        assert {"grid", "march"} <= methods <= {f["method"] for f in meta["families"]}, name
        # the same settings per family for every case, nothing best-of'd away
        measured = {f["name"]: f["settings"] for f in meta["families"]}
        for fam, labels in measured.items():
            rows = [r["label"] for r in case["runs"] if r["family"] == fam]
            skipped = [x["label"] for x in case["skipped"] if x["family"] == fam]
            assert rows + skipped == labels or (rows and "crash" in _last(case, fam)), (name, fam)
        refine = {r["render"].get("refine_iters") for r in case["runs"] if r["method"] == "grid"}
        assert {0, 8} <= refine, name
        for run in case["runs"]:
            assert "crash" in run or {"time", "error"} <= set(run), run
            if "crash" in run:
                continue
            assert run["time"]["total_s"] > 0
            # every setting timed alike: the same warm-up and repetitions
            assert run["time"]["runs"] == meta["repeat"]
            assert run["time"]["warmup_runs"] == int(meta["warmup"])
            e = run["error"]
            for key in ("coverage", "misses", "false_hits", "meets_bar", "nonfinite",
                        "off_surface_pixels", "miss_pixels", "false_hit_pixels",
                        "gross_depth_pixels", "gross_pixels"):
                assert key in e, key
            assert abs(e["coverage"] - e["misses"] - e["false_hits"]) < 1e-12
            assert e["miss_pixels"] + e["false_hit_pixels"] == round(e["coverage"] * e["pixels"])
            assert e["gross_pixels"] == (e["miss_pixels"] + e["false_hit_pixels"]
                                         + e["gross_depth_pixels"]), (name, run["label"])
            dmax = e["depth"]["max"]
            if dmax is not None and dmax > meta["bar"]["gross_depth"]:
                assert e["gross_depth_pixels"] >= 1, (name, run["label"])
            if e["gross_depth_pixels"]:
                assert dmax > meta["bar"]["gross_depth"], (name, run["label"])
            assert set(e["depth"]) == {"mean", "p99", "max"}
            assert set(e["normal_deg"]) == {"mean", "p99", "max"}
        s = case["summary"]
        for key in ("best", "best_s", "march_best", "march_best_s", "speedup", "grid_best",
                    "grid_speedup", "grid_speedup_film"):
            assert key in s, key
        assert f"| {name} | {case['width']}x{case['height']} | grid |" in md, name
        _check_summary(case, meta["bar"])

    assert "## Flicker" in md and "## Film" in md
    assert {a["name"] for a in report["flicker"]} == {"anim_balls_drift", "anim_noise_offset"}
    for anim in report["flicker"]:
        _check_flicker(anim, meta)
    assert [c["name"] for c in report["film"]] == ["minimal_two_balls", "smooth_blobs",
                                                   "cloud_1k", "minimal_noise"]
    film_labels = [s for f in meta["families"] for s in f["film"]]
    for case in report["film"]:
        assert [r["label"] for r in case["runs"]] == film_labels, case["name"]
        assert f"| {case['name']} | {case['width']}x{case['height']} |" in md
        for run in case["runs"]:
            if "crash" in run:
                continue
            e = run["error"]
            assert e["pixels"] == case["width"] * case["height"]
            assert e["gross_pixels"] == (e["miss_pixels"] + e["false_hit_pixels"]
                                         + e["gross_depth_pixels"])
            assert e["meets_bar"] == _meets(e, meta["bar"]), (case["name"], run["label"])


def _last(case: dict, family: str) -> dict:
    return [r for r in case["runs"] if r["family"] == family][-1]


def _check_families(meta: dict) -> None:
    """Every available family is in the sweep; a family is left out only while the scene model
    lacks its field; families with a knob sweep the same number of settings."""
    from isomarch.server.render import scene as model

    names = [f["name"] for f in meta["families"]]
    assert {"march", "grid", "grid refine=0"} <= set(names)
    want = {"segment": ("RenderSettings", "segment"), "grid no_miss": ("GridSettings", "no_miss")}
    for fam, (cls, field) in want.items():
        present = field in getattr(model, cls).model_fields
        assert (fam in names) == present, (fam, names)
        assert (fam in [f["name"] for f in meta["families_left_out"]]) == (not present), fam
    counts = {len(f["settings"]) for f in meta["families"] if f["knob"] is not None}
    assert len(counts) == 1, meta["families"]


def _meets(e: dict, bar: dict) -> bool:
    p99 = e["depth"]["p99"]
    depth_ok = p99 < bar["depth_p99"] if p99 is not None else e["reference_hits"] == 0
    return (depth_ok and e["coverage"] < bar["coverage"]
            and e["gross_pixels"] <= bar["gross_pixels"] and not e["nonfinite"])


def _check_flicker(anim: dict, meta: dict) -> None:
    name = anim["name"]
    assert anim["frames"] >= 2 and anim["reference_s"] > 0, name
    labels = [s for f in meta["families"] for s in f["flicker"]]
    assert [r["label"] for r in anim["runs"]] == labels, name
    npix = anim["width"] * anim["height"]
    for r in anim["runs"]:
        if "crash" in r:
            continue
        for key in ("flip_share", "flip_pixels", "depth_noise_p99_mean", "depth_noise_max",
                    "coverage_mean", "depth_p99_mean", "gross_pixels", "gross_pixels_max_frame"):
            assert key in r, (name, key)
        assert r["frame_pairs"] == anim["frames"] - 1
        assert r["flip_share"] == pytest.approx(r["flip_pixels"] / (r["frame_pairs"] * npix))
        assert r["reference_flip_pixels"] == anim["reference_flip_pixels"]
        assert r["gross_pixels_max_frame"] <= r["gross_pixels"] <= (
            anim["frames"] * r["gross_pixels_max_frame"])
        if r["depth_noise_p99_mean"] is not None:
            assert 0 <= r["depth_noise_p99_mean"] <= r["depth_noise_max"], (name, r["label"])


def _check_summary(case: dict, bar: dict) -> None:
    """The summary recomputed from the case's runs: each run's meets_bar from its errors and
    the bar in meta, the fastest runs meeting it (overall, march, grid) and the speedups."""
    name, s = case["name"], case["summary"]
    rows = list({r["label"]: r for r in case["runs"]}.values())  # the last row per setting
    for r in rows:
        if "crash" in r:
            continue
        e = r["error"]
        assert e["meets_bar"] == _meets(e, bar), (name, r["label"], e)
        if e["gross_pixels"]:  # a wrong root is never within the bar, whatever the p99
            assert not e["meets_bar"], (name, r["label"])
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
    # per family: counts, the fastest meeting the bar, or the closest when none does
    assert set(s["families"]) == {r["family"] for r in rows}, name
    for fam, f in s["families"].items():
        frows = [r for r in rows if r["family"] == fam]
        fok = [r for r in frows if r in ok]
        assert f["settings"] == len(frows) and f["meeting"] == len(fok), (name, fam)
        if not fok:
            assert f["best"] is None and f["vs_march"] is None, (name, fam)
            continue
        want = min(fok, key=lambda r: r["time"]["total_s"])
        assert f["best_s"] == want["time"]["total_s"] and f["closest"] is None, (name, fam)
        assert by_label[f["best"]]["family"] == fam, (name, fam)
        if s["march_best"]:
            assert f["vs_march"] == pytest.approx(s["march_best_s"] / f["best_s"], rel=1e-12)
            assert f["vs_march_film"] > 0, (name, fam)
