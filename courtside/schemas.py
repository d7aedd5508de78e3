"""The wire schemas of Courtside's HTTP API (``/api/v1``), shared by the server and the robot agent.

These pydantic models are the contract between the two sides: the server validates requests and serialises
responses with them, the agent parses what it receives with them. They are defined here once and never copied.
Times are ISO 8601 UTC; trajectory times are seconds relative to the first joint state of the recording; positions
are in the ``court`` frame in metres; joint arrays follow ``joint_names`` (``courtside.frames.JOINT_NAMES``).
"""

from __future__ import annotations

import math
from datetime import datetime
from typing import Annotated, Any, Generic, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, field_validator

from courtside.rubric import validate_score

Role = Literal["evaluator", "operator", "admin"]
VersionStatus = Literal["candidate", "published", "retired"]
JobStatus = Literal["queued", "running", "succeeded", "failed"]
ScoreState = Literal["unscored", "scored", "partial", "complete"]
"""``unscored``: no score; ``scored``: at least one; ``partial``: fewer than the configured evaluators per stroke
(but some); ``complete``: at least that many."""

USERNAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
ROBOT_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
MIN_PASSWORD_LENGTH = 8
MAX_COMMENT_LENGTH = 2000
MAX_ROW_ID = 2**31 - 1
MAX_REFINE_STROKES = 10_000
"""Most strokes a refinement request may list (``"all scored"`` takes any number): PostgreSQL binds at most 65 535
parameters to a statement, and a longer list is no choice an operator makes by hand."""
MAX_TOKEN_HOURS = 10 * 366 * 24
"""Longest lifetime a token may be given, h (ten years; a token without expiry is asked for by omitting it)."""
"""Largest row id: ids are PostgreSQL ``integer`` columns (32-bit) on both engines."""

RowId = Annotated[int, Field(ge=1, le=MAX_ROW_ID)]
"""The id of a stored row (user, robot, token, recording, stroke, version, job) in a request: a positive 32-bit
integer. Anything else cannot name a row, and is refused at the boundary (422) instead of reaching the database,
where SQLite cannot bind integers beyond 64 bits and PostgreSQL refuses those beyond 32."""

T = TypeVar("T")


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- errors ------------------------------------------------------------------------------------------------------


class ProblemFieldError(BaseModel):
    """One invalid field of a request: where it is (``["body", "score"]``) and what is wrong with it."""

    loc: list[str | int]
    msg: str
    type: str


class Problem(BaseModel):
    """An RFC 9457 problem detail (``application/problem+json``), the body of every 4xx and 5xx response."""

    type: str = Field(default="about:blank", description="A URI reference naming the kind of problem.")
    title: str = Field(description="A short summary of the kind of problem.")
    status: int = Field(description="The HTTP status code.")
    detail: str | None = Field(default=None, description="What went wrong in this occurrence, for a person.")
    instance: str | None = Field(default=None, description="The request path.")
    errors: list[ProblemFieldError] | None = Field(default=None, description="The invalid fields (422 only).")


# --- principals, users, robots, tokens ---------------------------------------------------------------------------


class LoginRequest(_Request):
    username: str = Field(min_length=1, max_length=64)
    password: str = Field(min_length=1, max_length=1024)
    name: str = Field(default="login", min_length=1, max_length=100, description="A label for the issued token.")


class TokenRequest(_Request):
    name: str = Field(min_length=1, max_length=100)
    expires_in_hours: float | None = Field(
        default=None, gt=0, le=MAX_TOKEN_HOURS, description="No expiry when omitted; at most ten years."
    )


class TokenCreated(BaseModel):
    """A newly issued bearer token. ``token`` is shown this once; the server keeps only a keyed hash of it."""

    id: int
    name: str
    token: str
    owner: Literal["user", "robot"]
    owner_id: int
    created_at: datetime
    expires_at: datetime | None


class TokenInfo(BaseModel):
    id: int
    name: str
    owner: Literal["user", "robot"]
    owner_id: int
    created_at: datetime
    expires_at: datetime | None
    revoked_at: datetime | None


class Me(BaseModel):
    """Who the request's credentials belong to."""

    kind: Literal["user", "robot"]
    id: int
    name: str
    role: Role | None = Field(description="The user's role; None for a robot.")


class UserCreate(_Request):
    username: str = Field(pattern=USERNAME_PATTERN)
    password: str = Field(min_length=MIN_PASSWORD_LENGTH, max_length=1024)
    role: Role = "evaluator"


class UserUpdate(_Request):
    role: Role | None = None
    active: bool | None = None
    password: str | None = Field(default=None, min_length=MIN_PASSWORD_LENGTH, max_length=1024)


