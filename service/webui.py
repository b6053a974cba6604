"""The web page at ``/`` (service/web/) and the three.js modules it imports, served from the repository's
node_modules (IMITATOR_NODE_MODULES_DIR, default ./node_modules; installed by ``make setup`` / ``npm install``;
nothing is fetched from a CDN)."""

from __future__ import annotations

import logging
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from .settings import Settings

log = logging.getLogger("imitator.service")
WEB_DIR = Path(__file__).resolve().parent / "web"


def install_web(app: FastAPI, settings: Settings) -> None:
    three_dir = Path(settings.node_modules_dir) / "three"
    swagger_dir = Path(settings.node_modules_dir) / "swagger-ui-dist"

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(WEB_DIR / "index.html", media_type="text/html")

    app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")
    if (three_dir / "build" / "three.module.js").exists():
        app.mount("/vendor/three/build", StaticFiles(directory=three_dir / "build"), name="three-build")
        app.mount(
            "/vendor/three/examples/jsm", StaticFiles(directory=three_dir / "examples" / "jsm"), name="three-addons"
        )
    else:
        log.warning("%s is missing (run `npm install`): the web page's 3D player will not load", three_dir)
    # Interactive API docs with Swagger UI's own files (npm swagger-ui-dist): /docs works offline.
    if (swagger_dir / "swagger-ui-bundle.js").exists():
        from fastapi.openapi.docs import get_swagger_ui_html

        app.mount("/vendor/swagger", StaticFiles(directory=swagger_dir), name="swagger")
        openapi_url = app.openapi_url
        assert openapi_url is not None  # create_app keeps FastAPI's default schema URL, /openapi.json

        @app.get("/docs", include_in_schema=False)
        def docs():
            return get_swagger_ui_html(
                openapi_url=openapi_url,
                title="Imitator API",
                swagger_js_url="/vendor/swagger/swagger-ui-bundle.js",
                swagger_css_url="/vendor/swagger/swagger-ui.css",
                swagger_favicon_url="/vendor/swagger/favicon-32x32.png",
            )
    else:
        log.warning("%s is missing (run `npm ci`): /docs (Swagger UI) is not served", swagger_dir)
