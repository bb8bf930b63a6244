"""Fixtures of the API tests: apps around the session's real PoCL renderer.

Every app shares the session's renderer (``pocl`` of tests/conftest.py: one OpenCL context, one
program cache), so a kernel variant is compiled once per test run however many apps are built.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer

from .helpers import api_settings


@pytest.fixture(scope="session")
def make_app(pocl: Renderer) -> Callable[..., FastAPI]:
    def _make(renderers: list[Any] | None = None, **overrides: Any) -> FastAPI:
        return create_app(api_settings(**overrides), renderers=renderers or [pocl])

    return _make


@pytest.fixture(scope="module")
def client(pocl: Renderer) -> Iterator[TestClient]:
    app = create_app(api_settings(), renderers=[pocl])
    with TestClient(app) as c:
        yield c
