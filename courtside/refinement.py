"""Algorithm 1 of the paper: refine a stroke primitive from scored strokes (softmax importance weights + weighted EM).

Shared by the server's refinement job, the robot and the experiment, so that all three compute the same thing:

1. α_n = softmax(β r_n) over the rewards of the executed strokes (:func:`importance_weights`);
2. weighted EM on Σ α_n log p(τ_n | θ), initialised from the base primitive, with c_n = N_eff α_n in the M-step
   (:meth:`courtside.promp.ProMP.refine`);
3. the new duration and hit phase are the α-weighted means over the strokes;
4. the safety gate (:func:`courtside.safety.gate_version`) on the candidate.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside.frames import ARM_JOINT_NAMES
from courtside.primitive import StrokePrimitive
from courtside.promp import FitResult, ProMP, RBFBasis, WeightPrior, validation
from courtside.promp.em import DEFAULT_MIN_NOISE_VARIANCE, NoiseModel
from courtside.promp.model import DEFAULT_MAX_ITER, DEFAULT_TOL, NEff, PriorSpec, resolve_n_eff
from courtside.safety import DEFAULT_MIN_FEASIBLE, GateLimits, SafetyReport, gate_version
from courtside.search import (
    DEFAULT_N_DIRECTIONS,
    DEFAULT_WEIGHT_SCALE,
    SearchDistribution,
    SearchUpdate,
    Weighting,
    initial_search,
    update_search,
)

logger = logging.getLogger(__name__)


def importance_weights(rewards: ArrayLike, *, beta: float = 1.0) -> NDArray[np.float64]:
    """α = softmax(β r), computed stably (the maximum is subtracted before exponentiating).

    Parameters
    ----------
    rewards : array, shape (n,)
        Finite rewards (rubric scores), n >= 1.
    beta : float
        Inverse temperature β >= 0; 0 gives uniform weights, larger values concentrate on the best strokes.

    Returns
    -------
    array, shape (n,)
        Non-negative weights summing to 1.
    """
    r = validation.float_array(rewards, "rewards", ndim=1)
    if r.size == 0:
        raise ValueError("rewards must not be empty")
    beta = validation.non_negative_float(beta, "beta")
    scaled = beta * r
    exponentials = np.exp(scaled - scaled.max())
    return exponentials / exponentials.sum()


def kish_effective_sample_size(weights: ArrayLike) -> float:
    """Kish's effective sample size 1 / Σ α_n² of normalised weights (n for uniform weights, 1 for a single one)."""
    alpha = validation.float_array(weights, "weights", ndim=1)
    if alpha.size == 0:
        raise ValueError("weights must not be empty")
    alpha = validation.importance_weights(alpha, alpha.size)
    return float(1.0 / np.sum(alpha * alpha))


@dataclass(frozen=True, eq=False)
class Demonstration:
    """One segmented stroke of the arm.

    Attributes
    ----------
    times : array, shape (T,)
        s, strictly increasing, T >= 2.
    positions : array, shape (T, n_dofs)
        Arm joint positions, rad, in ``ARM_JOINT_NAMES`` order (n_dofs = 7 for the WAM).
    hit_phase : float
        Phase in (0, 1) where the racket crossed the hit plane.
    """

    times: NDArray[np.float64]
    positions: NDArray[np.float64]
    hit_phase: float

    def __post_init__(self) -> None:
        stamps = validation.time_stamps(self.times, "times")
        values = validation.float_array(self.positions, "positions", ndim=2)
        if values.shape[0] != stamps.size or values.shape[1] < 1:
            raise ValueError(f"positions must have shape ({stamps.size}, n_dofs), got {values.shape}")
        hit_phase = validation.non_negative_float(self.hit_phase, "hit_phase")
        if not 0.0 < hit_phase < 1.0:
            raise ValueError(f"hit_phase must lie in (0, 1), got {hit_phase!r}")
        stamps.setflags(write=False)
        values.setflags(write=False)
        object.__setattr__(self, "times", stamps)
        object.__setattr__(self, "positions", values)
        object.__setattr__(self, "hit_phase", hit_phase)

    @property
    def duration(self) -> float:
        """t_end − t_0, s."""
        return float(self.times[-1] - self.times[0])


