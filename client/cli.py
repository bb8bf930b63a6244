"""``isomarch``: the thin command-line client of an isomarch service (HTTP only).

Every command talks to the service at ``--server`` (or ``ISOMARCH_SERVER``, default
http://127.0.0.1:8000) with the bearer token ``--token`` (or ``ISOMARCH_TOKEN``) when the service
has one. It never imports the server or OpenCL: what it knows of the service is the HTTP
contract in openapi.yaml.

Exit codes: 0 done; 1 the service answered with an error, or a watched job failed or was
canceled; 2 bad usage or bad input: what the client could check itself (a missing file, a mesh
file of an unknown type, frames in --out that another job wrote) and what the service refused as
invalid (422: an invalid scene or job document, the same code as ``isomarch-server render``
gives it; 413: too large); 3 the service could not be reached.

A job id may be given by any unique prefix of it (as ``git`` takes commit ids): an ambiguous
prefix is an error that lists the jobs it matches.

Frame numbers are the service's: a job's frames are numbered from its ``first_frame`` (0 unless
the document or ``submit --frames 1001-1100`` says otherwise). A file pattern names one file per
frame by its number: ``####`` is the number zero-padded to four digits (as many digits as
``#``), ``%04d`` the same in printf style (``cache.####.ply``, ``shot/beauty.%04d.exr``).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable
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

#: mesh files the service reads (it tells them apart by their contents: anything that is not
#: PLY, NPY or NPZ is read as OBJ, so the client refuses other names before uploading)
MESH_SUFFIXES = (".obj", ".ply", ".npy", ".npz")

#: a job id argument: the whole id, or any unique prefix of it
JobIdArg = Annotated[str, typer.Argument(help="job id (or a unique prefix of it)")]

#: statuses that mean the input itself was refused: exit 2, as the local command does
INPUT_REFUSED = {413, 422}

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


#: field errors of a 422 listed one per line (the rest are counted)
SHOWN_ERRORS = 20


def _error_text(r: httpx.Response) -> str:
    """The service's Error body: its message, then the field and limit it names, on one line;
    then, when the body lists more than one field error, each one's field and message on a
    line of its own (up to :data:`SHOWN_ERRORS`), so that the typo the headline's "(and N
    more)" stands for is shown too."""
    try:
        body = r.json()
    except ValueError:
        return f"HTTP {r.status_code} {r.reason_phrase}"
    if not isinstance(body, dict) or "message" not in body:
        return f"HTTP {r.status_code}: {json.dumps(body)[:300]}"
    out = f"HTTP {r.status_code} {body.get('code', '')}: {body['message']}"
    extra = [f"{k}={body[k]}" for k in ("field", "limit", "setting") if body.get(k) is not None]
    out += f" ({', '.join(extra)})" if extra else ""
    errors = [e for e in body.get("errors") or [] if isinstance(e, dict)]
    if len(errors) > 1:
        lines = []
        for e in errors[:SHOWN_ERRORS]:
            where = f"{e['field']}: " if e.get("field") else ""
            bound = f" (limit {e['limit']})" if e.get("limit") is not None else ""
            lines.append(f"  {where}{e.get('message', '')}{bound}")
        if len(errors) > SHOWN_ERRORS:
            lines.append(f"  ... and {len(errors) - SHOWN_ERRORS} more")
        out += f"\n{len(errors)} errors:\n" + "\n".join(lines)
    return out


def _call(
    method: str, path: str, *, client: httpx.Client | None = None, **kw: Any
) -> httpx.Response:
    """One request (on ``client``, kept open by the caller for many, or on a new one); a
    refusal or an unreachable service ends the command with its message and exit code."""
    try:
        if client is not None:
            r = client.request(method, path, **kw)
        else:
            with _http() as c:
                r = c.request(method, path, **kw)
    except httpx.TransportError as exc:
        raise _fail(f"cannot reach the service at {ctx.server}: {exc}", 3) from None
    if r.status_code >= 400:
        raise _fail(_error_text(r), 2 if r.status_code in INPUT_REFUSED else 1)
    return r


