"""``courtside-server``: what each command does, and that what it prints is true (on a real SQLite file)."""

from __future__ import annotations

import io
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from server.auth import principal_for_token
from server.cli import main
from server.db import Database
from server.models import PrimitiveVersion
from tests.factories import shared_primitive
from tests.server.conftest import SECRET
from tests.server.factories import write_stroke


class Cli:
    """Runs ``courtside-server`` in this process and captures what it prints."""

    def __init__(self, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> None:
        self._capsys = capsys
        self._monkeypatch = monkeypatch

    def __call__(self, *argv: str, stdin: str | None = None) -> tuple[int, str, str]:
        if stdin is not None:
            self._monkeypatch.setattr("sys.stdin", io.StringIO(stdin))
        code = main(list(argv))
        captured = self._capsys.readouterr()
        return code, captured.out, captured.err


@pytest.fixture
def cli(capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch) -> Cli:
    return Cli(capsys, monkeypatch)


@pytest.fixture
def env(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("COURTSIDE_DATA_DIR", str(tmp_path / "var"))
    monkeypatch.setenv("COURTSIDE_SECRET_KEY", SECRET)
    return tmp_path


def _database(env: Path) -> Database:
    return Database(f"sqlite:///{env / 'var' / 'courtside.sqlite3'}")


def test_without_a_command_it_prints_its_help(cli: Cli) -> None:
    code, out, _ = cli()
    assert code == 2 and "serve" in out and "primitives" in out


def test_bad_settings_stop_it_with_the_reason(cli: Cli, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("COURTSIDE_SECRET_KEY", raising=False)
    monkeypatch.delenv("COURTSIDE_DEMO", raising=False)
    code, _, err = cli("users", "list")
    assert code == 2
    assert err == (
        "courtside-server: invalid settings: COURTSIDE_SECRET_KEY must be set "
        "(the default is accepted only with COURTSIDE_DEMO=1)\n"
    )


def test_an_unmigrated_database_is_refused_until_it_is_migrated(env: Path, cli: Cli) -> None:
    for argv in (("users", "list"), ("serve",), ("worker",)):
        code, _, err = cli(*argv)
        assert code == 1
        assert "has no schema yet (it was never migrated)" in err and "courtside-server migrate" in err
    assert cli("migrate")[1] == "migrated the database from empty to revision 0001\n"
    assert cli("migrate")[1] == "the database is already at revision 0001\n"
    assert cli("users", "list")[1].endswith("0 user(s)\n")


def test_users_are_created_listed_changed_and_given_tokens(env: Path, cli: Cli) -> None:
    cli("migrate")
    code, out, _ = cli("users", "create", "alice", "--role", "operator", "--password-stdin", stdin="long-password\n")
    assert (code, out) == (0, "created user alice (id 1, role operator)\n")
    code, _, err = cli("users", "create", "bob", "--password-stdin", stdin="short\n")
    assert (code, err) == (1, "courtside-server: the password must be at least 8 characters long\n")
    assert cli("users", "set-role", "alice", "admin")[1] == "user alice: role operator -> admin\n"
    listing = cli("users", "list")[1]
    assert re.search(r"1\s+alice\s+admin\s+yes", listing)
    code, out, _ = cli("users", "token", "alice", "--name", "laptop")
    header, token = out.splitlines()
    assert header == "token 1 ('laptop') for user alice; it is shown only now, store it:"
    database = _database(env)
    try:
        with database.reading() as session:
            principal = principal_for_token(session, SECRET, token)
    finally:
        database.dispose()
    assert principal is not None and (principal.name, principal.role) == ("alice", "admin")
    assert cli("users", "set-role", "nobody", "admin")[2] == "courtside-server: no user named 'nobody'\n"


def test_users_are_reactivated_and_the_last_admin_keeps_the_role(env: Path, cli: Cli) -> None:
    cli("migrate")
    cli("users", "create", "root", "--role", "admin", "--password-stdin", stdin="long-password\n")
    cli("users", "create", "dora", "--password-stdin", stdin="long-password\n")
    code, _, err = cli("users", "set-role", "root", "operator")
    assert (code, err) == (1, "courtside-server: root is the last active admin; make another user an admin first\n")
    database = _database(env)
    try:
        with database.transaction() as session:
            session.execute(sa.text("UPDATE users SET active = :f WHERE username = 'dora'"), {"f": False})
    finally:
        database.dispose()
    assert cli("users", "reactivate", "dora") == (0, "user dora is active again\n", "")
    assert re.search(r"2\s+dora\s+evaluator\s+yes", cli("users", "list")[1])
    assert cli("users", "reactivate", "dora") == (0, "user dora is already active\n", "")
    assert cli("users", "reactivate", "nobody") == (1, "", "courtside-server: no user named 'nobody'\n")
    database = _database(env)
    try:
        with database.reading() as session:
            events = session.execute(
                sa.text(
                    "SELECT action, actor FROM audit_events WHERE target_type = 'user' AND target_id = 2 ORDER BY id"
                )
            ).all()
    finally:
        database.dispose()
    assert [tuple(e) for e in events] == [("user.create", "system:cli"), ("user.activate", "system:cli")]


def test_robots_are_created_and_given_tokens(env: Path, cli: Cli) -> None:
    cli("migrate")
    code, out, _ = cli("robots", "create", "wam1")
    assert code == 0 and out.startswith("created robot wam1 (id 1) from the bundled URDF (sha256 ")
    assert cli("robots", "create", "wam1")[2] == "courtside-server: the robot name 'wam1' is taken\n"
    header, token = cli("robots", "token", "wam1")[1].splitlines()
    assert header == "token 1 ('robot') for robot wam1; it is shown only now, store it:"
    database = _database(env)
    try:
        with database.reading() as session:
            principal = principal_for_token(session, SECRET, token)
    finally:
        database.dispose()
    assert principal is not None and (principal.kind, principal.name) == ("robot", "wam1")


def test_fit_makes_a_published_version_1_from_demonstration_bags(env: Path, cli: Cli) -> None:
    cli("migrate")
    cli("robots", "create", "wam1")
    rng = np.random.default_rng(5)
    demos = env / "demos"
    for _ in range(6):
        write_stroke(demos, rng)
    code, out, err = cli("primitives", "fit", str(demos), "--robot", "wam1", "--n-basis", "8")
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].startswith(f"fitted 6 demonstrations from {demos}: ")
    assert lines[1:] == ["stored version 1 (id 1) of robot wam1", "published version 1 (id 1)"]
    database = _database(env)
    try:
        with database.reading() as session:
            version = session.scalar(sa.select(PrimitiveVersion))
            assert (version.version, version.status, version.source) == (1, "published", "fit")
            assert version.fit["n_demos"] == 6 and version.safety["ok"] is True
    finally:
        database.dispose()
    listing = cli("primitives", "list", "--robot", "wam1")[1]
    assert re.search(r"1\s+wam1\s+1\s+published\s+fit", listing)


def test_fit_needs_at_least_two_bags(env: Path, cli: Cli) -> None:
    cli("migrate")
    cli("robots", "create", "wam1")
    (env / "empty").mkdir()
    code, _, err = cli("primitives", "fit", str(env / "empty"), "--robot", "wam1")
    assert (
        code == 1
        and err == f"courtside-server: {env / 'empty'} holds 0 bag file(s) (.mcap, .db3, .bag); need at least 2\n"
    )


def test_a_primitive_file_is_imported_and_published(env: Path, cli: Cli) -> None:
    cli("migrate")
    cli("robots", "create", "wam1")
    primitive = shared_primitive()
    path = env / "primitive.json"
    path.write_text(primitive.to_json())
    code, out, _ = cli("primitives", "import", str(path), "--robot", "wam1")
    assert code == 0
    assert out == f"imported {path} as version 1 (id 1) of robot wam1, checksum {primitive.checksum[:12]}…\n"
    assert cli("primitives", "publish", "1")[1] == "version 1 (id 1) is published for robot 1\n"
    path.write_text("{}")
    code, _, err = cli("primitives", "import", str(path), "--robot", "wam1")
    assert code == 1 and err.startswith("courtside-server: not a valid stroke primitive:")


def _wait_for_line(process: subprocess.Popen[str], expected: str, timeout: float = 60) -> str:
    deadline = time.monotonic() + timeout
    assert process.stdout is not None
    while time.monotonic() < deadline:
        line = process.stdout.readline()
        if expected in line:
            return line
        assert line or process.poll() is None, f"the process exited with {process.poll()}"
    raise AssertionError(f"no line with {expected!r} within {timeout} s")


def test_serve_and_worker_run_as_processes_and_stop_on_sigterm(env: Path) -> None:
    environment = {**os.environ, "COURTSIDE_LOG_LEVEL": "WARNING"}
    port = _free_port()
    serve = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--migrate", "--port", str(port), "--no-worker"],
        env=environment,
        stdout=subprocess.PIPE,
        text=True,
    )
    worker = None
    try:
        line = _wait_for_line(serve, "courtside-server")
        assert f"on http://127.0.0.1:{port} (without a worker)" in line
        deadline = time.monotonic() + 30
        while True:
            try:
                ready = httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline, "the server never answered"
                time.sleep(0.1)
        assert ready.json() == {"status": "ready", "revision": "0001"}
        worker = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "worker", "--name", "extra"],
            env=environment,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert "running refine" in _wait_for_line(worker, "worker extra@")
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(30) == 0
        assert worker.stdout is not None and "stopped" in worker.stdout.read()
        serve.send_signal(signal.SIGTERM)
        # uvicorn shuts down gracefully, then re-raises the signal it caught, so the exit status names SIGTERM.
        assert serve.wait(30) in (0, -signal.SIGTERM)
    finally:
        for process in (serve, worker):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait(10)


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])
