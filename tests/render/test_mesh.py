"""Points and per-point attributes from PLY, OBJ, NPY and NPZ files (server/render/mesh.py), the
rule that merges them into a scene document, and the command line's --mesh."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import numpy as np
import pytest
from isomarch.server.cli import app
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.mesh import (
    AttributeConflict,
    MeshError,
    Points,
    TooManyPoints,
    apply_points,
    file_type_of,
    load_points,
    sniff_type,
)
from isomarch.server.render.scene import Scene
from typer.testing import CliRunner

from .helpers import MINIMAL

POS = np.array([[-0.4, 0.0, 0.0], [0.4, 0.0, 0.0], [0.0, 0.3, 0.1]])
RAD = np.array([0.7, 0.5, 0.25])
STR = np.array([1.0, -0.5, 2.0])


def ply(props: dict[str, np.ndarray], fmt: str = "ascii", faces: bool = False) -> bytes:
    """A PLY whose vertex element has x, y, z (double) then ``props`` (double), in order."""
    cols = {"x": POS[:, 0], "y": POS[:, 1], "z": POS[:, 2], **props}
    n = len(POS)
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n}"]
    lines += [f"property double {name}" for name in cols]
    if faces:
        lines += ["element face 1", "property list uchar int vertex_indices"]
    header = ("\n".join([*lines, "end_header"]) + "\n").encode()
    if fmt == "ascii":
        body = "".join(" ".join(repr(float(c[i])) for c in cols.values()) + "\n" for i in range(n))
        return header + body.encode() + (b"3 0 1 2\n" if faces else b"")
    order = "<" if fmt == "binary_little_endian" else ">"
    rec = np.zeros(n, dtype=[(name, order + "f8") for name in cols])
    for name, c in cols.items():
        rec[name] = c
    tail = np.uint8(3).tobytes() + np.array([0, 1, 2], order + "i4").tobytes() if faces else b""
    return header + rec.tobytes() + tail


def npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def npz(**arrays: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


# -- PLY
@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("faces", [False, True], ids=["points-only", "with-faces"])
def test_ply_radius_and_strength_are_read(fmt: str, faces: bool) -> None:
    """A particle cache is a points-only PLY (trimesh gives a PointCloud): the same properties
    are read from it as from a mesh."""
    p = load_points(ply({"pscale": RAD, "strength": STR}, fmt, faces), "ply")
    np.testing.assert_array_equal(p.positions, POS)
    np.testing.assert_array_equal(p.radius, RAD)
    np.testing.assert_array_equal(p.strength, STR)
    assert (p.radius_from, p.strength_from) == ("'pscale'", "'strength'")


@pytest.mark.parametrize(
    ("props", "radius_from", "strength_from"),
    [
        ({"radius": RAD, "pscale": RAD * 9, "scale": RAD * 7}, "'radius'", None),
        ({"scale": RAD * 9, "pscale": RAD}, "'pscale'", None),
        ({"scale": RAD}, "'scale'", None),
        ({"Radius": RAD, "Density": STR}, "'Radius'", "'Density'"),
        ({"density": STR * 3, "strength": STR}, None, "'strength'"),
        ({"red": RAD}, None, None),
    ],
)
def test_ply_attribute_names_and_precedence(props, radius_from, strength_from) -> None:
    p = load_points(ply(props), "ply")
    assert (p.radius_from, p.strength_from) == (radius_from, strength_from)
    if radius_from:
        np.testing.assert_array_equal(p.radius, RAD)
    else:
        assert p.radius is None
    if strength_from:
        np.testing.assert_array_equal(p.strength, STR)
    else:
        assert p.strength is None


def test_obj_gives_positions_only() -> None:
    p = load_points(b"v -0.4 0 0 1\nv 0.4 0 0 1\nv 0 0.3 0.1 1\nf 1 2 3\n", "obj")
    np.testing.assert_array_equal(p.positions, POS)
    assert p.radius is None and p.strength is None


@pytest.mark.parametrize(
    ("props", "match"),
    [
        ({"pscale": np.array([0.7, -0.5, 0.25])}, "'pscale' has a negative radius .* index 1"),
        ({"radius": np.array([0.7, 0.0, 0.25])}, "'radius' has a radius of 0 .* index 1"),
        ({"radius": np.array([0.7, 0.5, np.nan])}, "'radius' has a non-finite radius .* index 2"),
        ({"radius": np.array([0.7, 0.5, 1e16])}, "radius above"),
        ({"strength": np.array([np.inf, 0.5, 1.0])}, "'strength' has a non-finite strength"),
        ({"density": np.array([1e21, 0.5, 1.0])}, "'density' has a strength beyond"),
    ],
)
def test_ply_bad_attributes_are_named(props, match) -> None:
    with pytest.raises(MeshError, match=match):
        load_points(ply(props, "binary_little_endian"), "ply")


def test_ply_list_property_is_refused() -> None:
    data = (
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
        b"property float z\nproperty list uchar float pscale\nend_header\n"
        b"0 0 0 2 1 1\n1 0 0 2 1 1\n"
    )
    with pytest.raises(MeshError, match="'pscale'"):
        load_points(data, "ply")


def test_ply_nan_position_is_refused() -> None:
    data = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
    data += b"property float z\nend_header\n0 0 0\nnan 0 0\n"
    with pytest.raises(MeshError, match="non-finite vertex coordinates .* index 1"):
        load_points(data, "ply")


# -- NPY and NPZ
@pytest.mark.parametrize("dtype", [np.float64, np.float32, ">f8", np.int32])
def test_npy_columns(dtype) -> None:
    table = np.column_stack([POS, RAD, STR])
    if np.dtype(dtype).kind == "i":
        table = np.round(table * 10)
    want = table.astype(dtype).astype(np.float64)
    p3 = load_points(npy(want[:, :3].astype(dtype)), "npy")
    assert p3.radius is None and p3.strength is None
    np.testing.assert_array_equal(p3.positions, want[:, :3])
    p4 = load_points(npy(want[:, :4].astype(dtype)), "npy")
    np.testing.assert_array_equal(p4.radius, want[:, 3])
    assert p4.strength is None
    p5 = load_points(npy(np.asfortranarray(want.astype(dtype))), "npy")
    np.testing.assert_array_equal(p5.radius, want[:, 3])
    np.testing.assert_array_equal(p5.strength, want[:, 4])
    assert (p5.radius_from, p5.strength_from) == ("column 4", "column 5")


def test_npz_named_arrays() -> None:
    p = load_points(npz(P=POS, pscale=RAD, strength=STR, v=np.ones((3, 3)), id=np.arange(3)),
                    "npz")
    np.testing.assert_array_equal(p.positions, POS)
    np.testing.assert_array_equal(p.radius, RAD)
    np.testing.assert_array_equal(p.strength, STR)
    p = load_points(npz(positions=POS, radius=RAD[:, None]), "npz")
    np.testing.assert_array_equal(p.radius, RAD)
    assert p.strength is None
    p = load_points(npz(positions=POS * 9, P=POS), "npz")  # P first
    np.testing.assert_array_equal(p.positions, POS)


def test_npz_single_array_follows_the_npy_rule() -> None:
    buf = io.BytesIO()
    np.savez(buf, np.column_stack([POS, RAD]))
    p = load_points(buf.getvalue(), "npz")
    np.testing.assert_array_equal(p.radius, RAD)


def _huge_npy_header(rows: int) -> bytes:
    """An .npy whose header claims ``rows`` x 3 float64 but holds almost no data."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f8", "fortran_order": False, "shape": (rows, 3)}
    )
    return buf.getvalue() + b"\0" * 48


