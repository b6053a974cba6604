"""The web page at ``/`` (service/web/) and the three.js modules it imports, served from the repository's
node_modules (installed by ``make setup`` / ``npm install``; nothing is fetched from a CDN)."""
from __future__ import annotations

import logging
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from .settings import REPO_ROOT

log = logging.getLogger("imitator.service")
WEB_DIR = Path(__file__).resolve().parent / "web"
THREE_DIR = Path(REPO_ROOT) / "node_modules" / "three"


def install_web(app: FastAPI) -> None:
    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(WEB_DIR / "index.html", media_type="text/html")

    app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")
    if (THREE_DIR / "build" / "three.module.js").exists():
        app.mount("/vendor/three/build", StaticFiles(directory=THREE_DIR / "build"), name="three-build")
        app.mount("/vendor/three/examples/jsm", StaticFiles(directory=THREE_DIR / "examples" / "jsm"),
                  name="three-addons")
    else:
        log.warning("%s is missing (run `npm install`): the web page's 3D player will not load", THREE_DIR)
