"""Host-side preparation, in float64: the local frame, the surface's bounding box, the grid
lattice, and the vertex bins that every kernel evaluates the field through.

Nothing here touches OpenCL; the engine uploads what these functions return.

Error of the tail cut (infinite-support falloffs). A vertex's term is dropped where
``|s_i| k(q) < tail_cutoff * T``, so at any point the cut changes D by at most
``n_cut * tail_cutoff * T`` (n_cut: the vertices cut there, at most N) and F by at most that
times ``max|1 + a fbm|``. With the default 1e-9 and a million vertices that is 1e-3 T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .scene import Falloff, Noise, Scene
from .spec import LANES

#: Vertex-bin entries allowed before bins are made coarser (24 bytes each on the device),
#: counting each bin's padding to whole chunks of LANES.
MAX_BIN_ENTRIES = 24_000_000
#: Bins allowed (4 bytes each for the offsets).
MAX_BINS = 4_000_000


#: noise lattice cells of the finest octave across the box the kernels work in. The kernels
#: evaluate noise at float32 local coordinates; past 2^22 cells a float32 step is a quarter of a
#: noise cell and the pattern they draw is no longer the one FIELD.md defines.
NOISE_CELLS_LIMIT = float(1 << 22)

#: widest box (world units along an axis) the kernels work in. They square float32 local
#: coordinates (|p - v|^2), and FLT_MAX is 3.4e38; a wider one is refused, never drawn as NaN.
MAX_BOX_EXTENT = 1.0e18


class UnrenderableScene(ValueError):
    """A valid scene the renderer cannot draw correctly: refused, never drawn wrong.

    ``field`` is the document field to change and ``limit`` the bound it went past."""

    def __init__(self, field: str, message: str, limit: float) -> None:
        super().__init__(message)
        self.field = field
        self.limit = limit


@dataclass
class FieldPrep:
    """The scene's field in its local frame: what the kernels need, before binning."""

    origin: np.ndarray  # (3,) float64: world position of the local frame's origin
    pos: np.ndarray  # (N,3) float64 local positions (vertices with s = 0 dropped)
    inv_r2: np.ndarray  # (N,) 1 / R^2
    strength: np.ndarray  # (N,)
    q_cut: np.ndarray  # (N,) the term is 0 for q >= q_cut
    support: np.ndarray  # (N,) world radius of the (cut) support: R sqrt(q_cut), or less where
    # that reaches far past the box (what the bins need: which of them the term can reach)
    box_lo: np.ndarray  # (3,) local: the box that holds every point where F >= T
    box_hi: np.ndarray  # (3,)
    noise_range: tuple[float, float]  # bounds of the noise factor 1 + a fbm
    empty: bool  # True when F < T everywhere: nothing to render
    seeds: np.ndarray  # (M,3) local positions of the vertices that can hold inside (front seeds)