def _check_demos(demos: Sequence[Demonstration], n_dofs: int) -> list[Demonstration]:
    demos = list(demos)
    for index, demo in enumerate(demos):
        if not isinstance(demo, Demonstration):
            raise ValueError(f"demos[{index}] must be a Demonstration, got {type(demo).__name__}")
        if demo.positions.shape[1] != n_dofs:
            raise ValueError(f"demos[{index}] has {demo.positions.shape[1]} joints, expected {n_dofs}")
    return demos


def fit_primitive(
    demos: Sequence[Demonstration],
    *,
    n_basis: int = 10,
    basis: RBFBasis | None = None,
    prior: PriorSpec = None,
    noise: NoiseModel = "diagonal",
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
    min_noise_variance: float = DEFAULT_MIN_NOISE_VARIANCE,
    joint_names: Sequence[str] = ARM_JOINT_NAMES,
) -> tuple[StrokePrimitive, FitResult]:
    """The base primitive from demonstrations: a ProMP by EM, the mean duration and the mean hit phase.

    Parameters as for :meth:`courtside.promp.ProMP.fit` (``basis`` overrides ``n_basis``); at least 2 demos.
    """
    names = tuple(joint_names)
    demos = _check_demos(demos, len(names))
    if len(demos) < 2:
        raise ValueError(f"at least 2 demonstrations are needed, got {len(demos)}")
    fit = ProMP.fit(
        [demo.times for demo in demos],
        [demo.positions for demo in demos],
        n_basis=None if basis is not None else n_basis,
        basis=basis,
        prior=prior,
        noise=noise,
        max_iter=max_iter,
        tol=tol,
        min_noise_variance=min_noise_variance,
    )
    duration = float(np.mean([demo.duration for demo in demos]))
    hit_phase = float(np.mean([demo.hit_phase for demo in demos]))
    primitive = StrokePrimitive(fit.promp, duration, hit_phase, names)
    logger.info(
        "refinement.base_fitted",
        extra={"n_demos": len(demos), "duration": duration, "hit_phase": hit_phase, "converged": fit.converged},
    )
    return primitive, fit


PriorName = Literal["none", "empirical", "hold"]
"""The priors a refinement request can name (:func:`named_prior`)."""
HOLD_DOF = 1e6
"""ν_0 of the ``hold`` prior: a round's strokes (N_eff ≈ 10) move Σ_w by about 10⁻⁵ of the way."""


def hold_prior(current: StrokePrimitive, *, dof: float = HOLD_DOF) -> WeightPrior:
    """An inverse-Wishart prior whose mode is ``current``'s Σ_w, with ``dof`` strokes' worth of belief: the
    weighted EM moves the mean stroke and leaves the exploration covariance (and so the primitive's ability to be
    aimed at any hit configuration) where it is."""
    size = current.promp.n_weights
    return WeightPrior(scale=(dof + size + 1) * current.promp.weight_cov, dof=dof)


def named_prior(name: PriorName, current: StrokePrimitive) -> PriorSpec:
    """The prior on Σ_w that ``name`` stands for when refining ``current``.

    - ``"none"``: maximum likelihood, the paper's Algorithm 1 as published. With a round's handful of strokes
      Σ_w collapses onto the few directions they span, and conditioning on a new hit configuration then needs
      accelerations no arm has (docs/experiment.md).
    - ``"empirical"``: :meth:`courtside.promp.WeightPrior.empirical` of ``current``'s Σ_w (the reference code's
      empirical-Bayes prior, ν_0 = P).
    - ``"hold"``: :func:`hold_prior`.
    """
    if name == "none":
        return None
    if name == "empirical":
        return "empirical"
    if name == "hold":
        return hold_prior(current)
    raise ValueError(f"prior must be 'none', 'empirical' or 'hold', got {name!r}")


