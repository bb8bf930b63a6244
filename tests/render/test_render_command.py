"""`isomarch-server render`: the local command, as a user runs it."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from isomarch.server.cli import app
from isomarch.server.render.exr import decode_exr
from typer.testing import CliRunner

from .helpers import MINIMAL

DOC = MINIMAL


def write(tmp_path: Path, doc) -> Path:
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(doc))
    return p


def test_renders_the_minimal_document(tmp_path):
    out = tmp_path / "out.exr"
    res = CliRunner().invoke(
        app,
        [
            "render",
            str(write(tmp_path, DOC)),
            "-o",
            str(out),
            "--width",
            "80",
            "--height",
            "60",
            "--channels",
            "N",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "render" in res.output and "coverage" in res.output
    _, ch = decode_exr(out.read_bytes())
    assert {"R", "G", "B", "A", "Z", "N.X"} <= set(ch)
    assert 0.05 < ch["A"].astype(float).mean() < 0.2


def test_auto_prints_its_choice(tmp_path):
    out = tmp_path / "out.exr"
    args = ["render", str(write(tmp_path, DOC)), "-o", str(out), "--method", "auto"]
    res = CliRunner().invoke(app, [*args, "--width", "320", "--height", "180"])
    assert res.exit_code == 0, res.output
    assert "method grid" in res.output
    assert "auto      grid: segment tracing predicted at" in res.output


def test_mesh_file_replaces_vertices(tmp_path):
    obj = tmp_path / "two.obj"
    obj.write_text("v -0.4 0 0\nv 0.4 0 0\nv 0 0.3 0\nf 1 2 3\n")
    out = tmp_path / "out.exr"
    res = CliRunner().invoke(
        app,
        [
            "render",
            str(write(tmp_path, DOC)),
            "-o",
            str(out),
            "--mesh",
            str(obj),
            "--width",
            "40",
            "--height",
            "30",
            "--method",
            "march",
        ],
    )
    assert res.exit_code == 0, res.output
    assert "3 vertices" in res.output


@pytest.mark.parametrize(
    ("doc", "args", "message"),
    [
        ({**DOC, "camera": {**DOC["camera"], "fov_y_deg": 180}}, [], "camera.fov_y_deg"),
        (DOC, ["--width", "0"], "camera.width"),
        ({**DOC, "mesh": {**DOC["mesh"], "radius": [1, 2, 3]}}, [], "mesh"),
        (DOC, ["--method", "magic"], "render.method"),
        (
            {**DOC, "field": {**DOC["field"], "noise": {
                "amplitude": 0.2, "frequency": 1e3, "octaves": 12, "lacunarity": 4}}},
            [],
            "field.noise: the finest octave",
        ),
    ],
)
def test_bad_input_names_the_field(tmp_path, doc, args, message):
    res = CliRunner().invoke(
        app, ["render", str(write(tmp_path, doc)), "-o", str(tmp_path / "x.exr"), *args]
    )
    assert res.exit_code == 2
    assert message in res.output
    assert "Traceback" not in res.output
    assert not (tmp_path / "x.exr").exists()


def test_unreadable_inputs_fail_cleanly(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    res = CliRunner().invoke(app, ["render", str(bad), "-o", str(tmp_path / "x.exr")])
    assert res.exit_code == 2 and "not valid JSON" in res.output
    res = CliRunner().invoke(app, ["render", str(tmp_path / "missing.json"), "-o", "x.exr"])
    assert res.exit_code == 2 and "cannot read" in res.output


def test_installed_entry_point(tmp_path):
    exe = shutil.which("isomarch-server", path=str(Path(sys.executable).parent))
    assert exe is not None, "isomarch-server is not installed next to the interpreter"
    out = tmp_path / "cli.exr"
    proc = subprocess.run(
        [
            exe,
            "render",
            str(write(tmp_path, DOC)),
            "-o",
            str(out),
            "--width",
            "32",
            "--height",
            "24",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0


def test_obj_vertices_no_face_uses_are_kept(tmp_path):
    """Faces are ignored (FIELD.md): a vertex that no face references still counts."""
    from isomarch.server.render.mesh import load_vertices

    data = b"mtllib missing.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 5 5 5\nf 1 2 3\n"
    v = load_vertices(data, "obj")
    assert v.shape == (4, 3) and v[3].tolist() == [5.0, 5.0, 5.0]
