"""A client that gives up mid-request is a client abort (499), not a server error; stale staged uploads go at start."""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from courtside.logs import record_fields
from server.app import create_app
from tests.server.conftest import LiveServer, Stack, make_settings


def _events(caplog: pytest.LogCaptureFixture) -> list[tuple[str, int, dict[str, Any]]]:
    return [(r.getMessage(), r.levelno, dict(record_fields(r))) for r in caplog.records]


def _abandoned(app: Any, method: str, path: str, token: str, first_chunk: bytes, declared: int) -> list[dict[str, Any]]:
    """Drive ``app`` with a request whose client sends ``first_chunk`` of a ``declared``-byte body and disconnects.

    Returns the messages the app sent; the app must return normally (a client gone is nothing to raise about)."""
    scope = {
        "type": "http",
        "asgi": {"version": "3.0", "spec_version": "2.3"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "root_path": "",
        "query_string": b"",
        "headers": [
            (b"host", b"testserver"),
            (b"authorization", f"Bearer {token}".encode()),
            (b"content-type", b"application/octet-stream"),
            (b"content-length", str(declared).encode()),
        ],
        "client": ("127.0.0.1", 50000),
        "server": ("testserver", 80),
        "state": {},
    }
    incoming: Iterator[dict[str, Any]] = iter(
        [{"type": "http.request", "body": first_chunk, "more_body": True}, {"type": "http.disconnect"}]
    )
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        message = next(incoming, None)
        if message is None:
            await asyncio.sleep(3600)  # a client that is gone sends nothing more
            raise AssertionError("unreachable")
        return message

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    asyncio.run(asyncio.wait_for(app(scope, receive, send), 30))
    return sent


def _assert_logged_as_abort(caplog: pytest.LogCaptureFixture, path: str) -> None:
    events = _events(caplog)
    names = [name for name, _, _ in events]
    assert "request.failed" not in names, events
    aborted = [(level, fields) for name, level, fields in events if name == "request.aborted"]
    assert len(aborted) == 1, events
    level, fields = aborted[0]
    assert level in (logging.INFO, logging.WARNING)
    assert fields["path"] == path and fields["status"] == 499
    access = [(level, fields) for name, level, fields in events if name == "http.request"]
    assert len(access) == 1, events
    assert access[0][1]["status"] == 499 and access[0][0] < logging.ERROR


def test_an_upload_abandoned_mid_body_is_a_client_abort_and_leaves_nothing_staged(
    api: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    data = api.bag().read_bytes()
    with caplog.at_level(logging.INFO):
        _abandoned(api.app, "POST", "/api/v1/recordings", api.team.robot_token, data[:1000], len(data))
    _assert_logged_as_abort(caplog, "/api/v1/recordings")
    assert [p for p in api.settings.staging_dir.glob("*") if p.is_file()] == []
    assert api.count("recordings") == 0


def test_a_json_body_abandoned_mid_body_is_a_client_abort_too(api: Stack, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO):
        _abandoned(api.app, "POST", "/api/v1/primitives", api.team.operator_token, b'{"document": {', 5000)
    _assert_logged_as_abort(caplog, "/api/v1/primitives")


def test_a_robot_that_hangs_up_mid_upload_on_the_live_server_is_logged_as_an_abort(
    api: Stack, caplog: pytest.LogCaptureFixture
) -> None:
    data = api.bag().read_bytes()
    host, port = api.base_url.removeprefix("http://").split(":")
    head = (
        f"POST /api/v1/recordings HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {api.team.robot_token}\r\n"
        f"Content-Type: application/octet-stream\r\nContent-Length: {len(data)}\r\n\r\n"
    )
    with caplog.at_level(logging.INFO):
        with socket.create_connection((host, int(port))) as connection:
            connection.sendall(head.encode() + data[: len(data) // 2])
            deadline = time.monotonic() + 10
            while not any(p.is_file() for p in api.settings.staging_dir.glob("upload-*.part")):
                assert time.monotonic() < deadline, "the upload was never staged"
                time.sleep(0.01)
        deadline = time.monotonic() + 10
        while not any(name == "http.request" for name, _, _ in _events(caplog)):
            assert time.monotonic() < deadline, "the aborted request was never logged"
            time.sleep(0.01)
    _assert_logged_as_abort(caplog, "/api/v1/recordings")
    assert [(r.name, r.getMessage()) for r in caplog.records if r.levelno >= logging.ERROR] == []
    assert [p for p in api.settings.staging_dir.glob("*") if p.is_file()] == []


def test_stale_staged_uploads_are_removed_when_the_server_starts(stack: Stack, tmp_path: Path) -> None:
    settings = make_settings(tmp_path, stack.settings.database_url)
    staging = settings.staging_dir
    staging.mkdir(parents=True)
    hour_ago = time.time() - 3600
    stale = [staging / f"upload-{i:032x}.part" for i in range(3)]
    for path in stale:
        path.write_bytes(b"half an upload left by a crash")
        os.utime(path, (hour_ago, hour_ago))
    live = staging / f"upload-{99:032x}.part"  # being written right now by another process (a CLI import)
    live.write_bytes(b"an upload in progress")
    others = [staging / "notes.txt", staging / "upload-not-ours.bin", settings.data_dir / "keep.part"]
    for path in others:
        path.write_text("not a staged upload")
        os.utime(path, (hour_ago, hour_ago))
    (staging / "a-directory.part").mkdir()

    server = LiveServer(create_app(settings, database=stack.database, extensions=[]))
    try:
        server.start()
        assert [path for path in stale if path.exists()] == []
        assert live.exists()
        assert all(path.exists() for path in others)
        assert (staging / "a-directory.part").is_dir()
    finally:
        server.stop()
