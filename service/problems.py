"""RFC 9457 problem details: every error the API returns is ``application/problem+json``
with ``type``, ``title``, ``status`` and ``detail`` (plus ``errors`` for request validation)."""

from __future__ import annotations

import errno
import logging
import os
import sqlite3
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException

from imitator.runtime.errors import ERRORS, ErrorCode

log = logging.getLogger("imitator.service")

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:imitator:problem:"

_TITLES = {
    400: "Bad request",
    401: "Unauthorized",
    403: "Forbidden",
    404: "Not found",
    405: "Method not allowed",
    408: "Request timeout",
    409: "Conflict",
    413: "Content too large",
    415: "Unsupported media type",
    422: "Unprocessable content",
    429: "Too many requests",
    500: "Internal server error",
    503: "Service unavailable",
}


class Problem(BaseModel):
    """RFC 9457 problem details."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[dict[str, Any]] | None = None


class ProblemError(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(
        self,
        status: int,
        slug: str,
        detail: str,
        title: str | None = None,
        headers: dict[str, str] | None = None,
        errors: list[dict[str, Any]] | None = None,
    ):
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.detail = detail
        self.title = title or _TITLES.get(status, "Error")
        self.headers = headers
        self.errors = errors


def problem_for(code: ErrorCode | str, detail: str) -> ProblemError:
    """The problem for an entry of the error vocabulary (runtime/errors.py): its status, slug and title."""
    entry = ERRORS[code] if isinstance(code, str) else code
    return ProblemError(entry.status, entry.slug, detail, entry.title)


def problem_body(
    status: int,
    slug: str,
    detail: str,
    title: str | None = None,
    instance: str | None = None,
    errors: list | None = None,
) -> dict[str, Any]:
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug,
        "title": title or _TITLES.get(status, "Error"),
        "status": status,
        "detail": detail,
    }
    if instance:
        body["instance"] = instance
    if errors is not None:
        body["errors"] = errors
    return body


def problem_response(
    status: int,
    slug: str,
    detail: str,
    title: str | None = None,
    headers: dict[str, str] | None = None,
    instance: str | None = None,
    errors: list | None = None,
) -> JSONResponse:
    return JSONResponse(
        problem_body(status, slug, detail, title, instance, errors),
        status_code=status,
        media_type=PROBLEM_MEDIA_TYPE,
        headers=headers,
    )


# A read-only, full or unwritable data directory (a volume mounted with the wrong owner: EACCES, EPERM), a failing
# disk or NFS server, no file descriptors left: the server's storage, not the request, is at fault
STORAGE_ERRNOS = {
    errno.EROFS,
    errno.ENOSPC,
    errno.EDQUOT,
    errno.EIO,
    errno.EACCES,
    errno.EPERM,
    errno.ESTALE,
    errno.EMFILE,
    errno.ENFILE,
}
SQLITE_STORAGE_MESSAGES = ("readonly", "disk is full", "disk i/o error", "unable to open database")


def storage_failure(exc: BaseException) -> str | None:
    """Why storage failed, when `exc` is a storage fault (then the answer is 503, not 500); else None."""
    if isinstance(exc, OSError) and exc.errno in STORAGE_ERRNOS:
        return os.strerror(exc.errno)
    if isinstance(exc, sqlite3.OperationalError) and any(m in str(exc).lower() for m in SQLITE_STORAGE_MESSAGES):
        return f"database: {exc}"
    return database_failure(exc)


def database_failure(exc: BaseException) -> str | None:
    """Why the database server could not be used, when `exc` says it is unreachable, restarting or out of
    connections (psycopg's OperationalError / InterfaceError, SQLAlchemy's pool timeout); else None. Errors that
    mean a bug (a bad query, a constraint) stay 500s."""
    import sqlalchemy.exc as sa_exc

    if isinstance(exc, sa_exc.DBAPIError) and exc.orig is not None:
        exc = exc.orig
    if isinstance(exc, sa_exc.TimeoutError):
        return "database: no connection free in the pool"
    try:
        import psycopg
    except ImportError:  # SQLite-only install
        return None
    if isinstance(exc, (psycopg.OperationalError, psycopg.InterfaceError)):
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        return f"database unavailable: {first[:300]}"
    return None


def not_found(what: str) -> ProblemError:
    return ProblemError(404, "not-found", f"{what} not found")


# Responses documented on every route (OpenAPI), so clients and schemathesis know the problem shape.
def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {
        c: {
            "model": Problem,
            "description": _TITLES.get(c, "Error"),
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for c in codes
    }


def _jsonable_errors(errors: Sequence[Any]) -> list[dict[str, Any]]:
    out = []
    for e in errors:
        out.append(
            {"loc": [str(x) for x in e.get("loc", ())], "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
        )
    return out


def _unavailable_or_internal(
    request: Request, exc: Exception, why: str | None, what: str, slug: str, detail: str, retry_after_s: int
) -> JSONResponse:
    """503 `slug` with Retry-After when `why` names an outage of `what`; otherwise the error is a bug: logged, 500."""
    if why is None:
        log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
        return problem_response(
            500, "internal-error", "an unexpected error occurred; it has been logged", instance=request.url.path
        )
    log.error("%s failure on %s %s: %s", what, request.method, request.url.path, why)
    return problem_response(503, slug, detail, headers={"Retry-After": str(retry_after_s)}, instance=request.url.path)


def install_handlers(app: FastAPI) -> None:
    @app.exception_handler(ProblemError)
    async def _problem(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(
            exc.status, exc.slug, exc.detail, exc.title, exc.headers, instance=request.url.path, errors=exc.errors
        )

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _jsonable_errors(exc.errors())
        parts = ["{}: {}".format(".".join(e["loc"]), e["msg"]) for e in errors[:5]]
        return problem_response(
            422,
            "validation-error",
            "; ".join(parts) or "invalid request",
            "Invalid request",
            instance=request.url.path,
            errors=errors,
        )

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        slug = {404: "not-found", 405: "method-not-allowed", 401: "unauthorized"}.get(exc.status_code, "http-error")
        detail = exc.detail if isinstance(exc.detail, str) else _TITLES.get(exc.status_code, "error")
        return problem_response(
            exc.status_code, slug, detail, headers=getattr(exc, "headers", None), instance=request.url.path
        )

    # OSError and sqlite3.Error get handlers of their own (not only the catch-all below, which Starlette
    # runs in its outermost middleware and then re-raises, resetting a keep-alive connection)
    @app.exception_handler(OSError)
    @app.exception_handler(sqlite3.Error)
    async def _storage(request: Request, exc: Exception) -> JSONResponse:
        why = storage_failure(exc)
        return _unavailable_or_internal(
            request,
            exc,
            why,
            "storage",
            "storage-unavailable",
            f"the server cannot write its data ({why}); nothing was stored, retry later",
            retry_after_s=30,
        )

    # the database server (PostgreSQL): unreachable or restarting is 503 with Retry-After, like a full disk
    import sqlalchemy.exc as sa_exc

    db_errors: list[type] = [sa_exc.SQLAlchemyError]
    try:
        import psycopg

        db_errors.append(psycopg.Error)
    except ImportError:
        pass
    for cls in db_errors:

        @app.exception_handler(cls)
        async def _database(request: Request, exc: Exception) -> JSONResponse:
            why = database_failure(exc)
            return _unavailable_or_internal(
                request,
                exc,
                why,
                "database",
                "database-unavailable",
                f"the server cannot reach its database ({why}); retry later",
                retry_after_s=5,
            )

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return problem_response(
            500, "internal-error", "an unexpected error occurred; it has been logged", instance=request.url.path
        )
