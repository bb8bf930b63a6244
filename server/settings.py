"""Service settings: ``ISOMARCH_*`` environment variables over an optional settings file.

Precedence, highest first: keyword arguments (the CLI's flags), ``ISOMARCH_*`` environment
variables, the settings file (``settings_file``, or ``ISOMARCH_SETTINGS_FILE``; TOML, JSON or
YAML by extension), then the defaults embedded here. Everything is validated when the object is
built, so a bad value stops the service at start-up with the name of the setting, never later
inside a request. Unknown keys in a settings file are errors (a typo must not pass silently).

The limits are what the HTTP layer enforces before any work is queued; the render layer never
sees settings (it takes explicit arguments).
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

PositiveInt = Annotated[int, Field(ge=1)]
PositiveSeconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class SettingsFileError(ValueError):
    """The settings file is missing, unreadable or not a mapping."""


def read_settings_file(path: Path) -> dict[str, Any]:
    """The settings file as a mapping; the format follows the extension (.toml, .json, .yaml)."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SettingsFileError(f"cannot read settings file {path}: {exc.strerror}") from None
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(raw.decode("utf-8"))
        elif suffix == ".json":
            data = json.loads(raw)
        elif suffix in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(raw) or {}
        else:
            raise SettingsFileError(
                f"settings file {path}: unknown extension {suffix!r} (use .toml, .json or .yaml)"
            )
    except (ValueError, UnicodeDecodeError) as exc:
        if isinstance(exc, SettingsFileError):
            raise
        raise SettingsFileError(f"settings file {path} does not parse: {exc}") from None
    except Exception as exc:  # yaml.YAMLError has no common base with ValueError
        raise SettingsFileError(f"settings file {path} does not parse: {exc}") from None
    if not isinstance(data, dict):
        raise SettingsFileError(f"settings file {path} must hold a mapping of setting names")
    return data


