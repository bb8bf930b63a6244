"""The jobs resource through the app, on the real PoCL renderer, with tiny frames.

Frames are 32x24 with a grid of resolution 16 and the 2-vertex minimal scene, so a job of a few
frames renders in well under a second. Where a test needs a frame to fail or to hold still, the
renderer is wrapped (:class:`Rigged`): it raises once for a chosen frame, or waits at a gate
while polling its cancel hook; the render itself is always the engine's.
"""

from __future__ import annotations

import copy
import email
import email.policy
import hashlib
import json
import logging
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.jobs.model import merge_patch
from isomarch.server.render.engine import RenderCancelled, Renderer
from isomarch.server.render.exr import decode_exr

from .helpers import api_settings, scene

#: FIELD.md's minimal document (with noise) at 32x24, grid resolution 16.
BASE = scene(**{"render.grid.resolution": 16})

TERMINAL = {"done", "failed", "canceled"}


def patches(n: int) -> list[dict[str, Any]]:
    """n frames, the camera moving sideways and the first vertex along x."""
    return [
        {
            "camera": {"position": [0.1 * k, 0, 4]},
            "mesh": {"vertices": [[-0.4 - 0.02 * k, 0, 0], [0.4, 0, 0]]},
        }
        for k in range(n)
    ]


def job_doc(n: int = 3, **extra: Any) -> dict[str, Any]:
    return {"name": "test", "scene": copy.deepcopy(BASE), "frames": patches(n), **extra}


class Rigged:
    """The real renderer, with three knobs: ``fail_once`` (camera x positions whose next render
    raises), ``raise_once`` (camera x position: the exception its next render raises) and
    ``gate`` (cleared: renders wait there, polling their cancel hook)."""

    def __init__(self, real: Renderer) -> None:
        self.real = real
        self.device = real.device
        self.fail_once: set[float] = set()
        self.raise_once: dict[float, Exception] = {}
        self.gate = threading.Event()
        self.gate.set()
        self.waiting = 0

    def render(
        self, scene: Any, cancel: Callable[[], bool] | None = None, field: Any = None
    ) -> Any:
        x = round(scene.camera.position[0], 6)
        if x in self.fail_once:
            self.fail_once.discard(x)
            raise RuntimeError(f"forced failure at camera x = {x}")
        if x in self.raise_once:
            raise self.raise_once.pop(x)
        self.waiting += 1
        try:
            while not self.gate.wait(0.01):
                if cancel is not None and cancel():
                    raise RenderCancelled("canceled at the test's gate")
        finally:
            self.waiting -= 1
        return self.real.render(scene, cancel)


@pytest.fixture(scope="module")
def rigged(pocl: Renderer) -> Rigged:
    return Rigged(pocl)


