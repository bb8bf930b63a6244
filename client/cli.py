"""``isomarch``: the thin command-line client of an isomarch service (HTTP only).

Every command talks to the service at ``--server`` (or ``ISOMARCH_SERVER``, default
http://127.0.0.1:8000) with the bearer token ``--token`` (or ``ISOMARCH_TOKEN``) when the service
has one. It never imports the server or OpenCL: what it knows of the service is the HTTP
contract in openapi.yaml.

Exit codes: 0 done; 1 the service answered with an error, or a watched job failed or was
canceled; 2 bad usage or input the client could check itself (a missing file); 3 the service
could not be reached.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer

app = typer.Typer(
    help="Client of the isomarch render service: frames and animation jobs over HTTP.",
    no_args_is_help=True,
    add_completion=False,
)

DEFAULT_SERVER = "http://127.0.0.1:8000"
TERMINAL = {"done", "failed", "canceled"}

#: tests hand in a client bound to an in-process app (httpx.Client or Starlette's TestClient)
_client_factory: Any = None


class _Ctx:
    server: str = DEFAULT_SERVER
    token: str | None = None
    timeout: float = 300.0


ctx = _Ctx()


def _fail(message: str, code: int) -> typer.Exit:
    typer.echo(f"isomarch: {message}", err=True)
    return typer.Exit(code)


def _http() -> httpx.Client:
    headers = {"Authorization": f"Bearer {ctx.token}"} if ctx.token else {}
    if _client_factory is not None:
        c = _client_factory()
        c.headers.update(headers)
        return c
    return httpx.Client(base_url=ctx.server, headers=headers, timeout=ctx.timeout)


def _error_text(r: httpx.Response) -> str:
    """The service's Error body as one line: message, then the field and limit it names."""
    try:
        body = r.json()
    except ValueError:
        return f"HTTP {r.status_code} {r.reason_phrase}"
    if not isinstance(body, dict) or "message" not in body:
        return f"HTTP {r.status_code}: {json.dumps(body)[:300]}"
    out = f"HTTP {r.status_code} {body.get('code', '')}: {body['message']}"
    extra = [f"{k}={body[k]}" for k in ("field", "limit", "setting") if body.get(k) is not None]
    return out + (f" ({', '.join(extra)})" if extra else "")


def _call(method: str, path: str, **kw: Any) -> httpx.Response:
    try:
        with _http() as c:
            r = c.request(method, path, **kw)
    except httpx.TransportError as exc:
        raise _fail(f"cannot reach the service at {ctx.server}: {exc}", 3) from None
    if r.status_code >= 400:
        raise _fail(_error_text(r), 1)
    return r


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise _fail(f"cannot read {what} {path}: {exc.strerror}", 2) from None
    except ValueError as exc:
        raise _fail(f"{what} {path} is not valid JSON: {exc}", 2) from None
    if not isinstance(doc, dict):
        raise _fail(f"{what} {path} must hold a JSON object", 2)
    return doc


def _write_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


@app.callback()
def _root(
    server: Annotated[
        str, typer.Option(envvar="ISOMARCH_SERVER", help="the service's base URL")
    ] = DEFAULT_SERVER,
    token: Annotated[
        str | None, typer.Option(envvar="ISOMARCH_TOKEN", help="bearer token, if it has one")
    ] = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for a response")] = 300.0,
) -> None:
    """isomarch client."""
    ctx.server, ctx.token, ctx.timeout = server.rstrip("/"), token, timeout


@app.command()
def render(
    scene: Annotated[Path, typer.Argument(help="scene document (JSON)")],
    output: Annotated[Path, typer.Option("-o", "--output", help="EXR file to write")],
    mesh: Annotated[
        Path | None, typer.Option(help="OBJ or PLY file whose vertices replace mesh.vertices")
    ] = None,
) -> None:
    """Render one frame on the service and write its EXR."""
    doc = _read_json(scene, "scene")
    if mesh is None:
        r = _call("POST", "/v1/render", json=doc)
    else:
        try:
            data = mesh.read_bytes()
        except OSError as exc:
            raise _fail(f"cannot read mesh {mesh}: {exc.strerror}", 2) from None
        files = {
            "scene": (None, json.dumps(doc), "application/json"),
            "mesh": (mesh.name, data, "application/octet-stream"),
        }
        r = _call("POST", "/v1/render", files=files)
    _write_atomic(output, r.content)
    total = r.headers.get("x-isomarch-total-seconds", "?")
    typer.echo(
        f"{output}: {len(r.content)} bytes, {r.headers.get('x-isomarch-method', '?')} on "
        f"{r.headers.get('x-isomarch-device', '?')}, {total} s"
    )


@app.command()
def check(scene: Annotated[Path, typer.Argument(help="scene document (JSON)")]) -> None:
    """Ask what rendering a scene would cost, and whether it would be accepted."""
    r = _call("POST", "/v1/render/check", json=_read_json(scene, "scene"))
    typer.echo(json.dumps(r.json(), indent=2))