def _job_ids(prefix: str) -> list[str]:
    """Ids of every job that start with ``prefix`` (the list, page by page)."""
    found: list[str] = []
    offset = 0
    while True:
        body = _call("GET", "/v1/jobs", params={"limit": 1000, "offset": offset}).json()
        page = body.get("jobs", []) if isinstance(body, dict) else []
        found += [j["id"] for j in page if str(j.get("id", "")).startswith(prefix)]
        if len(page) < 1000:
            return found
        offset += len(page)


def _job(job_id: str) -> dict[str, Any]:
    """The job ``job_id`` names: the job of that id, or the one job whose id starts with it."""
    try:
        with _http() as c:
            r = c.get(f"/v1/jobs/{job_id}")
    except httpx.TransportError as exc:
        raise _fail(f"cannot reach the service at {ctx.server}: {exc}", 3) from None
    if r.status_code not in (404, 422):
        if r.status_code >= 400:
            raise _fail(_error_text(r), 1)
        return r.json()
    matches = _job_ids(job_id) if job_id else []
    if len(matches) == 1:
        return _call("GET", f"/v1/jobs/{matches[0]}").json()
    if not matches:
        raise _fail(f"HTTP 404 not_found: no job {job_id!r} (and no job id starts with it)", 1)
    shown = ", ".join(matches[:10])
    if len(matches) > 10:
        shown += f" and {len(matches) - 10} more"
    raise _fail(f"job id prefix {job_id!r} is ambiguous: it matches {shown}", 2)


def _resolve(job_id: str) -> str:
    """The whole id of the job ``job_id`` names (see :func:`_job`)."""
    return str(_job(job_id)["id"])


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


def _version(value: bool) -> None:
    if not value:
        return
    from importlib.metadata import PackageNotFoundError, version

    try:
        typer.echo(f"isomarch {version('isomarch')}")
    except PackageNotFoundError:  # pragma: no cover - a bare source tree
        typer.echo("isomarch (version unknown: not installed)")
    raise typer.Exit(0)


@app.callback()
def _root(
    server: Annotated[
        str, typer.Option(envvar="ISOMARCH_SERVER", help="the service's base URL")
    ] = DEFAULT_SERVER,
    token: Annotated[
        str | None, typer.Option(envvar="ISOMARCH_TOKEN", help="bearer token, if it has one")
    ] = None,
    timeout: Annotated[float, typer.Option(help="seconds to wait for a response")] = 300.0,
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="print the version and exit"
        ),
    ] = False,
) -> None:
    """isomarch client."""
    ctx.server, ctx.token, ctx.timeout = server.rstrip("/"), token, timeout


def _mesh_part(mesh: Path) -> tuple[str, bytes, str]:
    if mesh.suffix.lower() not in MESH_SUFFIXES:
        raise _fail(
            f"mesh {mesh}: unknown mesh file type {mesh.suffix or '(no extension)'!r}: the "
            f"service reads {', '.join(MESH_SUFFIXES)} (convert an STL or other mesh to PLY "
            "or OBJ first)",
            2,
        )
    try:
        data = mesh.read_bytes()
    except OSError as exc:
        raise _fail(f"cannot read mesh {mesh}: {exc.strerror}", 2) from None
    return (mesh.name, data, "application/octet-stream")


# -- frame-numbered file patterns
_HASHES = re.compile(r"#+")
_PRINTF = re.compile(r"%(0?)(\d*)d")


def frame_pattern(text: str) -> Callable[[int], str] | None:
    """The file name of each frame number for a pattern with one ``####`` (the number padded
    with zeros to as many digits as there are ``#``) or one printf ``%04d`` / ``%d``; None for
    text with neither (a plain name). ValueError for a pattern with two of them."""
    found = [(m, "#") for m in _HASHES.finditer(text)] + [
        (m, "%") for m in _PRINTF.finditer(text)
    ]
    if not found:
        return None
    if len(found) > 1:
        raise ValueError(
            f"the pattern {text!r} has {len(found)} frame-number fields; give one (#### or %04d)"
        )
    m, kind = found[0]
    width = len(m.group(0)) if kind == "#" else int(m.group(2) or 0)
    head, tail = text[: m.start()], text[m.end() :]

    def name(n: int) -> str:
        return f"{head}{n:0{width}d}{tail}" if width else f"{head}{n}{tail}"

    return name


