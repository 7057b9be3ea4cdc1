"""The live web view: ``GET /`` (the page) and ``GET /static/<file>`` (its script and style sheet).

No auth here: the page holds no data; it reads the WebSocket stream, which checks the credentials
the page passes on from its own URL (``?access_token=`` / ``?api_key=``). Not in the OpenAPI schema.
"""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse

WEB_DIR = Path(__file__).resolve().parent.parent / "web"

# the files the page is made of, and their types: nothing else under web/ is served
STATIC_TYPES: dict[str, str] = {
    "app.js": "text/javascript; charset=utf-8",
    "style.css": "text/css; charset=utf-8",
}

_HOST = re.compile(r"^[A-Za-z0-9.\-]+(:[0-9]{1,5})?$|^\[[0-9A-Fa-f:.]+\](:[0-9]{1,5})?$")

router = APIRouter(tags=["web"], include_in_schema=False)


def _security_headers(request: Request) -> dict[str, str]:
    # the page's own origin only; the WebSocket's origin spelled out, as not every browser counts
    # ws(s):// of the same host as 'self'
    connect = "'self'"
    host = request.headers.get("host", "")
    if _HOST.match(host):
        connect += f" ws://{host} wss://{host}"
    csp = f"default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src {connect}; base-uri 'none'; frame-ancestors 'none'"
    return {
        "Content-Security-Policy": csp,
        "X-Content-Type-Options": "nosniff",
        "Referrer-Policy": "no-referrer",  # the page's URL may hold an access token
        "Cache-Control": "no-cache",
    }


@router.get("/", include_in_schema=False)
async def index(request: Request) -> FileResponse:
    return FileResponse(WEB_DIR / "index.html", media_type="text/html; charset=utf-8", headers=_security_headers(request))


@router.get("/static/{name}", include_in_schema=False)
async def static(name: str, request: Request) -> FileResponse:
    media_type = STATIC_TYPES.get(name)
    if media_type is None:
        raise HTTPException(404, detail=f"no static file {name!r}")
    return FileResponse(WEB_DIR / name, media_type=media_type, headers=_security_headers(request))