def _job_line(job: dict[str, Any]) -> str:
    counts = job.get("counts") or {}
    done = counts.get("done", 0)
    eta = job.get("eta_s")
    running = job.get("state") not in TERMINAL
    eta_s = f", about {eta:.0f} s left" if running and isinstance(eta, (int, float)) else ""
    return (
        f"{job['id']}  {job['state']:<8}  {done}/{job.get('frame_count', '?')} frames"
        f"{eta_s}  {job.get('name', '')}"
    )


@app.command()
def submit(
    job: Annotated[Path, typer.Argument(help="job document (JSON): scene, frames, animate")],
    idempotency_key: Annotated[
        str | None,
        typer.Option(help="resubmitting with the same key returns the same job, not a new one"),
    ] = None,
    wait: Annotated[bool, typer.Option(help="watch the job until it ends")] = False,
) -> None:
    """Submit an animation job; prints its id."""
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    r = _call("POST", "/v1/jobs", json=_read_json(job, "job"), headers=headers)
    body = r.json()
    typer.echo(body["id"])
    if wait:
        watch(body["id"])


@app.command("jobs")
def list_jobs(
    state: Annotated[str | None, typer.Option(help="only jobs in this state")] = None,
) -> None:
    """List jobs, newest first."""
    r = _call("GET", "/v1/jobs", params={"state": state} if state else None)
    body = r.json()
    items = body.get("jobs", body) if isinstance(body, dict) else body
    for job in items:
        typer.echo(_job_line(job))


@app.command()
def status(job_id: Annotated[str, typer.Argument(help="job id")]) -> None:
    """Show a job and its frames' states (JSON)."""
    typer.echo(json.dumps(_call("GET", f"/v1/jobs/{job_id}").json(), indent=2))


@app.command()
def watch(job_id: Annotated[str, typer.Argument(help="job id")]) -> None:
    """Follow a job's events with a progress bar until it ends (exit 1 if it did not finish)."""
    from httpx_sse import connect_sse
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    job = _call("GET", f"/v1/jobs/{job_id}").json()
    total = int(job.get("frame_count") or 0)
    state = job["state"]
    last_id: str | None = None
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task(job.get("name", job_id), total=total)
        bar.update(task, completed=(job.get("counts") or {}).get("done", 0))
        while state not in TERMINAL:
            headers = {"Last-Event-ID": last_id} if last_id else {}
            try:
                with _http() as c, connect_sse(
                    c, "GET", f"/v1/jobs/{job_id}/events", headers=headers, timeout=None
                ) as source:
                    if source.response.status_code >= 400:
                        source.response.read()
                        raise _fail(_error_text(source.response), 1)
                    for ev in source.iter_sse():
                        last_id = ev.id or last_id
                        data = ev.json() if ev.data else {}
                        if ev.event == "frame.done":
                            bar.advance(task)
                        elif ev.event == "job":
                            state = data.get("state", state)
                            if state in TERMINAL:
                                break
            except httpx.TransportError as exc:
                raise _fail(f"lost the service at {ctx.server}: {exc}", 3) from None
            if state not in TERMINAL:  # the stream ended early: look, then resume after last_id
                state = _call("GET", f"/v1/jobs/{job_id}").json()["state"]
    job = _call("GET", f"/v1/jobs/{job_id}").json()
    typer.echo(_job_line(job))
    if job["state"] != "done":
        raise typer.Exit(1)


@app.command()
def fetch(
    job_id: Annotated[str, typer.Argument(help="job id")],
    out_dir: Annotated[Path, typer.Option("-o", "--out", help="directory for the frames")],
) -> None:
    """Download a job's finished frames as OUT/frame_NNNNNN.exr (skips those already there)."""
    job = _call("GET", f"/v1/jobs/{job_id}").json()
    got = 0
    for f in job.get("frames", []):
        if f["state"] != "done":
            continue
        path = out_dir / f"frame_{f['frame']:06d}.exr"
        if path.exists():
            continue
        r = _call("GET", f"/v1/jobs/{job_id}/frames/{f['frame']}")
        _write_atomic(path, r.content)
        got += 1
    typer.echo(f"{got} frame(s) written to {out_dir}")


def _action(verb: str, job_id: str) -> None:
    r = _call("POST", f"/v1/jobs/{job_id}/{verb}")
    typer.echo(_job_line(r.json()))


@app.command()
def cancel(job_id: Annotated[str, typer.Argument(help="job id")]) -> None:
    """Cancel a job: queued frames at once, running ones at their next cancel poll."""
    _action("cancel", job_id)


@app.command()
def retry(job_id: Annotated[str, typer.Argument(help="job id")]) -> None:
    """Queue a job's failed frames again."""
    _action("retry", job_id)


@app.command()
def delete(job_id: Annotated[str, typer.Argument(help="job id")]) -> None:
    """Delete a job and its frames."""
    _call("DELETE", f"/v1/jobs/{job_id}")
    typer.echo(f"{job_id} deleted")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