def prepare_field(scene: Scene) -> FieldPrep:
    """Everything about the field that does not depend on the grid resolution."""
    fld = scene.field
    T = fld.threshold
    pos, rad, st = scene.mesh.arrays()
    keep = st != 0.0
    pos, rad, st = pos[keep], rad[keep], st[keep]
    nlo, nhi = fld.noise.factor_range() if fld.noise is not None else (1.0, 1.0)
    eps = scene.render.tail_cutoff
    fall = fld.falloff

    # eps * T may underflow and the quotient overflow: an infinite q_cut only means "no cut"
    with np.errstate(divide="ignore", over="ignore"):
        if fall.compact:
            q_cut = np.ones_like(st)
        elif fall is Falloff.blinn:
            q_cut = np.log(np.maximum(np.abs(st) / (eps * T), 1.0)) / fld.sharpness
        else:
            q_cut = np.abs(st) / (eps * T)
    alive = q_cut > 0
    pos, rad, st, q_cut = pos[alive], rad[alive], st[alive], q_cut[alive]

    # Vertices that can make F exceed T: positive ones, or all of them where the noise factor
    # can turn negative (then a negative density times a negative factor is positive).
    can_inside = st > 0 if nlo >= 0 else np.ones_like(st, dtype=bool)
    amax = max(abs(nlo), abs(nhi))
    s_sum = float(np.abs(st[can_inside]).sum())
    ratio = s_sum * amax / T
    # Beyond r_i of every such vertex, each term is at most |s_i| T / (s_sum amax), so F < T.
    if fall.compact:
        reach = rad.copy()
    elif fall is Falloff.blinn:
        reach = rad * math.sqrt(max(math.log(ratio), 0.0) / fld.sharpness) if ratio > 1 else 0 * rad
    else:
        reach = rad * math.sqrt(ratio)
    with np.errstate(over="ignore"):
        cut_support = rad * np.sqrt(q_cut)
    reach = np.minimum(reach, cut_support)
    in_box = can_inside & (reach > 0)
    # k <= 1 everywhere except for inverse_square, whose centres are singular
    empty = (ratio <= 1.0 and fall is not Falloff.inverse_square) or not bool(in_box.any())
    if pos.shape[0] == 0:
        empty = True

    if empty:
        origin = pos.mean(axis=0) if pos.shape[0] else np.zeros(3)
        lo = hi = np.zeros(3)
    else:
        wlo = (pos[in_box] - reach[in_box, None]).min(axis=0)
        whi = (pos[in_box] + reach[in_box, None]).max(axis=0)
        extent = float(np.max(whi - wlo))
        if not extent <= MAX_BOX_EXTENT:  # NaN and inf included
            raise _box_too_wide(scene, pos[in_box], rad[in_box], st[in_box], ratio, extent)
        origin = wlo
        lo, hi = np.zeros(3), whi - wlo
        if fld.noise is not None:
            _check_noise_resolution(fld.noise, float(np.max(hi)))
    local = pos - origin
    # A support past every point of the box need only reach the box: the bins hold the term
    # everywhere either way, while a huge one (a tiny tail_cutoff: 1e150, or inf) would
    # overflow the bins' integer index ranges and leave the term out of all but one bin.
    far = np.sqrt((np.maximum(np.abs(local - lo), np.abs(local - hi)) ** 2).sum(axis=1))
    return FieldPrep(
        origin=origin,
        pos=local,
        inv_r2=1.0 / rad**2,
        strength=st,
        q_cut=q_cut,
        support=np.minimum(cut_support, 2.0 * far + rad),
        box_lo=lo,
        box_hi=hi,
        noise_range=(nlo, nhi),
        empty=empty,
        seeds=pos[can_inside] - origin,
    )


def _box_too_wide(
    scene: Scene, pos: np.ndarray, rad: np.ndarray, st: np.ndarray, ratio: float, extent: float
) -> UnrenderableScene:
    """The refusal of a field whose box (of the vertices ``pos`` that bound it) is wider than
    MAX_BOX_EXTENT, naming the knob that shrinks it and the value that makes it fit.

    Each vertex's reach h_i must satisfy 2 h_i + (the vertices' own spread) <= MAX_BOX_EXTENT.
    inverse_square reaches R sqrt(min(S, |s| / eps) / T) (S = ratio T): T >= R^2 min(...) / h^2.
    blinn reaches R sqrt(min(ln ratio, ln(|s| / (eps T))) / b): b >= R^2 ln(...) / h^2."""
    fld = scene.field
    T, eps = fld.threshold, scene.render.tail_cutoff
    spread = float(np.max(pos.max(axis=0) - pos.min(axis=0)))
    h2 = ((MAX_BOX_EXTENT - spread) / 2.0) ** 2
    wide = (
        f"the surface's bounding box would be {extent:.4g} units across, over the "
        f"{MAX_BOX_EXTENT:g} that the kernels' float32 local frame holds"
    )
    with np.errstate(divide="ignore", over="ignore"):
        if fld.falloff is Falloff.inverse_square:
            need = float(np.max(rad**2 * np.minimum(ratio * T, np.abs(st) / eps) / h2))
            need *= 1.0 + 1e-9
            return UnrenderableScene(
                "field.threshold",
                f"field.threshold = {T:g} is too small for these strengths and radii: {wide}; "
                f"raise field.threshold to at least {need:.6g} (or lower mesh.strength or "
                "mesh.radius)",
                need,
            )
        if fld.falloff is Falloff.blinn:
            logs = np.minimum(math.log(ratio), np.log(np.abs(st) / (eps * T)))
            need = float(np.max(rad**2 * np.maximum(logs, 0.0) / h2)) * (1.0 + 1e-9)
            return UnrenderableScene(
                "field.sharpness",
                f"field.sharpness = {fld.sharpness:g} is too small for these radii: {wide}; "
                f"raise field.sharpness to at least {need:.6g} (or lower mesh.radius)",
                need,
            )
    return UnrenderableScene("mesh.radius", f"mesh.radius: {wide}", MAX_BOX_EXTENT)


