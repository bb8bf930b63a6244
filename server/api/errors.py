"""One error type for the whole API and the handlers that turn everything into an Error body.

Routes raise :class:`ApiError`; pydantic validation errors become 422 with the field named;
Starlette's 404/405 and any unexpected exception become the same JSON shape. No body ever
carries a traceback, a file path or an exception's repr: the unexpected case is logged with
the request id and answered with that id only.
"""

from __future__ import annotations

import hmac
import logging
import math
import sys
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from ..jobs.storage import RETRY_AFTER_S, StorageFull, is_disk_full
from ..render.prep import UnrenderableScene
from .schemas import Error, ErrorCode, FieldError

log = logging.getLogger("isomarch.server.api")

#: pydantic ctx keys that hold the bound a value violated, in order of preference.
_LIMIT_KEYS = ("le", "lt", "ge", "gt", "max_length", "min_length", "multiple_of", "expected")

#: loc components pydantic adds for union members ("float", "list[constrained-float]"): they are
#: not fields of the document and are dropped from the dotted name.
_TYPE_TAGS = {"float", "int", "str", "bool", "list", "tuple", "dict", "none", "null"}


class ApiError(Exception):
    """An error answered with an :class:`Error` body."""

    def __init__(
        self,
        status: int,
        code: ErrorCode,
        message: str,
        *,
        field: str | None = None,
        limit: int | float | str | None = None,
        setting: str | None = None,
        errors: Sequence[FieldError] = (),
        headers: Mapping[str, str] | None = None,
    ) -> None:
        super().__init__(message)
        self.status = status
        self.body = Error(
            code=code,
            message=message,
            field=field,
            limit=limit,
            setting=setting,
            errors=list(errors),
        )
        self.headers = dict(headers or {})


def field_name(loc: Iterable[int | str], prefix: str | None = None) -> str | None:
    """pydantic's loc as a dotted name ('camera.width'), union member tags dropped."""
    parts = [prefix] if prefix else []
    for p in loc:
        s = str(p)
        if isinstance(p, str) and ("[" in s or "-" in s or s in _TYPE_TAGS):
            continue
        parts.append(s)
    return ".".join(parts) or None


def _json_safe_limit(v: Any) -> int | float | str | None:
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, int):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, str):
        return v[:200]
    return None


def validation_api_error(exc: ValidationError, prefix: str | None = None) -> ApiError:
    """A 422 naming every offending field and its bound."""
    errors: list[FieldError] = []
    for e in exc.errors(include_url=False, include_input=False):
        ctx = e.get("ctx") or {}
        limit = next((ctx[k] for k in _LIMIT_KEYS if k in ctx), None)
        msg = e["msg"]
        if e["type"] == "json_invalid":
            msg = "body is not valid JSON: " + str(ctx.get("error", ""))[:200]
        errors.append(
            FieldError(
                field=field_name(e["loc"], prefix),
                message=msg,
                type=e["type"],
                limit=_json_safe_limit(limit),
            )
        )
    # The headline error: one with a bound if any (of a union's branches, the one that says
    # what to change), else the first.
    first = next((e for e in errors if e.limit is not None), None) or (
        errors[0] if errors else FieldError(field=None, message="invalid", type="invalid")
    )
    where = f"{first.field}: " if first.field else ""
    # the others by name, so that the typo the headline is not about is seen even by a client
    # that shows only the message (errors[] has each one's message)
    others = [e.field or "(the document)" for e in errors if e is not first]
    named = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
    more = f" (and {len(others)} more: {named})" if others else ""
    return ApiError(
        422,
        "validation_error",
        f"{where}{first.message}{more}",
        field=first.field,
        limit=first.limit,
        errors=errors,
    )


def error_response(request: Request | None, err: ApiError) -> JSONResponse:
    body = err.body
    rid = getattr(request.state, "request_id", None) if request is not None else None
    _count_error(request.app if request is not None else None, body.code)
    if rid:
        body = body.model_copy(update={"request_id": rid})
    return JSONResponse(
        body.model_dump(mode="json"), status_code=err.status, headers=err.headers
    )


def _count_error(app: Any, code: str) -> None:
    metrics = getattr(getattr(app, "state", None), "metrics", None)
    if metrics is not None:
        metrics.errors.labels(code).inc()


_STARLETTE_CODES: dict[int, ErrorCode] = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    413: "payload_too_large",
    415: "unsupported_media_type",
}


def unrenderable_error(exc: UnrenderableScene) -> ApiError:
    """The 422 of a valid scene the renderer refuses (it names the field and the limit)."""
    return ApiError(422, "limit_exceeded", str(exc), field=exc.field, limit=exc.limit)


def storage_full_error(what: str | None = None) -> ApiError:
    """The 507 of a write that found the server's disk full: nothing was changed; the client
    may try again later (Retry-After), once an operator has made room."""
    thing = what or "the change"
    return ApiError(
        507,
        "insufficient_storage",
        f"the server's disk is full: {thing} could not be written, and nothing was changed; "
        f"try again later (an operator must make room)",
        headers={"Retry-After": str(RETRY_AFTER_S)},
    )


