"""The search distribution: what the robot explores per stroke, and how scores move it (a CMA-ES-style update).

A primitive version may carry a :class:`SearchDistribution` over θ = (aim, z): the four aim parameters
(``courtside.aim``) and the coordinates z of a few directions in weight space. The directions (``basis``, shape
(k, n_weights)) are the leading principal directions of the ProMP's weight covariance *conditioned at the hit phase*,
scaled by their standard deviations: moving along them changes how the arm swings through the hit configuration
(its velocity at contact, the arc before and after) while leaving the hit configuration itself where the IK put
it. The version's own mean weights already include ``basis.T @ mean_z``; a stroke that explores draws
θ ~ N(mean, σ² C) inside the aim bounds and plays the aim θ[:4] with the conditioned mean weights plus
``basis.T @ (θ[4:] − mean[4:])``.

This distribution is separate from Σ_w: Σ_w stays what conditioning needs (how the stroke bends to reach a hit
configuration), the search distribution is what exploration tries, and it adapts across rounds:

1. **Weights** of the scored strokes (:func:`search_weights`): the paper's fixed-β softmax, rank-based weights
   (CMA-ES's log-rank weights on the better half, ties sharing their ranks), or REPS (episodic relative entropy
   policy search: softmax with the temperature that keeps the KL divergence between the weights and the sampling
   distribution at a bound ε, from the convex dual, solved with scipy).
2. **Reuse**: strokes of earlier rounds count with importance ratios p(θ)/q(θ) of the current distribution over
   the one they were drawn from, clipped at 3 and self-normalised, so that a round's ten strokes are not all the
   update sees.
3. **Update** (:func:`update_search`): the weighted recombination of the mean, the rank-μ covariance update and
   cumulative step-size adaptation (CSA), with the learning rates of Hansen's CMA-ES tutorial for the given
   dimension and the weights' effective sample size.

The ``cma`` package's ask/tell is not used: ``tell`` takes exactly the population one ``ask`` returned, its state
is a Python object rather than a document a version can carry, and it has no reuse of earlier generations — while
here strokes arrive and are scored asynchronously, over several versions, and the server must be able to rebuild
the update from stored strokes and versions alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from courtside import validation
from courtside.aim import AIM_BOUNDS, AIM_PARAMETERS, StrokeAim

Weighting = Literal["softmax", "rank", "reps"]
WEIGHTINGS: tuple[str, ...] = ("softmax", "rank", "reps")

DEFAULT_AIM_SCALES = {"face_pitch": 0.05, "face_yaw": 0.03, "hit_time_offset": 0.004, "speed": 0.06}
"""The initial standard deviation of each aim parameter: about 2.9° and 1.7° of face, 4 ms, 6 % of speed —
enough to change a return, small enough that most explored strokes stay good tennis."""
DEFAULT_WEIGHT_SCALE = 0.5
"""The initial standard deviation of each weight-space coordinate, in units of the conditioned ProMP's own."""
DEFAULT_N_DIRECTIONS = 3
MAX_DIRECTIONS = 10
MAX_ABS_Z = 10.0
"""Weight-space coordinates beyond this many conditioned standard deviations are refused."""
MIN_STEP, MAX_STEP = 1e-3, 3.0
"""σ is kept in this range: exploration never quite stops, and never exceeds three times its start."""