def demonstration_from_exploration(
    primitive: StrokePrimitive, weight_deviation: ArrayLike, *, n_steps: int = 100
) -> Demonstration:
    """The stroke a robot chose while exploring, rebuilt in weight space: Φ(μ_w + δ) on ``n_steps`` phases at the
    primitive's duration and hit phase, δ the sampled weights minus the conditioned mean's (the ``strike``
    event's ``weight_deviation``).

    Refitting to it moves the mean stroke by what exploration tried and was scored for, and by nothing else: the
    measured stroke also carries the ball's conditioning, the blend from the ready pose, the arm's tracking lag
    and the segmentation's timing, each of which a refit takes for intent and accumulates round after round.
    """
    if not isinstance(primitive, StrokePrimitive):
        raise ValueError(f"primitive must be a StrokePrimitive, got {type(primitive).__name__}")
    promp = primitive.promp
    deviation = validation.float_array(weight_deviation, "weight_deviation", ndim=1)
    if deviation.shape != (promp.n_weights,):
        raise ValueError(f"weight_deviation must have {promp.n_weights} values, got {deviation.size}")
    phases = np.linspace(0.0, 1.0, validation.count(n_steps, "n_steps", minimum=2))
    positions, _ = promp.trajectory_from_weights(promp.weight_mean + deviation, phases, duration=primitive.duration)
    return Demonstration(phases * primitive.duration, positions, primitive.hit_phase)


MAX_CONDITIONING_TARGETS = 200
"""Hit configurations the conditioning check tries at most (evenly chosen among the strokes)."""


def hit_configurations(demos: Sequence[Demonstration]) -> NDArray[np.float64]:
    """Each demonstration's joint positions at its hit phase (linear interpolation), shape (n, n_dofs); at most
    :data:`MAX_CONDITIONING_TARGETS`, evenly spaced over the sequence."""
    chosen = list(demos)
    if len(chosen) > MAX_CONDITIONING_TARGETS:
        indices = np.linspace(0, len(chosen) - 1, MAX_CONDITIONING_TARGETS).round().astype(int)
        chosen = [chosen[i] for i in indices]
    rows = []
    for demo in chosen:
        t = demo.times[0] + demo.hit_phase * (demo.times[-1] - demo.times[0])
        rows.append([np.interp(t, demo.times, demo.positions[:, j]) for j in range(demo.positions.shape[1])])
    return np.array(rows, dtype=float)


@dataclass(frozen=True, eq=False)
class RefinementResult:
    """A refined candidate and how it was obtained.

    Attributes
    ----------
    primitive : StrokePrimitive
        The candidate (publish it only when ``safety.ok``).
    weights : array, shape (n,)
        α, the importance weights of the strokes.
    n_eff : float
        N_eff used in c_n = N_eff α_n.
    fit : FitResult
        The weighted EM run (its ``log_likelihoods`` is the curve a job records).
    safety : SafetyReport
        The gate's verdict on the candidate.
    """

    primitive: StrokePrimitive
    weights: NDArray[np.float64]
    n_eff: float
    fit: FitResult
    safety: SafetyReport


