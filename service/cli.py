"""`imitator serve`: run the API with uvicorn (one process; enrolment runs in worker subprocesses)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from .settings import Settings

if TYPE_CHECKING:
    import uvicorn
    from fastapi import FastAPI


def serve(
    host: str | None = None, port: int | None = None, data_dir: Path | None = None, model_dir: Path | None = None
) -> None:
    import uvicorn

    # values of several types, each checked by Settings' own validation (mypy cannot follow a **dict)
    overrides: dict[str, Any] = {
        k: v for k, v in dict(host=host, port=port, data_dir=data_dir, model_dir=model_dir).items() if v is not None
    }
    try:
        settings = Settings(**overrides)
        logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
        from .app import create_app

        app = create_app(settings)
    except Exception as e:  # ConfigurationError, invalid settings (IMITATOR_ADAPT_CONFIG ...), unwritable data dir
        print(f"imitator serve: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print(
        f"Imitator API on http://{settings.host}:{settings.port} (docs: /docs); data in {settings.data_dir}",
        file=sys.stderr,
        flush=True,
    )

    class StoppingServer(uvicorn.Server):
        def handle_exit(self, sig: int, frame: FrameType | None) -> None:
            # at the signal, not once the requests in flight have drained: no new enrolment job starts meanwhile
            app.state.begin_shutdown()
            super().handle_exit(sig, frame)

    StoppingServer(uvicorn_config(app, settings)).run()


def uvicorn_config(app: FastAPI, settings: Settings, **kw: Any) -> uvicorn.Config:
    """The server's uvicorn settings (also used by the tests' in-process server): one process, request headers
    that must arrive within IMITATOR_HEADER_TIMEOUT_S (service/http_protocol.py), WebSocket messages of at most
    limits.WS_MAX_MESSAGE_BYTES, and requests in flight cut off IMITATOR_SHUTDOWN_TIMEOUT_S after SIGTERM."""
    import uvicorn

    from .http_protocol import header_deadline_protocol
    from .limits import WS_MAX_MESSAGE_BYTES

    # uvicorn.Config's keyword arguments, which **kw may override (the tests' quieter log level)
    base: dict[str, Any] = dict(
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        workers=1,
        http=header_deadline_protocol(settings.header_timeout_s),
        ws_max_size=WS_MAX_MESSAGE_BYTES,  # uvicorn's default, 16 MiB, was read whole before the key check
        # without it a client trickling a body held a stopping server until the body's own deadline (15 min)
        timeout_graceful_shutdown=settings.shutdown_timeout_s,
    )
    base.update(kw)
    return uvicorn.Config(app, **base)