@dataclass(frozen=True, eq=False)
class SearchDistribution:
    """N(mean, step² cov) over θ = (aim, z), with its weight-space directions and CSA state.

    Attributes
    ----------
    mean : array, shape (d,)
        d = 4 + k: the aim parameters in :data:`courtside.aim.AIM_PARAMETERS` order, then the k coordinates.
    cov : array, shape (d, d)
        C, symmetric positive definite (units of θ squared).
    step : float
        σ, the global step size, in [MIN_STEP, MAX_STEP].
    basis : array, shape (k, n_weights)
        The weight-space directions, one per row (weights per unit of z).
    path : array, shape (d,)
        The CSA evolution path p_σ.
    generation : int
        How many updates made this distribution.
    """

    mean: NDArray[np.float64]
    cov: NDArray[np.float64]
    step: float
    basis: NDArray[np.float64]
    path: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    generation: int = 0

    def __post_init__(self) -> None:
        basis = np.array(self.basis, dtype=float)
        if basis.ndim != 2 or basis.shape[0] > MAX_DIRECTIONS or basis.shape[1] < 1:
            raise ValueError(f"search basis must have shape (k, n_weights) with k <= {MAX_DIRECTIONS}")
        k = basis.shape[0]
        d = len(AIM_PARAMETERS) + k
        basis = validation.finite_array(basis, "search basis", basis.shape, read_only=True)
        mean = validation.finite_array(self.mean, "search mean", (d,), read_only=True)
        StrokeAim.from_vector(mean[: len(AIM_PARAMETERS)])  # the nominal aim must be a real stroke's
        if np.any(np.abs(mean[len(AIM_PARAMETERS) :]) > MAX_ABS_Z):
            raise ValueError(f"search mean's weight coordinates must lie within ±{MAX_ABS_Z:g}")
        cov = validation.finite_array(self.cov, "search cov", (d, d), read_only=True)
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
            raise ValueError("search cov must be symmetric")
        try:
            np.linalg.cholesky(cov)
        except np.linalg.LinAlgError as exc:
            raise ValueError("search cov must be positive definite") from exc
        scales = np.sqrt(np.diag(cov))
        bounds = np.array([AIM_BOUNDS[name][1] - AIM_BOUNDS[name][0] for name in AIM_PARAMETERS])
        if np.any(scales[: len(AIM_PARAMETERS)] > bounds) or np.any(scales[len(AIM_PARAMETERS) :] > MAX_ABS_Z):
            raise ValueError("search cov is wider than the aim bounds allow")
        step = validation.finite(self.step, "search step")
        if not MIN_STEP <= step <= MAX_STEP:
            raise ValueError(f"search step must lie in [{MIN_STEP:g}, {MAX_STEP:g}], got {step!r}")
        path = np.zeros(d) if np.size(self.path) == 0 else self.path
        path = validation.finite_array(path, "search path", (d,), read_only=True)
        if isinstance(self.generation, bool) or not isinstance(self.generation, int | np.integer):
            raise ValueError("search generation must be an integer")
        if self.generation < 0:
            raise ValueError("search generation must be non-negative")
        for name, value in (("mean", mean), ("cov", cov), ("basis", basis), ("path", path)):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "step", step)
        object.__setattr__(self, "generation", int(self.generation))

    @property
    def dimension(self) -> int:
        """Parameters searched: the aim parameters and one per weight direction."""
        return int(self.mean.size)

    @property
    def n_directions(self) -> int:
        """Weight directions searched, k."""
        return int(self.basis.shape[0])

    @property
    def names(self) -> tuple[str, ...]:
        """The searched parameters' names: the aim parameters, then ``z1`` … ``zk``."""
        return (*AIM_PARAMETERS, *(f"z{i + 1}" for i in range(self.n_directions)))

    @property
    def aim(self) -> StrokeAim:
        """The nominal aim: the mean's aim part."""
        return StrokeAim.from_vector(self.mean[: len(AIM_PARAMETERS)])

    def std(self) -> NDArray[np.float64]:
        """σ √diag(C), shape (d,): each parameter's exploration standard deviation."""
        return self.step * np.sqrt(np.diag(self.cov))

    def sample(self, rng: np.random.Generator, *, max_tries: int = 50) -> NDArray[np.float64]:
        """One θ (d,) from N(mean, σ² C) inside the aim bounds and |z| ≤ MAX_ABS_Z (rejection; clipped after
        ``max_tries``, which only a distribution piled against a bound needs)."""
        factor = np.linalg.cholesky(self.cov)
        low, high = _bounds(self.n_directions)
        theta = self.mean
        for _ in range(max_tries):
            theta = self.mean + self.step * factor @ rng.standard_normal(self.dimension)
            if np.all(theta >= low) and np.all(theta <= high):
                return theta
        return np.clip(theta, low, high)

    def log_density(self, thetas: ArrayLike) -> NDArray[np.float64]:
        """log N(θ; mean, σ² C) of each row of ``thetas`` (n, d) (the bounds' truncation is not renormalised:
        the densities are used in ratios between nearby distributions)."""
        points = np.atleast_2d(np.asarray(thetas, dtype=float))
        if points.shape[1] != self.dimension:
            raise ValueError(f"search samples must have {self.dimension} values, got {points.shape[1]}")
        cov = self.step**2 * self.cov
        factor = np.linalg.cholesky(cov)
        solved = np.linalg.solve(factor, (points - self.mean).T)
        log_det = 2.0 * float(np.sum(np.log(np.diag(factor))))
        return -0.5 * (np.sum(solved * solved, axis=0) + log_det + self.dimension * math.log(2.0 * math.pi))

    def weight_offset(self, theta: ArrayLike) -> NDArray[np.float64]:
        """The weights (n_weights,) that θ adds to the version's mean weights: basis.T (z − mean_z)."""
        values = np.asarray(theta, dtype=float)
        return self.basis.T @ (values[len(AIM_PARAMETERS) :] - self.mean[len(AIM_PARAMETERS) :])

    def to_document(self) -> dict[str, Any]:
        """The distribution as a JSON object (what ``from_document`` reads)."""
        return {
            "mean": self.mean.tolist(),
            "cov": self.cov.tolist(),
            "step": self.step,
            "basis": self.basis.tolist(),
            "path": self.path.tolist(),
            "generation": self.generation,
        }

    @classmethod
    def from_document(cls, data: Any, *, n_weights: int) -> SearchDistribution:
        """The distribution ``to_document`` wrote for ``n_weights`` weights; ValueError for anything else."""
        if not isinstance(data, dict):
            raise ValueError("search must be an object")
        expected = {"mean", "cov", "step", "basis", "path", "generation"}
        if set(data) != expected:
            raise ValueError(
                f"search fields: missing {sorted(expected - set(data))}, unexpected {sorted(set(data) - expected)}"
            )
        basis = np.array(data["basis"], dtype=float) if isinstance(data["basis"], list) else None
        if basis is None or basis.ndim != 2 or basis.shape[1] != n_weights:
            raise ValueError(f"search basis must be a list of rows of {n_weights} weights")
        return cls(data["mean"], data["cov"], data["step"], basis, data["path"], data["generation"])