def _check_noise_resolution(noise: Noise, extent: float) -> None:
    finest = noise.frequency * noise.lacunarity ** (noise.octaves - 1)
    cells = extent * finest
    if cells > NOISE_CELLS_LIMIT:
        raise UnrenderableScene(
            "field.noise.frequency",
            f"field.noise: the finest octave (frequency {noise.frequency:g} x lacunarity "
            f"{noise.lacunarity:g}^{noise.octaves - 1} = {finest:.4g} per unit) puts "
            f"{cells:.4g} noise cells across the surface's bounding box ({extent:.4g} units), "
            f"over the limit of {NOISE_CELLS_LIMIT:.0f} that float32 kernels resolve; lower "
            "field.noise.frequency, octaves or lacunarity",
            NOISE_CELLS_LIMIT,
        )


@dataclass
class Lattice:
    """A grid of cubic cells of edge ``cell`` from the local origin, padded to whole bricks."""

    cell: float
    bricks: tuple[int, int, int]  # bricks along x, y, z
    brick: int  # cells per brick edge

    @property
    def cells(self) -> tuple[int, int, int]:
        b = self.brick
        return (self.bricks[0] * b, self.bricks[1] * b, self.bricks[2] * b)

    @property
    def brick_size(self) -> float:
        return self.cell * self.brick

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.bricks, dtype=np.float64) * self.brick_size

    def dense_corners(self) -> int:
        c = self.cells
        return (c[0] + 1) * (c[1] + 1) * (c[2] + 1)


def make_lattice(box_hi: np.ndarray, resolution: int, brick: int) -> Lattice:
    """resolution cells along the longest axis of [0, box_hi]."""
    longest = float(np.max(box_hi))
    cell = longest / resolution if longest > 0 else 1.0
    cells = np.maximum(np.ceil(box_hi / cell - 1e-9), 1).astype(np.int64)
    bricks = tuple(int(x) for x in np.ceil(cells / brick).astype(np.int64))
    return Lattice(cell=cell, bricks=bricks, brick=brick)  # type: ignore[arg-type]


@dataclass
class Bins:
    """Per bin, a contiguous copy of every vertex whose support overlaps the bin, in chunks of
    LANES vertices (im_types.h): chunk c is ``chunks[c]``, rows x, y, z (local), 1/R^2, s and
    q_cut, one column per vertex; a bin's last chunk is padded with columns of zeros (q_cut 0:
    a term that is 0 everywhere)."""

    start: np.ndarray  # (nbins+1,) int32 offsets into chunks
    chunks: np.ndarray  # (nchunks, 6, LANES) float32
    entries: int  # vertex copies, padding not counted
    bin_bricks: int  # bin edge in bricks
    dims: tuple[int, int, int]
    bin_size: float  # world units

    @property
    def nbytes(self) -> int:
        """Host (and device) bytes of the two arrays."""
        return self.start.nbytes + self.chunks.nbytes