def refine_primitive(
    base: StrokePrimitive,
    demos: Sequence[Demonstration],
    rewards: ArrayLike,
    *,
    beta: float = 1.0,
    n_eff: NEff = "n",
    prior: PriorSpec = None,
    max_iter: int = DEFAULT_MAX_ITER,
    tol: float = DEFAULT_TOL,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    n_sigma: float = 2.0,
    acceleration_limits: ArrayLike | None = None,
    min_feasible: float = DEFAULT_MIN_FEASIBLE,
    condition_cov: float = 1e-6,
    targets: ArrayLike | None = None,
) -> RefinementResult:
    """One round of Algorithm 1 from ``base`` on scored strokes, followed by the safety gate.

    Parameters
    ----------
    base : StrokePrimitive
        θ, the parameters the strokes were executed with; EM starts from them.
    demos : sequence of Demonstration
        The executed strokes, segmented, at least 2.
    rewards : array, shape (len(demos),)
        Their rewards (e.g. the mean rubric score per stroke).
    beta, n_eff, prior, max_iter, tol
        See :func:`importance_weights` and :meth:`courtside.promp.ProMP.refine`.
    lower, upper, velocity_limits, n_sigma
        The gate's limits (arm joints, rad and rad/s) and band width; see :func:`courtside.safety.check_primitive`.
    acceleration_limits : array, shape (n_dofs,), optional
        With them (rad/s²) the gate also checks that the candidate can still be aimed
        (:func:`courtside.safety.check_conditioning`): conditioned on the hit configurations the strokes reached
        (each demonstration's positions at its hit phase, at most :data:`MAX_CONDITIONING_TARGETS` of them), its
        mean stroke must stay inside every limit for at least ``min_feasible`` of them — or for as many as the
        base's does, where the base does worse than that. Without them, only the band check.
    min_feasible : float
        Fraction in [0, 1].
    condition_cov : float
        The controller's conditioning variance, rad².
    targets : array, shape (n, n_dofs), optional
        The hit configurations to check instead of the strokes' own. A candidate fitted to a few strokes reaches
        those strokes' configurations by construction; configurations it was not fitted to (earlier strokes of
        the robot, from other versions) show whether it can be aimed at the next ball.
    """
    if not isinstance(base, StrokePrimitive):
        raise ValueError(f"base must be a StrokePrimitive, got {type(base).__name__}")
    demos = _check_demos(demos, base.promp.n_dofs)
    r = validation.float_array(rewards, "rewards", ndim=1)
    if r.size != len(demos):
        raise ValueError(f"rewards must hold one reward per demonstration ({len(demos)}), got {r.size}")
    alpha = importance_weights(r, beta=beta)
    fit = base.promp.refine(
        [demo.times for demo in demos],
        [demo.positions for demo in demos],
        alpha,
        n_eff=n_eff,
        prior=prior,
        max_iter=max_iter,
        tol=tol,
    )
    effective = resolve_n_eff(n_eff, alpha)
    duration = float(alpha @ np.array([demo.duration for demo in demos]))
    hit_phase = float(alpha @ np.array([demo.hit_phase for demo in demos]))
    primitive = StrokePrimitive(fit.promp, duration, hit_phase, base.joint_names)
    aim_at = None if acceleration_limits is None else hit_configurations(demos) if targets is None else targets
    safety = gate_version(
        primitive,  # fitted without aim: as played already
        GateLimits(lower, upper, velocity_limits, acceleration_limits),
        n_sigma=n_sigma,
        targets=aim_at,
        reference=StrokePrimitive(base.promp, base.duration, base.hit_phase, base.joint_names),  # at its own timing
        min_feasible=min_feasible,
        condition_cov=condition_cov,
    )
    alpha.setflags(write=False)
    logger.info(
        "refinement.refined",
        extra={
            "n_strokes": len(demos),
            "beta": beta,
            "n_eff": effective,
            "n_iterations": fit.n_iterations,
            "safety_ok": safety.ok,
        },
    )
    return RefinementResult(primitive, alpha, effective, fit, safety)


# ---------------------------------------------------------------------------------------------------------------
# Search: the aim parameters and a weight-space subspace, adapted by a CMA-ES-style update (courtside.search)


def start_search(
    primitive: StrokePrimitive,
    *,
    n_directions: int = DEFAULT_N_DIRECTIONS,
    condition_cov: float = 1e-6,
    aim_scales: dict[str, float] | None = None,
    weight_scale: float = DEFAULT_WEIGHT_SCALE,
) -> StrokePrimitive:
    """``primitive`` with a first search distribution (:func:`courtside.search.initial_search`) around its aim.

    The weight-space directions are the leading principal directions of Σ_w conditioned at the hit phase (on the
    primitive's own hit configuration, with the controller's ``condition_cov``): they change the swing through the
    hit configuration, not the hit configuration.
    """
    promp = primitive.promp
    seed, _ = promp.mean_trajectory(np.array([primitive.hit_phase]), duration=primitive.duration)
    conditioned = promp.condition(primitive.hit_phase, seed[0], cov=condition_cov, duration=primitive.duration)
    search = initial_search(
        conditioned.weight_cov,
        aim=primitive.aim,
        n_directions=n_directions,
        aim_scales=aim_scales,
        weight_scale=weight_scale,
    )
    return primitive.with_play(primitive.aim, search)


