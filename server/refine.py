"""The refinement job: scored strokes of a version → a candidate version, gate checked.

A job has a ``method`` (:data:`METHODS`); the server's default is :data:`DEFAULT_METHOD`.

``weighted-em`` (the paper's Algorithm 1)
    Takes the strokes executed with the base version that have scores (or the operator's chosen subset), rewards
    r_n = the mean of each stroke's current scores, importance weights α = softmax(β r), and runs the weighted EM
    from the base parameters (:func:`courtside.refinement.refine_primitive`) on each stroke's recorded exploration
    (its strike event's weight deviation, rebuilt by :func:`courtside.refinement.demonstration_from_exploration`)
    or on its measured, segmented joint states (``source``). With the ``hold`` prior and the exploration source
    this is reward-weighted regression on the mean: μ_w ← μ_w + Σ α_n δ_n, Σ_w kept.
``search``
    One CMA-ES-style update of the base version's search distribution (:func:`courtside.refinement.refine_search`)
    over θ = (aim parameters, weight-space coordinates), from the θ each stroke's strike event recorded
    (``search_sample``): the base version's scored strokes and those of up to ``reuse − 1`` of its ancestors
    whose search has the same weight-space basis, each with the density of its θ under the search distribution of
    the version it was played with (the importance ratios reuse earlier rounds). A stroke without a usable sample
    is ignored and counted. A base version without a search distribution gets its first
    (:func:`courtside.refinement.start_search`), which needs no strokes.

Either way the candidate passes the safety gate with the robot's limits (for a search candidate at its played
timing), whose aiming check tries the hit configurations of the robot's most recent strokes. The candidate's
dataset (stroke ids, rewards, weights), fit (the method, its settings and what it found) and safety report are
kept with it, and it is published when ``auto_publish`` is on and the gate passed. A job that fails stores
nothing and says why in its error. The version's ``job_id`` is unique, so a job that is rerun after its worker
died still produces at most one version. A job payload without ``method`` (queued before methods existed) runs
as ``weighted-em``; a search payload without ``adapt_step`` (queued before it could be turned off) adapts σ.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from courtside.bags import EVENT_STRIKE
from courtside.primitive import StrokePrimitive
from courtside.promp.document import number_array
from courtside.refinement import (
    MAX_CONDITIONING_TARGETS,
    Demonstration,
    demonstration_from_exploration,
    hit_configurations,
    named_prior,
    refine_primitive,
    refine_search,
    start_search,
)
from courtside.safety import SafetyReport, gate_version
from courtside.schemas import RefineRequest
from courtside.search import SearchDistribution
from server import audit, versions
from server.audit import WORKER, Actor
from server.errors import InvalidRequestError
from server.ingest import decode_arrays
from server.jobs import JobContext, JobFailedError, JobKind, enqueue, register_job_kind
from server.models import Job, PrimitiveVersion, Robot, Stroke, StrokeData
from server.robots import robot_model
from server.settings import Settings

logger = logging.getLogger(__name__)

KIND = "refine"
MIN_STROKES = 2
METHOD_WEIGHTED_EM = "weighted-em"
METHOD_SEARCH = "search"
METHODS = (METHOD_WEIGHTED_EM, METHOD_SEARCH)
DEFAULT_METHOD = METHOD_SEARCH
"""What a refinement runs when its request names no method (the API, the operator's form, the demo)."""
LEGACY_METHOD = METHOD_WEIGHTED_EM
"""What a job payload or a version's fit without a method was made with: the only method before there were two."""
MAX_LISTED_IGNORED = 50
"""A search job's result names at most this many of the strokes it ignored."""


def method_of(payload_or_fit: dict[str, Any] | None) -> str:
    """The method a job payload or a version's fit names; :data:`LEGACY_METHOD` when it names none."""
    method = (payload_or_fit or {}).get("method")
    return method if method in METHODS else LEGACY_METHOD


def _scored_strokes(
    session: Session, version_ids: list[int], stroke_ids: list[int] | None
) -> list[tuple[int, int, float]]:
    """(stroke id, version id, mean score) of the scored strokes of ``version_ids``, in id order (only
    ``stroke_ids``)."""
    statement = sa.select(Stroke.id, Stroke.primitive_version_id, Stroke.score_sum / Stroke.score_count).where(
        Stroke.primitive_version_id.in_(version_ids), Stroke.score_count > 0
    )
    if stroke_ids is not None:
        statement = statement.where(Stroke.id.in_(stroke_ids))
    rows = session.execute(statement.order_by(Stroke.id))
    # The IN clause leaves no NULL version; the check narrows the column's optional type.
    return [(int(i), int(v), float(r)) for i, v, r in rows if v is not None]


def _search_window(session: Session, base: PrimitiveVersion, reuse: int) -> dict[int, SearchDistribution]:
    """The versions a search from ``base`` learns from, with their search distributions: the base and those of up
    to ``reuse − 1`` of its ancestors (the ``parent_id`` chain) whose search distribution has the base's weight-space
    basis — the strokes of any other carry no θ, or θ in other coordinates. Empty when the base has no search."""
    current = StrokePrimitive.from_json(base.document).search
    if current is None:
        return {}
    window = {base.id: current}
    version = base
    for _ in range(reuse - 1):
        if version.parent_id is None:
            break
        parent = session.get(PrimitiveVersion, version.parent_id)
        if parent is None:
            break
        search = StrokePrimitive.from_json(parent.document).search
        if search is not None and _same_basis(search, current):
            window[parent.id] = search
        version = parent
    return window


def _same_basis(a: SearchDistribution, b: SearchDistribution) -> bool:
    return a.basis.shape == b.basis.shape and bool(np.allclose(a.basis, b.basis, rtol=1e-9, atol=1e-12))


def _window_text(base: PrimitiveVersion, n_versions: int) -> str:
    where = f"version {base.version} (id {base.id})"
    if n_versions > 1:
        where += f" or the {n_versions - 1} version(s) before it that share its search"
    return where


def _resolved(body: RefineRequest) -> RefineRequest:
    """The request with its method named (the server's default when it names none)."""
    return body if body.method is not None else body.model_copy(update={"method": DEFAULT_METHOD})


def request_refinement(session: Session, body: RefineRequest, *, actor: Actor, settings: Settings) -> Job:
    """Check a refinement request and enqueue its job in ``session`` (the caller commits).

    Raises NotFoundError for an unknown base version and InvalidRequestError (422) when the strokes do not
    qualify: named strokes that do not exist, were not executed with the base version (for ``search``: with it or
    one of the ``reuse − 1`` versions before it) or have no score, or fewer than 2 scored strokes in all. A
    ``search`` from a base version without a search distribution starts one and needs no strokes.
    """
    body = _resolved(body)
    base = versions.get_version(session, body.base_version_id)
    chosen = body.stroke_ids if isinstance(body.stroke_ids, list) else None
    window = _search_window(session, base, body.reuse) if body.method == METHOD_SEARCH else {base.id: None}
    starts = not window
    usable = [] if starts else _scored_strokes(session, list(window), chosen)
    if not starts:
        if chosen is not None:
            wrong = sorted(set(chosen) - {stroke_id for stroke_id, _, _ in usable})
            if wrong:
                raise InvalidRequestError(
                    f"strokes {wrong} are not scored strokes executed with {_window_text(base, len(window))}"
                )
        if len(usable) < MIN_STROKES:
            raise InvalidRequestError(
                f"{_window_text(base, len(window))} {'have' if len(window) > 1 else 'has'} {len(usable)} scored "
                f"stroke(s); a refinement needs at least {MIN_STROKES}"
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
        method=body.method,
        n_strokes=len(usable),
        beta=body.beta,
        n_eff=body.n_eff,
        weighting=body.weighting if body.method == METHOD_SEARCH else None,
    )
    return job


@dataclass(frozen=True, eq=False)
class RefineOutcome:
    """What a refinement computed, before it is stored: the candidate, its gate report and its records."""

    robot_id: int
    base_version_id: int
    primitive: StrokePrimitive
    safety: SafetyReport
    dataset: list[dict[str, Any]]
    fit: dict[str, Any]


def _demonstration(arrays: dict[str, Any], hit_phase: float) -> Demonstration:
    return Demonstration(
        times=arrays["segment_times"], positions=arrays["segment_positions"], hit_phase=float(hit_phase)
    )


def _strike(events: list[Any]) -> dict[str, Any]:
    """The data of a stroke's ``strike`` event ({} without one)."""
    for event in events:
        if isinstance(event, dict) and event.get("kind") == EVENT_STRIKE:
            data = event.get("data")
            return data if isinstance(data, dict) else {}
    return {}


def _finite_vector(values: Any, length: int) -> np.ndarray | None:
    """``values`` as a float array when it is a JSON list of ``length`` finite numbers, else None."""
    try:
        return number_array(values, "a recorded vector", (length,))
    except ValueError:
        return None


def _weight_deviation(events: list[Any], n_weights: int) -> np.ndarray | None:
    """The exploration a stroke's ``strike`` event recorded, when it holds ``n_weights`` finite numbers."""
    return _finite_vector(_strike(events).get("weight_deviation"), n_weights)


def search_sample(events: list[Any], dimension: int) -> np.ndarray | None:
    """The θ a stroke's ``strike`` event recorded (``search_sample``), when it holds ``dimension`` finite numbers."""
    return _finite_vector(_strike(events).get("search_sample"), dimension)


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


def _limits(urdf: str, primitive: StrokePrimitive) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return versions.limits_for(robot_model(urdf), tuple(primitive.joint_names))


def _search_facts(search: SearchDistribution) -> dict[str, Any]:
    """What a version's fit records of its search distribution: σ, each parameter's mean and std, the generation."""
    return {
        "step": float(search.step),
        "mean": {name: float(v) for name, v in zip(search.names, search.mean, strict=True)},
        "std": {name: float(v) for name, v in zip(search.names, search.std(), strict=True)},
        "generation": int(search.generation),
        "aim": search.aim.to_document(),
    }


def _search_settings(request: RefineRequest) -> dict[str, Any]:
    return {
        "method": METHOD_SEARCH,
        "weighting": request.weighting,
        "beta": request.beta,
        "kl_bound": request.kl_bound,
        "mean_rate": request.mean_rate,
        "adapt_step": request.adapt_step,
        "reuse": request.reuse,
        "n_sigma": request.n_sigma,
    }


def _run_weighted_em(context: JobContext, request: RefineRequest) -> RefineOutcome:
    """The paper's Algorithm 1 (see the module docstring)."""
    chosen = request.stroke_ids if isinstance(request.stroke_ids, list) else None
    with context.database.reading() as session:
        base = session.get(PrimitiveVersion, request.base_version_id)
        if base is None:
            raise JobFailedError(f"the base version {request.base_version_id} does not exist")
        urdf = session.execute(sa.select(Robot.urdf).where(Robot.id == base.robot_id)).scalar_one()
        scored = _scored_strokes(session, [base.id], chosen)
        if len(scored) < MIN_STROKES:
            raise JobFailedError(f"only {len(scored)} scored stroke(s) of the base version remain; need {MIN_STROKES}")
        ids = [stroke_id for stroke_id, _, _ in scored]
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
    rewards = np.array([reward for _, _, reward in scored])
    context.log(
        "refine.data",
        f"{len(demos)} strokes of version {base_id} ({source}), mean reward {float(rewards.mean()):.3f}",
        method=METHOD_WEIGHTED_EM,
        n_strokes=len(demos),
        mean_reward=float(rewards.mean()),
        source=source,
    )
    lower, upper, velocity, acceleration = _limits(urdf, base_primitive)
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
    return RefineOutcome(
        robot_id,
        base_id,
        result.primitive,
        result.safety,
        dataset=[
            {"stroke_id": stroke_id, "reward": float(reward), "weight": float(weight)}
            for stroke_id, reward, weight in zip(ids, rewards, result.weights, strict=True)
        ],
        fit={
            "method": METHOD_WEIGHTED_EM,
            "beta": request.beta,
            "prior": request.prior,
            "source": source,
            "n_eff_mode": request.n_eff,
            "n_eff": float(result.n_eff),
            "log_likelihoods": [float(x) for x in result.fit.log_likelihoods],
            "n_iterations": int(result.fit.n_iterations),
            "converged": bool(result.fit.converged),
        },
    )


def _gate_start(
    candidate: StrokePrimitive, base: StrokePrimitive, urdf: str, targets: np.ndarray, n_sigma: float
) -> SafetyReport:
    """The gate of a version that starts a search, as :func:`courtside.refinement.refine_search` gates an update:
    the candidate at its played timing, and the aiming check against the base as played."""
    limits = robot_model(urdf).limits(candidate.joint_names)
    return gate_version(candidate, limits, n_sigma=n_sigma, targets=targets, reference=base)


def _own_hit_configuration(primitive: StrokePrimitive) -> np.ndarray:
    """The mean stroke's configuration at its hit phase, shape (1, n_dofs): the aiming check's target when the robot
    has no strokes yet."""
    positions, _ = primitive.promp.mean_trajectory(np.array([primitive.hit_phase]), duration=primitive.duration)
    return np.asarray(positions, dtype=float).reshape(1, -1)


def _run_search(context: JobContext, request: RefineRequest) -> RefineOutcome:
    """One search update of the base version's distribution, or its first (see the module docstring)."""
    chosen = request.stroke_ids if isinstance(request.stroke_ids, list) else None
    with context.database.reading() as session:
        base = session.get(PrimitiveVersion, request.base_version_id)
        if base is None:
            raise JobFailedError(f"the base version {request.base_version_id} does not exist")
        urdf = session.execute(sa.select(Robot.urdf).where(Robot.id == base.robot_id)).scalar_one()
        robot_id, base_id = base.robot_id, base.id
        base_primitive = StrokePrimitive.from_json(base.document)
        targets = _gate_targets(session, robot_id)
        window = _search_window(session, base, request.reuse)
        rows: Sequence[Any] = []
        scored: list[tuple[int, int, float]] = []
        if base_primitive.search is not None:
            scored = _scored_strokes(session, list(window), chosen)
            rows = session.execute(
                sa.select(Stroke.id, StrokeData.events)
                .join(StrokeData, StrokeData.stroke_id == Stroke.id)
                .where(Stroke.id.in_([stroke_id for stroke_id, _, _ in scored]))
                .order_by(Stroke.id)
            ).all()
    if len(targets) == 0:
        targets = _own_hit_configuration(base_primitive)
    settings = _search_settings(request)
    if base_primitive.search is None:
        candidate = start_search(base_primitive)
        safety = _gate_start(candidate, base_primitive, urdf, targets, request.n_sigma)
        if candidate.search is None:
            raise JobFailedError(f"no search distribution could be started from version {base_id}")
        context.log(
            "refine.search_started",
            f"version {base_id} had no search distribution: a first one around its aim, "
            f"{candidate.search.n_directions} weight-space directions, safety ok={safety.ok}",
            method=METHOD_SEARCH,
            n_directions=candidate.search.n_directions,
            safety_ok=bool(safety.ok),
        )
        fit = {**settings, "started": True, "n_used": 0, "n_ignored": 0, **_search_facts(candidate.search)}
        return RefineOutcome(robot_id, base_id, candidate, safety, dataset=[], fit=fit)

    current = base_primitive.search
    events = {int(row.id): row.events for row in rows}
    used: list[tuple[int, int, float, np.ndarray]] = []
    ignored: list[int] = []
    for stroke_id, version_id, reward in scored:
        sample = search_sample(events.get(stroke_id) or [], current.dimension)
        if sample is None:
            ignored.append(stroke_id)
            continue
        used.append((stroke_id, version_id, reward, sample))
    if len(used) < MIN_STROKES:
        raise JobFailedError(
            f"{len(used)} scored stroke(s) of version {base_id} and the versions before it that share its search "
            f"carry a search sample ({current.dimension} finite values); need {MIN_STROKES} ({len(ignored)} ignored)"
        )
    samples = np.array([sample for _, _, _, sample in used])
    rewards = np.array([reward for _, _, reward, _ in used])
    behaviour = np.array([float(window[version_id].log_density(sample)[0]) for _, version_id, _, sample in used])
    context.log(
        "refine.data",
        f"{len(used)} strokes of {len({v for _, v, _, _ in used})} version(s) up to {base_id} "
        f"({len(ignored)} ignored), mean reward {float(rewards.mean()):.3f}",
        method=METHOD_SEARCH,
        n_strokes=len(used),
        n_ignored=len(ignored),
        mean_reward=float(rewards.mean()),
    )
    lower, upper, velocity, acceleration = _limits(urdf, base_primitive)
    result = refine_search(
        base_primitive,
        samples,
        rewards,
        behaviour,
        weighting=request.weighting,
        beta=request.beta,
        kl_bound=request.kl_bound,
        mean_rate=request.mean_rate,
        adapt_step=request.adapt_step,
        lower=lower,
        upper=upper,
        velocity_limits=velocity,
        acceleration_limits=acceleration,
        n_sigma=request.n_sigma,
        targets=targets,
    )
    update = result.update
    context.log(
        "refine.searched",
        f"μ_eff {update.effective_size:.2f}, σ {current.step:.3g} → {update.distribution.step:.3g}, "
        f"safety ok={result.safety.ok}",
        mu_eff=float(update.effective_size),
        step=float(update.distribution.step),
        safety_ok=bool(result.safety.ok),
    )
    fit = {
        **settings,
        "started": False,
        "n_used": len(used),
        "n_ignored": len(ignored),
        "ignored": ignored[:MAX_LISTED_IGNORED],
        "versions": sorted({version_id for _, version_id, _, _ in used}),
        "played_with": [version_id for _, version_id, _, _ in used],
        "importance_ratios": [float(x) for x in update.ratios],
        "mu_eff": float(update.effective_size),
        "mean_shift": {name: float(v) for name, v in zip(current.names, update.mean_shift, strict=True)},
        "previous_step": float(current.step),
        **_search_facts(update.distribution),
    }
    dataset = [
        {"stroke_id": stroke_id, "reward": float(reward), "weight": float(weight)}
        for (stroke_id, _, reward, _), weight in zip(used, update.weights, strict=True)
    ]
    return RefineOutcome(robot_id, base_id, result.primitive, result.safety, dataset=dataset, fit=fit)


def run_refinement(context: JobContext) -> RefineOutcome:
    """Load the data, refine with the job's method, gate (no transaction is held while it computes)."""
    payload = dict(context.payload)
    payload.setdefault("method", LEGACY_METHOD)  # queued before there were methods
    payload.setdefault("adapt_step", True)  # a search queued before σ's adaptation could be turned off adapted it
    request = _resolved(RefineRequest.model_validate(payload))
    if request.method == METHOD_SEARCH:
        return _run_search(context, request)
    return _run_weighted_em(context, request)


def _job_result(version: PrimitiveVersion) -> dict[str, Any]:
    fit = version.fit or {}
    method = method_of(fit)
    result: dict[str, Any] = {
        "version_id": version.id,
        "version": version.version,
        "status": version.status,
        "method": method,
        "n_strokes": len(version.dataset or []),
        "safety_ok": bool(version.safety.get("ok")),
    }
    if method == METHOD_SEARCH:
        keys = ("weighting", "started", "n_used", "n_ignored", "ignored", "mu_eff", "step", "aim", "std")
        return {**result, **{key: fit.get(key) for key in keys}}
    return {
        **result,
        "source": fit.get("source"),
        "n_eff": fit.get("n_eff"),
        "n_iterations": fit.get("n_iterations"),
        "converged": fit.get("converged"),
        "log_likelihoods": fit.get("log_likelihoods"),
    }


def store_refinement(session: Session, context: JobContext, outcome: RefineOutcome) -> dict[str, Any]:
    """Store the candidate (at most one per job) and publish it if configured; returns the job's result."""
    version = session.scalar(sa.select(PrimitiveVersion).where(PrimitiveVersion.job_id == context.job_id))
    if version is None:
        version = versions.create_version(
            session,
            robot_id=outcome.robot_id,
            primitive=outcome.primitive,
            source="refine",
            safety=outcome.safety.to_dict(),
            actor=WORKER,
            parent_id=outcome.base_version_id,
            job_id=context.job_id,
            dataset=outcome.dataset,
            fit=outcome.fit,
        )
        if context.settings.auto_publish and outcome.safety.ok:
            versions.publish(session, version.id, actor=WORKER, require_approval=False)
    return _job_result(version)


REFINE = JobKind(KIND, run_refinement, store_refinement)
register_job_kind(REFINE)
