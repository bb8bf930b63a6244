"""The OpenCL renderer (both methods) against the float64 reference, conventions, edge cases."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from isomarch.server.render.engine import RenderCancelled
from isomarch.server.render.reference import render_reference
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL, compare, scene_size


def make(doc: dict, **render) -> Scene:
    d = {**doc, "render": {**doc.get("render", {}), **render}}
    return Scene.model_validate(d)


def small(doc: dict, w: int = 96, h: int = 72) -> dict:
    return {**doc, "camera": {**doc["camera"], "width": w, "height": h}}


#: render settings of each method the tests hold to the reference: the plain grid (the
#: interpolant alone) at 160 cells, and the default grid (no-miss, resolution from the image)
METHODS = {
    "grid": {"method": "grid", "grid": {"no_miss": False, "resolution": 160}},
    "no_miss": {"method": "grid", "grid": {"no_miss": True}},
    "march": {"method": "march"},
    "segment": {"method": "segment"},
}

# Tolerances: 3-5x what the renderer measures on these scenes (PoCL; figures of every method),
# so a real regression fails them; test_tolerances_fail_on_degraded_settings shows they can.
#: depth error p99, relative to the size: measured <= 2.9e-6
DEPTH_P99 = 1e-5
#: largest depth error: measured <= 1.14e-5 (wyvill + noise, grid)
DEPTH_MAX = 5e-5
#: normal error p99, degrees: measured <= 0.024
NORMAL_P99 = 0.1


@pytest.mark.parametrize("method", list(METHODS))
def test_minimal_document_matches_reference(renderer, method):
    scene = make(small(MINIMAL, 200, 150), **METHODS[method])
    frame = renderer.render(scene)
    ref = render_reference(scene)
    c = compare(frame, ref, scene_size(scene))
    assert c.gross == 0, c  # measured 0 with every method
    assert c.depth_p99 < DEPTH_P99 and c.depth_max < DEPTH_MAX, c  # measured 1.8e-6, 9.7e-6
    for name, arr in frame.channels.items():
        assert arr.shape == (150, 200) and arr.dtype == np.float32, name
        assert np.all(np.isfinite(arr)), name


FALLOFFS = {
    "linear": {"radius": 0.9, "threshold": 0.3},
    "soft": {"radius": 0.8, "threshold": 0.3},
    "wyvill": {"radius": 0.8, "threshold": 0.3},
    "blinn": {"radius": 0.7, "threshold": 0.3},
    "inverse_square": {"radius": 0.25, "threshold": 0.5},
}


def falloff_doc(falloff: str, noise: bool) -> dict:
    p = FALLOFFS[falloff]
    doc = {
        "mesh": {
            "vertices": [[-0.45, 0, 0], [0.45, 0.1, 0], [0, 0.5, -0.2]],
            "radius": p["radius"],
            "strength": [1.0, 0.8, -0.3],
        },
        "field": {"falloff": falloff, "threshold": p["threshold"]},
        "camera": {
            "position": [0.3, 0.4, 4],
            "look_at": [0, 0.1, 0],
            "fov_y_deg": 35,
            "width": 80,
            "height": 60,
        },
        "render": {"channels": ["N"]},
    }
    if noise:
        doc["field"]["noise"] = {"amplitude": 0.25, "frequency": 2.0, "octaves": 2}
    return doc


def _falloff_errors(renderer, falloff: str, noise: bool, render: dict):
    scene = make(falloff_doc(falloff, noise), **render)
    frame = renderer.render(scene)
    ref = _falloff_reference(falloff, noise)
    assert ref.hit.mean() > 0.05, "the test scene must show a surface"
    for arr in frame.channels.values():
        assert np.all(np.isfinite(arr))
    return compare(frame, ref, scene_size(scene))


@functools.cache
def _falloff_reference(falloff: str, noise: bool):
    return render_reference(make(falloff_doc(falloff, noise)))


@pytest.mark.parametrize("falloff", list(FALLOFFS))
@pytest.mark.parametrize("noise", [False, True])
@pytest.mark.parametrize("method", list(METHODS))
def test_each_falloff_and_noise(renderer, falloff, noise, method):
    c = _falloff_errors(renderer, falloff, noise, METHODS[method])
    # Every method and case measures 0 (the default grid missed two grazing rays of soft +
    # noise, chords of 0.005 and 0.008 through F > T, until its graze probe looked for F's own
    # closest approach instead of the interpolant's).
    assert c.gross == 0, c
    assert c.depth_p99 < DEPTH_P99, c
    assert c.depth_max < DEPTH_MAX, c
    assert c.normal_p99_deg is not None and c.normal_p99_deg < NORMAL_P99, c


@pytest.mark.parametrize(
    "render, fails",
    [
        # without the true-field polish the interpolant's root is off by 4.5e-5 .. 3.2e-4
        ({"method": "grid", "refine_iters": 0, "grid": {"no_miss": False}}, "depth_p99"),
        # 4 cells along the box: every case loses pixels (measured 10 .. 89 gross; at 8 cells
        # soft and wyvill without noise and blinn with it keep every pixel)
        ({"method": "grid", "grid": {"resolution": 4, "no_miss": False}}, "gross"),
        # 16 march steps across the box step over rims (measured 2 .. 26 gross)
        ({"method": "march", "march": {"steps": 16}}, "gross"),
    ],
    ids=["refine-off", "coarse-grid", "coarse-march"],
)
def test_tolerances_fail_on_degraded_settings(renderer, render, fails):
    """The tolerances above can fail: each degraded setting breaks its bound on every case."""
    for falloff in FALLOFFS:
        for noise in (False, True):
            c = _falloff_errors(renderer, falloff, noise, render)
            if fails == "gross":
                assert c.gross > 0, (falloff, noise, c)
            else:
                assert c.depth_p99 >= DEPTH_P99, (falloff, noise, c)


def one_sphere(center=(0.0, 0.0, 0.0), w=64, h=48, **cam) -> dict:
    return {
        "mesh": {"vertices": [list(center)], "radius": 1.0},
        "field": {"falloff": "soft", "threshold": 0.125},  # (1 - q)^3 = 1/8: q = 1/2
        "camera": {
            "position": [0, 0, 5],
            "look_at": [0, 0, 0],
            "fov_y_deg": 30,
            "width": w,
            "height": h,
            **cam,
        },
    }


def test_row_zero_is_the_top_and_columns_run_left_to_right(renderer):
    up = renderer.render(make(one_sphere((0.0, 0.9, 0.0))))
    rows = np.nonzero(up.channels["A"].any(axis=1))[0]
    assert rows.mean() < 24  # the sphere above the axis is in the upper rows
    right = renderer.render(make(one_sphere((0.9, 0.0, 0.0))))
    cols = np.nonzero(right.channels["A"].any(axis=0))[0]
    assert cols.mean() > 32


def test_pixel_centres_and_depth_along_the_view_axis(renderer):
    # odd width and height: the central pixel's centre is exactly on the optical axis
    f = renderer.render(make(one_sphere(w=65, h=49), channels=["T", "P"]))
    # the sphere is symmetric about the axis: coverage is mirror-symmetric about the centre
    a = f.channels["A"]
    assert np.array_equal(a, a[::-1, :]) and np.array_equal(a, a[:, ::-1])
    r = np.sqrt(0.5)
    assert abs(f.channels["Z"][24, 32] - (5 - r)) < 1e-5
    assert abs(f.channels["T"][24, 32] - (5 - r)) < 1e-5
    # off-axis: Z = t * dot(d, f) < t
    j, i = np.nonzero(a)
    k = np.argmax(np.abs(i - 32) + np.abs(j - 24))
    assert f.channels["Z"][j[k], i[k]] < f.channels["T"][j[k], i[k]]
    # P = position + t d lies on the sphere of radius sqrt(1/2)
    p = np.stack([f.channels[f"P.{c}"] for c in "XYZ"], -1)[a > 0]
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), r, atol=1e-5)


def test_background_is_documented_constant(renderer):
    scene = make(one_sphere(), z_background=1e10)
    f = renderer.render(scene)
    miss = f.channels["A"] == 0
    assert miss.any()
    assert np.all(f.channels["Z"][miss] == np.float32(1e10))
    assert np.all(f.channels["R"][miss] == 0)


@pytest.mark.parametrize("method", ["grid", "march"])
def test_camera_inside_sees_the_inside(renderer, method):
    doc = one_sphere(w=32, h=24)
    doc["camera"].update(position=[0.1, 0.0, 0.2], look_at=[0.1, 0.0, -1.0])
    f = renderer.render(make(doc, method=method))
    assert f.channels["A"].min() == 1.0
    ref = render_reference(make(doc))
    np.testing.assert_allclose(f.channels["Z"], ref.depth, atol=1e-4)


def test_weak_vertices_surface_between_them_is_found(renderer):
    """Each vertex alone stays below T, and F at each vertex stays below T; the surface rises
    between them. A front that stopped where corners fall below T would miss it."""
    doc = {
        "mesh": {"vertices": [[-0.15, 0, 0], [0.15, 0, 0]], "radius": 1.0, "strength": 0.5},
        "field": {"falloff": "soft", "threshold": 0.9},
        "camera": {
            "position": [0, 0, 2],
            "look_at": [0, 0, 0],
            "fov_y_deg": 20,
            "width": 64,
            "height": 48,
        },
    }
    scene = make(doc)
    from isomarch.server.render.reference import field_value

    assert np.all(field_value(np.array([[-0.15, 0, 0], [0.15, 0, 0]]), scene) < 0.9)
    assert field_value(np.array([[0.0, 0, 0]]), scene)[0] > 0.9
    # The lens is ~0.1 across, in supports 2.3 wide: the tightened box must shrink to the
    # lens, so that even resolution 32 gives cells small against it.
    prep, grid = renderer.prepare_grid(make(doc, grid={"resolution": 32}))
    assert grid is not None and grid.kept.shape[0] > 0
    assert float(np.max(prep.box_hi)) < 0.5, prep.box_hi
    for res in (32, 160, 640):
        s = make(doc, grid={"resolution": res})
        f = renderer.render(s)
        ref = render_reference(s)
        assert ref.hit.sum() > 20
        c = compare(f, ref, scene_size(s))
        assert c.misses <= 0.02 * ref.hit.sum(), (res, c)
    # The vertex-seeded front: at fine cells the bound over a vertex's own brick stays below T,
    # so it never spreads and the whole lens is lost (why the octree front is the default).
    s = make(doc, grid={"resolution": 640, "front": "vertex"})
    assert renderer.render(s).channels["A"].sum() == 0


def test_translation_far_from_origin_keeps_relative_accuracy(renderer):
    base = falloff_doc("soft", True)
    errs = []
    for off in (0.0, 1e5, 1e7):
        doc = {
            **base,
            "mesh": {
                **base["mesh"],
                "vertices": [
                    [x + off, y - off / 3, z + off / 2] for x, y, z in base["mesh"]["vertices"]
                ],
            },
            "camera": {
                **base["camera"],
                "position": [0.3 + off, 0.4 - off / 3, 4 + off / 2],
                "look_at": [off, 0.1 - off / 3, off / 2],
            },
        }
        s = make(doc)
        f = renderer.render(s)
        ref = render_reference(s)
        errs.append(compare(f, ref, scene_size(s)))
    base_err = errs[0]
    for c in errs[1:]:
        assert c.coverage_disagree <= max(2 * base_err.coverage_disagree, 0.005), c
        assert c.depth_p99 <= max(2 * base_err.depth_p99, 2e-5), (c, base_err)


def test_no_surface_gives_an_empty_frame(renderer):
    doc = one_sphere()
    doc["field"]["threshold"] = 1.5  # soft k <= 1: F < T everywhere
    f = renderer.render(make(doc))
    assert f.channels["A"].max() == 0
    assert f.stats["corners_evaluated"] == 0


def test_singular_field_has_no_nan_or_inf(renderer):
    doc = {
        "mesh": {
            "vertices": [[0, 0, 0], [0, 0, 0], [0.3, 0, 0]],
            "radius": 0.1,
            "strength": [1.0, 1.0, 1e-3],
        },
        "field": {"falloff": "inverse_square", "threshold": 1.0},
        "camera": {
            "position": [0.05, 0.02, 1.0],
            "look_at": [0, 0, 0],
            "fov_y_deg": 40,
            "width": 48,
            "height": 36,
        },
        "render": {"channels": ["N", "P", "T", "cost"]},
    }
    for method in ("grid", "march"):
        f = renderer.render(make(doc, method=method))
        assert f.channels["A"].sum() > 10
        for name, arr in f.channels.items():
            assert np.all(np.isfinite(arr)), name


def test_cancel_stops_the_render(renderer):
    with pytest.raises(RenderCancelled):
        renderer.render(make(small(MINIMAL)), cancel=lambda: True)


def test_a_cancel_mid_render_stops_it_within_a_launch(renderer, monkeypatch):
    """Kernel launches return at once: a loop that polled between enqueues would have queued
    every band before its first poll and never seen a cancel that comes mid-render. The march
    method polls the hook once per band of BAND_PIXELS // width rows, before that band's launch,
    with one band in flight: at poll k, k - 1 bands are launched and all but the last done."""
    import pyopencl as cl
    from isomarch.server.render.spec import KernelSpec
    from isomarch.server.render.trace import BAND_PIXELS

    doc = {**MINIMAL, "camera": {**MINIMAL["camera"], "width": 1280, "height": 960}}
    scene = make(doc, method="march", march={"steps": 200})
    band = make({**doc, "camera": {**doc["camera"], "height": 51}}, method="march",
                march={"steps": 200})
    before = renderer.render(band)  # builds the program the full frame uses too
    rows = BAND_PIXELS // 1280
    bands = -(-960 // rows)
    assert rows == 51 and bands == 19

    built = renderer.programs.get(KernelSpec.for_scene(scene))
    launch = built.kernels["im_render_march"]
    launches: list[cl.Event] = []

    def counted(*args, **kw):
        ev = launch(*args, **kw)
        launches.append(ev)
        return ev

    monkeypatch.setitem(built.kernels, "im_render_march", counted)

    def done(ev: cl.Event) -> bool:
        return ev.command_execution_status == cl.command_execution_status.COMPLETE

    cancel_at = 3  # the hook says cancel from its 3rd poll on: bands 1 and 2 are launched
    polls: list[tuple[int, bool]] = []  # per poll: bands launched, all but the last one done

    def cancel() -> bool:
        polls.append((len(launches), all(done(ev) for ev in launches[:-1])))
        return len(polls) >= cancel_at

    with pytest.raises(RenderCancelled):
        renderer.render(scene, cancel=cancel)
    assert polls == [(k, True) for k in range(cancel_at)], polls  # stopped at the first True
    assert len(launches) == cancel_at - 1 < bands  # the rest of the frame was never launched
    assert all(done(ev) for ev in launches)  # and nothing of it is left on the queue

    launches.clear()
    after = renderer.render(band)  # the next render works, and draws what it drew before
    assert len(launches) == 1
    assert before.channels.keys() == after.channels.keys()
    for name, arr in before.channels.items():
        assert np.array_equal(arr, after.channels[name], equal_nan=True), name

    # uncancelled, the hook is polled once per band, each before that band's launch
    launched_at_poll: list[int] = []

    def never() -> bool:
        launched_at_poll.append(len(launches))
        return False

    launches.clear()
    renderer.render(scene, cancel=never)
    assert launched_at_poll == list(range(bands)) and len(launches) == bands


@pytest.mark.parametrize("front", ["octree", "vertex"])
def test_front_keeps_every_brick_the_dense_grid_finds_alive(renderer, front):
    """Dense float64 corners on the same lattice: every brick with a sign change (by a margin
    beyond float32 rounding) must be in the front's table."""
    from isomarch.server.render.reference import field_value

    rng = np.random.default_rng(11)
    doc = {
        "mesh": {
            "vertices": rng.uniform(-1, 1, (30, 3)).tolist(),
            "radius": rng.uniform(0.15, 0.4, 30).tolist(),
            "strength": rng.uniform(0.3, 1.0, 30).tolist(),
        },
        "field": {
            "falloff": "wyvill",
            "threshold": 0.4,
            "noise": {"amplitude": 0.3, "frequency": 3.0},
        },
        "camera": MINIMAL["camera"],
        "render": {"grid": {"resolution": 48, "front": front}},
    }
    scene = Scene.model_validate(doc)
    prep, grid = renderer.prepare_grid(scene)
    lat = grid.lattice
    c = lat.cells
    idx = np.stack(np.meshgrid(*(np.arange(n + 1) for n in c), indexing="ij"), -1).reshape(-1, 3)
    g = field_value(idx * lat.cell + prep.origin, scene).reshape(c[0] + 1, c[1] + 1, c[2] + 1)
    g -= scene.field.threshold
    b = lat.brick
    missing = 0
    for bx in range(lat.bricks[0]):
        for by in range(lat.bricks[1]):
            for bz in range(lat.bricks[2]):
                blk = g[bx * b : bx * b + b + 1, by * b : by * b + b + 1, bz * b : bz * b + b + 1]
                if blk.max() > 1e-5 and blk.min() < -1e-5 and grid.table[bz, by, bx] < 0:
                    missing += 1
    assert missing == 0
    # and it evaluated fewer corners than the dense grid
    assert grid.kept.shape[0] < np.prod(lat.bricks)


