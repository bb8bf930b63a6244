"""PNG previews of a frame's beauty: tone-mapped to 8-bit sRGB, optionally shrunk to a thumbnail.

The preview is an RGB PNG (colour type 2, 8 bits, no alpha) of the beauty composited over black.
The frame's R, G, B are premultiplied by A (FIELD.md section 6: a miss is 0, an edge pixel its
covered share of the colour), so "over black" is R, G, B as they are; A is not used. Each
linear value is clamped to [0, 1] (NaN counts as 0) and put through the sRGB transfer function
(IEC 61966-2-1: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055), then rounded to the
nearest of 0..255. There is no other tone curve: a value of 1 or more is white.

A thumbnail (``size``: the longest side in pixels) keeps the aspect ratio (the short side is
rounded half up, at least 1 pixel) and is the exact area average of the frame's pixels over each
thumbnail pixel, taken on the linear premultiplied values before the transfer function. A frame
is never enlarged: a ``size`` at or above its longest side gives the frame's own size.

The file carries an ``sRGB`` chunk (perceptual intent) and a ``Software`` text chunk. Written
with zlib alone, no imaging library.
"""

from __future__ import annotations

import functools
import struct
import zlib
from collections.abc import Mapping

import numpy as np

#: Bounds of ``size`` (longest side of a thumbnail, pixels).
MIN_SIZE = 1
MAX_SIZE = 4096

PNG_MEDIA_TYPE = "image/png"
_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@functools.cache
def software() -> str:
    """'isomarch <version>' of the installed package."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"isomarch {version('isomarch')}"
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "isomarch (unknown version)"


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer function on linear values clamped to [0, 1] (NaN as 0), float64."""
    x = np.nan_to_num(np.asarray(linear, dtype=np.float64), nan=0.0, posinf=1.0, neginf=0.0)
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1.0 / 2.4) - 0.055)


def to_srgb8(linear: np.ndarray) -> np.ndarray:
    """8-bit sRGB code values of linear values (see :func:`srgb_encode`), uint8."""
    return np.rint(srgb_encode(linear) * 255.0).astype(np.uint8)


def thumbnail_shape(height: int, width: int, size: int | None) -> tuple[int, int]:
    """(h, w) of a preview of a height x width frame whose longest side is at most ``size``."""
    if size is None or size >= max(height, width):
        return height, width
    if height >= width:
        return size, max(1, int(width * size / height + 0.5))
    return max(1, int(height * size / width + 0.5)), size


def _area_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """Boundaries of n_out equal spans over [0, n_in], as (index, fraction) of each edge."""
    edges = np.arange(n_out + 1, dtype=np.float64) * (n_in / n_out)
    edges[-1] = n_in
    idx = np.minimum(np.floor(edges).astype(np.int64), n_in - 1)
    return edges, idx


def _shrink_axis(img: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """Area average of ``img`` along ``axis`` to ``n_out`` samples (exact box filter)."""
    n_in = img.shape[axis]
    if n_out == n_in:
        return img
    a = np.moveaxis(img, axis, 0).astype(np.float64)
    # C(x) = integral of the piecewise-constant pixels from 0 to x, exact at the span edges
    csum = np.concatenate([np.zeros((1, *a.shape[1:])), np.cumsum(a, axis=0)], axis=0)
    edges, idx = _area_weights(n_in, n_out)
    frac = (edges - idx)[(...,) + (None,) * (a.ndim - 1)]
    at = csum[idx] + frac * a[idx]
    out = (at[1:] - at[:-1]) / (edges[1:] - edges[:-1])[(...,) + (None,) * (a.ndim - 1)]
    return np.moveaxis(out, 0, axis)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return (
        struct.pack(">I", len(data))
        + kind
        + data
        + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    )


def encode_png(rgb8: np.ndarray) -> bytes:
    """An 8-bit RGB PNG of an (H, W, 3) uint8 array, row 0 at the top."""
    rgb8 = np.ascontiguousarray(rgb8, dtype=np.uint8)
    if rgb8.ndim != 3 or rgb8.shape[2] != 3 or 0 in rgb8.shape:
        raise ValueError(f"expected a non-empty (H, W, 3) array, got shape {rgb8.shape}")
    h, w, _ = rgb8.shape
    rows = np.zeros((h, 1 + 3 * w), dtype=np.uint8)  # filter byte 0 (None) on every row
    rows[:, 1:] = rgb8.reshape(h, 3 * w)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"".join(
        [
            _SIGNATURE,
            _chunk(b"IHDR", ihdr),
            _chunk(b"sRGB", b"\x00"),
            _chunk(b"tEXt", b"Software\x00" + software().encode("latin-1", "replace")),
            _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)),
            _chunk(b"IEND", b""),
        ]
    )


def preview_rgb(channels: Mapping[str, np.ndarray], size: int | None = None) -> np.ndarray:
    """The preview's (h, w, 3) uint8 sRGB pixels (what :func:`png_preview` encodes)."""
    if size is not None:
        if isinstance(size, bool) or not isinstance(size, (int, np.integer)):
            raise TypeError(f"size must be an int or None, not {type(size).__name__}")
        if not MIN_SIZE <= size <= MAX_SIZE:
            raise ValueError(f"size must satisfy {MIN_SIZE} <= size <= {MAX_SIZE}, not {size}")
        size = int(size)
    missing = [c for c in ("R", "G", "B") if c not in channels]
    if missing:
        raise ValueError(f"the frame has no {', '.join(missing)} channel")
    planes = [np.asarray(channels[c]) for c in ("R", "G", "B")]
    shape = planes[0].shape
    if len(shape) != 2 or 0 in shape or any(p.shape != shape for p in planes):
        raise ValueError(
            f"R, G, B must be non-empty (H, W) arrays of one shape, not "
            f"{', '.join(str(p.shape) for p in planes)}"
        )
    h, w = thumbnail_shape(shape[0], shape[1], size)
    out = np.empty((h, w, 3), dtype=np.uint8)
    for k, plane in enumerate(planes):  # one channel at a time: a float64 copy of one plane
        if (h, w) != shape:
            plane = np.nan_to_num(plane.astype(np.float64), nan=0.0, posinf=1.0, neginf=0.0)
            plane = _shrink_axis(_shrink_axis(plane, h, 0), w, 1)
        out[..., k] = to_srgb8(plane)
    return out


def png_preview(channels: Mapping[str, np.ndarray], size: int | None = None) -> bytes:
    """A tone-mapped 8-bit sRGB PNG of a frame's beauty (see the module docstring).

    Parameters
    ----------
    channels : mapping of str to (H, W) array
        The frame's channels by EXR name; R, G and B (linear, premultiplied) are used.
    size : int, optional
        Longest side of the preview in pixels, ``MIN_SIZE <= size <= MAX_SIZE``; the aspect
        ratio is kept and the frame is never enlarged. None: the frame's own size.

    Raises
    ------
    ValueError
        A missing R, G or B channel, channels of different shapes, ``size`` out of range.
    TypeError
        ``size`` not an int.
    """
    return encode_png(preview_rgb(channels, size))