def install_handlers(app: FastAPI) -> None:
    """Route every error path of the app to an Error body."""

    @app.exception_handler(StorageFull)
    async def _storage_full(request: Request, exc: StorageFull) -> JSONResponse:
        return error_response(request, storage_full_error(exc.what))

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(request, exc)

    @app.exception_handler(UnrenderableScene)
    async def _unrenderable(request: Request, exc: UnrenderableScene) -> JSONResponse:
        return error_response(request, unrenderable_error(exc))

    @app.exception_handler(RequestValidationError)
    async def _request_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for e in exc.errors():
            ctx = e.get("ctx") or {}
            limit = next((ctx[k] for k in _LIMIT_KEYS if k in ctx and k != "expected"), None)
            errors.append(
                FieldError(
                    field=parameter_name(e.get("loc", ())),
                    message=str(e.get("msg", "invalid")),
                    type=str(e.get("type", "invalid")),
                    limit=_json_safe_limit(limit),
                )
            )
        first = errors[0] if errors else FieldError(field=None, message="invalid", type="x")
        where = f"{first.field}: " if first.field else ""
        return error_response(
            request,
            ApiError(
                422,
                "validation_error",
                f"{where}{first.message}",
                field=first.field,
                limit=first.limit,
                errors=errors,
            ),
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code in (404, 405) and not _open_path(request) and not _authorized(request):
            # no route discovery without the token: an unknown path, or a method a route does
            # not take, is the 401 any guarded request without the token gets
            return error_response(request, unauthorized_error())
        code = _STARLETTE_CODES.get(exc.status_code, "bad_request")
        message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            allowed = allowed_methods(request)
            if allowed:
                headers["Allow"] = ", ".join(allowed)
                message = f"{request.method} is not allowed here: use {', '.join(allowed)}"
        return error_response(request, ApiError(exc.status_code, code, message, headers=headers))


#: where a request's parameters are, in pydantic's loc of a request validation error
_PARAMETER_PLACES = {"header", "query", "path", "cookie"}


def parameter_name(loc: Sequence[int | str]) -> str | None:
    """The field of a request validation error: a parameter by its own name, as the client
    sends it ('Idempotency-Key', 'Last-Event-ID', 'limit'; pydantic's loc is ('header',
    'Idempotency-Key')), a body field as :func:`field_name` names it."""
    loc = tuple(loc)
    if len(loc) >= 2 and loc[0] in _PARAMETER_PLACES:
        rest = field_name(loc[2:])
        return f"{loc[1]}.{rest}" if rest else str(loc[1])
    return field_name(loc)


def unauthorized_error() -> ApiError:
    """The 401 of a guarded request without the service's token (security.require_token's)."""
    return ApiError(
        401,
        "unauthorized",
        "missing or wrong bearer token",
        field="Authorization",
        headers={"WWW-Authenticate": 'Bearer realm="isomarch"'},
    )


def _authorized(request: Request) -> bool:
    """Whether the request carries the service's token (or the service has none)."""
    expected = getattr(request.app.state, "token", None)
    if expected is None:
        return True
    scheme, _, given = (request.headers.get("authorization") or "").partition(" ")
    return scheme.lower() == "bearer" and hmac.compare_digest(
        given.encode("utf-8"), expected.encode("utf-8")
    )


#: the paths that need no token: GET /v1/health (for probes) and FastAPI's API docs (every
#: router but health's carries security.Authorized; tests/api/test_security.py checks this
#: list against the OpenAPI document)
OPEN_PATHS = frozenset({"/v1/health", "/docs", "/docs/oauth2-redirect", "/openapi.json"})

#: the methods a 405's Allow may list
_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


def _open_path(request: Request) -> bool:
    """Whether the path is one that needs no token: a wrong method there may say so to
    anyone."""
    return request.url.path in OPEN_PATHS


def allowed_methods(request: Request) -> list[str]:
    """Every method some route takes at the request's path (Starlette's 405 lists only the
    first route's: GET /v1/jobs and POST /v1/jobs are two routes): each method asked of the
    app's routes in turn."""
    allowed = []
    for method in _METHODS:
        scope = {**request.scope, "method": method}
        for route in request.app.router.routes:
            try:
                match, _ = route.matches(scope)
            except Exception:  # a route that cannot judge this scope takes nothing
                continue
            if match is Match.FULL:
                allowed.append(method)
                break
    return allowed


class CatchAllMiddleware:
    """Answers any exception that escapes the app with a 500 Error body and no detail.

    Starlette's own last-resort handler re-raises after answering (so servers log twice and test
    clients raise); this one logs once, with the request id, and swallows.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_wrapper(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        except Exception:
            rid = scope.get("state", {}).get("request_id")
            log.exception("unhandled error in request %s %s (id %s)", scope.get("method"),
                          scope.get("path"), rid)
            if started:
                return  # the client sees a truncated response; nothing else can be done
            if is_disk_full(sys.exc_info()[1]):  # a write no route expected to fail so
                err = storage_full_error()
                _count_error(scope.get("app"), err.body.code)
                body = err.body.model_copy(update={"request_id": rid})
                response = JSONResponse(
                    body.model_dump(mode="json"), status_code=err.status, headers=err.headers
                )
                await response(scope, receive, send)
                return
            _count_error(scope.get("app"), "internal_error")
            body = Error(code="internal_error", message="internal error", request_id=rid)
            response = JSONResponse(body.model_dump(mode="json"), status_code=500)
            await response(scope, receive, send)
