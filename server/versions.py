"""Primitive versions: immutable parameters with their lineage, and the approve / publish / roll back / retire
life cycle.

A version's document is the StrokePrimitive JSON exactly as produced, its checksum the primitive's own content
checksum. Version numbers count per robot (``robots.version_counter``, bumped by one relative UPDATE, so two
versions created at once never get the same number). A robot has at most one published version (a partial unique
index says so); publishing one retires the one before, rolling back retires the published version and publishes
its parent again. Publishing needs an operator's approval unless the system publishes after a safe refinement
with ``auto_publish``; nothing that failed the safety gate is ever approved or published. Every change is in the
audit log with its actor.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from courtside.frames import ARM_JOINT_NAMES
from courtside.kinematics import RobotModel
from courtside.logs import log_event
from courtside.primitive import StrokePrimitive, check_bounds
from courtside.safety import check_primitive
from server import audit
from server.audit import Actor
from server.db import utcnow
from server.errors import ConflictError, InvalidRequestError, NotFoundError
from server.models import PrimitiveVersion, Robot, VersionStatus

logger = logging.getLogger(__name__)

DEFAULT_N_SIGMA = 2.0


def parse_primitive(document: str | dict[str, Any]) -> StrokePrimitive:
    """A StrokePrimitive from its JSON text or decoded document; 422 when it is not a valid arm primitive."""
    try:
        if isinstance(document, str):
            primitive = StrokePrimitive.from_json(document)
        else:
            primitive = StrokePrimitive.from_document(document)
    except ValueError as exc:
        raise InvalidRequestError(f"not a valid stroke primitive: {exc}", kind="invalid-primitive") from exc
    if tuple(primitive.joint_names) != ARM_JOINT_NAMES:
        raise InvalidRequestError(
            f"the primitive's joints {list(primitive.joint_names)} are not the arm joints {list(ARM_JOINT_NAMES)}",
            kind="invalid-primitive",
        )
    return primitive


def limits_for(
    model: RobotModel, joint_names: tuple[str, ...]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The robot's position, velocity and acceleration limits of ``joint_names`` (matched by name), each shape
    (len(names),)."""
    limits = model.limits(joint_names)
    return limits.lower, limits.upper, limits.velocity, limits.acceleration


def safety_report(primitive: StrokePrimitive, model: RobotModel, *, n_sigma: float = DEFAULT_N_SIGMA) -> dict[str, Any]:
    """The safety gate's report (mean and ±n_sigma σ positions and velocities inside the robot's limits), at the
    timing the version's aim plays it: an imported version that swings faster than its nominal duration is checked
    at the speed it would be played."""
    lower, upper, velocity, _ = limits_for(model, tuple(primitive.joint_names))
    report = check_primitive(primitive.as_played(), lower=lower, upper=upper, velocity_limits=velocity, n_sigma=n_sigma)
    return report.to_dict()


def create_version(
    session: Session,
    *,
    robot_id: int,
    primitive: StrokePrimitive,
    source: str,
    safety: dict[str, Any],
    actor: Actor,
    parent_id: int | None = None,
    job_id: int | None = None,
    dataset: list[dict[str, Any]] | None = None,
    fit: dict[str, Any] | None = None,
    note: str | None = None,
) -> PrimitiveVersion:
    """Store a new candidate version of ``robot_id`` with the next version number. Flushes; the caller commits.

    422 for a primitive outside what a document may hold (:func:`courtside.primitive.check_bounds`): every stored
    version must load again, on the server and on the robot."""
    try:
        check_bounds(primitive)
    except ValueError as exc:
        raise InvalidRequestError(f"not a valid stroke primitive: {exc}", kind="invalid-primitive") from exc
    number = session.execute(
        sa.update(Robot)
        .where(Robot.id == robot_id)
        .values(version_counter=Robot.version_counter + 1)
        .returning(Robot.version_counter)
        .execution_options(synchronize_session=False)
    ).scalar_one_or_none()
    if number is None:
        raise NotFoundError(f"no robot with id {robot_id}")
    version = PrimitiveVersion(
        robot_id=robot_id,
        version=number,
        status=VersionStatus.CANDIDATE.value,
        source=source,
        document=primitive.to_json(),
        checksum=primitive.checksum,
        parent_id=parent_id,
        job_id=job_id,
        dataset=dataset,
        fit=fit,
        safety=safety,
        note=note,
        created_by_id=actor.user_id,
    )
    session.add(version)
    session.flush()
    audit.record(
        session,
        actor,
        "version.create",
        "version",
        version.id,
        robot_id=robot_id,
        version=number,
        source=source,
        checksum=version.checksum,
        parent_id=parent_id,
        job_id=job_id,
        safety_ok=bool(safety.get("ok")),
    )
    log_event(logger, "version.created", version_id=version.id, robot_id=robot_id, version=number, source=source)
    return version


def get_version(session: Session, version_id: int, *, lock: bool = False) -> PrimitiveVersion:
    statement = sa.select(PrimitiveVersion).where(PrimitiveVersion.id == version_id)
    if lock:
        statement = statement.with_for_update()
    version = session.scalar(statement)
    if version is None:
        raise NotFoundError(f"no primitive version with id {version_id}")
    return version


