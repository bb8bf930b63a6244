"""render.method 'auto': the grid or segment tracing by a cost model, never march, said why."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from isomarch.server.render import auto
from isomarch.server.render.estimate import estimate
from isomarch.server.render.prep import prepare_field
from isomarch.server.render.scene import Scene

from .helpers import MINIMAL


def _cloud(n: int, width: int, height: int, falloff: str = "soft", seed: int = 2) -> Scene:
    """The grid benchmark's cloud (bench/scenes_grid.py): n vertices in a ball of radius 2,
    radii about 1.5x the mean spacing for the soft falloff."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pos = d * 2.0 * rng.uniform(0, 1, (n, 1)) ** (1 / 3)
    spacing = 2.0 * (4.0 / 3.0 * np.pi / n) ** (1 / 3)
    radius = 1.5 * spacing if falloff == "soft" else 0.05
    threshold = 0.3 if falloff == "soft" else 1.0
    return Scene.model_validate({
        "mesh": {"vertices": pos.tolist(), "radius": radius},
        "field": {"falloff": falloff, "threshold": threshold},
        "camera": {"position": [1.5, 2.0, 7.5], "look_at": [0, 0, 0], "fov_y_deg": 40,
                   "width": width, "height": height},
        "render": {"method": "auto"},
    })


def _choice(scene: Scene) -> auto.Choice:
    return auto.choose(scene, prepare_field(scene))


def test_a_method_set_in_the_scene_is_kept() -> None:
    for method in ("grid", "march", "segment"):
        scene = Scene.model_validate({**copy.deepcopy(MINIMAL), "render": {"method": method}})
        resolved, choice = auto.resolve(scene, prepare_field(scene))
        assert resolved is scene and choice.method == method and choice.reason == "set"


def test_auto_never_picks_march_and_says_why() -> None:
    for n, size in ((2, (16, 9)), (2, (1280, 720)), (20_000, (40, 22)), (300, (640, 360))):
        choice = _choice(_cloud(n, *size))
        assert choice.method in ("grid", "segment")
        assert choice.reason.startswith(choice.method + ":")
        assert f"{choice.features['rays']:.0f} rays" in choice.reason


def test_more_rays_favour_the_grid() -> None:
    """The grid's preparation is paid once per frame, segment tracing pays per ray: the
    predicted ratio segment / grid grows with the image on one scene."""
    ratios = [_choice(_cloud(1000, w, h)).ratio
              for w, h in ((40, 22), (160, 90), (640, 360), (1280, 720))]
    assert ratios == sorted(ratios) and ratios[-1] > ratios[0]


def test_a_production_frame_goes_to_the_grid() -> None:
    assert _choice(_cloud(1000, 1280, 720)).method == "grid"
    assert _choice(_minimal(1280, 720)).method == "grid"


def _minimal(width: int, height: int) -> Scene:
    doc = copy.deepcopy(MINIMAL)
    doc["camera"].update(width=width, height=height)
    doc["render"] = {"method": "auto"}
    return Scene.model_validate(doc)


def test_inverse_square_goes_to_the_grid_at_every_size() -> None:
    """Every inverse_square vertex reaches every point: a segment step sums them all."""
    for w, h in ((16, 9), (160, 90), (1280, 720)):
        c = _choice(_cloud(1000, w, h, falloff="inverse_square"))
        assert c.features["terms"] == pytest.approx(1000)
        assert c.method == "grid", c.reason


def test_a_thumbnail_of_a_cheap_field_goes_to_segment_tracing() -> None:
    """Where the field is cheap and the rays few, the grid's preparation is what costs."""
    doc = copy.deepcopy(MINIMAL)
    doc["field"].pop("noise")
    doc["camera"].update(width=64, height=36)
    doc["render"] = {"method": "auto"}
    c = _choice(Scene.model_validate(doc))
    assert c.method == "segment", c.reason


def test_the_estimate_and_the_renderer_agree(renderer) -> None:
    for n, size in ((20_000, (60, 34)), (300, (320, 180))):
        scene = _cloud(n, *size)
        est = estimate(scene)
        frame = renderer.render(scene, field=est.field)
        assert frame.stats["method"] == est.method == est.kernel_spec.method
        assert frame.stats["method_reason"] == est.method_reason
        assert est.method_reason.startswith(est.method + ":")


def test_auto_renders_what_its_method_renders(renderer) -> None:
    scene = _cloud(300, 96, 54)
    frame = renderer.render(scene)
    method = frame.stats["method"]
    explicit = scene.with_method(method)
    same = renderer.render(explicit)
    assert "method_reason" not in same.stats
    for name, arr in frame.channels.items():
        np.testing.assert_array_equal(arr, same.channels[name], err_msg=name)


def test_fit_recovers_the_model_of_exact_ratios() -> None:
    rng = np.random.default_rng(5)
    rows = [
        {"rays": float(r), "terms": float(t), "vertices": float(n), "resolution": float(res)}
        for r, t, n, res in zip(
            rng.integers(500, 10**6, 40), rng.uniform(1, 50, 40), rng.integers(2, 10**5, 40),
            rng.choice([20, 40, 80, 160], 40),
        )
    ]
    truth = (-1.5, 0.2, 0.3, -0.05, 0.1)
    got = auto.fit(rows, [auto.predict(f, truth) for f in rows])
    assert got == pytest.approx(truth, abs=1e-9)
