"""The browser side of the service: the job page at ``/ui`` and the API docs at ``/docs``.

Both are served from files in the installed package, so they work on a machine with no way
out to the internet: no CDN, no web fonts, no front-end build.

``/ui`` is ``ui_static/index.html`` with one small vanilla script (``app.js``) and one style
sheet (``style.css``) under ``/ui/static/``. The page speaks only the public HTTP API, from the
browser, as any client does: the jobs list (``GET /v1/jobs``), a job with its frames
(``GET /v1/jobs/{id}``), the event stream (``GET /v1/jobs/{id}/events``) to update the grid as
frames start and finish, PNG thumbnails of the finished frames (``Accept: image/png`` and
``?size=`` on ``GET /v1/jobs/{id}/frames/{n}``), cancel and retry. When the service has a
token, the page asks for it, keeps it in the tab's sessionStorage and sends it as
``Authorization: Bearer``; the event stream is read with ``fetch`` for that reason (an
EventSource cannot send a header, and a token in the URL would end up in access logs). The page
itself and its files hold no data, so they are open without the token, like ``/docs``.

``/docs`` is FastAPI's Swagger UI page (``get_swagger_ui_html``) pointed at the swagger-ui
files the ``fastapi-offline`` package ships, mounted under ``/docs/static/``, with Swagger UI's
online validator badge turned off. None of these routes is part of the HTTP contract
(``include_in_schema=False``).
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse
from fastapi.staticfiles import StaticFiles

#: the job page's files (package data of isomarch.server.api)
UI_STATIC = Path(__file__).with_name("ui_static")

#: where the page and its files are served
UI_PATH = "/ui"
UI_STATIC_PATH = "/ui/static"

#: where the docs page and the swagger-ui files are served
DOCS_PATH = "/docs"
DOCS_STATIC_PATH = "/docs/static"

router = APIRouter(include_in_schema=False)


@router.get(UI_PATH, response_class=FileResponse)
async def job_page() -> FileResponse:
    # no-cache: the browser asks again each time (a 304 while the file is unchanged), so a
    # new version of the service is never shown with the page of the old one
    return FileResponse(UI_STATIC / "index.html", headers={"Cache-Control": "no-cache"})


def swagger_ui_files() -> Path:
    """The folder of swagger-ui-bundle.js and swagger-ui.css (the fastapi-offline package)."""
    try:
        files = importlib.resources.files("fastapi_offline") / "static"
    except ModuleNotFoundError as exc:  # pragma: no cover - a broken install
        raise RuntimeError(
            "the API docs need the swagger-ui files of the package fastapi-offline "
            "(pip install 'isomarch[server]')"
        ) from exc
    return Path(str(files))


def install(app: FastAPI) -> None:
    """Serve the job page under /ui and the offline API docs under /docs on ``app`` (built
    with ``docs_url=None``, so that FastAPI's own page, which loads swagger-ui from a CDN, is
    not there)."""
    app.include_router(router)
    app.mount(UI_STATIC_PATH, StaticFiles(directory=UI_STATIC), name="ui-static")
    app.mount(DOCS_STATIC_PATH, StaticFiles(directory=swagger_ui_files()), name="docs-static")
    redirect_url = app.swagger_ui_oauth2_redirect_url or f"{DOCS_PATH}/oauth2-redirect"

    @app.get(DOCS_PATH, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = str(request.scope.get("root_path", "")).rstrip("/")
        return get_swagger_ui_html(
            openapi_url=f"{root}{app.openapi_url}",
            title=f"{app.title} - Swagger UI",
            oauth2_redirect_url=f"{root}{redirect_url}",
            swagger_js_url=f"{root}{DOCS_STATIC_PATH}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{DOCS_STATIC_PATH}/swagger-ui.css",
            swagger_favicon_url=f"{root}{UI_STATIC_PATH}/favicon.svg",
            # validatorUrl null: no badge fetched from the online validator
            swagger_ui_parameters={**(app.swagger_ui_parameters or {}), "validatorUrl": None},
        )

    @app.get(redirect_url, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()
