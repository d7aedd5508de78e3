"""Users, robots and their tokens, created and changed programmatically (the API, the CLI, the demo and tests).

Every change is audited. Functions add to the caller's session and flush; the caller commits, so a change and
its audit event land together (``with database.transaction() as session: create_user(session, ...)``).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta

import sqlalchemy as sa
from sqlalchemy.orm import Session

from server import audit
from server.audit import Actor
from server.auth import hash_password, new_token, token_digest, unauthorized, verify_password
from server.db import utcnow
from server.errors import ConflictError, InvalidRequestError, NotFoundError
from server.models import ApiToken, Robot, Role, User
from server.robots import default_urdf, robot_model, urdf_sha256


@dataclass(frozen=True)
class IssuedToken:
    """A token row and its secret (the only moment the secret exists outside the caller's hands)."""

    row: ApiToken
    secret: str


def create_user(session: Session, *, username: str, password: str, role: Role | str, actor: Actor) -> User:
    """Create an active user. Raises ConflictError when the username is taken."""
    if session.scalar(sa.select(User.id).where(User.username == username)) is not None:
        raise ConflictError(f"the username {username!r} is taken")
    user = User(username=username, password_hash=hash_password(password), role=str(Role(role)), active=True)
    session.add(user)
    session.flush()
    audit.record(session, actor, "user.create", "user", user.id, username=username, role=user.role)
    return user


def get_user(session: Session, user_id: int) -> User:
    user = session.get(User, user_id)
    if user is None:
        raise NotFoundError(f"no user with id {user_id}")
    return user


def user_by_name(session: Session, username: str) -> User:
    user = session.scalar(sa.select(User).where(User.username == username))
    if user is None:
        raise NotFoundError(f"no user named {username!r}")
    return user


def update_user(
    session: Session,
    user: User,
    *,
    actor: Actor,
    role: Role | str | None = None,
    active: bool | None = None,
    password: str | None = None,
) -> User:
    """Change a user's role, active flag or password; each change is audited separately.

    Raises InvalidRequestError (422), changing nothing, when the change would demote or deactivate the last active
    admin: there must always be one, or nobody could manage users except through the command line.
    """
    new_role = user.role if role is None else str(Role(role))
    new_active = user.active if active is None else active
    if _is_active_admin(user.role, user.active) and not _is_active_admin(new_role, new_active):
        _check_another_active_admin(session, user)
    if role is not None and str(Role(role)) != user.role:
        audit.record(session, actor, "user.set_role", "user", user.id, old=user.role, new=str(Role(role)))
        user.role = str(Role(role))
    if active is not None and active != user.active:
        audit.record(session, actor, "user.activate" if active else "user.deactivate", "user", user.id)
        user.active = active
    if password is not None:
        user.password_hash = hash_password(password)
        audit.record(session, actor, "user.set_password", "user", user.id)
    session.flush()
    return user


def _is_active_admin(role: str, active: bool) -> bool:
    return role == str(Role.ADMIN) and active


def _check_another_active_admin(session: Session, user: User) -> None:
    """Raise InvalidRequestError unless an active admin other than ``user`` exists.

    On PostgreSQL the active admins' rows are locked in id order, so that two admins demoting each other at once
    are serialised and the second sees the first's change; SQLite has one writer at a time.
    """
    admins = session.scalars(
        sa.select(User.id)
        .where(User.role == str(Role.ADMIN), User.active.is_(True))
        .order_by(User.id)
        .with_for_update()
    ).all()
    if not any(admin_id != user.id for admin_id in admins):
        raise InvalidRequestError(
            f"{user.username} is the last active admin; make another user an admin first", kind="last-admin"
        )


def authenticate(session: Session, username: str, password: str) -> User:
    """The active user with these credentials. Raises 401 otherwise, without saying which part was wrong."""
    user = session.scalar(sa.select(User).where(User.username == username))
    if not verify_password(user.password_hash if user else None, password) or user is None or not user.active:
        raise unauthorized("wrong username or password, or the account is deactivated")
    return user


def _issue(
    session: Session,
    secret_key: str,
    *,
    name: str,
    actor: Actor,
    user: User | None = None,
    robot: Robot | None = None,
    expires_at: datetime | None = None,
) -> IssuedToken:
    secret = new_token()
    row = ApiToken(
        name=name,
        token_hash=token_digest(secret_key, secret),
        user_id=user.id if user else None,
        robot_id=robot.id if robot else None,
        created_by_id=actor.user_id,
        created_at=utcnow(),
        expires_at=expires_at,
    )
    session.add(row)
    session.flush()
    owner, owner_id = ("user", user.id) if user else ("robot", robot.id if robot else None)
    audit.record(session, actor, "token.create", "token", row.id, name=name, owner=owner, owner_id=owner_id)
    return IssuedToken(row, secret)


def issue_user_token(
    session: Session,
    secret_key: str,
    user: User,
    *,
    name: str,
    actor: Actor,
    expires_in: timedelta | None = None,
) -> IssuedToken:
    """A new bearer token for ``user`` (no expiry unless ``expires_in``)."""
    expires_at = utcnow() + expires_in if expires_in is not None else None
    return _issue(session, secret_key, name=name, actor=actor, user=user, expires_at=expires_at)


def issue_robot_token(session: Session, secret_key: str, robot: Robot, *, name: str, actor: Actor) -> IssuedToken:
    """A new bearer token bound to ``robot``: it may upload recordings and pull the robot's primitive, nothing else."""
    return _issue(session, secret_key, name=name, actor=actor, robot=robot)


def revoke_token(session: Session, token_id: int, *, actor: Actor) -> ApiToken:
    """Revoke a token (idempotent: revoking a revoked token changes nothing)."""
    row = session.get(ApiToken, token_id)
    if row is None:
        raise NotFoundError(f"no token with id {token_id}")
    if row.revoked_at is None:
        row.revoked_at = utcnow()
        audit.record(session, actor, "token.revoke", "token", row.id, name=row.name)
        session.flush()
    return row


def create_robot(session: Session, *, name: str, actor: Actor, urdf: str | None = None) -> Robot:
    """Create a robot with its URDF (the bundled model when omitted), checked by building its kinematic model."""
    if session.scalar(sa.select(Robot.id).where(Robot.name == name)) is not None:
        raise ConflictError(f"the robot name {name!r} is taken")
    text = urdf if urdf is not None else default_urdf()
    try:
        robot_model(text)
    except ValueError as exc:
        raise InvalidRequestError(f"the robot's URDF is not usable: {exc}", kind="invalid-urdf") from exc
    robot = Robot(name=name, urdf=text, urdf_sha256=urdf_sha256(text), version_counter=0)
    session.add(robot)
    session.flush()
    audit.record(session, actor, "robot.create", "robot", robot.id, name=name, urdf_sha256=robot.urdf_sha256)
    return robot


def get_robot(session: Session, robot_id: int) -> Robot:
    robot = session.get(Robot, robot_id)
    if robot is None:
        raise NotFoundError(f"no robot with id {robot_id}")
    return robot


def robot_by_name(session: Session, name: str) -> Robot:
    robot = session.scalar(sa.select(Robot).where(Robot.name == name))
    if robot is None:
        raise NotFoundError(f"no robot named {name!r}")
    return robot
