"""``isomarch-server render``: render one scene document to an EXR file, locally, no server.

Prints what it did and how long each stage took. Bad input ends with a message naming the
field and a non-zero exit status, never a traceback.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from .command_line import fail


def format_validation_error(exc: ValidationError, prefix: str = "") -> str:
    """One line per problem: the dotted field path, then pydantic's message."""
    lines = []
    for e in exc.errors(include_url=False, include_input=False):
        loc = ".".join(str(p) for p in e["loc"] if not str(p).startswith("function-"))
        lines.append(f"  {prefix}{loc or '(document)'}: {e['msg']}")
    return "\n".join(lines)


def _fail(message: str, code: int = 2) -> typer.Exit:
    return fail(message, code, command="render")


def _merge(doc: dict[str, Any], path: tuple[str, ...], value: Any) -> None:
    node = doc
    for key in path[:-1]:
        node = node.setdefault(key, {})
        if not isinstance(node, dict):
            raise _fail(f"{'.'.join(path[:-1])} must be an object")
    node[path[-1]] = value


def render_command(
    scene_file: Annotated[Path, typer.Argument(help="scene document (JSON, see FIELD.md)")],
    output: Annotated[Path, typer.Option("-o", "--output", help="EXR file to write")],
    mesh: Annotated[
        Path | None,
        typer.Option(
            "--mesh",
            help="OBJ, PLY, NPY or NPZ file whose points replace mesh.vertices; its per-point "
            "radius (PLY radius/pscale/scale, NPY column 4, NPZ radius/pscale) and strength "
            "(PLY strength/density, NPY column 5, NPZ strength) replace the document's single "
            "number; a per-vertex list in the document for the same attribute is an error",
        ),
    ] = None,
    method: Annotated[str | None, typer.Option(help="grid, march, segment or auto")] = None,
    resolution: Annotated[
        int | None,
        typer.Option(help="grid cells along the longest axis (default: from the image footprint)"),
    ] = None,
    no_miss: Annotated[
        bool | None,
        typer.Option(
            "--no-miss/--may-miss",
            help="grid: trace the cells the interpolant cannot rule out on the true field "
            "(the default), or the interpolant alone",
        ),
    ] = None,
    steps: Annotated[int | None, typer.Option(help="march: steps across the longest axis")] = None,
    width: Annotated[int | None, typer.Option(help="image width in pixels")] = None,
    height: Annotated[int | None, typer.Option(help="image height in pixels")] = None,
    channels: Annotated[
        str | None, typer.Option(help="extra channels, comma-separated: N,P,T,cost")
    ] = None,
    device: Annotated[
        str | None, typer.Option(help="OpenCL device (substring of platform or device name)")
    ] = None,
    compression: Annotated[str, typer.Option(help="zip, zips, piz, dwaa or none")] = "zip",
) -> None:
    """Render SCENE_FILE to an OpenEXR frame with the OpenCL renderer."""
    from .render.mesh import MeshError, apply_points, file_type_of, load_points
    from .render.scene import Scene

    t0 = time.perf_counter()
    try:
        doc = json.loads(scene_file.read_text())
    except OSError as exc:
        raise _fail(f"cannot read {scene_file}: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise _fail(f"{scene_file} is not valid JSON: {exc.msg} (line {exc.lineno})") from None
    if not isinstance(doc, dict):
        raise _fail(f"{scene_file} must hold a JSON object")
    if mesh is not None:
        try:
            points = load_points(mesh.read_bytes(), file_type_of(mesh.name))
            apply_points(doc, points)
        except OSError as exc:
            raise _fail(f"cannot read {mesh}: {exc.strerror}") from None
        except MeshError as exc:  # AttributeConflict included: it names both places
            raise _fail(f"{mesh}: {exc}") from None
        typer.echo(f"mesh      {mesh.name}: {points.describe()}")
    for path, value in (
        (("render", "method"), method),
        (("render", "grid", "resolution"), resolution),
        (("render", "grid", "no_miss"), no_miss),
        (("render", "march", "steps"), steps),
        (("camera", "width"), width),
        (("camera", "height"), height),
    ):
        if value is not None:
            _merge(doc, path, value)
    if channels is not None:
        _merge(doc, ("render", "channels"), [c.strip() for c in channels.split(",") if c.strip()])
    try:
        scene = Scene.model_validate(doc)
    except ValidationError as exc:
        raise _fail(f"invalid scene {scene_file}:\n" + format_validation_error(exc)) from None
    t_parse = time.perf_counter() - t0

    from .render.engine import Renderer

    t = time.perf_counter()
    try:
        renderer = Renderer(device=device)
    except (ValueError, RuntimeError) as exc:
        raise _fail(str(exc)) from None
    t_ctx = time.perf_counter() - t
    from .render.prep import UnrenderableScene

    try:
        frame = renderer.render(scene)
    except UnrenderableScene as exc:
        raise _fail(f"cannot render {scene_file}: {exc}") from None
    t = time.perf_counter()
    data = frame.to_exr(compression=compression)
    t_exr = time.perf_counter() - t
    try:
        output.write_bytes(data)
    except OSError as exc:
        raise _fail(f"cannot write {output}: {exc.strerror}") from None
    st = frame.stats
    cam = scene.camera
    typer.echo(f"device    {st['device']}")
    typer.echo(
        f"scene     {st.get('vertices', 0)} vertices, {scene.field.falloff.value}, "
        f"noise {'on' if scene.field.noise else 'off'}, {cam.width}x{cam.height}, "
        f"method {st['method']}"
    )
    if "method_reason" in st:
        typer.echo(f"auto      {st['method_reason']}")
    typer.echo(f"kernel    {st['kernel_spec']}")
    if st["method"] == "grid" and "grid_shape" in st:
        frac = st["corners_evaluated"] / max(st["corners_dense"], 1)
        why = st.get("resolution_from", "set")
        if why == "footprint":
            why = f"footprint {st.get('footprint_px', 0):.0f} px"
        typer.echo(
            f"grid      {st['grid_shape']} cells (resolution {st.get('resolution')}: {why}), "
            f"{st['bricks_alive']} alive bricks of {st['bricks_dense']}, corners "
            f"{st['corners_evaluated']} ({100 * frac:.1f}% of dense)"
        )
    cover = float(frame.channels["A"].mean())
    typer.echo(f"coverage  {100 * cover:.2f}% of pixels")
    typer.echo(
        "timings   parse {:.3f}s  context {:.3f}s  build {:.3f}s  field {:.3f}s  "
        "prep {:.3f}s  render {:.3f}s  exr {:.3f}s".format(
            t_parse,
            t_ctx,
            st["build_s"],
            st.get("field_s", 0.0),
            st["prep_s"],
            st["render_s"],
            t_exr,
        )
    )
    typer.echo(
        f"wrote     {output} ({len(data)} bytes, channels {', '.join(sorted(frame.channels))})"
    )
    sys.stdout.flush()
