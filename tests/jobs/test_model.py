"""The job document: RFC 7396 merge patches, animate tracks, and per-frame validation."""

from __future__ import annotations

import copy

import pytest
from isomarch.server.jobs.model import FrameInvalid, JobDocument, frame_scenes, merge_patch
from pydantic import ValidationError

from .conftest import scene

# RFC 7396, appendix A: (target, patch, result)
RFC7396_EXAMPLES = [
    ({"a": "b"}, {"a": "c"}, {"a": "c"}),
    ({"a": "b"}, {"b": "c"}, {"a": "b", "b": "c"}),
    ({"a": "b"}, {"a": None}, {}),
    ({"a": "b", "b": "c"}, {"a": None}, {"b": "c"}),
    ({"a": ["b"]}, {"a": "c"}, {"a": "c"}),
    ({"a": "c"}, {"a": ["b"]}, {"a": ["b"]}),
    ({"a": {"b": "c"}}, {"a": {"b": "d", "c": None}}, {"a": {"b": "d"}}),
    ({"a": [{"b": "c"}]}, {"a": [1]}, {"a": [1]}),
    (["a", "b"], ["c", "d"], ["c", "d"]),
    ({"a": "b"}, ["c"], ["c"]),
    ({"a": "foo"}, None, None),
    ({"a": "foo"}, "bar", "bar"),
    ({"e": None}, {"a": 1}, {"e": None, "a": 1}),
    ([1, 2], {"a": "b", "c": None}, {"a": "b"}),
    ({}, {"a": {"bb": {"ccc": None}}}, {"a": {"bb": {}}}),
]


@pytest.mark.parametrize(("target", "patch", "result"), RFC7396_EXAMPLES)
def test_merge_patch_follows_rfc7396_appendix_a(target, patch, result) -> None:
    before = (copy.deepcopy(target), copy.deepcopy(patch))
    assert merge_patch(target, patch) == result
    assert (target, patch) == before  # neither argument is modified


def test_merge_patch_result_shares_nothing_with_its_inputs() -> None:
    target = {"a": {"b": [1, 2]}}
    patch = {"c": {"d": [3]}}
    out = merge_patch(target, patch)
    out["a"]["b"].append(9)
    out["c"]["d"].append(9)
    assert target == {"a": {"b": [1, 2]}} and patch == {"c": {"d": [3]}}


def _job(**fields) -> JobDocument:
    return JobDocument.model_validate({"scene": scene(), **fields})


def test_a_float_track_moves_linearly_whatever_the_json_number_type() -> None:
    # [-1, 0, 4] is how JavaScript writes [-1.0, 0.0, 4.0]: a camera position is a float
    # member, so it must not be rounded to integers
    doc = _job(
        animate={
            "count": 5,
            "tracks": [{"path": "/camera/position", "from": [-1, 0, 4], "to": [1, 0, 2]}],
        }
    )
    got = [d["camera"]["position"] for d in doc.frame_documents()]
    assert got == [[-1 + 0.5 * k, 0.0, 4 - 0.5 * k] for k in range(5)]
    assert all(isinstance(v, float) for p in got for v in p)


def test_a_scalar_float_track_with_integer_ends_keeps_fractions() -> None:
    track = {"path": "/camera/fov_y_deg", "from": 30, "to": 31}
    doc = _job(animate={"count": 3, "tracks": [track]})
    assert [d["camera"]["fov_y_deg"] for d in doc.frame_documents()] == [30.0, 30.5, 31.0]


def test_an_integer_member_gets_integers_rounded_half_up() -> None:
    doc = _job(
        animate={
            "count": 4,
            "tracks": [
                {"path": "/camera/width", "from": 32, "to": 35},
                {"path": "/field/noise/octaves", "from": 1.0, "to": 2.0},
            ],
        }
    )
    docs = doc.frame_documents()
    widths = [d["camera"]["width"] for d in docs]
    octaves = [d["field"]["noise"]["octaves"] for d in docs]
    assert widths == [32, 33, 34, 35] and all(type(w) is int for w in widths)
    # 1, 1.333, 1.667, 2 -> half up
    assert octaves == [1, 1, 2, 2] and all(type(o) is int for o in octaves)
    # and every frame validates strictly (an int member would refuse 33.0)
    assert [s.camera.width for s in frame_scenes(doc)] == widths