def test_the_point_limit_is_checked_from_the_header() -> None:
    with pytest.raises(TooManyPoints) as exc:
        load_points(_huge_npy_header(10**12), "npy", max_vertices=100)
    assert (exc.value.count, exc.value.limit) == (10**12, 100)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("P.npy", _huge_npy_header(10**12))
    with pytest.raises(TooManyPoints):
        load_points(buf.getvalue(), "npz", max_vertices=100)


@pytest.mark.parametrize(
    ("data", "kind", "match"),
    [
        (npy(np.zeros((3, 2))), "npy", r"shape \(3, 2\)"),
        (npy(np.zeros((3, 6))), "npy", r"shape \(3, 6\)"),
        (npy(np.zeros(9)), "npy", r"shape \(9,\)"),
        (npy(np.zeros((0, 3))), "npy", "no points"),
        (npy(np.array([[0, 0, 0, -0.1]])), "npy", "radius column .* negative radius"),
        (npy(np.array([[0, 0, np.nan]])), "npy", "non-finite vertex coordinates"),
        (npy(np.array([[0, 0, 1e9]])), "npy", "beyond"),
        (npy(np.zeros((2, 3), complex)), "npy", "real numbers"),
        (npy(np.array([[None, 1, 2]], dtype=object)), "npy", "real numbers"),
        (npy(np.zeros(2, dtype=[("x", "f8"), ("y", "f8")])), "npy", "real numbers"),
        (npy(np.zeros((4, 3)))[:-8], "npy", "truncated"),
        (b"\x93NUMPY\x01\x00garbage", "npy", "bad header"),
        (npz(P=np.zeros((3, 4))), "npz", r"'P' has shape \(3, 4\)"),
        (npz(P=POS, radius=RAD[:2]), "npz", r"'radius' has shape \(2,\)"),
        (npz(P=POS, pscale=-RAD), "npz", "'pscale' has a negative radius"),
        (npz(P=POS, strength=np.array([1, np.nan, 1])), "npz", "'strength' has a non-finite"),
        (npz(a=POS, b=RAD), "npz", "no position array"),
        (b"PK\x03\x04 not a zip", "npz", "not a readable zip"),
        (npz(), "npz", "no arrays|not a readable zip"),
    ],
)
def test_bad_array_files_are_named(data: bytes, kind: str, match: str) -> None:
    with pytest.raises(MeshError, match=match):
        load_points(data, kind)


