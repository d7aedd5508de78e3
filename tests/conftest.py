"""Suite-wide fixtures: the optional services (PostgreSQL, a real browser) and CI's strictness about them.

Locally a test that needs PostgreSQL or Chromium skips with the reason when the service is missing. With
``COURTSIDE_CI=1`` (set by ``.ci/run``) the same absence is a failure: CI never passes by skipping them.

The factories of users, robots and published versions, and the ``rng`` fixture, are the plugin
:mod:`tests.factories`, registered here (the only conftest where pytest takes ``pytest_plugins``).
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Iterator

import pytest

pytest_plugins = ["tests.factories"]

IN_CI = os.environ.get("COURTSIDE_CI") == "1"
DEFAULT_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _missing(reason: str) -> None:
    if IN_CI:
        pytest.fail(f"required in CI: {reason}", pytrace=False)
    pytest.skip(reason)


def _postgres_admin_url() -> str:
    return os.environ.get("COURTSIDE_TEST_POSTGRES_URL", DEFAULT_POSTGRES_URL)


@pytest.fixture(scope="session")
def postgres_admin_url() -> str:
    """URL of a reachable PostgreSQL database the suite may create and drop databases from."""
    import sqlalchemy as sa

    url = _postgres_admin_url()
    engine = sa.create_engine(url, connect_args={"connect_timeout": 3})
    try:
        with engine.connect() as connection:
            connection.execute(sa.text("select 1"))
    except Exception as exc:  # any failure to reach the server means "not available"
        _missing(f"PostgreSQL not reachable at {url}: {type(exc).__name__}")
    finally:
        engine.dispose()
    return url


@pytest.fixture
def postgres_url(postgres_admin_url: str) -> Iterator[str]:
    """A fresh, empty PostgreSQL database for one test, dropped afterwards."""
    import sqlalchemy as sa

    name = f"courtside_t_{uuid.uuid4().hex[:12]}"
    admin = sa.create_engine(postgres_admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(postgres_admin_url).set(database=name)
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as connection:
            connection.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(scope="session")
def chromium_path() -> str:
    """Path of Debian's chromium executable for Playwright (``COURTSIDE_CHROMIUM`` overrides)."""
    path = os.environ.get("COURTSIDE_CHROMIUM") or shutil.which("chromium")
    if not path or not os.path.exists(path):
        _missing("Debian's chromium is not installed (apt-get install chromium)")
    return path
