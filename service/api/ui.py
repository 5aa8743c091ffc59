"""The dashboard under ``/ui``: read-only HTML pages rendered on the server (Jinja2), the
plots inline SVG. Same keys as the API, with the ``read`` scope: either an
``Authorization: Bearer`` header, or the key typed once into ``/ui/login``, which keeps it in
an HttpOnly, SameSite=Strict cookie scoped to ``/ui`` (never in a URL, so never in an access
log). Pages never echo the key; a Content-Security-Policy forbids scripts altogether."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any
from urllib.parse import parse_qs

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup

from service import campaigns, dashboard
from service.api.deps import Runtime, RuntimeDep, authenticate, get_runtime
from service.errors import Problem
from service.security import Principal

COOKIE = "basil_ui_key"
CSP = "default-src 'none'; style-src 'unsafe-inline'; img-src data:; form-action 'self'"
_templates = Environment(
    loader=FileSystemLoader(Path(__file__).resolve().parent.parent / "templates"),
    autoescape=select_autoescape(default=True, default_for_string=True),
)
router = APIRouter(prefix="/ui", include_in_schema=False)


class LoginRequired(Exception):
    """No key, or a key that does not authenticate: go to the login page."""


def _token(request: Request) -> str | None:
    scheme, _, credentials = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "bearer" and credentials:
        return credentials
    return request.cookies.get(COOKIE)


def ui_principal(request: Request, runtime: Annotated[Runtime, Depends(get_runtime)]) -> Principal:
    token = _token(request)
    if not token:
        raise LoginRequired
    try:
        principal = authenticate(request, runtime, token)
    except Problem as problem:
        if problem.status == 401:
            raise LoginRequired from None
        raise
    if not principal.allows("read"):
        raise Problem(403, "missing-scope", "this key lacks the 'read' scope")
    return principal


Viewer = Annotated[Principal, Depends(ui_principal)]


def page(template: str, status: int = 200, **context: Any) -> HTMLResponse:
    html = _templates.get_template(template).render(**context)
    return HTMLResponse(
        html,
        status_code=status,
        headers={
            "Content-Security-Policy": CSP,
            "X-Content-Type-Options": "nosniff",
            "Referrer-Policy": "no-referrer",
            "Cache-Control": "no-store",
        },
    )


@router.get("", response_class=HTMLResponse)
def campaigns_list(runtime: RuntimeDep, principal: Viewer) -> HTMLResponse:
    listed = campaigns.list_campaigns(runtime.db, principal, 10_000, None, archived=True)
    return page("campaigns.html", principal=principal, campaigns=listed["campaigns"])


@router.get("/campaigns/{campaign_id}", response_class=HTMLResponse)
def campaign_detail(campaign_id: str, runtime: RuntimeDep, principal: Viewer) -> HTMLResponse:
    view = dashboard.campaign_page(runtime.db, principal, campaign_id)
    for name in ("progress_svg", "diagnostics_svg", "predictive_svg"):
        view[name] = Markup(view[name])  # made here by matplotlib, not from user input
    return page("campaign.html", principal=principal, **view)


@router.get("/login", response_class=HTMLResponse)
def login_form(failed: bool = False) -> HTMLResponse:
    return page("login.html", status=401 if failed else 200, failed=failed)


@router.post("/login")
async def login(request: Request, runtime: RuntimeDep) -> Response:
    form = parse_qs((await request.body()).decode("utf-8", "replace"))
    token = (form.get("key") or [""])[0].strip()
    try:
        authenticate(request, runtime, token)
    except Problem as problem:
        if problem.status != 401:
            raise
        return RedirectResponse("/ui/login?failed=true", status_code=303)
    response = RedirectResponse("/ui", status_code=303)
    response.set_cookie(
        COOKIE,
        token,
        httponly=True,
        samesite="strict",
        path="/ui",
        secure=request.url.scheme == "https",
    )
    return response


@router.get("/logout")
def logout() -> Response:
    response = RedirectResponse("/ui/login", status_code=303)
    response.delete_cookie(COOKIE, path="/ui")
    return response


def install(app: FastAPI) -> None:
    app.include_router(router)

    @app.exception_handler(LoginRequired)
    async def _login(_: Request, __: LoginRequired) -> Response:
        return RedirectResponse("/ui/login", status_code=303)