def test_types_from_magic_and_name() -> None:
    assert sniff_type(npy(POS)) == "npy"
    assert sniff_type(npz(P=POS)) == "npz"
    assert sniff_type(ply({})) == "ply"
    assert sniff_type(b"v 0 0 0\n") == "obj"
    assert [file_type_of(n) for n in ("a.OBJ", "b.ply", "c.npy", "cache.0001.npz")] == [
        "obj", "ply", "npy", "npz"]
    with pytest.raises(MeshError, match="npz"):
        file_type_of("a.bgeo")


# -- the rule
def test_a_file_attribute_replaces_the_documents_single_number() -> None:
    doc = json.loads(json.dumps(MINIMAL))
    doc["mesh"]["radius"] = 0.1
    apply_points(doc, Points(POS, radius=RAD, radius_from="'pscale'"))
    mesh = Scene.model_validate(doc).mesh
    pos, rad, st = mesh.arrays()
    np.testing.assert_array_equal(pos, POS)
    np.testing.assert_array_equal(rad, RAD)
    np.testing.assert_array_equal(st, 1.0)  # the document's strength stays


def test_a_file_attribute_fills_in_a_missing_radius() -> None:
    doc = json.loads(json.dumps(MINIMAL))
    del doc["mesh"]["radius"], doc["mesh"]["vertices"]
    apply_points(doc, Points(POS, radius=RAD, strength=STR))
    _, rad, st = Scene.model_validate(doc).mesh.arrays()
    np.testing.assert_array_equal(rad, RAD)
    np.testing.assert_array_equal(st, STR)


