"""Fixtures of the server tests: one real database per test module and engine, and a live server on it.

``populated`` is parametrised over a SQLite file and a PostgreSQL database (the PostgreSQL half skips locally and
fails in CI when the server is unreachable, through the suite's ``postgres_admin_url``), each a copy of a migrated
template holding a team (robot, admin, operator, evaluators). ``stack`` serves the app on it with uvicorn on a
free loopback port; ``api`` gives each test that stack with the data tables emptied (users, robots and tokens
stay).
"""

from __future__ import annotations

import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa
import uvicorn

from courtside.primitive import StrokePrimitive
from server.app import create_app
from server.blobs import BlobStore
from server.db import Database, upgrade
from server.settings import Settings
from tests.factories import Team, make_team, publish_base
from tests.server.factories import write_stroke

SECRET = "test-secret-key-that-is-long-enough-0123456789"
DATA_TABLES = (
    "skips",
    "feedback_edits",
    "feedback",
    "stroke_data",
    "strokes",
    "ground_truths",
    "recordings",
    "primitive_versions",
    "job_events",
    "jobs",
    "audit_events",
)

ENGINES = ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]


class Templates:
    """One migrated database per engine with a team in it, made once per session and copied for each module.

    Migrating and hashing the team's passwords (argon2, deliberately slow) take seconds; copying a SQLite file
    or creating a PostgreSQL database from a template takes a fraction of that.
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._sqlite: tuple[Path, Team] | None = None
        self._postgres: tuple[str, str, Team] | None = None

    @staticmethod
    def _populate(url: str) -> Team:
        upgrade(url)
        database = Database(url)
        try:
            team = make_team(database, SECRET, n_evaluators=3)
            if database.is_sqlite:
                with database.engine.connect() as connection:
                    connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            database.dispose()
        return team

    def sqlite(self) -> tuple[Path, Team]:
        if self._sqlite is None:
            path = self.directory / "template.sqlite3"
            self._sqlite = (path, self._populate(f"sqlite:///{path}"))
        return self._sqlite

    def postgres(self, admin_url: str) -> tuple[str, Team]:
        if self._postgres is None:
            name = f"courtside_tpl_{uuid.uuid4().hex[:12]}"
            _admin(admin_url, f'CREATE DATABASE "{name}"')
            url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
            self._postgres = (admin_url, name, self._populate(url))
        return self._postgres[1], self._postgres[2]

    def drop(self) -> None:
        if self._postgres is not None:
            admin_url, name, _ = self._postgres
            _admin(admin_url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _admin(admin_url: str, statement: str) -> None:
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.execute(sa.text(statement))
    finally:
        admin.dispose()


@pytest.fixture(scope="session")
def templates(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Templates]:
    made = Templates(tmp_path_factory.mktemp("templates"))
    try:
        yield made
    finally:
        made.drop()


@pytest.fixture(scope="module", params=ENGINES)
def populated(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, templates: Templates
) -> Iterator[tuple[str, Team]]:
    """A database of its own for one test module (a SQLite file or a PostgreSQL database), migrated, with a team."""
    if request.param == "sqlite":
        source, team = templates.sqlite()
        target = tmp_path_factory.mktemp("sqlite") / "courtside.sqlite3"
        shutil.copyfile(source, target)
        yield f"sqlite:///{target}", team
        return
    admin_url = request.getfixturevalue("postgres_admin_url")
    template, team = templates.postgres(admin_url)
    name = f"courtside_s_{uuid.uuid4().hex[:12]}"
    _admin(admin_url, f'CREATE DATABASE "{name}" TEMPLATE "{template}"')
    try:
        yield sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False), team
    finally:
        _admin(admin_url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


class LiveServer:
    """The app served by uvicorn in a thread on a free loopback port."""

    def __init__(self, app: Any) -> None:
        config = uvicorn.Config(app, host="127.0.0.1", port=0, log_config=None, access_log=False, lifespan="on")
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="live-server", daemon=True)

    def start(self) -> str:
        self._thread.start()
        deadline = time.monotonic() + 10
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.01)
        port = self._server.servers[0].sockets[0].getsockname()[1]
        return f"http://127.0.0.1:{port}"

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(10)


class BagPool:
    """Recordings written once per session and handed out again to every test.

    Writing a bag takes tens of milliseconds; tests start from empty tables, so the n-th recording a test asks
    for with the same arguments can be the same file in every test (and on both engines).
    """

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._rng = np.random.default_rng(2024)
        self._bags: dict[tuple[tuple[str, Any], ...], list[Path]] = {}
        self._taken: dict[tuple[tuple[str, Any], ...], int] = {}
        self._lock = threading.Lock()

    def take(self, kwargs: dict[str, Any]) -> Path:
        key = tuple(sorted(kwargs.items()))
        with self._lock:
            index = self._taken.get(key, 0)
            self._taken[key] = index + 1
            bags = self._bags.setdefault(key, [])
            while len(bags) <= index:
                bags.append(write_stroke(self.directory, self._rng, **kwargs))
            return bags[index]

    def restart(self) -> None:
        with self._lock:
            self._taken.clear()


@pytest.fixture(scope="session")
def bag_pool(tmp_path_factory: pytest.TempPathFactory) -> BagPool:
    return BagPool(tmp_path_factory.mktemp("bags"))


@dataclass
class Stack:
    """A migrated database with a team, served live; clients for each role."""

    settings: Settings
    database: Database
    app: Any
    base_url: str
    team: Team
    tmp: Path
    pool: BagPool
    clients: dict[str, httpx.Client] = field(default_factory=dict)

    @property
    def blobs(self) -> BlobStore:
        return self.app.state.blobs

    def client(self, token: str | None = None) -> httpx.Client:
        key = token or ""
        if key not in self.clients:
            headers = {"Authorization": f"Bearer {token}"} if token else {}
            self.clients[key] = httpx.Client(base_url=self.base_url, headers=headers, timeout=60)
        return self.clients[key]

    @property
    def anonymous(self) -> httpx.Client:
        return self.client()

    @property
    def robot(self) -> httpx.Client:
        return self.client(self.team.robot_token)

    @property
    def operator(self) -> httpx.Client:
        return self.client(self.team.operator_token)

    @property
    def admin(self) -> httpx.Client:
        return self.client(self.team.admin_token)

    def evaluator(self, index: int = 0) -> httpx.Client:
        return self.client(self.team.evaluator_tokens[index])

    def publish_base(self, primitive: StrokePrimitive | None = None) -> tuple[int, str]:
        """Store and publish a base version for the team's robot; returns (version id, checksum)."""
        return publish_base(self.database, self.team.robot_id, primitive)

    def bag(self, **kwargs: Any) -> Path:
        """A distinct recording for this test (with ``kwargs`` as for :func:`synthetic_stroke`)."""
        return self.pool.take(kwargs)

    def upload(self, path: Path) -> dict[str, Any]:
        response = self.robot.post("/api/v1/recordings", content=path.read_bytes())
        assert response.status_code in (200, 201), response.text
        return response.json()

    def upload_strokes(self, n: int, **kwargs: Any) -> list[int]:
        return [self.upload(self.bag(**kwargs))["stroke_id"] for _ in range(n)]

    def count(self, table: str) -> int:
        with self.database.reading() as session:
            return int(session.scalar(sa.text(f"SELECT count(*) FROM {table}")) or 0)

    def reset(self) -> None:
        """Empty the data tables (users, robots and tokens stay) and the data directory's blobs."""
        self.pool.restart()
        with self.database.transaction() as session:
            if self.database.is_sqlite:
                for table in DATA_TABLES:
                    session.execute(sa.text(f"DELETE FROM {table}"))
            else:
                session.execute(sa.text(f"TRUNCATE {', '.join(DATA_TABLES)} RESTART IDENTITY CASCADE"))
            session.execute(sa.text("UPDATE robots SET version_counter = 0"))
        for path in sorted(self.settings.blob_dir.rglob("*"), reverse=True):
            if path.is_file():
                path.unlink()