def _bounds(n_directions: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    low = np.array([AIM_BOUNDS[name][0] for name in AIM_PARAMETERS] + [-MAX_ABS_Z] * n_directions)
    high = np.array([AIM_BOUNDS[name][1] for name in AIM_PARAMETERS] + [MAX_ABS_Z] * n_directions)
    return low, high


def initial_search(
    conditioned_weight_cov: ArrayLike,
    *,
    aim: StrokeAim | None = None,
    n_directions: int = DEFAULT_N_DIRECTIONS,
    aim_scales: dict[str, float] | None = None,
    weight_scale: float = DEFAULT_WEIGHT_SCALE,
) -> SearchDistribution:
    """A first search distribution: centred on ``aim`` (nominal by default) and z = 0, diagonal.

    Parameters
    ----------
    conditioned_weight_cov : array, shape (n_weights, n_weights)
        The ProMP's weight covariance conditioned at the hit phase: its leading ``n_directions`` eigenvectors,
        scaled by the square roots of their eigenvalues, are the basis.
    aim_scales : dict, optional
        Initial standard deviations of the aim parameters (default :data:`DEFAULT_AIM_SCALES`).
    weight_scale : float
        Initial standard deviation of each z, in units of the conditioned ProMP's standard deviation.
    """
    cov = np.asarray(conditioned_weight_cov, dtype=float)
    if cov.ndim != 2 or cov.shape[0] != cov.shape[1]:
        raise ValueError("conditioned_weight_cov must be a square matrix")
    if not 0 <= int(n_directions) <= min(MAX_DIRECTIONS, cov.shape[0]):
        raise ValueError(f"n_directions must lie in [0, {min(MAX_DIRECTIONS, cov.shape[0])}]")
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    order = np.argsort(values)[::-1][: int(n_directions)]
    basis = (vectors[:, order] * np.sqrt(np.maximum(values[order], 0.0))).T
    scales = {**DEFAULT_AIM_SCALES, **(aim_scales or {})}
    diagonal = [float(scales[name]) ** 2 for name in AIM_PARAMETERS] + [float(weight_scale) ** 2] * int(n_directions)
    mean = np.concatenate(((aim or StrokeAim()).vector(), np.zeros(int(n_directions))))
    return SearchDistribution(mean, np.diag(diagonal), 1.0, basis.reshape(int(n_directions), cov.shape[0]))


# ---------------------------------------------------------------------------------------------------------------
# Weights


MAX_RATIO = 3.0
"""Importance ratios are clipped at this (as PPO clips its probability ratio): a stroke of an earlier round counts
at most three times as much as one of the newest, however improbable its old distribution made it."""


def importance_ratios(log_target: ArrayLike, log_behaviour: ArrayLike) -> NDArray[np.float64]:
    """Importance ratios p/q clipped at :data:`MAX_RATIO`, self-normalised to sum to 1."""
    target = np.asarray(log_target, dtype=float)
    behaviour = np.asarray(log_behaviour, dtype=float)
    if target.shape != behaviour.shape or target.ndim != 1 or target.size == 0:
        raise ValueError("log densities must be two non-empty arrays of the same length")
    if not (np.all(np.isfinite(target)) and np.all(np.isfinite(behaviour))):
        raise ValueError("log densities must be finite")
    ratio = np.exp(np.minimum(target - behaviour, math.log(MAX_RATIO)))
    total = float(ratio.sum())
    if not total > 0.0:  # every stroke impossible under the current distribution: count them equally
        return np.full(ratio.size, 1.0 / ratio.size)
    return ratio / total


def rank_weights(rewards: ArrayLike) -> NDArray[np.float64]:
    """CMA-ES's positive recombination weights ln(μ + ½) − ln(rank) on the better half (μ = ⌊n/2⌋, at least 1),
    zero below; strokes with equal rewards share the mean weight of the ranks they occupy. Unnormalised."""
    r = np.asarray(rewards, dtype=float)
    n = r.size
    mu = max(1, n // 2)
    per_rank = np.maximum(0.0, math.log(mu + 0.5) - np.log(np.arange(1, n + 1)))
    order = np.argsort(-r, kind="stable")
    weights = np.empty(n)
    sorted_rewards = r[order]
    start = 0
    while start < n:
        stop = start
        while stop + 1 < n and sorted_rewards[stop + 1] == sorted_rewards[start]:
            stop += 1
        weights[order[start : stop + 1]] = per_rank[start : stop + 1].mean()
        start = stop + 1
    return weights


def reps_temperature(rewards: ArrayLike, prior: ArrayLike, kl_bound: float) -> float:
    """η of episodic REPS: the minimiser of the dual g(η) = η ε + η log Σ q_i exp((r_i − r_max)/η) + r_max.

    The weights q_i exp(r_i/η) (normalised) are then the distribution closest to the rewards' optimum whose KL
    divergence from q is ε. Solved over log η with scipy's bounded scalar minimiser (the dual is convex in η).
    """
    r = np.asarray(rewards, dtype=float)
    q = np.asarray(prior, dtype=float)
    epsilon = validation.positive(kl_bound, "kl_bound")
    spread = float(r.max() - r.min())
    if spread <= 0.0:
        return math.inf  # all rewards equal: any temperature gives the prior
    shifted = r - r.max()

    def dual(log_eta: float) -> float:
        eta = math.exp(log_eta)
        return eta * epsilon + eta * math.log(float(np.sum(q * np.exp(shifted / eta))))

    low, high = math.log(spread * 1e-4), math.log(spread * 1e4)
    result = scipy.optimize.minimize_scalar(dual, bounds=(low, high), method="bounded", options={"xatol": 1e-6})
    return float(math.exp(result.x))


def search_weights(
    rewards: ArrayLike,
    ratios: ArrayLike,
    *,
    weighting: Weighting = "rank",
    beta: float = 1.0,
    kl_bound: float = 1.0,
) -> NDArray[np.float64]:
    """Recombination weights (n,), summing to 1, of strokes with ``rewards`` and importance ``ratios``.

    ``softmax``: ρ_i exp(β r_i) (the paper's, with the importance ratios). ``rank``: ρ_i times
    :func:`rank_weights`. ``reps``: ρ_i exp(r_i/η) with η from :func:`reps_temperature` at ``kl_bound``.
    """
    r = np.asarray(rewards, dtype=float)
    rho = np.asarray(ratios, dtype=float)
    if r.ndim != 1 or r.shape != rho.shape or r.size == 0:
        raise ValueError("rewards and ratios must be two non-empty arrays of the same length")
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(rho)) and np.all(rho >= 0.0)):
        raise ValueError("rewards must be finite and ratios finite and non-negative")
    rho = rho / rho.sum()
    if weighting == "softmax":
        beta = validation.non_negative(beta, "beta")
        raw = rho * np.exp(beta * (r - r.max()))
    elif weighting == "rank":
        raw = rho * rank_weights(r)
    elif weighting == "reps":
        eta = reps_temperature(r, rho, kl_bound)
        raw = rho.copy() if math.isinf(eta) else rho * np.exp((r - r.max()) / eta)
    else:
        raise ValueError(f"weighting must be one of {', '.join(WEIGHTINGS)}, got {weighting!r}")
    total = float(raw.sum())
    if not total > 0.0:
        return rho
    return raw / total