def _lock_robot(session: Session, robot_id: int) -> None:
    """Serialise life-cycle changes of one robot's versions (PostgreSQL row lock; SQLite's write lock)."""
    session.execute(sa.select(Robot.id).where(Robot.id == robot_id).with_for_update())


def _require_safe(version: PrimitiveVersion, action: str) -> None:
    if not version.safety.get("ok"):
        raise ConflictError(f"version {version.version} failed the safety gate and cannot be {action}")


def approve(session: Session, version_id: int, *, actor: Actor) -> PrimitiveVersion:
    """An operator's approval of a candidate that passed the safety gate (idempotent). Flushes."""
    version = get_version(session, version_id, lock=True)
    if version.status != VersionStatus.CANDIDATE.value:
        raise ConflictError(f"version {version.version} is {version.status}; only a candidate can be approved")
    _require_safe(version, "approved")
    if version.approved_at is None:
        version.approved_at = utcnow()
        version.approved_by_id = actor.user_id
        audit.record(session, actor, "version.approve", "version", version.id, version=version.version)
        session.flush()
    return version


def _publish(session: Session, version: PrimitiveVersion, *, actor: Actor, action: str) -> PrimitiveVersion:
    now = utcnow()
    previous = session.scalar(
        sa.select(PrimitiveVersion).where(
            PrimitiveVersion.robot_id == version.robot_id,
            PrimitiveVersion.status == VersionStatus.PUBLISHED.value,
            PrimitiveVersion.id != version.id,
        )
    )
    if previous is not None:
        previous.status = VersionStatus.RETIRED.value
        previous.retired_at = now
        session.flush()  # the old one leaves the partial unique index before the new one enters it
    version.status = VersionStatus.PUBLISHED.value
    version.published_at = now
    version.retired_at = None
    audit.record(
        session,
        actor,
        action,
        "version",
        version.id,
        robot_id=version.robot_id,
        version=version.version,
        checksum=version.checksum,
        replaced_version_id=previous.id if previous is not None else None,
    )
    session.flush()
    log_event(
        logger,
        "version.published" if action == "version.publish" else "version.rolled_back",
        version_id=version.id,
        robot_id=version.robot_id,
        version=version.version,
    )
    return version


def publish(session: Session, version_id: int, *, actor: Actor, require_approval: bool = True) -> PrimitiveVersion:
    """Publish a version for its robot, retiring the one published before. Flushes.

    A candidate must be approved first (unless ``require_approval`` is False: ``auto_publish`` and the CLI);
    a retired version may be published again. Publishing the published version changes nothing.
    """
    robot_id = get_version(session, version_id).robot_id
    _lock_robot(session, robot_id)
    version = get_version(session, version_id, lock=True)
    if version.status == VersionStatus.PUBLISHED.value:
        return version
    _require_safe(version, "published")
    if require_approval and version.status == VersionStatus.CANDIDATE.value and version.approved_at is None:
        raise ConflictError(f"version {version.version} is not approved; approve it before publishing")
    return _publish(session, version, actor=actor, action="version.publish")


def rollback(session: Session, version_id: int, *, actor: Actor) -> PrimitiveVersion:
    """Retire the published ``version_id`` and publish its parent again; returns the parent. Flushes."""
    robot_id = get_version(session, version_id).robot_id
    _lock_robot(session, robot_id)
    version = get_version(session, version_id, lock=True)
    if version.status != VersionStatus.PUBLISHED.value:
        raise ConflictError(f"version {version.version} is {version.status}; only the published version rolls back")
    if version.parent_id is None:
        raise ConflictError(f"version {version.version} has no parent to roll back to")
    parent = get_version(session, version.parent_id, lock=True)
    _require_safe(parent, "published")
    return _publish(session, parent, actor=actor, action="version.rollback")


def retire(session: Session, version_id: int, *, actor: Actor) -> PrimitiveVersion:
    """Retire a candidate (rejected) or the published version (the robot then has none). Flushes."""
    version = get_version(session, version_id, lock=True)
    if version.status == VersionStatus.RETIRED.value:
        return version
    was = version.status
    version.status = VersionStatus.RETIRED.value
    version.retired_at = utcnow()
    audit.record(session, actor, "version.retire", "version", version.id, version=version.version, was=was)
    session.flush()
    return version


def published(session: Session, robot_id: int) -> PrimitiveVersion | None:
    """The robot's published version, or None."""
    return session.scalar(
        sa.select(PrimitiveVersion).where(
            PrimitiveVersion.robot_id == robot_id, PrimitiveVersion.status == VersionStatus.PUBLISHED.value
        )
    )


def import_version(
    session: Session,
    *,
    robot_id: int,
    document: str | dict[str, Any],
    model: RobotModel,
    actor: Actor,
    source: str = "import",
    note: str | None = None,
    fit: dict[str, Any] | None = None,
) -> PrimitiveVersion:
    """Store an externally made primitive (a file, a fit from demonstrations) as a candidate, gate checked."""
    primitive = parse_primitive(document)
    return create_version(
        session,
        robot_id=robot_id,
        primitive=primitive,
        source=source,
        safety=safety_report(primitive, model),
        actor=actor,
        note=note,
        fit=fit,
    )