@pytest.fixture(scope="module")
def client(rigged: Rigged, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    data = tmp_path_factory.mktemp("jobs-data")
    settings = api_settings(data_dir=data, max_job_frames=40, frame_max_failures=1)
    with TestClient(create_app(settings, renderers=[rigged])) as c:
        c.data_dir = data  # type: ignore[attr-defined]
        yield c


@pytest.fixture(autouse=True)
def _settle(rigged: Rigged, client: TestClient) -> Iterator[None]:
    """Each test starts with the gate open, nothing rigged to fail and no job left running by
    the one before (one renderer: a leftover frame at a closed gate would hold the queue)."""
    yield
    rigged.gate.set()
    rigged.fail_once.clear()
    rigged.raise_once.clear()
    t0 = time.monotonic()
    while any(
        client.get("/v1/jobs", params={"state": s, "limit": 1}).json()["jobs"]
        for s in ("queued", "running")
    ):
        assert time.monotonic() - t0 < 30, "jobs left running"
        time.sleep(0.02)


def submit(c: TestClient, doc: dict[str, Any], **headers: str) -> dict[str, Any]:
    r = c.post("/v1/jobs", json=doc, headers=headers)
    assert r.status_code == 201, r.text
    return r.json()


def wait_for(
    c: TestClient, job_id: str, cond: Callable[[dict[str, Any]], bool], timeout: float = 30.0
) -> dict[str, Any]:
    t0 = time.monotonic()
    while True:
        r = c.get(f"/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        if cond(job):
            return job
        assert time.monotonic() - t0 < timeout, f"job never got there: {job}"
        time.sleep(0.02)


def terminal(job: dict[str, Any]) -> bool:
    return job["state"] in TERMINAL


def channels(exr: bytes) -> dict[str, np.ndarray]:
    return decode_exr(exr)[1]


# -- submit, poll, fetch
def test_frames_are_the_single_frame_renders_of_the_patched_scenes(client: TestClient) -> None:
    doc = job_doc(3)
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 201, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}" == job["links"]["self"]
    assert job["frame_count"] == 3 and job["name"] == "test" and job["priority"] == 0
    assert job["state"] in ("queued", "running", "done")

    job = wait_for(client, job["id"], terminal)
    assert job["state"] == "done", job
    assert job["progress"] == 1.0 and job["counts"]["done"] == 3
    assert job["attempts"] == 3
    assert job["timings"]["finished_at"] >= job["timings"]["started_at"]
    assert job["timings"]["elapsed_s"] >= 0
    assert [f["frame"] for f in job["frames"]] == [0, 1, 2]
    for k, f in enumerate(job["frames"]):
        assert f["state"] == "done" and f["attempts"] == 1 and f["error"] is None
        got = client.get(f["href"])
        assert got.status_code == 200, got.text
        assert got.headers["content-type"] == "image/x-exr"
        assert got.headers["x-isomarch-frame"] == str(k)
        digest = hashlib.sha256(got.content).hexdigest()
        assert got.headers["etag"] == f'"{digest}"' and f["sha256"] == digest
        assert f["bytes"] == len(got.content)
        # the same scene through POST /v1/render: the same pixels (the file headers differ in
        # their timings)
        alone = client.post("/v1/render", json=merge_patch(doc["scene"], doc["frames"][k]))
        assert alone.status_code == 200, alone.text
        a, b = channels(got.content), channels(alone.content)
        assert sorted(a) == sorted(b)
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=f"frame {k} {name}")
    # the frames differ from each other: the patches reached the renderer
    z = [channels(client.get(f["href"]).content)["Z"] for f in job["frames"]]
    assert not np.array_equal(z[0], z[2])

    again = client.get(job["frames"][0]["href"], headers={"If-None-Match": got.headers["etag"]})
    assert again.status_code == 200  # another frame's ETag
    same = client.get(job["frames"][2]["href"], headers={"If-None-Match": got.headers["etag"]})
    assert same.status_code == 304 and same.content == b""


def test_an_animate_job_renders_its_generated_frames(client: TestClient) -> None:
    doc = {
        "scene": copy.deepcopy(BASE),
        "animate": {
            "count": 2,
            "tracks": [{"path": "/camera/position", "from": [0, 0, 4], "to": [0.5, 0, 4]}],
        },
    }
    job = wait_for(client, submit(client, doc)["id"], terminal)
    assert job["state"] == "done" and job["frame_count"] == 2


# -- validation at submission
def test_auto_is_chosen_once_for_the_whole_job(client: TestClient) -> None:
    """render.method 'auto' in a job runs one method on every frame, chosen on the first:
    here segment tracing at 16x12, for a second frame at 32x24 that alone would get the grid
    (a job of 'auto' was a 500 before: the frame's kernel spec had no 'auto')."""
    base = scene(**{"render.method": "auto", "camera.width": 16, "camera.height": 12})
    big = {"camera": {"width": 32, "height": 24}}
    alone = client.post("/v1/render/check", json=merge_patch(base, big))
    assert alone.json()["method"] == "grid", alone.text
    job = submit(client, {"scene": base, "frames": [{}, big]})
    assert job["method_reason"].startswith("segment: segment tracing predicted at "), job
    job = wait_for(client, job["id"], terminal)
    assert job["state"] == "done", job
    assert job["method_reason"].startswith("segment: ")
    for f, patch in zip(job["frames"], [{}, big]):
        header, got = decode_exr(client.get(f["href"]).content)
        assert header["isomarch/method"] == "segment"
        pinned = merge_patch(merge_patch(base, patch), {"render": {"method": "segment"}})
        ref = channels(client.post("/v1/render", json=pinned).content)
        for name in got:
            np.testing.assert_array_equal(got[name], ref[name], err_msg=name)
    # a job without 'auto' has no reason
    assert submit(client, job_doc(1))["method_reason"] is None


def test_a_bad_frame_is_named_and_nothing_is_queued(client: TestClient) -> None:
    before = client.get("/v1/jobs", params={"limit": 1000}).json()["jobs"]
    doc = job_doc(20)
    doc["frames"][17]["camera"]["width"] = 0
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "validation_error"
    assert body["field"] == "frames.17.camera.width"
    assert body["message"].startswith("frame 17: frames.17.camera.width: ")
    assert all(e["field"].startswith("frames.17.") for e in body["errors"])
    assert client.get("/v1/jobs", params={"limit": 1000}).json()["jobs"] == before


