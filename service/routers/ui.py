"""The operator map: ``GET /ui`` and its static files (``service/web``, shipped as package data).

The page is plain HTML, CSS and JavaScript, no build step and nothing from another origin: its
Content-Security-Policy allows this node only. It holds no key; the operator types one into it.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

router = APIRouter(tags=["ui"])

WEB_DIR = Path(__file__).resolve().parents[1] / "web"

#: Everything the page loads or calls is on this node; no inline script, style or frame.
CONTENT_SECURITY_POLICY = "default-src 'self'; img-src 'self' data:; object-src 'none'; base-uri 'none'; frame-ancestors 'none'"


@cache
def _page() -> str:
    return (WEB_DIR / "index.html").read_text(encoding="utf-8")


@router.get("/ui", response_class=HTMLResponse, summary="The operator map (a page for a browser)")
async def ui_page() -> HTMLResponse:
    return HTMLResponse(_page(), headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY, "Cache-Control": "no-cache"})


def static_files() -> StaticFiles:
    """The page's scripts and styles, mounted at ``/ui/static``."""
    return StaticFiles(directory=WEB_DIR)