def _frame_range(text: str) -> range:
    """'1001-1100' (both ends included) or '1001' as a range of frame numbers."""
    m = re.fullmatch(r"\s*(-?\d+)\s*(?:-\s*(-?\d+)\s*)?", text)
    if m is None:
        raise _fail(f"--frames {text!r}: give FIRST-LAST (e.g. 1001-1100) or one number", 2)
    first = int(m.group(1))
    last = int(m.group(2)) if m.group(2) is not None else first
    if last < first:
        raise _fail(f"--frames {text!r}: the last frame is before the first", 2)
    return range(first, last + 1)


def _split_channels(values: list[str]) -> list[str]:
    return [c.strip() for v in values for c in v.split(",") if c.strip()]


@app.command()
def render(
    scene: Annotated[Path, typer.Argument(help="scene document (JSON)")],
    output: Annotated[Path, typer.Option("-o", "--output", help="EXR file to write")],
    mesh: Annotated[
        Path | None,
        typer.Option(help="OBJ, PLY, NPY or NPZ file whose points replace mesh.vertices"),
    ] = None,
    width: Annotated[int | None, typer.Option(help="camera.width, in pixels")] = None,
    height: Annotated[int | None, typer.Option(help="camera.height, in pixels")] = None,
    method: Annotated[
        str | None, typer.Option(help="render.method: grid, march, segment or auto")
    ] = None,
    channels: Annotated[
        list[str] | None,
        typer.Option(
            help="render.channels beyond R, G, B, A, Z: N, P, T, cost (comma separated, or "
            "the option repeated)"
        ),
    ] = None,
) -> None:
    """Render one frame on the service and write its EXR (the options override the scene's
    own values)."""
    doc = _read_json(scene, "scene")
    camera = doc.get("camera") if isinstance(doc.get("camera"), dict) else None
    if width is not None or height is not None:
        camera = doc["camera"] = dict(camera or {})
        if width is not None:
            camera["width"] = width
        if height is not None:
            camera["height"] = height
    if method is not None or channels:
        given = doc.get("render")
        settings: dict[str, Any] = dict(given) if isinstance(given, dict) else {}
        doc["render"] = settings
        if method is not None:
            settings["method"] = method
        if channels:
            settings["channels"] = _split_channels(channels)
    if mesh is None:
        r = _call("POST", "/v1/render", json=doc)
    else:
        files = {
            "scene": (None, json.dumps(doc), "application/json"),
            "mesh": _mesh_part(mesh),
        }
        r = _call("POST", "/v1/render", files=files)
    _write_atomic(output, r.content)
    total = r.headers.get("x-isomarch-total-seconds", "?")
    typer.echo(
        f"{output}: {len(r.content)} bytes, {r.headers.get('x-isomarch-method', '?')} on "
        f"{r.headers.get('x-isomarch-device', '?')}, {total} s"
    )
    try:
        reason = json.loads(r.headers.get("x-isomarch-stats", "{}")).get("method_reason")
    except (ValueError, AttributeError):
        reason = None
    if reason:
        typer.echo(f"auto: {reason}")


@app.command()
def check(scene: Annotated[Path, typer.Argument(help="scene document (JSON)")]) -> None:
    """Ask what rendering a scene would cost, and whether it would be accepted."""
    r = _call("POST", "/v1/render/check", json=_read_json(scene, "scene"))
    typer.echo(json.dumps(r.json(), indent=2))


def _shown_state(job: dict[str, Any]) -> str:
    """The job's state; 'canceling' once a cancel is taken and frames still run."""
    if job.get("state") not in TERMINAL and job.get("cancel_requested"):
        return "canceling"
    return str(job.get("state"))