def test_each_frame_passes_the_render_limits(client: TestClient) -> None:
    doc = job_doc(8)
    doc["frames"][5]["camera"].update(width=200, height=100)  # over max_pixels = 64 * 48
    r = client.post("/v1/jobs", json=doc)
    assert r.status_code == 422, r.text
    body = r.json()
    assert body["code"] == "limit_exceeded" and body["setting"] == "max_pixels"
    assert body["field"] == "frames.5.camera" and body["message"].startswith("frame 5: ")
    assert body["limit"] == 64 * 48

    doc = job_doc(3)
    doc["frames"][2]["render"] = {"grid": {"resolution": 4096}}  # over max_grid_cells
    body = client.post("/v1/jobs", json=doc).json()
    assert (
        body["setting"] == "max_grid_cells" and body["field"] == "frames.2.render.grid.resolution"
    )


def test_more_frames_than_the_setting_allows_is_refused(client: TestClient) -> None:
    r = client.post("/v1/jobs", json={"scene": BASE, "frames": [{}] * 41})
    assert r.status_code == 422, r.text
    body = r.json()
    assert (body["code"], body["setting"], body["limit"]) == (
        "limit_exceeded",
        "max_job_frames",
        40,
    )
    assert body["field"] == "frames"
    r = client.post("/v1/jobs", json={"scene": BASE, "animate": {"count": 41}})
    assert r.json()["field"] == "animate.count"


def test_the_document_itself_is_validated(client: TestClient) -> None:
    for doc, field in [
        ({"scene": BASE}, None),
        ({"scene": BASE, "frames": [], "priority": 0}, None),
        ({"scene": BASE, "frames": [{}], "priority": 1000}, "priority"),
        ({"scene": BASE, "frames": [{}], "colour": "red"}, "colour"),
    ]:
        r = client.post("/v1/jobs", json=doc)
        assert r.status_code == 422, (doc, r.text)
        assert r.json()["code"] == "validation_error" and r.json()["field"] == field
    r = client.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["message"]


def test_body_size_and_media_type(client: TestClient) -> None:
    big = job_doc(1, name="x" * 100)
    big["frames"] = [{"camera": {"position": [0.001 * k, 0, 4]}} for k in range(40)]
    big["scene"]["pad"] = "y" * 40_000  # over max_body_bytes = 32768, before any validation
    r = client.post("/v1/jobs", json=big)
    assert r.status_code == 413, r.text
    assert r.json()["setting"] == "max_body_bytes" and r.json()["code"] == "payload_too_large"
    r = client.post(
        "/v1/jobs", content=json.dumps(job_doc(1)), headers={"content-type": "text/plain"}
    )
    assert r.status_code == 415 and r.json()["field"] == "Content-Type"


# -- idempotency
def test_a_resubmission_with_the_same_key_is_the_same_job(client: TestClient) -> None:
    doc = job_doc(2)
    first = client.post("/v1/jobs", json=doc, headers={"Idempotency-Key": "key-one"})
    assert first.status_code == 201, first.text
    again = client.post("/v1/jobs", json=doc, headers={"Idempotency-Key": "key-one"})
    assert again.status_code == 200, again.text
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["location"] == first.headers["location"]

    other = client.post("/v1/jobs", json=job_doc(3), headers={"Idempotency-Key": "key-one"})
    assert other.status_code == 409, other.text
    assert other.json()["code"] == "conflict" and other.json()["field"] == "Idempotency-Key"

    # without a key, the same document is a new job
    assert submit(client, doc)["id"] != first.json()["id"]
    ids = [j["id"] for j in client.get("/v1/jobs", params={"limit": 1000}).json()["jobs"]]
    assert ids.count(first.json()["id"]) == 1
    bad = client.post("/v1/jobs", json=doc, headers={"Idempotency-Key": "a key with spaces"})
    assert bad.status_code == 422