class _SettingsFileSource(PydanticBaseSettingsSource):
    """Values from the file named by ``settings_file`` (found in the higher-priority sources)."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False  # unused: __call__ returns the whole mapping

    def __call__(self) -> dict[str, Any]:
        path = self.current_state.get("settings_file")
        if not path:
            return {}
        return read_settings_file(Path(path))


class Settings(BaseSettings):
    """Every knob of the service, with the default that ``make run`` uses."""

    model_config = SettingsConfigDict(
        env_prefix="ISOMARCH_", extra="forbid", validate_default=True, frozen=True
    )

    settings_file: Path | None = Field(
        default=None, description="TOML, JSON or YAML file of settings (below the environment)"
    )

    # -- serving
    host: str = Field(default="127.0.0.1", description="address to listen on")
    port: Annotated[int, Field(ge=0, le=65535)] = 8000
    log_level: str = Field(default="info", pattern="^(critical|error|warning|info|debug)$")
    token: SecretStr | None = Field(
        default=None,
        description="when set, every endpoint but /v1/health needs 'Authorization: Bearer <token>'",
    )

    # -- devices and the render queue
    devices: Annotated[list[str], NoDecode] = Field(
        default=["pocl"],
        description="device selectors (substring of a platform or device name), one renderer "
        "each; comma separated in the environment",
    )
    queue_size: Annotated[int, Field(ge=0)] = Field(
        default=8, description="renders that may wait for a device; beyond it: 503"
    )
    queue_timeout_s: PositiveSeconds = Field(
        default=30.0, description="longest wait for a device before a 503"
    )
    render_timeout_s: PositiveSeconds = Field(
        default=60.0, description="time budget of one render on its device; beyond it: 504"
    )
    render_grace_s: PositiveSeconds = Field(
        default=10.0,
        description="how long a response waits, past the budget, for the kernel in flight to "
        "finish before it answers 504 anyway (the device stays busy until it does)",
    )
    warmup: bool = Field(default=True, description="render a tiny frame at start-up")

    # -- limits, checked before anything is queued
    max_pixels: PositiveInt = Field(default=4_194_304, description="camera.width * camera.height")
    max_vertices: PositiveInt = Field(default=200_000, description="mesh vertices")
    max_grid_cells: PositiveInt = Field(
        default=32_000_000, description="dense grid cells of the grid method"
    )
    max_march_steps: PositiveInt = Field(
        default=65_536, description="render.march.steps of the march method"
    )
    max_sample_rays: PositiveInt = Field(
        default=4_194_304 * 16,
        description="camera.width * camera.height * render.samples^2: the rays an antialiased "
        "frame traces where every pixel is refined (a 4096 x 1024 frame at 4 x 4)",
    )
    max_mesh_file_bytes: PositiveInt = Field(
        default=64 * 1024 * 1024, description="size of an uploaded OBJ/PLY part"
    )
    max_body_bytes: PositiveInt = Field(
        default=80 * 1024 * 1024, description="size of a request body (multipart, all parts)"
    )
    max_scene_bytes: PositiveInt = Field(
        default=16 * 1024 * 1024,
        description="size of the scene document: a JSON body, or the scene part of a multipart",
    )
    max_mesh_upload_bytes: PositiveInt = Field(
        default=256 * 1024 * 1024,
        description="size of one mesh or point file stored with POST /v1/meshes (a particle "
        "cache a job's frames name); beyond it: 413",
    )

    # -- jobs (animations)
    data_dir: Path = Field(
        default_factory=lambda: Path(
            os.environ.get("XDG_DATA_HOME") or Path.home() / ".local/share"
        ) / "isomarch",
        description="the job store (jobs.sqlite3) and, in embedded mode, the frames",
    )
    jobs_mode: Literal["embedded", "farm"] = Field(
        default="embedded",
        description="embedded: in-process workers, one per device; farm: RQ on redis_url, "
        "frames rendered by 'isomarch-server worker' processes",
    )
    redis_url: str | None = Field(
        default=None, description="Redis of the farm (farm mode), e.g. redis://host:6379/0"
    )
    farm_queue: str = Field(
        default="isomarch",
        pattern=r"^[A-Za-z0-9-]{1,64}$",
        description="farm mode: the RQ queue name (one farm per name); workers take it with "
        "'isomarch-server worker --queue'",
    )
    storage_root: Path | None = Field(
        default=None,
        description="where frames are written (shared by every worker in farm mode); "
        "default: <data_dir>/frames",
    )
    max_job_frames: Annotated[int, Field(ge=1, le=100_000)] = Field(
        default=10_000, description="frames one job may hold"
    )
    max_job_expanded_bytes: PositiveInt = Field(
        default=64 * 1024 * 1024,
        description="work bound of one job submission, in bytes of JSON: every frame's patch "
        "(animate tracks expanded), plus each scene section (mesh, field, camera, render) a "
        "frame's patch changes, re-validated for that frame, plus 24 bytes per mesh vertex for "
        "each distinct mesh, field and render settings the grid-cell estimate runs on",
    )
    min_free_disk_bytes: Annotated[int, Field(ge=0)] = Field(
        default=64 * 1024 * 1024,
        description="GET /v1/health says 'degraded' when the disk of the job store or of the "
        "frames has less than this free (0: never for free space; a write that finds the disk "
        "full says so anyway, and is answered 507)",
    )
    frame_max_failures: Annotated[int, Field(ge=1, le=100)] = Field(
        default=3, description="failed tries (errors, lost workers) before a frame is failed"
    )
    frame_lease_s: PositiveSeconds = Field(
        default=15.0,
        description="farm mode: a running frame whose worker has not renewed its lease for this "
        "long is rendered again elsewhere; a worker whose heartbeat is this old is not counted",
    )
    frame_time_limit_s: Annotated[float, Field(gt=0, le=7 * 24 * 3600, allow_inf_nan=False)] = (
        Field(
            default=3600.0,
            description="farm mode: a frame's attempt running longer than this (seconds, up to "
            "a week) is failed, counted as a failure, and its worker is told to stop it",
        )
    )

    @property
    def frames_root(self) -> Path:
        return self.storage_root if self.storage_root is not None else self.data_dir / "frames"

    @field_validator("devices", mode="before")
    @classmethod
    def _split_devices(cls, v: Any) -> Any:
        if isinstance(v, str):
            v = [s.strip() for s in v.split(",")]
        return v

    @field_validator("devices")
    @classmethod
    def _some_devices(cls, v: list[str]) -> list[str]:
        if not v or any(not s for s in v):
            raise ValueError("give at least one non-empty device selector")
        return v

    @field_validator("token")
    @classmethod
    def _token_not_blank(cls, v: SecretStr | None) -> SecretStr | None:
        if v is not None and len(v.get_secret_value().strip()) < 8:
            raise ValueError("token must have at least 8 non-blank characters (or be unset)")
        return v

    @model_validator(mode="after")
    def _limits_consistent(self) -> Settings:
        if self.max_scene_bytes > self.max_body_bytes:
            raise ValueError("max_scene_bytes must not exceed max_body_bytes")
        if self.jobs_mode == "farm" and not self.redis_url:
            raise ValueError("jobs_mode 'farm' needs redis_url (ISOMARCH_REDIS_URL)")
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return (init_settings, env_settings, _SettingsFileSource(settings_cls))

    def public_limits(self) -> dict[str, int]:
        """The limits a client may see (GET /v1/health, POST /v1/render/check)."""
        return {
            "max_pixels": self.max_pixels,
            "max_vertices": self.max_vertices,
            "max_grid_cells": self.max_grid_cells,
            "max_march_steps": self.max_march_steps,
            "max_sample_rays": self.max_sample_rays,
            "max_mesh_file_bytes": self.max_mesh_file_bytes,
            "max_body_bytes": self.max_body_bytes,
            "max_scene_bytes": self.max_scene_bytes,
            "max_mesh_upload_bytes": self.max_mesh_upload_bytes,
        }
