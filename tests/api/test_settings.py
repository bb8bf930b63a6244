"""Settings: defaults, ISOMARCH_* variables over a settings file, validation at start-up."""

from __future__ import annotations

from pathlib import Path

import pytest
from isomarch.server.settings import Settings, SettingsFileError
from pydantic import ValidationError


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for name in list(os.environ):
        if name.startswith("ISOMARCH_"):
            monkeypatch.delenv(name)


def test_embedded_defaults() -> None:
    s = Settings()
    assert s.devices == ["pocl"] and s.token is None
    assert s.host == "127.0.0.1" and s.port == 8000
    assert s.max_pixels > 0 and s.queue_size >= 0


def test_environment_over_file_over_defaults(tmp_path: Path, monkeypatch) -> None:
    f = tmp_path / "isomarch.toml"
    f.write_text('max_pixels = 1000\nqueue_size = 3\ndevices = ["cuda"]\n')
    monkeypatch.setenv("ISOMARCH_QUEUE_SIZE", "5")
    s = Settings(settings_file=f)
    assert (s.max_pixels, s.queue_size, s.devices) == (1000, 5, ["cuda"])
    assert Settings(settings_file=f, queue_size=7).queue_size == 7


def test_settings_file_from_the_environment(tmp_path: Path, monkeypatch) -> None:
    f = tmp_path / "isomarch.json"
    f.write_text('{"max_vertices": 12}')
    monkeypatch.setenv("ISOMARCH_SETTINGS_FILE", str(f))
    assert Settings().max_vertices == 12


def test_yaml_settings_file(tmp_path: Path) -> None:
    f = tmp_path / "isomarch.yaml"
    f.write_text("render_timeout_s: 2.5\ntoken: a-long-enough-token\n")
    s = Settings(settings_file=f)
    assert s.render_timeout_s == 2.5
    assert s.token is not None and s.token.get_secret_value() == "a-long-enough-token"
    assert "a-long-enough-token" not in repr(s)


def test_devices_are_comma_separated_in_the_environment(monkeypatch) -> None:
    monkeypatch.setenv("ISOMARCH_DEVICES", "pocl, nvidia")
    assert Settings().devices == ["pocl", "nvidia"]


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("ISOMARCH_MAX_PIXELS", "0"),
        ("ISOMARCH_MAX_PIXELS", "lots"),
        ("ISOMARCH_PORT", "70000"),
        ("ISOMARCH_RENDER_TIMEOUT_S", "-1"),
        ("ISOMARCH_QUEUE_SIZE", "-1"),
        ("ISOMARCH_TOKEN", "short"),
        ("ISOMARCH_DEVICES", ""),
        ("ISOMARCH_LOG_LEVEL", "chatty"),
    ],
)
def test_bad_values_are_refused_by_name(monkeypatch, name: str, value: str) -> None:
    monkeypatch.setenv(name, value)
    with pytest.raises(ValidationError) as exc:
        Settings()
    field = name.removeprefix("ISOMARCH_").lower()
    assert field in {str(e["loc"][0]) for e in exc.value.errors()}


def test_unknown_keys_in_a_file_are_refused(tmp_path: Path) -> None:
    f = tmp_path / "isomarch.toml"
    f.write_text("max_pixel = 10\n")
    with pytest.raises(ValidationError, match="max_pixel"):
        Settings(settings_file=f)


def test_inconsistent_limits_are_refused() -> None:
    with pytest.raises(ValidationError, match="max_scene_bytes"):
        Settings(max_body_bytes=100, max_scene_bytes=200)


@pytest.mark.parametrize(
    ("name", "text", "match"),
    [
        ("missing.toml", None, "cannot read"),
        ("bad.toml", "= =", "does not parse"),
        ("bad.yaml", "a: [", "does not parse"),
        ("list.json", "[1, 2]", "mapping"),
        ("settings.ini", "a=1", "extension"),
    ],
)
def test_bad_settings_files(tmp_path: Path, name: str, text: str | None, match: str) -> None:
    f = tmp_path / name
    if text is not None:
        f.write_text(text)
    with pytest.raises(SettingsFileError, match=match):
        Settings(settings_file=f)
