"""OpenEXR frames in memory (FIELD.md section 6), with the official OpenEXR python bindings.

:func:`encode_exr` writes one single-part scanline image to bytes (no temporary file):
``dataWindow = displayWindow = (0,0)-(W-1,H-1)``, increasing-y line order, so EXR row 0 is image
row 0, the top. ``R``, ``G``, ``B`` and ``A`` are stored as HALF (what compositors expect for
colour; values beyond 65504 become infinite), every other channel (``Z``, ``N.X`` ..., ``P.X``
..., ``T``, ``cost``) as FLOAT.

The camera goes into the standard attributes ``worldToCamera`` and ``worldToNDC`` (M44f), in
the OpenEXR convention that Nuke, Houdini and Maya read: row vectors, ``p' = [x y z 1] * M``,
translation in the last row (see :func:`camera_matrices`). M44f is float32: for a camera
1e7 from the origin its translation row is only good to about 1 world unit; the pixels do not
depend on it.

Every file also names what made it and what its colours mean: ``software`` (string,
``"isomarch <version>"``), ``chromaticities`` (Rec.709 / sRGB primaries, D65 white:
:data:`REC709_CHROMATICITIES`) and ``colorInteropID`` = ``"lin_rec709_scene"`` (the Color Interop
Forum's ID of linear, scene-referred Rec.709, the attribute OpenEXR 3.4 added: the pixel values
are linear, which chromaticities alone cannot say). A frame of a job also carries
``isomarch/job`` (string, the job id) and ``isomarch/frame`` (int, the frame number), given as
``encode_exr(..., job=..., frame=...)``.

Compression ``"zip"`` by default; ``"none"``, ``"rle"``, ``"zips"``, ``"piz"`` are lossless too.
``"dwaa"`` and ``"dwab"`` are lossy on the channels OpenEXR classifies as colour by the suffix
after the last dot: R, G, B and Y, which includes ``N.Y`` and ``P.Y``; other channels stay
lossless.

:func:`decode_exr` reads such bytes back into ``(header, channels)``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping

import numpy as np
import OpenEXR

from .preview import software
from .scene import Camera

#: Channels written as HALF; all others are FLOAT.
HALF_CHANNELS = frozenset({"R", "G", "B", "A"})

#: Accepted values of ``compression``.
COMPRESSIONS: dict[str, OpenEXR.Compression] = {
    "none": OpenEXR.NO_COMPRESSION,
    "rle": OpenEXR.RLE_COMPRESSION,
    "zips": OpenEXR.ZIPS_COMPRESSION,
    "zip": OpenEXR.ZIP_COMPRESSION,
    "piz": OpenEXR.PIZ_COMPRESSION,
    "dwaa": OpenEXR.DWAA_COMPRESSION,
    "dwab": OpenEXR.DWAB_COMPRESSION,
}

#: Header attributes this module writes itself (or the library does); extra_header may not
#: override them.
RESERVED_ATTRIBUTES = frozenset(
    {
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "type",
        "name",
        "version",
        "chunkCount",
        "tiles",
        "worldToCamera",
        "worldToNDC",
        "software",
        "chromaticities",
        "colorInteropID",
        "isomarch/job",
        "isomarch/frame",
    }
)

#: Rec.709 primaries and D65 white, as (red.x, red.y, green.x, green.y, blue.x, blue.y,
#: white.x, white.y): the ``chromaticities`` attribute of every frame.
REC709_CHROMATICITIES = (0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.3290)
#: The Color Interop Forum's ID of linear, scene-referred Rec.709 (``colorInteropID``).
COLOR_INTEROP_ID = "lin_rec709_scene"

_INT32 = (-(2**31), 2**31 - 1)


def camera_matrices(camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The camera as OpenEXR's ``worldToCamera`` and ``worldToNDC``, float64 4x4.

    Both act on row vectors, ``[x y z 1] @ M`` (the Imath convention of the EXR attributes).

    worldToCamera
        To OpenEXR's (RenderMan's) camera space: origin at ``camera.position``, +x = r (right in
        the image), +y = u (up), +z = f (the view direction; points in front have z > 0, and z
        is the Z channel's depth). Left-handed, as the standard attribute is defined.
    worldToNDC
        ``worldToCamera`` followed by the pinhole projection; after the homogeneous divide, NDC x
        runs 0 to 1 left to right and y 0 to 1 top to bottom over the display window, so pixel
        (i, j)'s centre is ``((i + 0.5) / W, (j + 0.5) / H)`` (FIELD.md section 5). NDC z is
        ``1 / z_camera`` (the attribute leaves z free; this choice keeps the matrix invertible).
    """
    f, r, u = camera.basis()
    o = np.asarray(camera.position, dtype=np.float64)
    w2c = np.eye(4)
    w2c[:3, 0], w2c[:3, 1], w2c[:3, 2] = r, u, f
    w2c[3, :3] = -np.array([o @ r, o @ u, o @ f])
    tan_half = math.tan(math.radians(camera.fov_y_deg) / 2.0)
    sx = tan_half * camera.width / camera.height
    proj = np.zeros((4, 4))
    proj[0, 0] = 0.5 / sx
    proj[1, 1] = -0.5 / tan_half
    proj[2, 0] = proj[2, 1] = 0.5
    proj[2, 3] = 1.0  # w = z_camera
    proj[3, 2] = 1.0  # z / w = 1 / z_camera
    return w2c, w2c @ proj


