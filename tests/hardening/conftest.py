"""Fixtures of the hardening tests: prepared databases (a crew of every role, a published base version), fuzz budgets.

- ``prepared_sqlite`` / ``prepared_postgres``: a migrated database of its own for one test, holding a :class:`Crew`
  (robot ``wam1`` and a second robot ``wam2``, an admin, an operator, evaluators, each with a bearer token) and a
  published base version of ``wam1``, made with :mod:`tests.factories`. Both are copies of a template made once
  per session (migrating and hashing the passwords with argon2 take seconds; a copy takes milliseconds). The
  PostgreSQL one uses the suite's ``postgres_admin_url`` (skipped locally, a failure in CI, when the server is
  unreachable).
- Budgets: ``COURTSIDE_FUZZ_BUDGET=large`` (``make fuzz``) runs the variants marked ``fuzz`` with many more examples;
  the normal run keeps to a small budget and skips them.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import pytest
import sqlalchemy as sa

from server.db import Database, upgrade
from server.settings import Settings
from tests.factories import Team, create_robot, make_team, publish_base
from tests.hardening.processes import PrivatePostgres, postgres_bin_dir

T = TypeVar("T")

SECRET = "hardening-test-secret-key-0123456789abcdef"
N_EVALUATORS = 4
"""The crew's evaluators; every user of the crew has the password :data:`tests.factories.PASSWORD`."""

FUZZ_BUDGET = os.environ.get("COURTSIDE_FUZZ_BUDGET", "small")
LARGE_BUDGET = FUZZ_BUDGET == "large"
large_budget = pytest.mark.skipif(not LARGE_BUDGET, reason="large fuzz budget: run with COURTSIDE_FUZZ_BUDGET=large")
"""Skips a test unless the large fuzz budget is asked for (mark it ``fuzz`` as well, so ``make fuzz`` selects it)."""


def budget(small: T, large: T) -> T:
    """``large`` under ``COURTSIDE_FUZZ_BUDGET=large``, else ``small``."""
    return large if LARGE_BUDGET else small


@dataclass(frozen=True)
class Crew:
    """Everyone who may call the server: the team of :func:`make_team` plus a second robot, with their tokens."""

    team: Team
    other_robot_id: int
    other_robot_token: str
    usernames: dict[str, str]

    @property
    def robot_id(self) -> int:
        return self.team.robot_id

    def token(self, principal: str) -> str | None:
        """The bearer token of ``principal`` (``anonymous`` has none)."""
        return {
            "anonymous": None,
            "robot": self.team.robot_token,
            "other_robot": self.other_robot_token,
            "evaluator": self.team.evaluator_tokens[0],
            "operator": self.team.operator_token,
            "admin": self.team.admin_token,
        }[principal]


PRINCIPALS = ("anonymous", "robot", "other_robot", "evaluator", "operator", "admin")


def make_crew(database: Database, *, n_evaluators: int = N_EVALUATORS) -> Crew:
    team = make_team(database, SECRET, n_evaluators=n_evaluators)
    with database.transaction() as session:
        other_id, other_token = create_robot(session, SECRET, "wam2")
    usernames = {**team.usernames, "evaluator": team.usernames["evaluator0"]}
    return Crew(team, other_id, other_token, usernames)


@dataclass
class Prepared:
    """A migrated database of one test, with the crew and a published base version of ``wam1``.

    Attributes
    ----------
    data_dir
        The data directory the server of this database uses (blobs, staging).
    """

    database_url: str
    database: Database
    crew: Crew
    base_version_id: int
    base_checksum: str
    data_dir: Path
    engine: str
    extra: dict[str, Any] = field(default_factory=dict)

    def settings(self, **overrides: Any) -> Settings:
        values: dict[str, Any] = {
            "data_dir": self.data_dir,
            "database_url": self.database_url,
            "secret_key": SECRET,
            "embedded_worker": False,
            "worker_lease_seconds": 2.0,
            "worker_heartbeat_seconds": 0.5,
            "worker_poll_seconds": 0.05,
            "stats_bootstrap_samples": 200,
            "max_upload_bytes": 4 * 1024 * 1024,
            "log_format": "text",
        }
        values.update(overrides)
        return Settings(**values)

    def environment(self, **overrides: str) -> dict[str, str]:
        """``COURTSIDE_*`` variables of a server or worker process on this database (JSON logs)."""
        values = {
            "COURTSIDE_DATA_DIR": str(self.data_dir),
            "COURTSIDE_DATABASE_URL": self.database_url,
            "COURTSIDE_SECRET_KEY": SECRET,
            "COURTSIDE_WORKER_LEASE_SECONDS": "2",
            "COURTSIDE_WORKER_HEARTBEAT_SECONDS": "0.5",
            "COURTSIDE_WORKER_POLL_SECONDS": "0.05",
            "COURTSIDE_STATS_BOOTSTRAP_SAMPLES": "200",
            "COURTSIDE_MAX_UPLOAD_BYTES": str(4 * 1024 * 1024),
            "COURTSIDE_LOG_FORMAT": "json",
            "COURTSIDE_LOG_LEVEL": "INFO",
        }
        values.update({f"COURTSIDE_{key.upper()}": value for key, value in overrides.items()})
        return values

    def scalar(self, sql: str, **params: Any) -> Any:
        with self.database.reading() as session:
            return session.scalar(sa.text(sql), params)

    def rows(self, sql: str, **params: Any) -> list[Any]:
        with self.database.reading() as session:
            return list(session.execute(sa.text(sql), params).all())


