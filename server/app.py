"""The FastAPI application factory.

``create_app(settings)`` wires the database, the blob store, authentication, problem-detail errors, the API
routers and (when ``settings.embedded_worker``) an in-process job worker that runs for the app's lifespan. Other
parts extend the app without editing this file:

- ``extensions``: callables ``install(app)`` run after the API routers are included, to add page routers, static
  mounts or principal resolvers. The web UI's package ``server.web``, when present, is installed this way by
  default (it must define ``install(app: FastAPI) -> None``).
- ``app.state.principal_resolvers``: the list :data:`server.auth.CurrentPrincipal` asks in turn.
"""

from __future__ import annotations

import importlib
import importlib.util
import logging
import time
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from starlette.datastructures import Headers
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from courtside import __version__
from courtside.logs import log_event
from server.api import API_PREFIX, api_router
from server.api.health import router as health_router
from server.auth import bearer_resolver
from server.blobs import BlobStore
from server.db import Database
from server.errors import install_problem_handlers, problem_openapi
from server.settings import Settings
from server.web.limits import LoginLimiter

logger = logging.getLogger(__name__)

Extension = Callable[[FastAPI], None]
DEFAULT_EXTENSION_MODULES = ("server.web",)
MAX_REQUEST_BYTES = 1024 * 1024
"""Largest request body but a recording's upload, bytes. The largest legitimate ones are a primitive's document to
import (~75 kB for 7 joints × 8 basis functions) and a URDF pasted on the admin's page (~21 kB for the bundled WAM).
The upload of a bag streams to disk and has its own limit (``COURTSIDE_MAX_UPLOAD_BYTES``)."""
STREAMED_UPLOADS = frozenset({("POST", f"{API_PREFIX}/recordings")})
"""Routes that read their body as a stream and enforce their own limit."""


def default_extensions() -> list[Extension]:
    """The ``install`` functions of the optional modules in :data:`DEFAULT_EXTENSION_MODULES` that exist."""
    found = []
    for name in DEFAULT_EXTENSION_MODULES:
        if importlib.util.find_spec(name) is not None:
            found.append(importlib.import_module(name).install)
    return found


CLIENT_CLOSED_REQUEST = 499
"""The status the access log records for a request whose client went away before it was answered (the
conventional "client closed request"); no response is sent for it."""


class RequestLogMiddleware:
    """Logs every HTTP request as the event ``http.request`` with method, path, status and duration.

    A client that disconnects before it is answered (an upload abandoned mid-body, a connection dropped while
    the body is read) is a client abort, not a server error: it is logged as ``request.aborted`` (a warning) and
    its ``http.request`` line records status 499. Starlette's ``ClientDisconnect`` raised by reading the body
    of such a request ends here, so it is neither answered with a 500 nor logged as ``request.failed``.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        started = False
        gone = False

        async def receive_and_watch() -> Message:
            nonlocal gone
            message = await receive()
            if message["type"] == "http.disconnect" and not started:
                gone = True
            return message

        async def send_and_record(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive_and_watch, send_and_record)
        except ClientDisconnect:
            gone = True
        finally:
            if gone:
                status = CLIENT_CLOSED_REQUEST
                log_event(
                    logger,
                    "request.aborted",
                    level=logging.WARNING,
                    method=scope["method"],
                    path=scope["path"],
                    status=status,
                )
            log_event(
                logger,
                "http.request",
                level=logging.INFO if status < 500 else logging.ERROR,
                method=scope["method"],
                path=scope["path"],
                status=status,
                duration_ms=round((time.perf_counter() - start) * 1000, 2),
            )


class RequestTooLargeError(StarletteHTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the request body exceeds the limit of {limit} bytes")


class BodyLimitMiddleware:
    """Refuses request bodies above ``limit`` bytes with 413, without reading them into memory.

    A ``Content-Length`` above the limit is refused at the first read of the body, before a byte of it is read; a
    chunked body as soon as what was read passes the limit. FastAPI reads JSON and form bodies whole before it
    parses them, so without this a client could make the server hold any amount in memory. The routes of
    :data:`STREAMED_UPLOADS` pass through.
    """

    def __init__(self, app: ASGIApp, *, limit: int = MAX_REQUEST_BYTES) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or (scope["method"], scope["path"]) in STREAMED_UPLOADS:
            await self.app(scope, receive, send)
            return
        declared = Headers(scope=scope).get("content-length")
        too_long = declared is not None and declared.isdigit() and int(declared) > self.limit
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            if too_long:
                raise RequestTooLargeError(self.limit)
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.limit:
                    raise RequestTooLargeError(self.limit)
            return message

        await self.app(scope, limited_receive, send)


def create_app(
    settings: Settings,
    *,
    database: Database | None = None,
    extensions: Sequence[Extension] | None = None,
) -> FastAPI:
    """Build the Courtside server application.

    Parameters
    ----------
    settings
        Validated settings.
    database
        The database to use; built from ``settings.database_url`` when omitted (and then disposed at shutdown).
    extensions
        ``install(app)`` callables run after the API is wired; :func:`default_extensions` when None.
    """
    owns_database = database is None
    db = database or Database.from_settings(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        from server.jobs import Worker, limit_blas_threads

        limit_blas_threads()
        blobs: BlobStore = app.state.blobs
        stale = blobs.remove_stale_staged()
        if stale:
            log_event(logger, "staging.cleaned", removed=len(stale), directory=str(blobs.staging_dir))
        worker = None
        if settings.embedded_worker:
            worker = Worker(db, settings, name="embedded")
            worker.start()
        log_event(logger, "server.started", version=__version__, database=db.engine.dialect.name)
        try:
            yield
        finally:
            if worker is not None:
                worker.stop()
            if owns_database:
                db.dispose()
            log_event(logger, "server.stopped")

    app = FastAPI(
        title="Courtside",
        version=__version__,
        summary="Recordings in, feedback kept, primitives versioned, refinement as durable jobs.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.database = db
    app.state.blobs = BlobStore(settings.blob_dir, settings.staging_dir)
    app.state.principal_resolvers = [bearer_resolver]
    app.state.login_limiter = LoginLimiter()

    install_problem_handlers(app)
    app.include_router(health_router)
    app.include_router(api_router())
    for install in default_extensions() if extensions is None else extensions:
        install(app)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = problem_openapi(FastAPI.openapi(app))
        return app.openapi_schema

    # FastAPI's documented way to extend the schema is to replace the method on the instance.
    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(BodyLimitMiddleware)
    app.add_middleware(RequestLogMiddleware)
    return app