def test_coarse_occupancy_matches_its_bricks():
    """Each coarse cell is 0 when all of its bricks (cut at the grid's edge) are outside, 1
    when all are inside, else 2; checked against a brute-force reading of random tables."""
    from isomarch.server.render.grid import coarse_occupancy
    from isomarch.server.render.spec import COARSE, SLOT_INSIDE, SLOT_OUTSIDE

    rng = np.random.default_rng(3)
    for shape in [(5, 9, 13), (8, 8, 8), (1, 2, 3)]:
        # mostly uniform blocks, a few stored slots
        table = np.where(rng.random(shape) < 0.5, SLOT_OUTSIDE, SLOT_INSIDE).astype(np.int32)
        table[rng.random(shape) < 0.05] = 7
        table[: shape[0] // 2] = SLOT_OUTSIDE
        occ = coarse_occupancy(table)
        assert occ.shape == tuple(-(-n // COARSE) for n in shape)
        for idx in np.ndindex(*occ.shape):
            blk = table[tuple(slice(i * COARSE, (i + 1) * COARSE) for i in idx)]
            want = 0 if (blk == SLOT_OUTSIDE).all() else 1 if (blk == SLOT_INSIDE).all() else 2
            assert occ[idx] == want, (shape, idx)


def test_camera_deep_inside_a_coarse_inside_cell(renderer):
    """A camera deep inside a large ball starts in coarse cells whose bricks are all inside:
    it must still see the inside of the surface (the side it carries is 'inside' from the
    start), at the reference's depth."""
    doc = one_sphere(w=32, h=24)
    doc["mesh"]["radius"] = 4.0
    doc["camera"].update(position=[0.1, 0.0, 0.2], look_at=[0.1, 0.0, -1.0])
    doc["render"] = {"grid": {"resolution": 320}}
    scene = make(doc)
    _, grid = renderer.prepare_grid(scene)
    assert (grid.coarse == 1).any() and (grid.coarse == 2).any()
    f = renderer.render(scene)
    assert f.channels["A"].min() == 1.0
    ref = render_reference(scene)
    np.testing.assert_allclose(f.channels["Z"], ref.depth, atol=1e-4)
