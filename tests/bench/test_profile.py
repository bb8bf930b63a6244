"""`make profile`'s flags reach the scene it renders: --no-miss runs the no-miss mode (its maybe
cells' kernel shows in the breakdown), --interpolant-only does not (argparse's
BooleanOptionalAction once read "--no-miss" as off)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

BALLS = {
    "mesh": {"vertices": [[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0]], "radius": 0.7, "strength": 1.0},
    "field": {"falloff": "soft", "threshold": 0.3},
    "camera": {"position": [0.0, 0.0, 4.0], "look_at": [0.0, 0.0, 0.0], "fov_y_deg": 40,
               "width": 32, "height": 18},
}


@pytest.mark.parametrize(("flag", "maybe"), [("--no-miss", True), ("--interpolant-only", False)])
def test_no_miss_flags(tmp_path, flag, maybe):
    scene = tmp_path / "balls.json"
    scene.write_text(json.dumps(BALLS))
    proc = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "profile.py"), str(scene), flag],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "kernel im_render_grid" in proc.stdout
    assert ("kernel im_maybe_cells" in proc.stdout) is maybe, proc.stdout
