"""Issue 13 point 2: numbers at the edge of the float range are refused with a 422 that names
the field and the limit, by POST /v1/render, POST /v1/render/check and POST /v1/jobs alike;
none of them is a 500, a check that says ok with a nonsense grid, or a job frame that fails.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.jobs.model import MAX_POINTER_DEPTH
from isomarch.server.render.exr import decode_exr
from isomarch.server.render.prep import MAX_BOX_EXTENT
from isomarch.server.render.scene import (
    MAX_RADIUS,
    MAX_STRENGTH,
    MIN_FOV_Y_DEG,
    MIN_THRESHOLD,
)

from .helpers import DELETE, scene

#: the test scene without noise (a noise check would refuse the wide boxes first)
PLAIN: dict[str, Any] = {"field.noise": DELETE}


def _refused(r, field: str, code: str = "validation_error") -> dict[str, Any]:
    assert r.status_code == 422, r.text
    body = r.json()
    assert (body["code"], body["field"]) == (code, field), body
    assert body["request_id"] == r.headers["x-request-id"]
    return body


def _job(doc_scene: dict[str, Any] | None = None, **fields: Any) -> dict[str, Any]:
    return {"name": "edge", "scene": copy.deepcopy(doc_scene or scene()), **fields}


def _post_raw(client: TestClient, doc: dict[str, Any]):
    """The document as Python's json writes it: NaN and Infinity literals included."""
    return client.post(
        "/v1/jobs", content=json.dumps(doc), headers={"content-type": "application/json"}
    )


def _no_jobs(client: TestClient) -> None:
    assert client.get("/v1/jobs").json()["jobs"] == []


# -- (a) a track pointer nests its patch once per token
def test_a_track_pointer_deeper_than_any_scene_member_is_a_422(client: TestClient) -> None:
    doc = _job(animate={"count": 2, "tracks": [{"path": "/a" * 5000, "from": 0, "to": 1}]})
    body = _refused(client.post("/v1/jobs", json=doc), "animate.tracks.0.path")
    assert body["limit"] == MAX_POINTER_DEPTH
    assert body["errors"][0]["type"] == "pointer_too_deep"
    # one token under the limit is no scene member either: a 422 at the track that names it
    doc["animate"]["tracks"][0]["path"] = "/a" * MAX_POINTER_DEPTH
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422 and r.json()["field"] == "animate.tracks.0.path", r.text
    _no_jobs(client)