def _check_channels(channels: Mapping[str, np.ndarray], camera: Camera) -> dict[str, np.ndarray]:
    if not isinstance(channels, Mapping) or not channels:
        raise ValueError("channels must be a non-empty mapping of name to (H, W) array")
    shape = (camera.height, camera.width)
    out: dict[str, np.ndarray] = {}
    for name, data in channels.items():
        if not isinstance(name, str) or not name or not name.isprintable():
            raise ValueError(f"channel name {name!r} must be a non-empty printable string")
        arr = np.asarray(data)
        if arr.shape != shape:
            raise ValueError(
                f"channel {name!r} has shape {arr.shape}; the camera needs (H, W) = {shape}"
            )
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_) or np.iscomplexobj(
            arr
        ):
            raise ValueError(f"channel {name!r} has non-real dtype {arr.dtype}")
        dtype = np.float16 if name in HALF_CHANNELS else np.float32
        with np.errstate(over="ignore"):
            out[name] = np.ascontiguousarray(arr, dtype=dtype)
    return out


def _check_extra(extra: Mapping[str, str | float | int] | None) -> dict[str, str | float | int]:
    out: dict[str, str | float | int] = {}
    for key, value in (extra or {}).items():
        if not isinstance(key, str) or not key:
            raise ValueError(f"header attribute name {key!r} must be a non-empty string")
        if key in RESERVED_ATTRIBUTES:
            raise ValueError(f"header attribute {key!r} is written by encode_exr itself")
        if isinstance(value, str):
            out[key] = value
        elif isinstance(value, (bool, np.bool_)):
            out[key] = int(value)
        elif isinstance(value, (int, np.integer)):
            # The bindings would wrap a value outside int32; keep its magnitude as a float.
            iv = int(value)
            out[key] = iv if _INT32[0] <= iv <= _INT32[1] else float(iv)
        elif isinstance(value, (float, np.floating)):
            out[key] = float(value)
        else:
            raise TypeError(
                f"header attribute {key!r} must be str, int or float, not {type(value).__name__}"
            )
    return out


def _job_attributes(job: str | None, frame: int | None) -> dict[str, str | int]:
    out: dict[str, str | int] = {}
    if job is not None:
        if not isinstance(job, str):
            raise TypeError(f"job must be a str, not {type(job).__name__}")
        if not job or len(job) > 200 or not job.isprintable():
            raise ValueError(f"job must be a non-empty printable string of at most 200 "
                             f"characters, not {job!r}")
        out["isomarch/job"] = job
    if frame is not None:
        if isinstance(frame, (bool, np.bool_)) or not isinstance(frame, (int, np.integer)):
            raise TypeError(f"frame must be an int, not {type(frame).__name__}")
        if not _INT32[0] <= int(frame) <= _INT32[1]:
            raise ValueError(f"frame must fit an int32, not {frame}")
        out["isomarch/frame"] = int(frame)
    return out


