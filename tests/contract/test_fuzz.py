"""Schemathesis against openapi.yaml and the real app (real renderer on PoCL).

A bounded run: few examples per operation, and the API tests' small limits, so that every scene
the fuzzer gets accepted renders in milliseconds. It must find no 5xx (a 504 for a render over
its budget is documented, so it is allowed) and no response that the spec does not describe.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from isomarch.server.app import create_app
from isomarch.server.render.engine import Renderer
from schemathesis.checks import not_a_server_error
from schemathesis.python import asgi
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from tests.api.helpers import api_settings

from .conftest import SPEC_PATH

schema = schemathesis.openapi.from_path(SPEC_PATH)

#: The app under test has a token, so that the spec's security requirement is exercised too.
TOKEN = "fuzz-token-0123456789"


@schema.auth()
class BearerToken:
    def get(self, case: schemathesis.Case, ctx: Any) -> str:
        return TOKEN

    def set(self, case: schemathesis.Case, data: str, ctx: Any) -> None:
        case.headers = {**(case.headers or {}), "Authorization": f"Bearer {data}"}

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]


@pytest.fixture(scope="module")
def session(pocl: Renderer) -> Iterator[Any]:
    app = create_app(api_settings(render_timeout_s=20.0, token=TOKEN), renderers=[pocl])
    with asgi.get_client(app) as client:
        yield client


@schema.parametrize()
@settings(
    max_examples=12,
    deadline=None,
    derandomize=True,
    suppress_health_check=list(HealthCheck),
    database=None,
)
def test_api_matches_its_contract(case: schemathesis.Case, session: Any) -> None:
    response = case.call(base_url="http://localhost", session=session)
    # 504 (render over its budget) is a documented answer, not a crash
    if response.status_code == 504:
        return
    case.validate_response(response, checks=CHECKS)
