"""The web viewer: one static page at ``/`` (plain HTML, CSS and JS, no build step, nothing from a CDN).

The page itself needs no API key (it asks for one when the API answers 401); everything it shows comes
from the ``/v1`` routes, so it can do nothing a client could not.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

STATIC = Path(__file__).resolve().parent.parent / "static"

router = APIRouter(include_in_schema=False)


@router.get("/")
async def index() -> FileResponse:
    return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})


def install_viewer(app: FastAPI) -> None:
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