def _job_line(job: dict[str, Any]) -> str:
    counts = job.get("counts") or {}
    done = counts.get("done", 0)
    eta = job.get("eta_s")
    running = job.get("state") not in TERMINAL
    eta_s = f", about {eta:.0f} s left" if running and isinstance(eta, (int, float)) else ""
    return (
        f"{job['id']}  {_shown_state(job):<8}  {done}/{job.get('frame_count', '?')} frames"
        f"{eta_s}  {job.get('name', '')}"
    )


def _frame_count(doc: dict[str, Any]) -> int | None:
    """How many frames the job document has, where it says (frames, or animate.count)."""
    if isinstance(doc.get("frames"), list):
        return len(doc["frames"])
    animate = doc.get("animate")
    if isinstance(animate, dict) and isinstance(animate.get("count"), int):
        return int(animate["count"])
    return None


def _sequence_files(pattern: str, numbers: range) -> list[Path]:
    """One existing mesh or point file per frame number; exit 2 naming the missing ones."""
    try:
        name = frame_pattern(pattern)
    except ValueError as exc:
        raise _fail(f"--points: {exc}", 2) from None
    if name is None:
        raise _fail(
            f"--points {pattern!r} has no frame number in it: give a pattern such as "
            "'cache.####.ply' or 'cache.%04d.ply'",
            2,
        )
    files = [Path(name(n)) for n in numbers]
    bad = sorted({f.suffix.lower() or "(no extension)" for f in files} - set(MESH_SUFFIXES))
    if bad:
        raise _fail(
            f"--points {pattern!r}: unknown mesh file type {bad[0]!r}: the service reads "
            f"{', '.join(MESH_SUFFIXES)} (convert an STL or other mesh to PLY or OBJ first)",
            2,
        )
    missing = [(n, f) for n, f in zip(numbers, files) if not f.is_file()]
    if missing:
        shown = ", ".join(f"{f} (frame {n})" for n, f in missing[:5])
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise _fail(
            f"--points: {len(missing)} of {len(files)} files are missing: {shown}{more}; "
            "nothing was uploaded",
            2,
        )
    return files


def _upload_points(files: list[Path]) -> list[str]:
    """Each file's id on the service (its SHA-256), uploading those it does not hold yet (a
    HEAD /v1/meshes/{id} first; a file the sequence repeats is sent once), with a progress bar
    on stderr; then one summary line on stderr (stdout keeps only the job id)."""
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        DownloadColumn,
        Progress,
        TimeRemainingColumn,
        TransferSpeedColumn,
    )

    ids: list[str] = []
    for f in files:
        digest = _sha256(f)
        if digest is None:
            raise _fail(f"cannot read {f}", 2)
        ids.append(digest)
    unique = dict(zip(ids, files))  # id -> its first file
    try:
        with _http() as c:
            todo = []
            for mesh_id, f in unique.items():
                r = c.head(f"/v1/meshes/{mesh_id}")
                if r.status_code == 404:
                    todo.append((mesh_id, f))
                elif r.status_code >= 400:
                    r = c.get(f"/v1/meshes/{mesh_id}")  # HEAD has no body: ask for the error
                    raise _fail(_error_text(r), 1)
            total = sum(f.stat().st_size for _, f in todo)
            if todo:  # nothing to send: no bar, only the summary line
                with Progress(
                    "[progress.description]{task.description}",
                    BarColumn(),
                    DownloadColumn(),
                    TransferSpeedColumn(),
                    TimeRemainingColumn(),
                    console=Console(stderr=True),
                    transient=False,
                ) as bar:
                    task = bar.add_task(f"uploading {len(todo)} file(s)", total=total or 1)
                    for mesh_id, f in todo:
                        data = f.read_bytes()
                        r = c.post(
                            "/v1/meshes",
                            content=data,
                            params={"format": f.suffix.lower().lstrip(".")},
                            headers={"Content-Type": "application/octet-stream"},
                        )
                        if r.status_code >= 400:
                            code = 2 if r.status_code in INPUT_REFUSED else 1
                            raise _fail(f"{f}: {_error_text(r)}", code)
                        if r.json().get("id") != mesh_id:
                            raise _fail(f"{f}: the service stored it under another id", 1)
                        bar.advance(task, len(data))
    except httpx.TransportError as exc:
        raise _fail(f"cannot reach the service at {ctx.server}: {exc}", 3) from None
    sent = sum(f.stat().st_size for _, f in todo)
    typer.echo(
        f"points: {len(files)} file(s), {len(todo)} uploaded ({sent} bytes), "
        f"{len(unique) - len(todo)} already on the service",
        err=True,
    )
    return ids