# ---------------------------------------------------------------------------------------------------------------
# The update


@dataclass(frozen=True, eq=False)
class SearchUpdate:
    """What :func:`update_search` did.

    Attributes
    ----------
    distribution : SearchDistribution
        The new distribution (its mean's z part is what the version's mean weights move by, through the basis).
    weights : array, shape (n,)
        The recombination weights of the strokes.
    ratios : array, shape (n,)
        Their importance ratios (normalised).
    effective_size : float
        μ_eff = 1 / Σ w², Kish's effective sample size of the weights.
    mean_shift : array, shape (d,)
        New mean minus old.
    """

    distribution: SearchDistribution
    weights: NDArray[np.float64]
    ratios: NDArray[np.float64]
    effective_size: float
    mean_shift: NDArray[np.float64]


def update_search(
    current: SearchDistribution,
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
) -> SearchUpdate:
    """One CMA-ES-style update of ``current`` from scored strokes, some possibly drawn from earlier distributions.

    Parameters
    ----------
    current : SearchDistribution
        The distribution of the version the newest strokes were played with.
    samples : array, shape (n, d)
        Each stroke's θ, as its ``strike`` event recorded it.
    rewards : array, shape (n,)
        Their rewards (mean rubric score per stroke).
    behaviour_log_density : array, shape (n,)
        log q(θ) under the distribution each stroke was drawn from (``current.log_density`` for its own strokes).
    weighting, beta, kl_bound
        See :func:`search_weights`.
    mean_rate : float
        c_m in (0, 1]: the mean moves this fraction of the way to the weighted recombination.
    adapt_step, adapt_cov : bool
        Whether σ (CSA) and C (rank-μ) adapt.
    centred : bool
        Move the mean by Σ (w_i − ρ_i)(θ_i − m), the recombination weights minus the importance ratios (zero-sum
        weights, as natural evolution strategies' utilities are), instead of Σ w_i (θ_i − m): strokes that all
        score alike then leave the mean where it is, instead of moving it by their sample mean's noise.
    """
    points = np.atleast_2d(np.asarray(samples, dtype=float))
    n, d = points.shape
    if d != current.dimension:
        raise ValueError(f"search samples must have {current.dimension} values, got {d}")
    r = np.asarray(rewards, dtype=float)
    if r.shape != (n,):
        raise ValueError(f"rewards must hold one reward per sample ({n}), got shape {r.shape}")
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(r))):
        raise ValueError("search samples and rewards must be finite")
    mean_rate = validation.finite(mean_rate, "mean_rate")
    if not 0.0 < mean_rate <= 1.0:
        raise ValueError(f"mean_rate must lie in (0, 1], got {mean_rate!r}")
    ratios = importance_ratios(current.log_density(points), behaviour_log_density)
    weights = search_weights(r, ratios, weighting=weighting, beta=beta, kl_bound=kl_bound)
    mu_eff = float(1.0 / np.sum(weights * weights))
    sigma, cov, mean = current.step, current.cov, current.mean
    steps = (points - mean) / sigma  # y_i
    recombination = weights - ratios if centred else weights
    shift = mean_rate * (recombination @ (points - mean))
    new_mean = mean + shift

    # Learning rates of Hansen's tutorial (2016), rank-μ only (no rank-one update).
    c_sigma = (mu_eff + 2.0) / (d + mu_eff + 5.0)
    d_sigma = 1.0 + 2.0 * max(0.0, math.sqrt((mu_eff - 1.0) / (d + 1.0)) - 1.0) + c_sigma
    c_mu = min(1.0, 2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((d + 2.0) ** 2 + mu_eff))
    c_mu = max(0.0, c_mu)
    expected_norm = math.sqrt(d) * (1.0 - 1.0 / (4.0 * d) + 1.0 / (21.0 * d * d))

    values, vectors = np.linalg.eigh(cov)
    inverse_sqrt = vectors @ np.diag(1.0 / np.sqrt(values)) @ vectors.T
    path = (1.0 - c_sigma) * current.path + math.sqrt(c_sigma * (2.0 - c_sigma) * mu_eff) * (
        inverse_sqrt @ (shift / (mean_rate * sigma))
    )
    new_sigma = sigma
    if adapt_step:
        new_sigma = sigma * math.exp((c_sigma / d_sigma) * (float(np.linalg.norm(path)) / expected_norm - 1.0))
        new_sigma = min(MAX_STEP, max(MIN_STEP, new_sigma))
    new_cov = cov
    if adapt_cov:
        new_cov = (1.0 - c_mu) * cov + c_mu * (steps.T * weights) @ steps
        new_cov = 0.5 * (new_cov + new_cov.T)
        new_cov = _within_bounds(new_cov, current.n_directions)

    low, high = _bounds(current.n_directions)
    new_mean = np.clip(new_mean, low, high)
    distribution = SearchDistribution(new_mean, new_cov, new_sigma, current.basis, path, current.generation + 1)
    return SearchUpdate(distribution, weights, ratios, mu_eff, new_mean - mean)


def _within_bounds(cov: NDArray[np.float64], n_directions: int) -> NDArray[np.float64]:
    """C with every marginal standard deviation at most a quarter of its parameter's range (a search must stay
    a search around a stroke, not a uniform scatter), and well conditioned."""
    low, high = _bounds(n_directions)
    cap = 0.25 * (high - low)
    scale = np.minimum(1.0, cap / np.sqrt(np.diag(cov)))
    capped = cov * np.outer(scale, scale)
    values, vectors = np.linalg.eigh(capped)
    floor = 1e-8 * float(values.max())
    return (vectors * np.maximum(values, floor)) @ vectors.T


def aim_of(theta: ArrayLike) -> StrokeAim:
    """The aim part of a θ."""
    return StrokeAim.from_vector(np.asarray(theta, dtype=float)[: len(AIM_PARAMETERS)])