def test_one_frame_animation_takes_the_from_value() -> None:
    track = {"path": "/field/threshold", "from": 0.2, "to": 0.9}
    doc = _job(animate={"count": 1, "tracks": [track]})
    assert [d["field"]["threshold"] for d in doc.frame_documents()] == [0.2]


def test_tracks_reject_mismatched_shapes_and_bad_pointers() -> None:
    for track in (
        {"path": "/camera/position", "from": [0, 0, 1], "to": [0, 1]},
        {"path": "/camera/position", "from": [0, 0, 1], "to": 3},
        {"path": "/field/threshold", "from": True, "to": 1},
        {"path": "camera/position", "from": 1, "to": 2},
        {"path": "/", "from": 1, "to": 2},
    ):
        with pytest.raises(ValidationError):
            _job(animate={"count": 2, "tracks": [track]})


def test_frames_and_animate_together_hand_written_patch_wins() -> None:
    doc = _job(
        animate={
            "count": 3,
            "tracks": [
                {"path": "/field/threshold", "from": 0.2, "to": 0.4},
                {"path": "/field/noise/offset", "from": [0, 0, 0], "to": [2, 0, 0]},
            ],
        },
        frames=[{}, {"field": {"threshold": 0.9}}, {"field": {"noise": None}}],
    )
    docs = doc.frame_documents()
    assert [d["field"]["threshold"] for d in docs] == [0.2, 0.9, 0.4]
    assert docs[0]["field"]["noise"]["offset"] == [0.0, 0.0, 0.0]
    assert docs[1]["field"]["noise"]["offset"] == [1.0, 0.0, 0.0]
    assert "noise" not in docs[2]["field"]  # a null in the frame's patch deletes the member
    assert docs[1]["field"]["noise"]["amplitude"] == 0.2  # the rest of the scene is kept


def test_frames_only_each_patch_merges_onto_the_scene() -> None:
    doc = _job(frames=[{}, {"camera": {"width": 40}}, {"render": {"grid": {"resolution": 20}}}])
    docs = doc.frame_documents()
    assert docs[0] == scene()
    assert docs[1]["camera"] == {**scene()["camera"], "width": 40}
    assert docs[2]["render"]["grid"] == {"resolution": 20}
    assert doc.frame_count == 3 and len(doc.patches()) == 3


@pytest.mark.parametrize(
    "fields",
    [
        {},  # neither frames nor animate
        {"frames": []},
        {"frames": [{}, {}], "animate": {"count": 3}},  # counts disagree
        {"frames": [{}], "priority": 101},
        {"frames": [{}], "nope": 1},
    ],
)
def test_bad_documents_are_refused(fields) -> None:
    with pytest.raises(ValidationError):
        _job(**fields)


def test_frame_scenes_names_the_first_bad_frame() -> None:
    doc = _job(frames=[{}, {}, {"camera": {"width": 0}}, {"camera": {"fov_y_deg": 500}}])
    with pytest.raises(FrameInvalid) as info:
        frame_scenes(doc)
    assert info.value.frame == 2
    assert "frame 2" in str(info.value) and "camera.width" in str(info.value)


def test_frame_scenes_validates_strictly_like_the_render_endpoint() -> None:
    doc = _job(frames=[{}, {"camera": {"height": 24.5}}])
    with pytest.raises(FrameInvalid) as info:
        frame_scenes(doc)
    assert info.value.frame == 1


def test_frame_scenes_gives_every_frame_in_order() -> None:
    doc = _job(animate={"count": 4, "tracks": [{"path": "/camera/height", "from": 24, "to": 30}]})
    assert [s.camera.height for s in frame_scenes(doc)] == [24, 26, 28, 30]