class UserOut(BaseModel):
    id: int
    username: str
    role: Role
    active: bool
    created_at: datetime


class RobotCreate(_Request):
    name: str = Field(pattern=ROBOT_NAME_PATTERN)
    urdf: str | None = Field(default=None, description="URDF text; the bundled WAM-on-wheelchair model if omitted.")


class RobotOut(BaseModel):
    id: int
    name: str
    urdf_sha256: str
    created_at: datetime
    published_version_id: int | None


class Page(BaseModel, Generic[T]):
    """One page of a list in keyset order. Pass ``next_cursor`` back as ``cursor`` for the next page."""

    items: list[T]
    next_cursor: str | None = Field(description="Opaque; None on the last page.")


class AuditEventOut(BaseModel):
    id: int
    at: datetime
    actor: str
    actor_user_id: int | None
    actor_robot_id: int | None
    action: str
    target_type: str
    target_id: int | None
    detail: dict[str, Any]


# --- recordings --------------------------------------------------------------------------------------------------


class RecordingUploaded(BaseModel):
    """The reply to an upload: the recording and its stroke. ``created`` is False for bytes already stored."""

    recording_id: int
    stroke_id: int
    sha256: str
    size_bytes: int
    created: bool


class RecordingOut(BaseModel):
    id: int
    robot_id: int
    stroke_id: int | None
    sha256: str
    size_bytes: int
    format: str
    ball_id: str | None
    recorded_at: datetime | None
    n_joint_states: int
    created_at: datetime


# --- primitive versions ------------------------------------------------------------------------------------------


class PublishedPrimitive(BaseModel):
    """What a robot pulls: its published version. The response's strong ETag is ``"<checksum>"``."""

    id: int
    robot_id: int
    version: int
    checksum: str = Field(description="sha256 of the StrokePrimitive document, as StrokePrimitive.checksum.")
    parameters: dict[str, Any] = Field(description="The StrokePrimitive JSON document (StrokePrimitive.from_json).")
    parent_id: int | None
    created_at: datetime
    published_at: datetime | None


class DatasetEntry(BaseModel):
    """A stroke used by a refinement, with its reward (mean score) and importance weight."""

    stroke_id: int
    reward: float
    weight: float


class PrimitiveVersionSummary(BaseModel):
    id: int
    robot_id: int
    version: int
    status: VersionStatus
    source: Literal["import", "fit", "refine"]
    checksum: str
    parent_id: int | None
    job_id: int | None
    safety_ok: bool
    note: str | None
    created_at: datetime
    approved_at: datetime | None
    published_at: datetime | None
    retired_at: datetime | None


class PrimitiveVersionOut(PrimitiveVersionSummary):
    """A version in full: its parameters, the dataset and fit that produced it, and its safety report."""

    parameters: dict[str, Any]
    dataset: list[DatasetEntry] | None
    fit: dict[str, Any] | None = Field(
        description=(
            "What made the version: its method ('weighted-em': beta, n_eff, prior, source, log_likelihoods, "
            "n_iterations, converged; 'search': weighting, beta, kl_bound, mean_rate, adapt_step, reuse, the strokes "
            "used and ignored, importance ratios, mu_eff, and the new distribution's step, mean, std and aim). A fit "
            "without a method is weighted-em."
        )
    )
    safety: dict[str, Any] = Field(description="The safety gate's report (SafetyReport.to_dict()).")


class PrimitiveImport(_Request):
    robot_id: RowId
    parameters: dict[str, Any] = Field(description="A StrokePrimitive JSON document.")
    note: str | None = Field(default=None, max_length=2000)


# --- evaluators --------------------------------------------------------------------------------------------------


class QueueItem(BaseModel):
    stroke_id: int
    reserved_until: datetime


class QueueBatch(BaseModel):
    """Strokes reserved for the caller to score, most urgent first; empty when nothing is left to score."""

    items: list[QueueItem]


class ScoreIn(_Request):
    score: float = Field(strict=True, description="One of the rubric's levels: 0, 0.25, 0.5, 1, 2 (a JSON number).")
    comment: str = Field(default="", max_length=MAX_COMMENT_LENGTH)

    @field_validator("score")
    @classmethod
    def _rubric_level(cls, value: float) -> float:
        if not math.isfinite(value):
            raise ValueError("score must be a finite number")
        return float(validate_score(value))


class ScoreEdit(BaseModel):
    action: Literal["create", "update", "delete"]
    score: float | None
    comment: str
    at: datetime


