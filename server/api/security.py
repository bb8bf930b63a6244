"""The optional bearer token: when the setting ``token`` is set, requests must carry it."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .errors import ApiError

# auto_error=False: a missing or malformed header is judged below, with the one Error body.
_bearer = HTTPBearer(auto_error=False, scheme_name="bearerAuth",
                     description="the service's token, when it has one (setting 'token')")


async def require_token(
    request: Request,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Refuse the request with 401 unless the token matches (or none is configured)."""
    expected = request.app.state.token
    if expected is None:
        return
    given = credentials.credentials if credentials is not None else ""
    # compare_digest on bytes: constant time in the length of the expected token
    if credentials is None or not hmac.compare_digest(
        given.encode("utf-8"), expected.encode("utf-8")
    ):
        raise ApiError(
            401,
            "unauthorized",
            "missing or wrong bearer token",
            field="Authorization",
            headers={"WWW-Authenticate": 'Bearer realm="isomarch"'},
        )


Authorized = Depends(require_token)