# -- issue 13 point 2: a document at the edge of the number range is refused, never a crash
def test_a_track_pointer_is_bounded_in_depth() -> None:
    from isomarch.server.jobs.model import MAX_POINTER_DEPTH

    with pytest.raises(ValidationError) as info:
        _job(animate={"count": 2, "tracks": [{"path": "/a" * 5000, "from": 0, "to": 1}]})
    (err,) = info.value.errors()
    assert err["loc"] == ("animate", "tracks", 0, "path")
    assert err["type"] == "pointer_too_deep" and err["ctx"]["max_length"] == MAX_POINTER_DEPTH
    # one token under the limit is no scene member: refused at the track, naming the members
    with pytest.raises(ValidationError) as info:
        _job(animate={"count": 2, "tracks": [
            {"path": "/a" * MAX_POINTER_DEPTH, "from": 0, "to": 1}]})
    (err,) = info.value.errors()
    assert err["loc"] == ("animate", "tracks", 0, "path")
    assert err["type"] == "unknown_member"


@pytest.mark.parametrize(
    "end",
    [float("nan"), float("inf"), -float("inf"), [0.0, float("nan"), 1.0], 10**400],
    ids=["nan", "inf", "-inf", "nan-in-an-array", "int-of-401-digits"],
)
def test_track_ends_must_be_finite_numbers(end) -> None:
    start = [0.0, 0.0, 1.0] if isinstance(end, list) else 1.0
    with pytest.raises(ValidationError) as info:
        _job(animate={"count": 3, "tracks": [{"path": "/camera/position", "from": start,
                                              "to": end}]})
    (err,) = info.value.errors()
    assert err["loc"] == ("animate", "tracks", 0, "to") and err["type"] == "finite_number"


def test_a_track_across_the_whole_float_range_stays_finite_and_in_order() -> None:
    track = {"path": "/render/z_background", "from": -1.7e308, "to": 1.7e308}
    doc = _job(animate={"count": 5, "tracks": [track]})
    got = [d["render"]["z_background"] for d in doc.frame_documents()]
    assert got[0] == -1.7e308 and got[-1] == 1.7e308 and got[2] == 0.0
    assert got == sorted(got)
    assert [s.render.z_background for s in frame_scenes(doc)] == got
    # an integer member: huge but finite integers, which the scene model refuses with its bound
    doc = _job(animate={"count": 3, "tracks": [{**track, "path": "/camera/width"}]})
    widths = [d["camera"]["width"] for d in doc.frame_documents()]
    assert all(type(w) is int for w in widths) and widths[1] == 0
    with pytest.raises(FrameInvalid) as info:
        frame_scenes(doc)
    assert info.value.frame == 0 and "camera.width" in str(info.value)


# -- issue 13 point 1: the scene validated once, each frame's patch against it
def _whole(scene_doc, patch):
    """What validating the frame's whole scene says: its scene, or the error's first loc."""
    import json

    from isomarch.server.render.scene import Scene

    try:
        return Scene.model_validate_json(json.dumps(merge_patch(scene_doc, patch)), strict=True)
    except ValidationError as exc:
        return exc.errors()[0]["loc"]