class ScoreOut(BaseModel):
    """The caller's current score of a stroke and every change they made to it."""

    stroke_id: int
    score: float
    comment: str
    created_at: datetime
    updated_at: datetime
    history: list[ScoreEdit]


class StrokeScore(BaseModel):
    """One evaluator's current score (operators only)."""

    evaluator_id: int
    username: str
    score: float
    comment: str
    updated_at: datetime


class Progress(BaseModel):
    scored_today: int = Field(description="Strokes the caller first scored since midnight in the requested zone.")
    scored_total: int
    queue_left: int = Field(description="Strokes that still need a score and that the caller may score.")
    queue_left_exact: bool = Field(description="False when queue_left is the cap of the count, not the whole queue.")
    evaluators_per_stroke: int


class HistoryItem(BaseModel):
    stroke_id: int
    score: float
    comment: str
    created_at: datetime
    updated_at: datetime


# --- strokes -----------------------------------------------------------------------------------------------------


class StrokeSummary(BaseModel):
    """A row of the operators' stroke list (no trajectory arrays)."""

    id: int
    recording_id: int
    robot_id: int
    primitive_version_id: int | None
    created_at: datetime
    hit_phase: float
    duration: float
    n_samples: int
    peak_speed: float
    score_count: int
    mean_score: float | None


class JointTrajectory(BaseModel):
    """Joint samples: ``times`` shape (n,) s; ``positions``/``velocities`` shape (n, n_joints) in rad, m, /s."""

    times: list[float]
    positions: list[list[float]]
    velocities: list[list[float]] | None


class StrokeSegmentOut(BaseModel):
    """Where the stroke is within the joint states (indices into them) and its hit phase in [0, 1]."""

    start_index: int
    end_index: int
    hit_index: int
    start_time: float
    end_time: float
    hit_time: float
    hit_phase: float


class BallTrack(BaseModel):
    """Raw camera measurements (times (k,), cameras (k,), positions (k, 3) m) and the EKF estimate."""

    measurement_times: list[float]
    measurement_cameras: list[str]
    measurement_positions: list[list[float]]
    estimate_times: list[float]
    estimate_positions: list[list[float]]
    estimate_velocities: list[list[float]]


class StrokeEventOut(BaseModel):
    time: float
    kind: str
    data: dict[str, Any]


class StrokeDetail(BaseModel):
    """Everything a replay of the stroke needs. Never the simulator's ground truth, never the primitive version
    (scoring is blind to it)."""

    id: int
    robot_id: int
    recording_id: int
    created_at: datetime
    joint_names: list[str]
    joint_states: JointTrajectory
    joint_commands: JointTrajectory | None
    segment: StrokeSegmentOut
    hit_point: list[float] | None = Field(description="Racket centre at the hit sample, court frame, m.")
    ball: BallTrack
    lab: dict[str, Any] = Field(description="Lab geometry from the recording: hit_plane {point, normal}, net, pillar.")
    events: list[StrokeEventOut]


# --- refinement jobs ---------------------------------------------------------------------------------------------