# -- frames before they are done; unknown jobs and frames
def test_a_frame_before_it_is_done_is_a_409_with_its_state(
    client: TestClient, rigged: Rigged
) -> None:
    rigged.gate.clear()
    job = submit(client, job_doc(2))
    wait_for(client, job["id"], lambda j: j["frames"][0]["state"] == "running")
    for k, state in [(0, "running"), (1, "queued")]:
        r = client.get(f"/v1/jobs/{job['id']}/frames/{k}")
        assert r.status_code == 409, r.text
        assert r.json()["code"] == "not_ready"
        assert f"frame {k} is {state}" in r.json()["message"]
        assert r.headers["x-isomarch-frame-state"] == state
        assert int(r.headers["retry-after"]) >= 1
    rigged.gate.set()
    assert wait_for(client, job["id"], terminal)["state"] == "done"
    assert client.get(f"/v1/jobs/{job['id']}/frames/1").status_code == 200


def test_unknown_jobs_and_frames_are_404s(client: TestClient) -> None:
    job = wait_for(client, submit(client, job_doc(1))["id"], terminal)
    for path in [
        "/v1/jobs/nosuchjob",
        "/v1/jobs/nosuchjob/frames/0",
        "/v1/jobs/nosuchjob/events",
        f"/v1/jobs/{job['id']}/frames/1",
        f"/v1/jobs/{job['id']}/frames/-1",
    ]:
        r = client.get(path, headers={"Accept": "multipart/mixed"})
        assert r.status_code == 404, (path, r.text)
        assert r.json()["code"] == "not_found"
    for path in ["/v1/jobs/nosuchjob/cancel", "/v1/jobs/nosuchjob/retry"]:
        assert client.post(path).status_code == 404
    assert client.delete("/v1/jobs/nosuchjob").status_code == 404
    assert client.get("/v1/jobs/bad%20id!").status_code == 422
    assert client.get(f"/v1/jobs/{job['id']}/frames/one").status_code == 422


# -- cancel, retry, delete
def test_cancel_then_retry(client: TestClient, rigged: Rigged) -> None:
    rigged.gate.clear()
    job = submit(client, job_doc(3))
    wait_for(client, job["id"], lambda j: j["counts"]["running"] == 1)
    r = client.post(f"/v1/jobs/{job['id']}/cancel")
    assert r.status_code == 202, r.text
    assert r.json()["cancel_requested"] is True
    job = wait_for(client, job["id"], terminal, timeout=10)
    assert job["state"] == "canceled" and job["counts"]["canceled"] == 3, job
    r = client.get(f"/v1/jobs/{job['id']}/frames/0")
    assert r.status_code == 409 and "canceled" in r.json()["message"]
    assert "retry-after" not in r.headers
    # canceling a terminal job changes nothing
    assert client.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200

    rigged.gate.set()
    r = client.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 202, r.text
    job = wait_for(client, job["id"], terminal)
    assert job["state"] == "done"
    assert job["frames"][0]["attempts"] == 2  # started once before the cancel, once after


def test_a_failed_frame_is_retried(client: TestClient, rigged: Rigged) -> None:
    rigged.fail_once.add(0.1)  # frame 1's camera
    job = wait_for(client, submit(client, job_doc(3))["id"], terminal)
    assert job["state"] == "failed", job
    f1 = job["frames"][1]
    assert f1["state"] == "failed" and f1["attempts"] == 1
    assert f1["error"] == f"the render failed (server log: task {job['id']}/1/1)"
    assert [f["state"] for f in job["frames"]] == ["done", "failed", "done"]
    r = client.get(f"/v1/jobs/{job['id']}/frames/1")
    assert r.status_code == 409 and "failed" in r.json()["message"]
    assert "/retry" in r.json()["message"]

    r = client.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 202, r.text
    job = wait_for(client, job["id"], terminal)
    assert job["state"] == "done"
    assert [f["attempts"] for f in job["frames"]] == [1, 2, 1]
    r = client.post(f"/v1/jobs/{job['id']}/retry")
    assert r.status_code == 409 and r.json()["code"] == "conflict"