def _with_points(doc: dict[str, Any], numbers: range, pattern: str) -> dict[str, Any]:
    """The job document with each frame's patch naming its uploaded file (mesh.file)."""
    count = _frame_count(doc)
    if count is not None and count != len(numbers):
        raise _fail(
            f"the job has {count} frames but --frames gives {len(numbers)} "
            f"({numbers[0]}-{numbers[-1]}); give one number per frame",
            2,
        )
    ids = _upload_points(_sequence_files(pattern, numbers))
    given = doc.get("frames")
    frames: list[Any] = given if isinstance(given, list) else [{}] * len(ids)
    patched = []
    for frame, mesh_id in zip(frames, ids):
        patch: dict[str, Any] = dict(frame) if isinstance(frame, dict) else {}
        mesh = patch.get("mesh")
        patch["mesh"] = {**(mesh if isinstance(mesh, dict) else {}), "file": mesh_id}
        patched.append(patch)
    return {**doc, "frames": patched}


@app.command()
def submit(
    job: Annotated[Path, typer.Argument(help="job document (JSON): scene, frames, animate")],
    idempotency_key: Annotated[
        str | None,
        typer.Option(help="resubmitting with the same key returns the same job, not a new one"),
    ] = None,
    wait: Annotated[bool, typer.Option(help="watch the job until it ends")] = False,
    points: Annotated[
        str | None,
        typer.Option(
            help="one point or mesh file per frame (a particle cache), by a pattern whose "
            "#### (or %04d) is the frame number, e.g. 'cache.####.ply': each file is uploaded "
            "once (skipped when the service has it already) and each frame's mesh.file names "
            "its own"
        ),
    ] = None,
    frames: Annotated[
        str | None,
        typer.Option(
            help="the job's frame numbers, FIRST-LAST (e.g. 1001-1100): its first_frame, and "
            "with --points the files to read; default: the document's own"
        ),
    ] = None,
) -> None:
    """Submit an animation job; prints its id."""
    doc = _read_json(job, "job")
    if frames is not None:
        numbers = _frame_range(frames)
        given = doc.get("first_frame")
        if given is not None and given != numbers[0]:
            raise _fail(
                f"the job document's first_frame is {given} but --frames starts at "
                f"{numbers[0]}; give one of them",
                2,
            )
        doc["first_frame"] = numbers[0]
    if points is not None:
        if frames is None:
            first = doc.get("first_frame", 0)
            count = _frame_count(doc)
            if not isinstance(first, int) or count is None:
                raise _fail("--points needs --frames FIRST-LAST (the frames to upload)", 2)
            numbers = range(first, first + count)
        doc = _with_points(doc, numbers, points)
    headers = {"Idempotency-Key": idempotency_key} if idempotency_key else {}
    r = _call("POST", "/v1/jobs", json=doc, headers=headers)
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


def _when(t: Any) -> str:
    """Unix seconds as local time, 'YYYY-MM-DD HH:MM:SS'; '-' for none."""
    if not isinstance(t, (int, float)):
        return "-"
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


def _secs(v: Any) -> str:
    return f"{v:.2f} s" if isinstance(v, (int, float)) else "-"


#: frames listed one by one by `status` (more: only those not done, unless --frames)
STATUS_FRAMES = 50