def make_settings(tmp: Path, database_url: str, **overrides: Any) -> Settings:
    values: dict[str, Any] = {
        "data_dir": tmp / "var",
        "database_url": database_url,
        "secret_key": SECRET,
        "embedded_worker": False,
        "worker_lease_seconds": 2.0,
        "worker_heartbeat_seconds": 0.5,
        "worker_poll_seconds": 0.05,
        "stats_bootstrap_samples": 500,
        "max_upload_bytes": 4 * 1024 * 1024,
        "log_format": "text",
    }
    values.update(overrides)
    return Settings(**values)


@pytest.fixture(scope="module")
def stack(populated: tuple[str, Team], tmp_path_factory: pytest.TempPathFactory, bag_pool: BagPool) -> Iterator[Stack]:
    database_url, team = populated
    tmp = tmp_path_factory.mktemp("server")
    settings = make_settings(tmp, database_url)
    database = Database(database_url)
    app = create_app(settings, database=database, extensions=[])
    server = LiveServer(app)
    result = Stack(settings, database, app, server.start(), team, tmp, bag_pool)
    try:
        yield result
    finally:
        for client in result.clients.values():
            client.close()
        server.stop()
        database.dispose()


@pytest.fixture
def api(stack: Stack) -> Stack:
    """The module's stack with empty data tables."""
    stack.reset()
    return stack