# -- (b) track ends: finite, and interpolated without overflow
@pytest.mark.parametrize("end", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("path", ["/camera/width", "/camera/fov_y_deg", "/camera/position"])
def test_a_non_finite_track_end_is_a_422_naming_it(
    client: TestClient, end: float, path: str
) -> None:
    value: Any = [0.0, end, 4.0] if path == "/camera/position" else end
    doc = _job(animate={"count": 3, "tracks": [{"path": path, "from": value, "to": value}]})
    doc["animate"]["tracks"][0]["from"] = [0.0, 0.0, 4.0] if path == "/camera/position" else 1
    body = _refused(_post_raw(client, doc), "animate.tracks.0.to")
    assert body["errors"][0]["type"] == "finite_number"
    _no_jobs(client)


def test_an_integer_too_large_for_a_float_is_a_422(client: TestClient) -> None:
    raw = json.dumps(_job(animate={"count": 3, "tracks": [
        {"path": "/camera/width", "from": 32, "to": 0}]}))
    raw = raw.replace('"to": 0', '"to": 1' + "0" * 400)
    r = client.post("/v1/jobs", content=raw, headers={"content-type": "application/json"})
    _refused(r, "animate.tracks.0.to")


def test_an_integer_track_across_the_whole_float_range_is_the_frames_422(
    client: TestClient,
) -> None:
    """b - a overflows for these ends: the values are still finite, and the frames that fall
    outside camera.width's range are refused as frames, with its limit."""
    track = {"path": "/camera/width", "from": -1.7e308, "to": 1.7e308}
    body = _refused(
        client.post("/v1/jobs", json=_job(animate={"count": 3, "tracks": [track]})),
        "frames.0.camera.width",
    )
    assert body["limit"] == 1
    _no_jobs(client)


# -- (c) the camera's numbers that reach a division
def test_a_vanishing_field_of_view_is_refused_by_render_check_and_jobs(
    client: TestClient,
) -> None:
    doc = scene(**{"camera.fov_y_deg": 5e-324})
    for route in ("/v1/render", "/v1/render/check"):
        body = _refused(client.post(route, json=doc), "camera.fov_y_deg")
        assert body["limit"] == MIN_FOV_Y_DEG
    body = _refused(
        client.post("/v1/jobs", json=_job(frames=[{}, {"camera": {"fov_y_deg": 5e-324}}])),
        "frames.1.camera.fov_y_deg",
    )
    assert body["limit"] == MIN_FOV_Y_DEG
    _no_jobs(client)
    ok = client.post("/v1/render", json=scene(**{"camera.fov_y_deg": MIN_FOV_Y_DEG}))
    assert ok.status_code == 200, ok.text


# -- (d) the field's numbers: the check and the render agree, and so does a job
FIELD_EDGES = [
    pytest.param("blinn", {"field.threshold": 5e-324}, "field.threshold", "validation_error",
                 MIN_THRESHOLD, id="blinn-threshold"),
    pytest.param("inverse_square", {"field.threshold": 5e-324}, "field.threshold",
                 "validation_error", MIN_THRESHOLD, id="inverse_square-threshold"),
    pytest.param("inverse_square", {"mesh.strength": 1e308}, "mesh.strength",
                 "validation_error", MAX_STRENGTH, id="strength"),
    pytest.param("soft", {"mesh.radius": 1e300}, "mesh.radius", "validation_error", MAX_RADIUS,
                 id="radius"),
    pytest.param("blinn", {"field.sharpness": 5e-324}, "field.sharpness", "limit_exceeded",
                 None, id="blinn-sharpness"),
    pytest.param("inverse_square", {"mesh.radius": MAX_RADIUS, "field.threshold": MIN_THRESHOLD},
                 "field.threshold", "limit_exceeded", None, id="inverse_square-wide-box"),
]


@pytest.mark.parametrize("method", ["grid", "auto"])
@pytest.mark.parametrize(("falloff", "change", "field", "code", "limit"), FIELD_EDGES)
def test_a_field_past_the_float32_range_is_refused_alike_everywhere(
    client: TestClient,
    falloff: str,
    change: dict,
    field: str,
    code: str,
    limit: float | None,
    method: str,
) -> None:
    """With 'auto' too: a job resolves it on its first such frame's field (model.MethodPin),
    which must refuse such a field as the estimate does."""
    doc = scene(**PLAIN, **{"field.falloff": falloff, "render.method": method}, **change)
    check = _refused(client.post("/v1/render/check", json=doc), field, code)
    render = _refused(client.post("/v1/render", json=doc), field, code)
    assert check["limit"] == render["limit"] and check["message"] == render["message"]
    if limit is not None:
        assert check["limit"] == limit
    body = _refused(
        client.post("/v1/jobs", json=_job(scene(**PLAIN), frames=[{}, doc])), f"frames.1.{field}",
        code,
    )
    assert body["limit"] == check["limit"]
    first = _refused(client.post("/v1/jobs", json=_job(doc, frames=[{}])), f"frames.0.{field}",
                     code)
    assert first["message"].startswith("frame 0: ") and first["limit"] == check["limit"]
    _no_jobs(client)


@pytest.mark.parametrize(
    ("falloff", "change", "field"),
    [
        ("blinn", {"field.sharpness": 1e-300}, "field.sharpness"),
        ("inverse_square", {"mesh.radius": MAX_RADIUS, "field.threshold": MIN_THRESHOLD},
         "field.threshold"),
    ],
)
def test_the_limit_of_a_too_wide_box_is_the_value_that_fits(
    client: TestClient, falloff: str, change: dict, field: str
) -> None:
    doc = scene(**PLAIN, **{"field.falloff": falloff}, **change)
    body = _refused(client.post("/v1/render/check", json=doc), field, "limit_exceeded")
    assert "float32" in body["message"] and f"{MAX_BOX_EXTENT:g}" in body["message"]
    fits = scene(**PLAIN, **{"field.falloff": falloff}, **{**change, field: body["limit"]})
    r = client.post("/v1/render/check", json=fits)
    assert r.status_code == 200, r.text
    assert all(0 < c <= 4096 for c in r.json()["grid_shape"]), r.json()
    assert client.post("/v1/render", json=fits).status_code == 200


def test_a_tail_cutoff_that_cuts_nothing_draws_the_same_frame(client: TestClient) -> None:
    """A cut support of 1e150 (or inf, where tail_cutoff * threshold underflows) overflowed the
    vertex bins' index ranges: the term was left out of all but one bin and the frame was
    blank."""
    xs = np.linspace(-2.0, 2.0, 40)
    base = scene(**PLAIN, **{
        "mesh.vertices": [[float(x), float(0.3 * np.sin(3 * x)), 0.0] for x in xs],
        "mesh.radius": 0.15,
        "field.falloff": "inverse_square",
        "field.threshold": 0.5,
        "camera.position": [0, 0, 6],
        "camera.fov_y_deg": 45,
        "render.grid.resolution": 32,
    })
    alpha = []
    for cutoff in (1e-12, 1e-300, 5e-324):
        r = client.post("/v1/render", json={**base, "render": {**base["render"],
                                                               "tail_cutoff": cutoff}})
        assert r.status_code == 200, r.text
        alpha.append(decode_exr(r.content)[1]["A"].astype(np.float32))
    assert alpha[0].sum() > 100
    np.testing.assert_array_equal(alpha[1], alpha[0])
    np.testing.assert_array_equal(alpha[2], alpha[0])
