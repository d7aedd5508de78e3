"""The refinement job (the paper's Algorithm 1): scored strokes of a version → a candidate version, gate checked.

Requesting one (:func:`request_refinement`) checks the base version and the strokes and enqueues a ``refine``
job in the caller's transaction. The job (:data:`REFINE`) takes the strokes executed with the base version that
have scores (or the operator's chosen subset), rewards r_n = the mean of each stroke's current scores, importance
weights α = softmax(β r), and runs the weighted EM from the base parameters
(:func:`courtside.refinement.refine_primitive`) on each stroke's recorded exploration (its strike event's weight
deviation, rebuilt by :func:`courtside.refinement.demonstration_from_exploration`) or on its measured, segmented
joint states (``source``), then the safety gate with the robot's limits, whose aiming check tries the hit
configurations of the robot's most recent strokes. It stores a
candidate version whose dataset (stroke ids, rewards, weights), fit (log-likelihood curve, iterations, N_eff) and
safety report are kept with it, and publishes it when ``auto_publish`` is on and the gate passed. A job that
fails stores nothing and says why in its error. The version's ``job_id`` is unique, so a job that is rerun
after its worker died still produces at most one version.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from courtside.bags import EVENT_STRIKE
from courtside.primitive import StrokePrimitive
from courtside.refinement import (
    MAX_CONDITIONING_TARGETS,
    Demonstration,
    RefinementResult,
    demonstration_from_exploration,
    hit_configurations,
    named_prior,
    refine_primitive,
)
from courtside.schemas import RefineRequest
from server import audit, versions
from server.audit import WORKER, Actor
from server.errors import InvalidRequestError
from server.ingest import decode_arrays
from server.jobs import JobContext, JobFailedError, JobKind, enqueue, register_job_kind
from server.models import Job, PrimitiveVersion, Robot, Stroke, StrokeData
from server.robots import robot_model
from server.settings import Settings

logger = logging.getLogger("courtside.server.refine")

KIND = "refine"
MIN_STROKES = 2


def _scored_strokes(session: Session, base_version_id: int, stroke_ids: list[int] | None) -> list[tuple[int, float]]:
    """(stroke id, mean score) of the scored strokes of the base version, in id order (only ``stroke_ids``)."""
    statement = sa.select(Stroke.id, Stroke.score_sum / Stroke.score_count).where(
        Stroke.primitive_version_id == base_version_id, Stroke.score_count > 0
    )
    if stroke_ids is not None:
        statement = statement.where(Stroke.id.in_(stroke_ids))
    return [(int(i), float(r)) for i, r in session.execute(statement.order_by(Stroke.id))]


def request_refinement(session: Session, body: RefineRequest, *, actor: Actor, settings: Settings) -> Job:
    """Check a refinement request and enqueue its job in ``session`` (the caller commits).

    Raises NotFoundError for an unknown base version and InvalidRequestError (422) when the strokes do not
    qualify: named strokes that do not exist, were not executed with the base version or have no score, or
    fewer than 2 scored strokes in all.
    """
    base = versions.get_version(session, body.base_version_id)
    chosen = body.stroke_ids if isinstance(body.stroke_ids, list) else None
    usable = _scored_strokes(session, base.id, chosen)
    if chosen is not None:
        wrong = sorted(set(chosen) - {stroke_id for stroke_id, _ in usable})
        if wrong:
            raise InvalidRequestError(
                f"strokes {wrong} are not scored strokes executed with version {base.version} (id {base.id})"
            )
    if len(usable) < MIN_STROKES:
        raise InvalidRequestError(
            f"version {base.version} (id {base.id}) has {len(usable)} scored stroke(s); "
            f"a refinement needs at least {MIN_STROKES}"
        )
    payload = body.model_dump(mode="json")
    job = enqueue(session, KIND, payload, max_attempts=settings.job_max_attempts, created_by_id=actor.user_id)
    audit.record(
        session,
        actor,
        "job.refine",
        "job",
        job.id,
        base_version_id=base.id,
        n_strokes=len(usable),
        beta=body.beta,
        n_eff=body.n_eff,
    )
    return job


@dataclass(frozen=True)
class RefineOutcome:
    robot_id: int
    base_version_id: int
    stroke_ids: list[int]
    rewards: list[float]
    result: RefinementResult
    request: RefineRequest
    source: str


def _demonstration(arrays: dict[str, Any], hit_phase: float) -> Demonstration:
    return Demonstration(
        times=arrays["segment_times"], positions=arrays["segment_positions"], hit_phase=float(hit_phase)
    )


def _weight_deviation(events: list[Any], n_weights: int) -> np.ndarray | None:
    """The exploration a stroke's ``strike`` event recorded, when it holds ``n_weights`` finite numbers."""
    for event in events:
        if isinstance(event, dict) and event.get("kind") == EVENT_STRIKE:
            data = event.get("data") or {}
            values = data.get("weight_deviation")
            if not isinstance(values, list) or len(values) != n_weights:
                return None
            try:
                deviation = np.array(values, dtype=float)
            except (TypeError, ValueError):
                return None
            return deviation if np.all(np.isfinite(deviation)) else None
    return None


def _gate_targets(session: Session, robot_id: int) -> np.ndarray:
    """Hit configurations of the robot's most recent strokes, of every version: what the aiming check tries."""
    rows = session.execute(
        sa.select(Stroke.hit_phase, StrokeData.arrays)
        .join(StrokeData, StrokeData.stroke_id == Stroke.id)
        .where(Stroke.robot_id == robot_id)
        .order_by(Stroke.id.desc())
        .limit(MAX_CONDITIONING_TARGETS)
    ).all()
    return hit_configurations([_demonstration(decode_arrays(row.arrays), row.hit_phase) for row in rows])


