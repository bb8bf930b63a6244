"""Reading the deployment files without Docker: compose's variable interpolation, a Dockerfile's
instructions, the build context that Dockerfile.dockerignore leaves, the health probe module."""

from __future__ import annotations

import fnmatch
import importlib.util
import re
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE_ONE_HOST = DOCKER / "compose.yaml"
COMPOSE_HOST_A = DOCKER / "compose.host-a.yaml"
COMPOSE_WORKERS = DOCKER / "compose.worker.yaml"
COMPOSE_FILES = (COMPOSE_ONE_HOST, COMPOSE_HOST_A, COMPOSE_WORKERS)

#: values for every variable the compose files require, as an admin's docker/.env gives them
REQUIRED_ENV = {
    "REDIS_PASSWORD": "3f6c0a9e1b7d4c2a8e5f0b1d2c3a4e5f",
    "ISOMARCH_TOKEN": "a-token-for-the-tests",
    "REDIS_BIND": "10.0.0.1",
    "REDIS_HOST": "10.0.0.1",
    "NFS_SERVER": "10.0.0.1",
    "ISOMARCH_TAG": "abc1234",
}

# compose's syntax: $$ is a literal $; ${NAME}, ${NAME:-default}, ${NAME-default},
# ${NAME:?message}, ${NAME?message}; $NAME
_VAR = re.compile(
    r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
    r"|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)"
)


class MissingVariable(Exception):
    """A ``${NAME:?message}`` whose variable is unset or empty: compose refuses the file."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"{name}: {message}")
        self.name, self.message = name, message


@dataclass(frozen=True)
class Variable:
    name: str
    op: str | None  # ":-", "-", ":?", "?" or None (no default, no message)
    arg: str


def variables(text: str) -> list[Variable]:
    """Every variable reference of a compose file's text ($$ escapes skipped)."""
    found = []
    for m in _VAR.finditer(text):
        if m.group(0) == "$$":
            continue
        if m.group("bare"):
            found.append(Variable(m.group("bare"), None, ""))
        else:
            found.append(Variable(m.group("name"), m.group("op"), m.group("arg") or ""))
    return found


def interpolate_str(value: str, env: dict[str, str]) -> str:
    def one(m: re.Match[str]) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group("name") or m.group("bare")
        op, arg = m.group("op"), m.group("arg") or ""
        current = env.get(name)
        unset_or_empty = not current
        if op == ":-":
            return arg if unset_or_empty else str(current)
        if op == "-":
            return arg if current is None else current
        if op == ":?" and unset_or_empty:
            raise MissingVariable(name, arg)
        if op == "?" and current is None:
            raise MissingVariable(name, arg)
        return current or ""

    return _VAR.sub(one, value)


def interpolate(obj: Any, env: dict[str, str]) -> Any:
    """``obj`` (parsed YAML) with every string interpolated the way compose does it."""
    if isinstance(obj, str):
        return interpolate_str(obj, env)
    if isinstance(obj, list):
        return [interpolate(v, env) for v in obj]
    if isinstance(obj, dict):
        return {k: interpolate(v, env) for k, v in obj.items()}
    return obj


def load_compose(*paths: Path, env: dict[str, str] | None = None) -> dict[str, Any]:
    """The compose model of ``paths`` (later files over earlier ones), interpolated with
    ``env`` (the required variables by default) and with compose's casts of the integers that
    variables fill in."""
    model: dict[str, Any] = {}
    for path in paths:
        model = merge(model, yaml.safe_load(path.read_text()))
    model = interpolate(model, REQUIRED_ENV if env is None else env)
    for svc in model.get("services", {}).values():
        deploy = svc.get("deploy") or {}
        if isinstance(deploy.get("replicas"), str):
            deploy["replicas"] = int(deploy["replicas"])
    return model


def merge(base: Any, over: Any) -> Any:
    """Compose's merge of an override file: mappings merged key by key, sequences such as ports
    appended, scalars replaced."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for key, value in over.items():
            out[key] = merge(base[key], value) if key in base else value
        return out
    if isinstance(base, list) and isinstance(over, list):
        return base + [v for v in over if v not in base]
    return over


# =============================================================================== Dockerfile
@dataclass
class Stage:
    name: str
    base: str
    instructions: list[tuple[str, str]] = field(default_factory=list)

    def all(self, keyword: str) -> list[str]:
        return [arg for kw, arg in self.instructions if kw == keyword]

    def env(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for arg in self.all("ENV"):
            for item in shlex.split(arg):
                key, _, value = item.partition("=")
                out[key] = value
        return out


def dockerfile_stages(path: Path = DOCKER / "Dockerfile") -> dict[str, Stage]:
    """The stages of a Dockerfile by name, each with its instructions (keyword, arguments),
    continuation lines joined and comments dropped."""
    lines: list[str] = []
    pending = ""
    for raw in path.read_text().splitlines():
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        if stripped.endswith("\\"):
            pending += stripped[:-1] + " "
            continue
        lines.append(pending + stripped)
        pending = ""
    stages: dict[str, Stage] = {}
    current: Stage | None = None
    for line in lines:
        keyword, _, arg = line.partition(" ")
        keyword = keyword.upper()
        if keyword == "FROM":
            parts = arg.split()
            name = parts[2] if len(parts) >= 3 and parts[1].upper() == "AS" else str(len(stages))
            current = stages[name] = Stage(name, parts[0])
        elif current is not None:
            current.instructions.append((keyword, arg.strip()))
    return stages


def copy_sources(arg: str) -> list[str]:
    """The context paths of a COPY instruction (none for COPY --from=...)."""
    words = shlex.split(arg)
    if any(w.startswith("--from=") for w in words):
        return []
    paths = [w for w in words if not w.startswith("--")]
    return paths[:-1]


def ignored(path: str, patterns: list[str]) -> bool:
    """Whether .dockerignore ``patterns`` leave ``path`` (relative to the context) out: the
    last pattern that matches it or one of its parent directories decides."""
    parts = path.strip("/").split("/")
    candidates = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    verdict = False
    for pattern in patterns:
        negate = pattern.startswith("!")
        pat = pattern[1:] if negate else pattern
        pat = pat.strip("/")
        for cand in candidates:
            if _match(pat, cand):
                verdict = not negate
                break
    return verdict


def _match(pattern: str, path: str) -> bool:
    if pattern.startswith("**/"):
        tail = pattern[3:]
        segs = path.split("/")
        return any(fnmatch.fnmatchcase("/".join(segs[i:]), tail) for i in range(len(segs)))
    return fnmatch.fnmatchcase(path, pattern) and path.count("/") == pattern.count("/")


def dockerignore_patterns(path: Path = DOCKER / "Dockerfile.dockerignore") -> list[str]:
    return [
        line.strip()
        for line in path.read_text().splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]


# ============================================================================== the probe
def healthcheck_module() -> ModuleType:
    """docker/healthcheck.py, imported from its file (it is not part of the package)."""
    spec = importlib.util.spec_from_file_location("isomarch_healthcheck", DOCKER / "healthcheck.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    return module