def test_a_failed_frame_says_why_without_the_exception_or_server_paths(
    client: TestClient, rigged: Rigged, caplog: pytest.LogCaptureFixture
) -> None:
    """Issue 13 point 6: the job's JSON (and its event stream) carries a reason and the task to
    look up in the server log; the exception's type, message and paths stay in that log."""
    secret = "/srv/isomarch/private/kernels/im_trace.cl"
    rigged.raise_once[0.1] = PermissionError(13, "Permission denied", secret)
    rigged.raise_once[0.2] = RuntimeError(f"clBuildProgram failed: see {secret}:42")
    with caplog.at_level(logging.WARNING, logger="isomarch.jobs"):
        job = wait_for(client, submit(client, job_doc(3))["id"], terminal)
    assert [f["state"] for f in job["frames"]] == ["done", "failed", "failed"], job
    jid = job["id"]
    assert job["frames"][1]["error"] == (
        f"the frame's file could not be written (or read) on the server (server log: task "
        f"{jid}/1/1)"
    )
    assert job["frames"][2]["error"] == f"the render failed (server log: task {jid}/2/1)"
    events = client.get(f"/v1/jobs/{jid}/events").text
    shown = [client.get(f"/v1/jobs/{jid}").text, events, client.get("/v1/jobs").text]
    for text in shown:
        for leak in (secret, "/srv/", "im_trace", "PermissionError", "RuntimeError", "Errno",
                     "clBuildProgram"):
            assert leak not in text, (leak, text)
    failed = [json.loads(e["data"]) for e in parse_sse(events) if e["event"] == "frame.failed"]
    assert [e["error"] for e in failed] == [job["frames"][1]["error"], job["frames"][2]["error"]]
    # the whole detail is in the server log, under the task the reason names
    assert f"{jid}/1/1" in caplog.text and "PermissionError" in caplog.text
    assert secret in caplog.text and "clBuildProgram" in caplog.text


def test_delete_removes_the_job_and_its_files(client: TestClient) -> None:
    job = wait_for(client, submit(client, job_doc(2))["id"], terminal)
    files = [p for p in Path(client.data_dir).rglob("*.exr") if job["id"] in str(p)]
    assert len(files) == 2
    r = client.delete(f"/v1/jobs/{job['id']}")
    assert r.status_code == 204 and r.content == b""
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}/frames/0").status_code == 404
    assert not any(p.exists() for p in files)
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 404


# -- list
def test_list_filters_by_state(client: TestClient, rigged: Rigged) -> None:
    done = wait_for(client, submit(client, job_doc(1))["id"], terminal)
    rigged.gate.clear()
    held = submit(client, job_doc(1))
    wait_for(client, held["id"], lambda j: j["state"] == "running")
    running = client.get("/v1/jobs", params={"state": "running"}).json()
    assert [j["id"] for j in running["jobs"]] == [held["id"]]
    assert "frames" not in running["jobs"][0]
    done_ids = [j["id"] for j in client.get("/v1/jobs?state=done&limit=1000").json()["jobs"]]
    assert done["id"] in done_ids and held["id"] not in done_ids
    everything = client.get("/v1/jobs", params={"limit": 1000}).json()["jobs"]
    assert everything[0]["id"] == held["id"]  # newest first
    page = client.get("/v1/jobs", params={"limit": 1, "offset": 1}).json()
    assert page["jobs"][0]["id"] == everything[1]["id"] and page["limit"] == 1
    rigged.gate.set()
    wait_for(client, held["id"], terminal)
    for bad in ("state=bogus", "limit=0", "limit=1001", "offset=-1"):
        r = client.get(f"/v1/jobs?{bad}")
        assert r.status_code == 422 and r.json()["code"] == "validation_error", bad


# -- the multipart stream of frames
def parse_multipart(content_type: str, body: bytes) -> list[email.message.Message]:
    head = f"Content-Type: {content_type}\r\nMIME-Version: 1.0\r\n\r\n".encode()
    msg = email.message_from_bytes(head + body, policy=email.policy.HTTP)
    assert msg.is_multipart() and not msg.defects, msg.defects
    return list(msg.iter_parts())


def test_the_frames_stream_as_multipart(client: TestClient, rigged: Rigged) -> None:
    rigged.gate.clear()
    job = submit(client, job_doc(3))
    # The test client hands over a response only once it is complete: the gate opens from a
    # timer, so the frames finish while the stream is open and waiting for them.
    threading.Timer(0.3, rigged.gate.set).start()
    r = client.get(f"/v1/jobs/{job['id']}/frames", headers={"Accept": "multipart/mixed"})
    assert r.status_code == 200, r.text
    body = r.content
    content_type = r.headers["content-type"]
    assert content_type.startswith("multipart/mixed; boundary=")
    parts = parse_multipart(content_type, body)
    *frames, summary = parts
    assert [p["X-Isomarch-Frame"] for p in frames] == ["0", "1", "2"]
    for p in frames:
        k = int(p["X-Isomarch-Frame"])
        assert p["Content-Type"] == "image/x-exr" and p["Content-ID"] == f"<frame-{k}>"
        data = p.get_payload(decode=True)
        assert data == client.get(f"/v1/jobs/{job['id']}/frames/{k}").content
        assert p["ETag"] == f'"{hashlib.sha256(data).hexdigest()}"'
        assert channels(data)["A"].shape == (24, 32)
    assert summary["Content-Type"] == "application/json"
    end = json.loads(summary.get_payload(decode=True))
    assert end == {"job_id": job["id"], "state": "done", "frames_sent": [0, 1, 2], "not_sent": []}

    # a finished job streams at once: every frame, then the summary
    again = client.get(f"/v1/jobs/{job['id']}/frames", headers={"Accept": "multipart/mixed"})
    assert len(parse_multipart(again.headers["content-type"], again.content)) == 4