def _status_text(job: dict[str, Any], all_frames: bool) -> str:
    counts = job.get("counts") or {}
    timings = job.get("timings") or {}
    lines = [
        f"job       {job['id']}",
        f"name      {job.get('name', '')}",
        f"state     {_shown_state(job)}  ({counts.get('done', 0)}/{job.get('frame_count', '?')} "
        "done; " + ", ".join(f"{counts.get(k, 0)} {k}" for k in
                             ("queued", "running", "failed", "canceled")) + ")",
        f"priority  {job.get('priority', 0)}",
        f"created   {_when(timings.get('created_at'))}",
        f"started   {_when(timings.get('started_at'))}",
        f"finished  {_when(timings.get('finished_at'))}",
        f"elapsed   {_secs(timings.get('elapsed_s'))}",
    ]
    if job.get("method_reason"):
        lines.append(f"method    {job['method_reason']}")
    eta = job.get("eta_s")
    if job.get("state") not in TERMINAL and isinstance(eta, (int, float)):
        lines.append(f"eta       about {eta:.0f} s")
    frames = job.get("frames") or []
    shown = frames if all_frames or len(frames) <= STATUS_FRAMES else [
        f for f in frames if f.get("state") != "done"
    ]
    if shown:
        lines.append("frames:")
        lines.append("  frame  state     tries  worker                render    finished")
    for f in shown:
        lines.append(
            f"  {f['frame']:>5}  {f.get('state', ''):<8}  {f.get('attempts', 0):>5}  "
            f"{(f.get('worker') or '-'):<20}  {_secs(f.get('render_s')):>8}  "
            f"{_when(f.get('finished_at'))}"
        )
        if f.get("error"):
            lines.append(f"         error: {f['error']}")
    if len(shown) < len(frames):
        lines.append(
            f"  ({len(frames) - len(shown)} done frames not listed: --frames lists every "
            "frame, --json gives the job as the service does)"
        )
    return "\n".join(lines)


@app.command()
def status(
    job_id: JobIdArg,
    as_json: Annotated[
        bool, typer.Option("--json", help="the job resource as the service gives it (raw JSON)")
    ] = False,
    all_frames: Annotated[
        bool, typer.Option("--frames", help="list every frame, done ones too")
    ] = False,
) -> None:
    """Show a job: its state, times (local time) and frames."""
    job = _job(job_id)
    if as_json:
        typer.echo(json.dumps(job, indent=2))
    else:
        typer.echo(_status_text(job, all_frames))


@app.command()
def watch(job_id: JobIdArg) -> None:
    """Follow a job's events with a progress bar until it ends (exit 1 if it did not finish)."""
    from httpx_sse import connect_sse
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    job = _job(job_id)
    job_id = job["id"]
    total = int(job.get("frame_count") or 0)
    state = job["state"]
    # The bar counts distinct done frames: the event log is replayed from its start (and again
    # after a reconnect), so a frame.done of a frame already counted must not count twice.
    done = {f["frame"] for f in job.get("frames", []) if f.get("state") == "done"}
    last_id: str | None = None
    with Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task(job.get("name", job_id), total=total)
        bar.update(task, completed=len(done))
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
                        if ev.event == "frame.done" and isinstance(data.get("frame"), int):
                            done.add(data["frame"])
                            bar.update(task, completed=len(done))
                        elif ev.event == "job":
                            state = data.get("state", state)
                            if state in TERMINAL:
                                break
            except httpx.TransportError as exc:
                raise _fail(f"lost the service at {ctx.server}: {exc}", 3) from None
            if state not in TERMINAL:  # the stream ended early: look, then resume after last_id
                state = _call("GET", f"/v1/jobs/{job_id}").json()["state"]
        job = _call("GET", f"/v1/jobs/{job_id}").json()
        done = {f["frame"] for f in job.get("frames", []) if f.get("state") == "done"}
        bar.update(task, completed=len(done))
    typer.echo(_job_line(job))
    if job["state"] != "done":
        raise typer.Exit(1)


def _sha256(path: Path) -> str | None:
    try:
        with path.open("rb") as fh:
            return hashlib.file_digest(fh, "sha256").hexdigest()
    except OSError:
        return None