def encode_exr(
    channels: Mapping[str, np.ndarray],
    camera: Camera,
    *,
    compression: str = "zip",
    extra_header: Mapping[str, str | float | int] | None = None,
    job: str | None = None,
    frame: int | None = None,
) -> bytes:
    """Encode one frame as an OpenEXR file in memory.

    Parameters
    ----------
    channels : mapping of str to array (H, W)
        Pixel data by EXR channel name, row 0 at the top; every array must have the camera's
        (height, width). R, G, B, A are written as HALF, all others as FLOAT.
    camera : Camera
        Gives the image size and the ``worldToCamera`` / ``worldToNDC`` attributes.
    compression : str
        One of :data:`COMPRESSIONS` (default ``"zip"``).
    extra_header : mapping of str to str, int or float, optional
        Further attributes (render statistics, ...). Strings are written as ``string``, ints as
        ``int`` (bools as 0/1; ints outside int32 as ``float``), floats as ``float`` (32-bit).
        Names in :data:`RESERVED_ATTRIBUTES` are refused.
    job : str, optional
        The id of the job the frame belongs to, written as ``isomarch/job`` (string).
    frame : int, optional
        The frame's number in its job (as the job numbers its frames), written as
        ``isomarch/frame`` (int).

    Returns
    -------
    bytes
        The complete .exr file.

    Raises
    ------
    ValueError
        A channel of the wrong shape or type, an unknown compression, a reserved attribute,
        an empty or unprintable job id, a frame number outside int32.
    TypeError
        An extra attribute value of another type; a job id that is not a str, a frame number
        that is not an int.
    """
    if not isinstance(camera, Camera):
        raise TypeError("camera must be a scene.Camera")
    try:
        comp = COMPRESSIONS[compression]
    except (KeyError, TypeError):
        raise ValueError(
            f"compression must be one of {sorted(COMPRESSIONS)}, not {compression!r}"
        ) from None
    pixels = _check_channels(channels, camera)
    w2c, w2ndc = camera_matrices(camera)
    w, h = camera.width, camera.height
    window = ((0, 0), (w - 1, h - 1))
    header: dict[str, object] = {
        **_check_extra(extra_header),
        **_job_attributes(job, frame),
        "software": software(),
        "chromaticities": REC709_CHROMATICITIES,
        "colorInteropID": COLOR_INTEROP_ID,
        "type": OpenEXR.scanlineimage,
        "compression": comp,
        "lineOrder": OpenEXR.INCREASING_Y,
        "dataWindow": window,
        "displayWindow": window,
        "pixelAspectRatio": 1.0,
        "worldToCamera": w2c.astype(np.float32),
        "worldToNDC": w2ndc.astype(np.float32),
    }
    stream = io.BytesIO()
    OpenEXR.File(header, pixels).write(stream)
    return stream.getvalue()


def decode_exr(data: bytes) -> tuple[dict[str, object], dict[str, np.ndarray]]:
    """Decode an in-memory OpenEXR file (single part).

    Returns
    -------
    header : dict
        Every attribute as the OpenEXR bindings give it: ``dataWindow`` / ``displayWindow``
        as ``(min, max)`` int32 pairs (x, y), ``compression`` as an ``OpenEXR.Compression``,
        M44f matrices as float32 (4, 4) arrays, strings, ints and floats as Python values.
    channels : dict of str to numpy.ndarray
        One (H, W) array per channel (float16 for HALF, float32 for FLOAT, uint32 for UINT),
        row 0 at the top; arrays are copies, safe to keep.

    Raises
    ------
    ValueError
        The bytes are not a readable OpenEXR file, or the file has several parts.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError("data must be bytes")
    try:
        exr = OpenEXR.File(io.BytesIO(bytes(data)), separate_channels=True)
    except RuntimeError as exc:
        raise ValueError(f"not a readable OpenEXR file: {exc}") from exc
    if len(exr.parts) != 1:
        raise ValueError(f"expected a single-part OpenEXR file, got {len(exr.parts)} parts")
    header = dict(exr.header())
    channels = {name: np.array(ch.pixels, copy=True) for name, ch in exr.channels().items()}
    return header, channels