EQUIVALENCE_CASES = {
    "nothing": ({}, {}),
    "camera": ({}, {"camera": {"position": [1, 0, 4]}}),
    "camera-bad": ({}, {"camera": {"position": [0, 0, 0]}}),  # look_at == position
    "camera-replaced-by-a-number": ({}, {"camera": 5}),
    "radius": ({}, {"mesh": {"radius": 0.5}}),
    "radius-bad": ({}, {"mesh": {"radius": -1}}),
    "radius-list": ({}, {"mesh": {"radius": [0.5, 0.6]}}),
    "radius-list-too-short": ({}, {"mesh": {"radius": [0.5]}}),
    "radius-list-in-the-scene": ({"mesh.radius": [0.5, 0.6]}, {"mesh": {"strength": 2}}),
    "strength-int": ({}, {"mesh": {"strength": 2}}),
    "strength-string": ({}, {"mesh": {"strength": "2"}}),
    "mesh-unknown-member": ({}, {"mesh": {"colour": 1}}),
    "vertices": ({}, {"mesh": {"vertices": [[0, 0, 0]]}}),
    "vertices-out-of-range": ({}, {"mesh": {"vertices": [[1e9, 0, 0]]}}),
    "mesh-deleted": ({}, {"mesh": None}),
    "render-deleted": ({"render": {"method": "march"}}, {"render": None}),
    "render-method": ({}, {"render": {"method": "march", "channels": ["T", "N", "T"]}}),
    "render-bad": ({}, {"render": {"method": "nope"}}),
    "unknown-section": ({}, {"lights": {}}),
    "unknown-section-deleted": ({"lights": {}}, {"lights": None}),
    "unknown-section-in-the-scene": ({"lights": {}}, {}),
    "scene-without-camera-frames-give-it": (
        {"camera": None},
        {"camera": {"position": [0, 0, 4], "look_at": [0, 0, 0], "fov_y_deg": 40,
                    "width": 32, "height": 24}},
    ),
    "scene-bad-camera-patched-good": ({"camera.width": 0}, {"camera": {"width": 8}}),
    "scene-bad-camera-left-bad": ({"camera.width": 0}, {"mesh": {"radius": 0.5}}),
    "noise-deleted": ({}, {"field": {"noise": None}}),
    "height-float": ({}, {"camera": {"height": 24.5}}),
}


@pytest.mark.parametrize(("changes", "patch"), EQUIVALENCE_CASES.values(),
                         ids=EQUIVALENCE_CASES.keys())
def test_checking_a_patch_against_the_scene_is_validating_the_whole_frame(changes, patch) -> None:
    """FrameChecker validates only the sections a patch changes; its verdict, scene and error
    are those of validating the frame's whole scene, as submission did before."""
    from isomarch.server.jobs.model import FrameChecker

    doc = scene()
    for path, value in changes.items():
        *head, last = path.split(".")
        node = doc
        for key in head:
            node = node[key]
        if value is None:
            node.pop(last)
        else:
            node[last] = value
    want = _whole(doc, patch)
    try:
        got = FrameChecker(doc).check(3, patch).scene
    except FrameInvalid as exc:
        assert exc.frame == 3
        assert exc.error.errors()[0]["loc"] == want
        return
    assert not isinstance(want, tuple), f"whole validation refuses it at {want}"
    assert got.model_dump() == want.model_dump()


def test_frames_share_the_scene_sections_their_patches_leave_alone() -> None:
    from isomarch.server.jobs.model import check_frames

    doc = _job(animate={"count": 3, "tracks": [
        {"path": "/camera/position", "from": [0, 0, 4], "to": [1, 0, 4]},
        {"path": "/mesh/radius", "from": 0.7, "to": 0.8}]})
    frames = list(check_frames(doc))
    assert frames[0].scene.field is frames[1].scene.field is frames[2].scene.field
    # the radius changes, the vertices are the scene's own objects
    assert frames[0].scene.mesh.vertices is frames[2].scene.mesh.vertices
    assert [f.scene.mesh.radius for f in frames] == [0.7, 0.75, 0.8]
    assert len({f.cost_key for f in frames}) == 3
    assert frames[1].patch == '{"camera":{"position":[0.5,0.0,4.0]},"mesh":{"radius":0.75}}'


def test_the_work_of_checking_frames_is_bounded() -> None:
    from isomarch.server.jobs.model import WorkLimit, check_frames

    doc = _job(frames=[{"mesh": {"vertices": [[0.1 * k, 0, 0]] * 50}} for k in range(20)])
    with pytest.raises(WorkLimit) as info:
        list(check_frames(doc, budget=10_000))
    assert info.value.limit == 10_000 and 0 < info.value.frame < 20
    assert len(list(check_frames(doc, budget=100_000))) == 20
