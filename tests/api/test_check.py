"""POST /v1/render/check: the cost of a scene, no render, the same refusals as a render."""

from __future__ import annotations

import json

from fastapi import FastAPI
from fastapi.testclient import TestClient
from isomarch.server.render.estimate import estimate
from isomarch.server.render.scene import Scene

from .helpers import SCENE, obj_bytes, scene


def test_check_reports_the_cost(client: TestClient) -> None:
    doc = scene(**{"render.channels": ["N", "cost"]})
    r = client.post("/v1/render/check", json=doc)
    assert r.status_code == 200, r.text
    body = r.json()
    est = estimate(Scene.model_validate(doc))
    assert body["ok"] is True
    assert body["cells"] == est.cells_dense
    assert body["grid_shape"] == list(est.grid_shape)
    assert body["memory_bytes_estimate"] == est.memory_bytes
    assert body["kernel_spec"]["falloff"] == "soft"
    assert body["kernel_spec"]["noise"] is True
    assert body["pixels"] == 32 * 24 and body["vertices"] == 2
    assert body["channels"] == ["R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "cost"]
    assert body["limits"]["max_pixels"] == 64 * 48


def test_check_renders_nothing(make_app) -> None:
    app: FastAPI = make_app()
    with TestClient(app) as c:
        assert c.post("/v1/render/check", json=SCENE).status_code == 200
        metrics = c.get("/metrics").text
    assert 'isomarch_renders_total{outcome="ok"}' not in metrics


def test_check_of_a_march_scene_has_no_grid(client: TestClient) -> None:
    r = client.post("/v1/render/check", json=scene(**{"render.method": "march",
                                                      "render.march.steps": 200}))
    assert r.status_code == 200, r.text
    assert r.json()["cells"] is None and r.json()["grid_shape"] is None


def test_check_refuses_what_render_refuses(client: TestClient) -> None:
    for doc in (scene(**{"camera.width": 640}), scene(**{"render.grid.resolution": 400})):
        a = client.post("/v1/render/check", json=doc)
        b = client.post("/v1/render", json=doc)
        assert a.status_code == b.status_code == 422
        assert {k: v for k, v in a.json().items() if k != "request_id"} == {
            k: v for k, v in b.json().items() if k != "request_id"
        }


def test_check_takes_a_mesh_file(client: TestClient) -> None:
    verts = [[x * 0.1, 0.0, 0.0] for x in range(7)]
    files = {
        "scene": (None, json.dumps(SCENE), "application/json"),
        "mesh": ("m.obj", obj_bytes(verts), "model/obj"),
    }
    r = client.post("/v1/render/check", files=files)
    assert r.status_code == 200, r.text
    assert r.json()["vertices"] == 7
