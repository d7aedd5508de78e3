"""The factories every suite that populates a server shares: users and robots with their tokens, the standard team,
the base primitive and its published version.

A pytest plugin, registered once in tests/conftest.py, so its fixtures reach every test; the conftests of
tests/server, tests/webui and tests/hardening build their databases with its functions, and tests that need one
more user or robot call them too. The server's modules are imported inside the functions that use them, so that
running the core's tests alone does not load the server.
"""

from __future__ import annotations

import functools
import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pytest

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from courtside.primitive import StrokePrimitive
    from server.accounts import IssuedToken
    from server.db import Database
    from server.models import User

PASSWORD = "password123"
"""The password of every user the factories create."""
BASE_SEED = 12345
"""The seed of the base primitive most suites publish (:func:`shared_primitive`)."""


@dataclass(frozen=True)
class Team:
    """A populated server: one robot and a user of every role, with their bearer tokens.

    ``usernames`` maps ``admin``, ``operator``, ``evaluator0``, ``evaluator1``, … to the users' names (all with
    :data:`PASSWORD`).
    """

    robot_id: int
    robot_token: str
    admin_id: int
    admin_token: str
    operator_id: int
    operator_token: str
    evaluator_ids: tuple[int, ...]
    evaluator_tokens: tuple[str, ...]
    usernames: dict[str, str]

    @staticmethod
    def header(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}


def create_user(
    session: Session, secret_key: str, username: str, role: str, *, password: str = PASSWORD, token_name: str = "t"
) -> tuple[User, IssuedToken]:
    """Create a user with ``role`` and issue it a bearer token named ``token_name``; returns both."""
    from server import accounts
    from server.audit import CLI

    user = accounts.create_user(session, username=username, password=password, role=role, actor=CLI)
    return user, accounts.issue_user_token(session, secret_key, user, name=token_name, actor=CLI)


def create_robot(session: Session, secret_key: str, name: str, *, urdf: str | None = None) -> tuple[int, str]:
    """Create a robot (the default URDF unless ``urdf``) with a bearer token; returns (robot id, token)."""
    from server import accounts
    from server.audit import CLI

    robot = accounts.create_robot(session, name=name, urdf=urdf, actor=CLI)
    return robot.id, accounts.issue_robot_token(session, secret_key, robot, name="robot", actor=CLI).secret


def team_usernames(robot: str = "wam1", n_evaluators: int = 2) -> dict[str, str]:
    """The users :func:`make_team` creates, by role name: ``{"admin": "wam1-admin", …, "evaluator0": …}``."""
    names = ["admin", "operator"] + [f"evaluator{i}" for i in range(n_evaluators)]
    return {name: f"{robot}-{name}" for name in names}


def make_team(database: Database, secret_key: str, *, robot: str = "wam1", n_evaluators: int = 2) -> Team:
    """Create a robot, then an admin, an operator and ``n_evaluators`` evaluators, each with a token."""
    usernames = team_usernames(robot, n_evaluators)
    with database.transaction() as session:
        robot_id, robot_token = create_robot(session, secret_key, robot)
        tokens: dict[str, tuple[int, str]] = {}
        for name, username in usernames.items():
            role = "evaluator" if name.startswith("evaluator") else name
            user, issued = create_user(session, secret_key, username, role)
            tokens[name] = (user.id, issued.secret)
        evaluators = [tokens[f"evaluator{i}"] for i in range(n_evaluators)]
        return Team(
            robot_id=robot_id,
            robot_token=robot_token,
            admin_id=tokens["admin"][0],
            admin_token=tokens["admin"][1],
            operator_id=tokens["operator"][0],
            operator_token=tokens["operator"][1],
            evaluator_ids=tuple(i for i, _ in evaluators),
            evaluator_tokens=tuple(t for _, t in evaluators),
            usernames=usernames,
        )


@functools.cache
def shared_primitive(seed: int = BASE_SEED) -> StrokePrimitive:
    """The base primitive of ``seed``, fitted once per session (fitting is deterministic but takes a moment)."""
    from tests.server.factories import base_primitive

    return base_primitive(np.random.default_rng(seed))


def publish_base(
    database: Database, robot_id: int, primitive: StrokePrimitive | None = None, *, source: str = "import"
) -> tuple[int, str]:
    """Store ``primitive`` (default :func:`shared_primitive`) as a version of ``robot_id`` with its safety report
    and publish it without approval; returns (version id, checksum)."""
    from server import versions
    from server.audit import CLI
    from tests.server.factories import model

    primitive = primitive or shared_primitive()
    with database.transaction() as session:
        version = versions.create_version(
            session,
            robot_id=robot_id,
            primitive=primitive,
            source=source,
            safety=versions.safety_report(primitive, model()),
            actor=CLI,
        )
        versions.publish(session, version.id, actor=CLI, require_approval=False)
        return version.id, version.checksum


@pytest.fixture
def rng(request: pytest.FixtureRequest) -> np.random.Generator:
    """A generator seeded from the test's name, so every test is reproducible on its own."""
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))
