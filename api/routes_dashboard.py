"""The control-room dashboard: static files under ``/dashboard/`` (plain HTML/JS/CSS, no build step).

Everything the page needs comes from this API (no CDN, no external fonts), so it works on a
control-room network with no internet access.  The files hold no data, so they are served without a
key; the page asks for one (login field or ``#token=KEY``) and sends it on every API call.

``dashboard_router()`` serves ``/`` (a redirect), ``/dashboard`` and ``/dashboard/<file>``; include it
in the app without a prefix: ``app.include_router(dashboard_router())``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException
from fastapi.responses import RedirectResponse, Response

DASHBOARD_DIR = Path(__file__).resolve().parent / "dashboard"
MEDIA_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
    ".ico": "image/x-icon",
}
# Same-origin only: scripts, styles and connections (REST and WebSocket) go to this API alone;
# images may also be blob: URLs (frames and the danger map are fetched with the key, then shown).
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CSP,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    # Revalidate every load so an upgraded API never runs with a stale app.js.
    "Cache-Control": "no-cache",
}


def _files() -> dict[str, Path]:
    """The servable files: exactly what is in the folder (a fixed allow-list, so no path can escape it)."""
    return {p.name: p for p in DASHBOARD_DIR.iterdir() if p.is_file() and p.suffix in MEDIA_TYPES}


def dashboard_router() -> APIRouter:
    """Routes of the dashboard; raises `FileNotFoundError` when the static files are missing (a broken install)."""
    if not (DASHBOARD_DIR / "index.html").is_file():
        raise FileNotFoundError(f"dashboard files missing: expected {DASHBOARD_DIR / 'index.html'}")
    files = _files()
    router = APIRouter(tags=["dashboard"], include_in_schema=False)

    def serve(name: str) -> Response:
        path = files.get(name)
        if path is None:
            raise HTTPException(404, f"no dashboard file {name!r}; the files are {sorted(files)}")
        return Response(path.read_bytes(), media_type=MEDIA_TYPES[path.suffix], headers=SECURITY_HEADERS)

    @router.get("/")
    async def root() -> RedirectResponse:
        return RedirectResponse("/dashboard/", status_code=307)

    @router.get("/dashboard")
    async def dashboard_no_slash() -> RedirectResponse:
        # Relative asset URLs in index.html resolve against /dashboard/, so the slash matters.
        return RedirectResponse("/dashboard/", status_code=307)

    @router.get("/dashboard/")
    async def index() -> Response:
        return serve("index.html")

    @router.get("/dashboard/{name}")
    async def asset(name: str) -> Response:
        return serve(name)

    return router