def test_without_the_attribute_the_documents_value_stays() -> None:
    doc = json.loads(json.dumps(MINIMAL))
    doc["mesh"]["radius"] = [0.3, 0.4, 0.5]  # a list of the file's length
    apply_points(doc, Points(POS, strength=STR))
    _, rad, st = Scene.model_validate(doc).mesh.arrays()
    np.testing.assert_array_equal(rad, [0.3, 0.4, 0.5])
    np.testing.assert_array_equal(st, STR)


@pytest.mark.parametrize("what", ["radius", "strength"])
def test_a_file_attribute_and_a_document_list_conflict(what: str) -> None:
    doc = json.loads(json.dumps(MINIMAL))
    doc["mesh"][what] = [0.5, 0.5, 0.5]
    before = json.loads(json.dumps(doc))
    pts = Points(POS, **{what: RAD, f"{what}_from": "'pscale'"})
    with pytest.raises(AttributeConflict) as exc:
        apply_points(doc, pts)
    assert exc.value.field == f"mesh.{what}"
    assert f"mesh.{what}" in str(exc.value) and "'pscale'" in str(exc.value)
    assert doc == before, "the document is left as it was"


# -- the command line
def _write(tmp_path: Path, doc: dict) -> Path:
    p = tmp_path / "scene.json"
    p.write_text(json.dumps(doc))
    return p


SMALL = {**MINIMAL, "field": {"falloff": "soft", "threshold": 0.3},
         "render": {"grid": {"resolution": 24}}}


def test_cli_npy_radius_renders_as_the_json_list(tmp_path: Path) -> None:
    cache = tmp_path / "cache.1001.npy"
    cache.write_bytes(npy(np.column_stack([POS, RAD])))
    doc = json.loads(json.dumps(SMALL))
    doc["mesh"]["vertices"] = [[9.0, 9.0, 9.0]]
    doc["mesh"]["radius"] = 0.01  # replaced by the file's radii
    twin = json.loads(json.dumps(SMALL))
    twin["mesh"]["vertices"] = POS.tolist()
    twin["mesh"]["radius"] = RAD.tolist()
    outs, logs = [], []
    for name, d, extra in (("file", doc, ["--mesh", str(cache)]), ("json", twin, [])):
        out = tmp_path / f"{name}.exr"
        sub = tmp_path / name
        sub.mkdir()
        res = CliRunner().invoke(app, ["render", str(_write(sub, d)), "-o", str(out),
                                       "--width", "32", "--height", "24", *extra])
        assert res.exit_code == 0, res.output
        outs.append(decode_exr(out.read_bytes())[1])
        logs.append(res.output)
    assert "3 vertices, radius from column 4, strength from the document" in logs[0]
    np.testing.assert_array_equal(outs[0]["A"], outs[1]["A"])
    np.testing.assert_allclose(outs[0]["Z"], outs[1]["Z"], rtol=1e-6)
    assert outs[0]["A"].astype(float).mean() > 0.05


def test_cli_reports_the_attribute_source_and_conflicts(tmp_path: Path) -> None:
    cache = tmp_path / "cache.ply"
    cache.write_bytes(ply({"pscale": RAD}))
    doc = json.loads(json.dumps(SMALL))
    doc["mesh"]["radius"] = [0.1, 0.2, 0.3]
    res = CliRunner().invoke(app, ["render", str(_write(tmp_path, doc)), "-o",
                                   str(tmp_path / "x.exr"), "--mesh", str(cache)])
    assert res.exit_code == 2
    assert "mesh.radius" in res.output and "'pscale'" in res.output
    assert not (tmp_path / "x.exr").exists()
    bad = tmp_path / "bad.npy"
    bad.write_bytes(npy(np.array([[0, 0, 0, -1.0]])))
    res = CliRunner().invoke(app, ["render", str(_write(tmp_path, SMALL)), "-o",
                                   str(tmp_path / "x.exr"), "--mesh", str(bad)])
    assert res.exit_code == 2 and "negative radius" in res.output
    assert "Traceback" not in res.output