def run_refinement(context: JobContext) -> RefineOutcome:
    """Load the data, refine, gate (no transaction is held while the EM runs)."""
    request = RefineRequest.model_validate(context.payload)
    chosen = request.stroke_ids if isinstance(request.stroke_ids, list) else None
    with context.database.reading() as session:
        base = session.get(PrimitiveVersion, request.base_version_id)
        if base is None:
            raise JobFailedError(f"the base version {request.base_version_id} does not exist")
        urdf = session.scalar(sa.select(Robot.urdf).where(Robot.id == base.robot_id))
        scored = _scored_strokes(session, base.id, chosen)
        if len(scored) < MIN_STROKES:
            raise JobFailedError(f"only {len(scored)} scored stroke(s) of the base version remain; need {MIN_STROKES}")
        ids = [stroke_id for stroke_id, _ in scored]
        rows = session.execute(
            sa.select(Stroke.id, Stroke.hit_phase, StrokeData.arrays, StrokeData.events)
            .join(StrokeData, StrokeData.stroke_id == Stroke.id)
            .where(Stroke.id.in_(ids))
            .order_by(Stroke.id)
        ).all()
        document, robot_id, base_id = base.document, base.robot_id, base.id
        targets = _gate_targets(session, robot_id)
    base_primitive = StrokePrimitive.from_json(document)
    deviations = [_weight_deviation(row.events, base_primitive.promp.n_weights) for row in rows]
    missing = [int(row.id) for row, deviation in zip(rows, deviations, strict=True) if deviation is None]
    source = request.source if request.source != "auto" else ("measured" if missing else "exploration")
    if source == "exploration":
        if missing:
            raise JobFailedError(
                f"strokes {missing[:20]} recorded no exploration (a strike event's weight_deviation for the base "
                "version's weights); refine them with source 'measured'"
            )
        demos = [demonstration_from_exploration(base_primitive, d) for d in deviations if d is not None]
    else:
        demos = [_demonstration(decode_arrays(row.arrays), row.hit_phase) for row in rows]
    rewards = np.array([reward for _, reward in scored])
    context.log(
        "refine.data",
        f"{len(demos)} strokes of version {base_id} ({source}), mean reward {float(rewards.mean()):.3f}",
        n_strokes=len(demos),
        mean_reward=float(rewards.mean()),
        source=source,
    )
    model = robot_model(urdf)
    lower, upper, velocity, acceleration = versions.limits_for(model, tuple(base_primitive.joint_names))
    result = refine_primitive(
        base_primitive,
        demos,
        rewards,
        beta=request.beta,
        n_eff=request.n_eff,
        prior=named_prior(request.prior, base_primitive),
        max_iter=request.max_iter,
        tol=request.tol,
        lower=lower,
        upper=upper,
        velocity_limits=velocity,
        n_sigma=request.n_sigma,
        acceleration_limits=acceleration,  # and the candidate can still be aimed
        targets=targets,
    )
    context.log(
        "refine.fitted",
        f"EM {result.fit.n_iterations} iterations, converged={result.fit.converged}, safety ok={result.safety.ok}",
        n_iterations=int(result.fit.n_iterations),
        converged=bool(result.fit.converged),
        n_eff=float(result.n_eff),
        safety_ok=bool(result.safety.ok),
    )
    return RefineOutcome(robot_id, base_id, ids, rewards.tolist(), result, request, source)


def store_refinement(session: Session, context: JobContext, outcome: RefineOutcome) -> dict[str, Any]:
    """Store the candidate (at most one per job) and publish it if configured; returns the job's result."""
    version = session.scalar(sa.select(PrimitiveVersion).where(PrimitiveVersion.job_id == context.job_id))
    if version is None:
        result = outcome.result
        version = versions.create_version(
            session,
            robot_id=outcome.robot_id,
            primitive=result.primitive,
            source="refine",
            safety=result.safety.to_dict(),
            actor=WORKER,
            parent_id=outcome.base_version_id,
            job_id=context.job_id,
            dataset=[
                {"stroke_id": stroke_id, "reward": reward, "weight": float(weight)}
                for stroke_id, reward, weight in zip(outcome.stroke_ids, outcome.rewards, result.weights, strict=True)
            ],
            fit={
                "beta": outcome.request.beta,
                "prior": outcome.request.prior,
                "source": outcome.source,
                "n_eff_mode": outcome.request.n_eff,
                "n_eff": float(result.n_eff),
                "log_likelihoods": [float(x) for x in result.fit.log_likelihoods],
                "n_iterations": int(result.fit.n_iterations),
                "converged": bool(result.fit.converged),
            },
        )
        if context.settings.auto_publish and result.safety.ok:
            versions.publish(session, version.id, actor=WORKER, require_approval=False)
    return {
        "version_id": version.id,
        "version": version.version,
        "status": version.status,
        "n_strokes": len(version.dataset or []),
        "source": (version.fit or {}).get("source"),
        "safety_ok": bool(version.safety.get("ok")),
        "n_eff": (version.fit or {}).get("n_eff"),
        "n_iterations": (version.fit or {}).get("n_iterations"),
        "converged": (version.fit or {}).get("converged"),
        "log_likelihoods": (version.fit or {}).get("log_likelihoods"),
    }


REFINE = JobKind(KIND, run_refinement, store_refinement)
register_job_kind(REFINE)
