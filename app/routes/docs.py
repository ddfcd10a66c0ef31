"""``/docs`` (Swagger UI) and ``/redoc`` (ReDoc): the API's pages, from files the lab ships (``static/vendor/``).

FastAPI's own pages load their scripts from a CDN and stay blank offline; these are the same pages pointed at the
vendored copies. Access is the rest of the API's (``app/security.py``): with a token, open ``/docs?token=...`` once
(or any page of the lab), and the cookie carries the spec's fetch and the "Try it out" calls.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse

VENDOR_PATH = "/static/vendor"
"""Where the app's static mount serves ``static/vendor/`` (``app/main.py``)."""
SWAGGER_UI_PARAMETERS = {"validatorUrl": None}
"""Swagger UI options: no badge from the online validator (it would send the spec off this machine)."""

router = APIRouter(include_in_schema=False)


def _urls(request: Request) -> tuple[str, str]:
    """``(OpenAPI document URL, vendored files URL)``, under the app's root path (behind a proxy)."""
    if not request.app.openapi_url:
        raise HTTPException(404, "this app publishes no OpenAPI document")
    root = str(request.scope.get("root_path", "")).rstrip("/")
    return root + request.app.openapi_url, root + VENDOR_PATH


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    """Swagger UI over the app's OpenAPI document."""
    spec, vendor = _urls(request)
    return get_swagger_ui_html(openapi_url=spec, title=f"{request.app.title} - Swagger UI",
                               swagger_js_url=f"{vendor}/swagger-ui/swagger-ui-bundle.js",
                               swagger_css_url=f"{vendor}/swagger-ui/swagger-ui.css",
                               swagger_favicon_url=f"{vendor}/swagger-ui/favicon-32x32.png",
                               oauth2_redirect_url=None, swagger_ui_parameters=SWAGGER_UI_PARAMETERS)


@router.get("/redoc")
def redoc(request: Request) -> HTMLResponse:
    """ReDoc over the app's OpenAPI document (no web fonts: the system's)."""
    spec, vendor = _urls(request)
    return get_redoc_html(openapi_url=spec, title=f"{request.app.title} - ReDoc",
                          redoc_js_url=f"{vendor}/redoc/redoc.standalone.js",
                          redoc_favicon_url=f"{vendor}/swagger-ui/favicon-32x32.png", with_google_fonts=False)