class RefineRequest(_Request):
    """Start a refinement of ``base_version_id`` from scored strokes.

    ``method`` chooses what the job does: ``weighted-em`` (the paper's Algorithm 1: importance weights and a
    weighted EM from the base parameters; ``beta``, ``n_eff``, ``prior``, ``source``, ``max_iter``, ``tol``) or
    ``search`` (one update of the base version's search distribution over the aim parameters and a weight-space
    subspace from its strokes' recorded samples; ``weighting``, ``beta``, ``kl_bound``, ``mean_rate``, ``adapt_step``,
    ``reuse``).
    Settings of the other method are stored with the job and ignored. Omitted, the server's default method runs.
    """

    base_version_id: RowId
    method: Literal["weighted-em", "search"] | None = Field(
        default=None,
        description=(
            "'weighted-em' (importance-weighted EM, the paper's Algorithm 1) or 'search' (a CMA-ES-style update of "
            "the base version's search distribution; a base without one gets its first); omitted: the server's "
            "default."
        ),
    )
    weighting: Literal["rank", "reps", "softmax"] = Field(
        default="rank",
        description=(
            "search: how scored strokes are weighted: 'rank' (CMA-ES log-rank weights on the better half, the "
            "default), 'softmax' (exp(β r)) or 'reps' (softmax at the temperature that keeps the weights' KL "
            "divergence at kl_bound)."
        ),
    )
    kl_bound: float = Field(
        default=1.0, gt=0, le=10, allow_inf_nan=False, description="search, 'reps': the KL bound ε of REPS."
    )
    mean_rate: float = Field(
        default=1.0,
        gt=0,
        le=1,
        allow_inf_nan=False,
        description="search: the fraction of the way the mean moves to the weighted recombination, in (0, 1].",
    )
    adapt_step: bool = Field(
        default=True,
        description=(
            "search: whether the step size σ adapts (cumulative step-size adaptation, CMA-ES's CSA, the default); "
            "off, σ stays and only the mean and the covariance move."
        ),
    )
    reuse: int = Field(
        default=3,
        ge=1,
        le=10,
        description=(
            "search: how many versions' strokes the update sees: the base version's and those of up to reuse − 1 "
            "of its ancestors, by importance ratios."
        ),
    )
    stroke_ids: Annotated[list[RowId], Field(max_length=MAX_REFINE_STROKES)] | Literal["all scored"] = Field(
        default="all scored", description="Scored strokes executed with the base version, or all of them."
    )
    beta: float = Field(
        default=1.0, ge=0, le=1000, description="Softmax temperature: α = softmax(β r) (weighted-em; search 'softmax')."
    )
    n_eff: Literal["n", "kish"] | float = Field(
        default="n", description="c_n = N_eff α_n: 'n' (the number of strokes), 'kish' (1/Σα²) or a number > 0."
    )
    max_iter: int = Field(default=20, ge=1, le=500, description="EM iteration cap.")
    tol: float = Field(
        default=1e-4, gt=0, allow_inf_nan=False, description="Convergence threshold on the log-likelihood change."
    )
    n_sigma: float = Field(
        default=2.0,
        ge=0.5,
        le=10,
        allow_inf_nan=False,
        description="The safety gate checks mean ± n_sigma σ, in [0.5, 10]: a narrower band gates the mean alone.",
    )
    source: Literal["auto", "exploration", "measured"] = Field(
        default="auto",
        description=(
            "What the EM refits: 'exploration' (each stroke rebuilt from the weights its strike event recorded), "
            "'measured' (the segmented joint states, the paper's) or 'auto' (exploration when every stroke has it)."
        ),
    )
    prior: Literal["none", "empirical", "hold"] = Field(
        default="hold",
        description=(
            "Prior on the weight covariance Σ_w: 'none' (maximum likelihood, the paper's Algorithm 1), 'empirical' "
            "(the reference code's empirical-Bayes prior from the base's Σ_w) or 'hold' (Σ_w kept, the mean moves)."
        ),
    )

    @field_validator("stroke_ids")
    @classmethod
    def _distinct(cls, value: list[int] | str) -> list[int] | str:
        if isinstance(value, list):
            if len(value) < 2:
                raise ValueError("a refinement needs at least 2 strokes")
            if len(set(value)) != len(value):
                raise ValueError("stroke_ids must not repeat a stroke")
        return value

    @field_validator("n_eff")
    @classmethod
    def _positive(cls, value: str | float) -> str | float:
        if not isinstance(value, str) and not (math.isfinite(value) and value > 0):
            raise ValueError("n_eff must be 'n', 'kish' or a finite number > 0")
        return value


class JobLogEntry(BaseModel):
    at: datetime
    level: str
    event: str
    message: str
    data: dict[str, Any] | None


class JobOut(BaseModel):
    id: int
    kind: str
    status: JobStatus
    payload: dict[str, Any]
    result: dict[str, Any] | None
    error: str | None
    attempts: int
    max_attempts: int
    created_by_id: int | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    log: list[JobLogEntry] | None = Field(default=None, description="Present on GET /jobs/{id}, not in lists.")


# --- statistics --------------------------------------------------------------------------------------------------


class EstimateOut(BaseModel):
    """A point estimate with its bootstrap interval."""

    value: float
    low: float
    high: float


class VersionPerformance(BaseModel):
    """A row of the paper's table: a version's hit rate, success rate and average reward over its scored strokes."""

    version_id: int
    version: int
    status: VersionStatus
    n: int = Field(description="Scored strokes.")
    n_scores: int
    hit_rate: EstimateOut | None
    success_rate: EstimateOut | None
    average_reward: EstimateOut | None


class PerformanceTable(BaseModel):
    robot_id: int
    confidence: float
    n_bootstrap: int
    rows: list[VersionPerformance]


class Agreement(BaseModel):
    """Krippendorff's α between evaluators over the strokes that have at least two scores."""

    alpha: float | None = Field(description="None when fewer than two strokes have two scores.")
    level: Literal["interval", "ordinal", "nominal"]
    n_units: int
    n_coders: int
    n_scores: int


class Health(BaseModel):
    status: Literal["ok", "ready"]
    revision: str | None = None