@dataclass(frozen=True, eq=False)
class SearchRefinementResult:
    """A candidate from :func:`refine_search` and how it was obtained.

    Attributes
    ----------
    primitive : StrokePrimitive
        The candidate: the current version's ProMP with its mean weights moved along the search basis, Σ_w
        unchanged, the new aim and search distribution (publish it only when ``safety.ok``).
    update : SearchUpdate
        The search update (weights, importance ratios, μ_eff, the mean's shift).
    safety : SafetyReport
        The gate's verdict on the candidate as played (its duration over its speed).
    """

    primitive: StrokePrimitive
    update: SearchUpdate
    safety: SafetyReport


def refine_search(
    current: StrokePrimitive,
    samples: ArrayLike,
    rewards: ArrayLike,
    behaviour_log_density: ArrayLike,
    *,
    weighting: Weighting = "rank",
    beta: float = 1.0,
    kl_bound: float = 1.0,
    mean_rate: float = 1.0,
    adapt_step: bool = True,
    adapt_cov: bool = True,
    centred: bool = False,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    acceleration_limits: ArrayLike | None = None,
    n_sigma: float = 2.0,
    min_feasible: float = DEFAULT_MIN_FEASIBLE,
    condition_cov: float = 1e-6,
    targets: ArrayLike | None = None,
) -> SearchRefinementResult:
    """One search update of ``current`` from scored strokes, followed by the safety gate.

    Parameters
    ----------
    current : StrokePrimitive
        The version the newest strokes were played with; it must carry a search distribution.
    samples : array, shape (n, d)
        Each stroke's θ (its ``strike`` event's ``search_sample``), n >= 2.
    rewards : array, shape (n,)
        Their rewards (mean rubric score per stroke).
    behaviour_log_density : array, shape (n,)
        log q(θ) under the search distribution of the version each stroke was played with.
    weighting, beta, kl_bound, mean_rate, adapt_step, adapt_cov, centred
        See :func:`courtside.search.update_search`.
    lower, upper, velocity_limits, acceleration_limits, n_sigma, min_feasible, condition_cov, targets
        The gate, as for :func:`refine_primitive`, applied to the candidate at its played timing; with
        ``acceleration_limits`` and ``targets`` (hit configurations, (m, n_dofs)) also the aiming check.
    """
    if not isinstance(current, StrokePrimitive) or current.search is None:
        raise ValueError("search refinement needs a primitive with a search distribution")
    points = np.atleast_2d(np.asarray(samples, dtype=float))
    if points.shape[0] < 2:
        raise ValueError(f"search refinement needs at least 2 scored strokes, got {points.shape[0]}")
    update = update_search(
        current.search,
        points,
        rewards,
        behaviour_log_density,
        weighting=weighting,
        beta=beta,
        kl_bound=kl_bound,
        mean_rate=mean_rate,
        adapt_step=adapt_step,
        adapt_cov=adapt_cov,
        centred=centred,
    )
    search = update.distribution
    promp = current.promp
    moved = promp.weight_mean + search.basis.T @ (search.mean[4:] - current.search.mean[4:])
    new_promp = ProMP(promp.basis_functions, moved, promp.weight_cov, promp.noise_cov)
    primitive = StrokePrimitive(new_promp, current.duration, current.hit_phase, current.joint_names, search.aim, search)
    safety = gate_version(
        primitive,
        GateLimits(lower, upper, velocity_limits, acceleration_limits),
        n_sigma=n_sigma,
        targets=None if acceleration_limits is None else targets,
        reference=current,
        min_feasible=min_feasible,
        condition_cov=condition_cov,
    )
    logger.info(
        "refinement.searched",
        extra={
            "n_strokes": int(points.shape[0]),
            "weighting": weighting,
            "effective_size": update.effective_size,
            "step": search.step,
            "safety_ok": safety.ok,
        },
    )
    return SearchRefinementResult(primitive, update, safety)


def behaviour_log_densities(samples: ArrayLike, distributions: Sequence[SearchDistribution]) -> NDArray[np.float64]:
    """log q_i(θ_i) of each sample (n, d) under the distribution it was drawn from (n of them)."""
    points = np.atleast_2d(np.asarray(samples, dtype=float))
    if len(distributions) != points.shape[0]:
        raise ValueError(f"one distribution per sample: {points.shape[0]} samples, {len(distributions)} distributions")
    return np.array([float(q.log_density(point)[0]) for q, point in zip(distributions, points, strict=True)])