def test_the_stream_says_which_frames_did_not_come(client: TestClient, rigged: Rigged) -> None:
    rigged.fail_once.add(0.0)
    job = wait_for(client, submit(client, job_doc(2))["id"], terminal)
    r = client.get(f"/v1/jobs/{job['id']}/frames", headers={"Accept": "multipart/mixed"})
    *frames, summary = parse_multipart(r.headers["content-type"], r.content)
    assert [p["X-Isomarch-Frame"] for p in frames] == ["1"]
    end = json.loads(summary.get_payload(decode=True))
    assert end["state"] == "failed" and end["frames_sent"] == [1]
    assert end["not_sent"][0]["frame"] == 0 and end["not_sent"][0]["state"] == "failed"
    assert end["not_sent"][0]["error"].startswith("the render failed (server log: task")
    assert "forced failure" not in end["not_sent"][0]["error"]


def test_the_frames_stream_needs_the_accept_header(client: TestClient) -> None:
    job = submit(client, job_doc(1))
    for accept in (None, "application/json", "*/*", "multipart/mixed;q=0"):
        r = client.get(f"/v1/jobs/{job['id']}/frames", headers={"Accept": accept} if accept else {})
        assert r.status_code == 406, (accept, r.text)
        assert r.json()["code"] == "not_acceptable"
    wait_for(client, job["id"], terminal)


# -- the event stream
def parse_sse(text: str) -> list[dict[str, Any]]:
    events, cur = [], {}
    for line in text.replace("\r\n", "\n").split("\n"):
        if not line:
            if "data" in cur:
                events.append(cur)
            cur = {}
        elif line.startswith(":"):
            continue  # a keep-alive comment
        else:
            key, _, value = line.partition(":")
            cur[key] = value[1:] if value.startswith(" ") else value
    return events


def test_the_events_stream_until_the_job_ends_and_resume(
    client: TestClient, rigged: Rigged
) -> None:
    rigged.gate.clear()
    job = submit(client, job_doc(2))
    threading.Timer(0.3, rigged.gate.set).start()  # the frames finish while the stream is open
    r = client.get(f"/v1/jobs/{job['id']}/events")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/event-stream")
    text = r.text
    events = parse_sse(text)
    ids = [int(e["id"]) for e in events]
    assert ids == list(range(1, len(ids) + 1)), ids
    for e in events:
        data = json.loads(e["data"])
        assert data["job_id"] == job["id"] and data["at"] > 0
        if e["event"].startswith("frame."):
            assert data["frame"] in (0, 1)
    types = [e["event"] for e in events]
    assert types.count("frame.done") == 2, types
    assert events[-1]["event"] == "job", events[-1]
    assert json.loads(events[-1]["data"])["state"] == "done"

    # resume after the third event: the rest, in order, nothing twice
    r = client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": "3"})
    rest = parse_sse(r.text)
    assert [e["id"] for e in rest] == [e["id"] for e in events[3:]]
    assert [e["data"] for e in rest] == [e["data"] for e in events[3:]]
    # after the terminal event there is nothing to send: the stream ends at once
    r = client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": events[-1]["id"]})
    assert r.status_code == 200 and parse_sse(r.text) == []
    bad = client.get(f"/v1/jobs/{job['id']}/events", headers={"Last-Event-ID": "-1"})
    assert bad.status_code == 422


def test_jobs_need_the_token(pocl: Renderer) -> None:
    with TestClient(create_app(api_settings(token="jobs-token-0123"), renderers=[pocl])) as c:
        assert c.get("/v1/jobs").status_code == 401
        assert c.post("/v1/jobs", json=job_doc(1)).status_code == 401
        r = c.get("/v1/jobs", headers={"Authorization": "Bearer jobs-token-0123"})
        assert r.status_code == 200 and r.json()["jobs"] == []
