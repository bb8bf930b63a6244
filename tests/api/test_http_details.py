"""Issue 13 point 8: a 422 of a header or query parameter names it as the client sends it."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from .helpers import SCENE


@pytest.mark.parametrize("key", ["has space", "\u00e9".encode(), "x" * 201])
def test_a_bad_idempotency_key_is_named(client: TestClient, key: str | bytes) -> None:
    doc = {"scene": SCENE, "frames": [{}]}
    r = client.post("/v1/jobs", json=doc, headers={"Idempotency-Key": key})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "Idempotency-Key", body
    assert body["message"].startswith("Idempotency-Key: ")
    assert [e["field"] for e in body["errors"]] == ["Idempotency-Key"]


@pytest.mark.parametrize("value", ["x", "-1", str(2**63)])
def test_a_bad_last_event_id_is_named(client: TestClient, value: str) -> None:
    r = client.get("/v1/jobs/abc/events", headers={"Last-Event-ID": value})
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["field"] == "Last-Event-ID" and body["message"].startswith("Last-Event-ID: ")


def test_a_bad_query_parameter_is_named_with_its_bound(client: TestClient) -> None:
    r = client.get("/v1/jobs", params={"limit": 0})
    assert r.status_code == 422
    body = r.json()
    assert body["field"] == "limit" and body["limit"] == 1, body
    r = client.get("/v1/jobs", params={"state": "nope"})
    assert r.status_code == 422 and r.json()["field"] == "state"