def prepare(url: str) -> tuple[Crew, int, str]:
    """Migrate ``url``, add the crew and publish a base version of ``wam1``; returns (crew, version id, checksum)."""
    upgrade(url)
    database = Database(url)
    try:
        crew = make_crew(database)
        version_id, checksum = publish_base(database, crew.robot_id)
        if database.is_sqlite:
            with database.engine.connect() as connection:
                connection.exec_driver_sql("PRAGMA wal_checkpoint(TRUNCATE)")
    finally:
        database.dispose()
    return crew, version_id, checksum


def _admin(admin_url: str, statement: str) -> None:
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as connection:
            connection.execute(sa.text(statement))
    finally:
        admin.dispose()


class Templates:
    """The prepared template databases of the session, one per engine, made when first asked for."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self._sqlite: tuple[Path, tuple[Crew, int, str]] | None = None
        self._postgres: tuple[str, str, tuple[Crew, int, str]] | None = None

    def sqlite(self) -> tuple[Path, tuple[Crew, int, str]]:
        if self._sqlite is None:
            path = self.directory / "template.sqlite3"
            self._sqlite = (path, prepare(f"sqlite:///{path}"))
        return self._sqlite

    def postgres(self, admin_url: str) -> tuple[str, tuple[Crew, int, str]]:
        if self._postgres is None:
            name = f"courtside_htpl_{uuid.uuid4().hex[:12]}"
            _admin(admin_url, f'CREATE DATABASE "{name}"')
            url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
            self._postgres = (admin_url, name, prepare(url))
        return self._postgres[1], self._postgres[2]

    def drop(self) -> None:
        if self._postgres is not None:
            _admin(self._postgres[0], f'DROP DATABASE IF EXISTS "{self._postgres[1]}" WITH (FORCE)')


@pytest.fixture(scope="session")
def hardening_templates(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Templates]:
    made = Templates(tmp_path_factory.mktemp("hardening-templates"))
    try:
        yield made
    finally:
        made.drop()


@contextmanager
def copied_sqlite(templates: Templates, directory: Path) -> Iterator[Prepared]:
    """A copy of the SQLite template under ``directory`` (its data directory is ``directory / "var"``)."""
    source, (crew, version_id, checksum) = templates.sqlite()
    target = directory / "var" / "courtside.sqlite3"
    target.parent.mkdir(parents=True)
    shutil.copyfile(source, target)
    url = f"sqlite:///{target}"
    database = Database(url)
    try:
        yield Prepared(url, database, crew, version_id, checksum, directory / "var", "sqlite")
    finally:
        database.dispose()


@contextmanager
def copied_postgres(templates: Templates, admin_url: str, directory: Path) -> Iterator[Prepared]:
    """A database made from the PostgreSQL template (dropped afterwards), data directory ``directory / "var"``."""
    template, (crew, version_id, checksum) = templates.postgres(admin_url)
    name = f"courtside_h_{uuid.uuid4().hex[:12]}"
    _admin(admin_url, f'CREATE DATABASE "{name}" TEMPLATE "{template}"')
    url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    database = Database(url)
    try:
        yield Prepared(url, database, crew, version_id, checksum, directory / "var", "postgresql")
    finally:
        database.dispose()
        _admin(admin_url, f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture
def prepared_sqlite(tmp_path: Path, hardening_templates: Templates) -> Iterator[Prepared]:
    with copied_sqlite(hardening_templates, tmp_path) as prepared:
        yield prepared


@pytest.fixture
def prepared_postgres(tmp_path: Path, hardening_templates: Templates, postgres_admin_url: str) -> Iterator[Prepared]:
    with copied_postgres(hardening_templates, postgres_admin_url, tmp_path) as prepared:
        yield prepared


ENGINES = ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]


@pytest.fixture(params=ENGINES)
def prepared(request: pytest.FixtureRequest, tmp_path: Path, hardening_templates: Templates) -> Iterator[Prepared]:
    """A prepared database of one test, on each engine in turn."""
    if request.param == "sqlite":
        with copied_sqlite(hardening_templates, tmp_path) as made:
            yield made
    else:
        admin_url = request.getfixturevalue("postgres_admin_url")
        with copied_postgres(hardening_templates, admin_url, tmp_path) as made:
            yield made


@pytest.fixture(scope="module", params=ENGINES)
def prepared_module(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory, hardening_templates: Templates
) -> Iterator[Prepared]:
    """A prepared database shared by the tests of one module, on each engine in turn."""
    directory = tmp_path_factory.mktemp(f"prepared-{request.param}")
    if request.param == "sqlite":
        with copied_sqlite(hardening_templates, directory) as made:
            yield made
    else:
        admin_url = request.getfixturevalue("postgres_admin_url")
        with copied_postgres(hardening_templates, admin_url, directory) as made:
            yield made


IN_CI = os.environ.get("COURTSIDE_CI") == "1"


@pytest.fixture(scope="module")
def private_postgres() -> Iterator[PrivatePostgres]:
    """A PostgreSQL server of the module's own (``initdb`` in a temporary directory), for tests that restart it.

    Locally it skips when the PostgreSQL binaries are not installed; in CI (``COURTSIDE_CI=1``) that is a failure.
    """
    bin_dir = postgres_bin_dir()
    if bin_dir is None:
        reason = "PostgreSQL's initdb and pg_ctl are not installed"
        if IN_CI:
            pytest.fail(f"required in CI: {reason}", pytrace=False)
        pytest.skip(reason)
    server = PrivatePostgres(bin_dir)
    try:
        server.create()
        yield server
    finally:
        server.destroy()


@pytest.fixture(scope="module")
def prepared_sqlite_module(
    tmp_path_factory: pytest.TempPathFactory, hardening_templates: Templates
) -> Iterator[Prepared]:
    """A prepared SQLite database shared by the tests of one module (for what does not depend on the engine)."""
    with copied_sqlite(hardening_templates, tmp_path_factory.mktemp("prepared-sqlite-only")) as made:
        yield made