@app.command()
def fetch(
    job_id: JobIdArg,
    out: Annotated[
        str,
        typer.Option(
            "-o",
            "--out",
            help="a directory for the frames (DIR/frame_NNNNNN.exr), or a file pattern whose "
            "#### (or %04d) is the frame number, e.g. 'shot/beauty.####.exr'",
        ),
    ],
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="replace files in --out that are not this job's frames (another job's, an "
            "older render); without it such files stop the fetch before anything is written",
        ),
    ] = False,
) -> None:
    """Download a job's finished frames, named by their frame numbers: as OUT/frame_NNNNNN.exr,
    or by the pattern OUT ('shot/beauty.####.exr': beauty.1001.exr ...), each checked against
    the SHA-256 the service gives for it. A file already there that is this job's frame (same
    SHA-256) is kept; one that is not is refused (exit 2), or replaced with --overwrite."""
    try:
        by_pattern = frame_pattern(out)
    except ValueError as exc:
        raise _fail(f"--out: {exc}", 2) from None
    out_dir = Path(out).parent if by_pattern is not None else Path(out)
    name = by_pattern or (lambda n: str(Path(out) / f"frame_{n:06d}.exr"))
    job = _job(job_id)
    job_id = job["id"]
    done = [f for f in job.get("frames", []) if f["state"] == "done"]
    todo: list[tuple[dict[str, Any], Path]] = []
    foreign: list[Path] = []
    kept = 0
    for f in done:
        path = Path(name(f["frame"]))
        if path.exists():
            if f.get("sha256") and _sha256(path) == f["sha256"]:
                kept += 1
                continue
            foreign.append(path)
        todo.append((f, path))
    if foreign and not overwrite:
        first = ", ".join(str(p) for p in foreign[:3])
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise _fail(
            f"{len(foreign)} file(s) in {out_dir} are not frames of job {job_id} (their "
            f"SHA-256 differs): {first}{more}; nothing was written. Use another --out, or "
            "--overwrite to replace them",
            2,
        )
    got = 0
    with _http() as c:  # one connection for every frame
        for f, path in todo:
            r = _call("GET", f"/v1/jobs/{job_id}/frames/{f['frame']}", client=c)
            digest = hashlib.sha256(r.content).hexdigest()
            if f.get("sha256") and digest != f["sha256"]:
                raise _fail(
                    f"frame {f['frame']}: the download's SHA-256 {digest} is not the job's "
                    f"{f['sha256']}; not written (fetch again)",
                    1,
                )
            _write_atomic(path, r.content)
            got += 1
    replaced = f", {len(foreign)} replaced" if foreign else ""
    kept_s = f", {kept} already there" if kept else ""
    typer.echo(f"{got} frame(s) written to {out_dir}{replaced}{kept_s}")


@app.command()
def cancel(
    job_id: JobIdArg,
    wait: Annotated[
        float,
        typer.Option(
            help="seconds to wait for the running frames to stop, so that the state printed "
            "is the one after the cancel (0: print at once; 'canceling' until they stop)"
        ),
    ] = 30.0,
) -> None:
    """Cancel a job: queued frames at once, running ones at their next cancel poll; prints the
    job's state after the cancel."""
    job_id = _resolve(job_id)
    job = _call("POST", f"/v1/jobs/{job_id}/cancel").json()
    deadline = time.monotonic() + max(0.0, wait)
    while job["state"] not in TERMINAL and time.monotonic() < deadline:
        time.sleep(0.2)
        job = _call("GET", f"/v1/jobs/{job_id}").json()
    typer.echo(_job_line(job))


@app.command()
def retry(job_id: JobIdArg) -> None:
    """Queue a job's failed and canceled frames again (done frames are kept)."""
    job_id = _resolve(job_id)
    typer.echo(_job_line(_call("POST", f"/v1/jobs/{job_id}/retry").json()))


@app.command()
def delete(job_id: JobIdArg) -> None:
    """Delete a job and its frames."""
    job_id = _resolve(job_id)
    _call("DELETE", f"/v1/jobs/{job_id}")
    typer.echo(f"{job_id} deleted")


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