def _bin_ranges(
    prep: FieldPrep, size: float, dims: np.ndarray, margin_size: float | None = None,
    extent: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per vertex, the first and last bin (per axis) of bins of ``size`` its support reaches,
    hi < lo where none. ``margin_size`` and ``extent`` (the bins' size for the margin, their
    far edge for "none") default to these bins'; larger ones give wider ranges."""
    # a small relative margin keeps float32 points on a bin face inside both bins' lists
    margin = prep.support * 1e-5 + (size if margin_size is None else margin_size) * 1e-6
    lo = np.floor((prep.pos - (prep.support + margin)[:, None]) / size).astype(np.int64)
    hi = np.floor((prep.pos + (prep.support + margin)[:, None]) / size).astype(np.int64)
    lo = np.clip(lo, 0, dims - 1)
    hi = np.clip(hi, 0, dims - 1)
    far = dims * size if extent is None else extent
    outside = np.any(
        (prep.pos + prep.support[:, None] < 0) | (prep.pos - prep.support[:, None] > far), axis=1
    )
    hi[outside] = lo[outside] - 1  # no bins at all
    return lo, hi


def _layout_counts(prep: FieldPrep, lat: Lattice, min_k: int) -> list[tuple[int, int, int]]:
    """(k, entries, bins) of the bins of k = min_k, 2 min_k, ... bricks a side, up to one
    bin, from one pass over the vertices: floor(floor(y) / m) = floor(y / m), so each coarser
    layout's ranges are the finest's divided by m = k / min_k. The finest is taken with the
    coarsest bins' margin and far edge, so no count is under the layout's own (build_bins's
    entry budget holds)."""
    nb = np.asarray(lat.bricks, dtype=np.int64)
    ks = [min_k]
    while not np.all(-(-nb // ks[-1]) == 1):
        ks.append(2 * ks[-1])
    big = ks[-1] * lat.brick_size
    dims0 = -(-nb // min_k)
    lo0, hi0 = _bin_ranges(prep, min_k * lat.brick_size, dims0, margin_size=big,
                           extent=-(-nb // ks[-1]) * big)
    none = np.any(hi0 < lo0, axis=1)
    out = []
    for k in ks:
        m = k // min_k
        counts = np.prod(hi0 // m - lo0 // m + 1, axis=1)
        counts[none] = 0
        out.append((k, int(counts.sum()), int(np.prod(-(-nb // k)))))
    return out


def build_bins(prep: FieldPrep, lat: Lattice, k: int | None = None, min_k: int = 1) -> Bins:
    """Bins of k bricks a side, aligned to whole bricks. Without k, the finest power of two
    from min_k up that the entry budget allows."""
    n = prep.pos.shape[0]
    nb = np.asarray(lat.bricks, dtype=np.int64)

    def layout(k: int) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, np.ndarray]:
        dims = -(-nb // k)
        size = k * lat.brick_size
        lo, hi = _bin_ranges(prep, size, dims)
        counts = np.prod(np.maximum(hi - lo + 1, 0), axis=1)
        return dims, size, lo, hi, counts

    if k is None:
        # The list a point sums over has (entries / bins) vertices on average. Finer bins
        # shorten it until supports span many bins; past that they only add copies (an
        # infinite-support field puts every vertex in every bin). Take the coarsest bins whose
        # average list is within 25% of the shortest one the entry budget allows.
        cands = []
        layouts = _layout_counts(prep, lat, min_k)
        for kk, entries, nbins in layouts:
            # at most LANES - 1 columns of padding per bin that lists anything
            padded = entries + min(nbins, entries) * (LANES - 1)
            if padded <= MAX_BIN_ENTRIES and nbins <= MAX_BINS:
                cands.append((kk, entries / nbins))
        if not cands:
            cands = [(layouts[-1][0], 0.0)]
        best = min(mean for _, mean in cands)
        k = max(kk for kk, mean in cands if mean <= 1.25 * best + 1e-9)
    dims, size, lo, hi, counts = layout(k)
    entries = int(counts.sum())
    nbins = int(np.prod(dims))
    # Enumerate (bin, vertex) pairs: vertex i covers the box lo[i]..hi[i] of bins. In int32
    # (entries and bins are far below 2^31 by the budgets above), which numpy divides faster.
    i32 = np.int32
    vid = np.repeat(np.arange(n, dtype=i32), counts)
    ext = np.maximum(hi - lo + 1, 0).astype(i32)
    # position of each pair inside its vertex's box, unravelled x-fastest
    first = np.repeat((np.cumsum(counts) - counts).astype(i32), counts)
    local = np.arange(entries, dtype=i32) - first
    ex, ey = ext[vid, 0], ext[vid, 1]
    row = local // ex
    lo32 = lo.astype(i32)
    bx = lo32[vid, 0] + (local - row * ex)
    by = lo32[vid, 1] + row % ey
    bz = lo32[vid, 2] + row // ey
    bin_id = (bz * i32(dims[1]) + by) * i32(dims[0]) + bx
    # vid is non-decreasing here, so a stable sort on the bin keeps each bin's list in vertex
    # order (what a lexsort on (vid, bin_id) gives, at a fraction of its cost); numpy's stable
    # sort of 16-bit keys is a radix sort, 2-4x faster than of 32-bit ones
    keys = bin_id.astype(np.uint16) if nbins <= 1 << 16 else bin_id
    order = np.argsort(keys, kind="stable")
    bin_id, vid = bin_id[order], vid[order]
    per_bin = np.bincount(bin_id, minlength=nbins)
    first_entry = np.cumsum(per_bin) - per_bin
    chunks_per_bin = -(-per_bin // LANES)
    start = np.zeros(nbins + 1, dtype=np.int64)
    start[1:] = np.cumsum(chunks_per_bin)
    # each entry's column in the padded lists: its bin's first column plus its rank in the bin
    col = (start[:-1] * LANES - first_entry)[bin_id] + np.arange(entries)
    # per vertex in float32 first, then gathered: half the bytes moved per entry
    per_vtx = np.empty((n, 6), dtype=np.float32)
    per_vtx[:, :3] = prep.pos
    per_vtx[:, 3] = prep.inv_r2
    per_vtx[:, 4] = prep.strength
    # float32 of a huge q_cut would overflow to inf: fine, it only means "no cut".
    per_vtx[:, 5] = np.minimum(prep.q_cut, 3.0e38)
    # one flat scatter per row: entry e's value of row f goes to chunk col // LANES, row f,
    # lane col % LANES
    flat = np.zeros(int(start[-1]) * 6 * LANES, dtype=np.float32)
    at = (col // LANES) * (6 * LANES) + col % LANES
    for f, values in enumerate(per_vtx.T):
        flat[at + f * LANES] = values[vid]
    chunks = flat.reshape(-1, 6, LANES)
    return Bins(
        start=start.astype(np.int32),
        chunks=chunks,
        entries=entries,
        bin_bricks=k,
        dims=(int(dims[0]), int(dims[1]), int(dims[2])),
        bin_size=size,
    )


def seed_bricks(prep: FieldPrep, lat: Lattice) -> np.ndarray:
    """Unique (M,3) int brick coordinates holding a vertex that can hold inside."""
    if prep.seeds.shape[0] == 0:
        return np.zeros((0, 3), dtype=np.int64)
    b = np.floor(prep.seeds / lat.brick_size).astype(np.int64)
    nb = np.asarray(lat.bricks)
    ok = np.all((b >= 0) & (b < nb), axis=1)
    return np.unique(b[ok], axis=0)


#: the 8 children of an octree box, and the 26 neighbours of a brick
CHILDREN = np.array([(x, y, z) for z in (0, 1) for y in (0, 1) for x in (0, 1)], dtype=np.int64)
NEIGHBOURS = np.array(
    [
        (x, y, z)
        for z in (-1, 0, 1)
        for y in (-1, 0, 1)
        for x in (-1, 0, 1)
        if (x, y, z) != (0, 0, 0)
    ],
    dtype=np.int64,
)
