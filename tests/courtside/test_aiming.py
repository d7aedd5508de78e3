"""Whether a primitive can still be aimed: the conditioning check of the safety gate and the priors that keep it.

A primitive is aimed by conditioning its ProMP at the hit phase on a hit configuration. How the conditioned mean
stroke bends towards the target is set by the shape of Σ_w, not its scale: a covariance spread smoothly over the
basis bends it smoothly, with accelerations that grow with the distance to the target; a covariance with no
variance where the target lies cannot bend the stroke to it at all. The refinement gate refuses a candidate that
can reach fewer of its strokes' hit configurations than it must.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from courtside.primitive import StrokePrimitive
from courtside.promp import ProMP, RBFBasis, WeightPrior
from courtside.refinement import (
    DEFAULT_MIN_FEASIBLE,
    MAX_CONDITIONING_TARGETS,
    Demonstration,
    fit_primitive,
    hit_configurations,
    hold_prior,
    named_prior,
    refine_primitive,
)
from courtside.safety import check_conditioning, feasible_targets

N_BASIS = 8
N_DOFS = 7
LOWER = np.full(N_DOFS, -3.0)
UPPER = np.full(N_DOFS, 3.0)
VELOCITY = np.full(N_DOFS, 20.0)
ACCELERATION = np.full(N_DOFS, 60.0)
LIMITS = {"lower": LOWER, "upper": UPPER, "velocity_limits": VELOCITY, "acceleration_limits": ACCELERATION}


def _primitive(weight_cov: np.ndarray) -> StrokePrimitive:
    """A still mean stroke (0.2 rad on every joint) with the given Σ_w, 0.5 s long, hit at phase 0.5."""
    mean = np.full(N_DOFS * N_BASIS, 0.2)
    promp = ProMP(RBFBasis.uniform(N_BASIS), mean, weight_cov, 1e-6 * np.eye(N_DOFS))
    return StrokePrimitive(promp, duration=0.5, hit_phase=0.5)


def smooth_cov() -> np.ndarray:
    """Per joint, neighbouring basis weights strongly correlated (a squared-exponential kernel over the basis)."""
    index = np.arange(N_BASIS)
    block = 0.01 * np.exp(-0.5 * ((index[:, None] - index[None, :]) / 3.0) ** 2) + 1e-8 * np.eye(N_BASIS)
    return np.kron(np.eye(N_DOFS), block)


def wiggly_cov() -> np.ndarray:
    """Per joint, the variance on a basis pattern that alternates in sign (what a few strokes can leave)."""
    pattern = np.array([(-1.0) ** k for k in range(N_BASIS)])
    block = 0.01 * np.outer(pattern, pattern) + 1e-8 * np.eye(N_BASIS)
    return np.kron(np.eye(N_DOFS), block)


TARGETS = 0.2 + np.random.default_rng(3).normal(0.0, 0.1, (12, N_DOFS))
"""Hit configurations about 0.1 rad around the mean's."""


def test_a_smooth_covariance_reaches_every_target_and_one_without_variance_there_none() -> None:
    smooth, worst, miss = feasible_targets(_primitive(smooth_cov()), TARGETS, **LIMITS)
    assert smooth.all() and worst == () and miss < 1e-3
    # The alternating pattern sums to almost nothing at the hit phase: the stroke cannot bend to the target.
    wiggly, worst, miss = feasible_targets(_primitive(wiggly_cov()), TARGETS, **LIMITS)
    assert not wiggly.any() and worst == () and miss > 0.1


def test_a_target_reached_only_beyond_the_acceleration_limits_is_infeasible() -> None:
    slow = {**LIMITS, "acceleration_limits": np.full(N_DOFS, 2.0)}
    feasible, worst, miss = feasible_targets(_primitive(smooth_cov()), TARGETS, **slow)
    assert not feasible.any() and miss < 1e-3
    assert {v.quantity for v in worst} == {"acceleration"}


def test_the_check_passes_with_enough_feasible_targets_and_reports_the_worst() -> None:
    report = check_conditioning(_primitive(wiggly_cov()), TARGETS, required=1, **LIMITS)
    assert not report.ok and (report.n_targets, report.n_feasible, report.required) == (12, 0, 1)
    assert report.feasible_fraction == 0.0 and report.max_reach_error > 0.1
    data = report.to_dict()
    json.dumps(data, allow_nan=False)
    assert data["n_feasible"] == 0 and data["max_reach_error"] == report.max_reach_error
    passed = check_conditioning(_primitive(smooth_cov()), TARGETS, required=12, **LIMITS)
    assert passed.ok and passed.violations == () and passed.feasible_fraction == 1.0


def test_bad_targets_are_refused() -> None:
    primitive = _primitive(smooth_cov())
    with pytest.raises(ValueError, match="7 columns"):
        feasible_targets(primitive, np.zeros((2, 6)), **LIMITS)
    with pytest.raises(ValueError):
        feasible_targets(primitive, np.full((1, N_DOFS), np.nan), **LIMITS)
    with pytest.raises(ValueError, match="required"):
        check_conditioning(primitive, TARGETS, required=-1, **LIMITS)
    with pytest.raises(ValueError, match="StrokePrimitive"):
        feasible_targets(primitive.promp, TARGETS, **LIMITS)  # type: ignore[arg-type]


def _strokes(rng: np.random.Generator, n: int) -> list[Demonstration]:
    """Still strokes around 0.2 rad with small per-stroke offsets (their hit configurations are near the mean's)."""
    demos = []
    for _ in range(n):
        times = np.linspace(0.0, 0.5, 100)
        offset = rng.normal(0.0, 0.03, N_DOFS)
        positions = 0.2 + offset + 0.02 * np.sin(2 * np.pi * times[:, None] / 0.5) + rng.normal(0, 1e-3, (100, 7))
        demos.append(Demonstration(times, positions, 0.5))
    return demos


def test_hit_configurations_are_the_strokes_at_their_hit_phase() -> None:
    times = np.linspace(1.0, 2.0, 11)
    positions = np.outer(times - 1.0, np.arange(1.0, 8.0))
    demo = Demonstration(times, positions, 0.25)
    assert hit_configurations([demo]) == pytest.approx(0.25 * np.arange(1.0, 8.0)[None, :])
    many = [demo] * (MAX_CONDITIONING_TARGETS + 50)
    assert hit_configurations(many).shape == (MAX_CONDITIONING_TARGETS, 7)


def test_the_refinement_gate_refuses_a_candidate_that_cannot_be_aimed() -> None:
    """The same strokes, the same base; a prior that forces the candidate's Σ_w onto the alternating pattern makes
    it un-aimable at the strokes' own hit configurations, and the gate says so."""
    base = _primitive(smooth_cov())
    demos = _strokes(np.random.default_rng(5), 10)
    rewards = np.linspace(0.0, 2.0, 10)
    size = N_DOFS * N_BASIS
    forced = WeightPrior(scale=(1e7 + size + 1) * wiggly_cov(), dof=1e7)
    result = refine_primitive(base, demos, rewards, prior=forced, max_iter=5, **LIMITS)
    conditioning = result.safety.conditioning
    assert conditioning is not None and conditioning.n_targets == 10
    assert conditioning.required == math.ceil(DEFAULT_MIN_FEASIBLE * 10) and conditioning.n_feasible == 0
    assert not result.safety.ok and result.safety.violations == ()  # the band check alone would have passed
    assert result.safety.to_dict()["conditioning"]["ok"] is False
    kept = refine_primitive(base, demos, rewards, prior=hold_prior(base), max_iter=5, **LIMITS)
    assert kept.safety.ok and kept.safety.conditioning is not None and kept.safety.conditioning.ok


def test_without_acceleration_limits_only_the_bands_are_checked() -> None:
    base = _primitive(smooth_cov())
    demos = _strokes(np.random.default_rng(6), 5)
    limits = {k: v for k, v in LIMITS.items() if k != "acceleration_limits"}
    result = refine_primitive(base, demos, np.ones(5), **limits)
    assert result.safety.conditioning is None and "conditioning" not in result.safety.to_dict()


def test_the_candidate_must_do_only_as_well_as_the_base_where_the_base_falls_short() -> None:
    """Limits no stroke here can keep: the base reaches no target either, so nothing is required of the candidate
    (the gate compares with what is published, it does not invent a standard the robot never met)."""
    base = _primitive(smooth_cov())
    demos = _strokes(np.random.default_rng(7), 6)
    tight = {**LIMITS, "velocity_limits": np.full(N_DOFS, 1e-3)}
    result = refine_primitive(base, demos, np.ones(6), prior=hold_prior(base), **tight)
    assert result.safety.conditioning is not None and result.safety.conditioning.required == 0
    with pytest.raises(ValueError, match="min_feasible"):
        refine_primitive(base, demos, np.ones(6), min_feasible=1.5, **LIMITS)


def test_the_hold_prior_keeps_the_covariance_and_moves_the_mean() -> None:
    rng = np.random.default_rng(8)
    base, _ = fit_primitive(_strokes(rng, 20), n_basis=N_BASIS, max_iter=20)
    shifted = [Demonstration(d.times, d.positions + 0.1, d.hit_phase) for d in _strokes(rng, 5)]
    result = refine_primitive(base, shifted, np.ones(5), prior=hold_prior(base), **LIMITS)
    before, after = base.promp.weight_cov, result.primitive.promp.weight_cov
    assert np.abs(after - before).max() < 1e-3 * np.abs(before).max()
    moved = result.primitive.promp.weight_mean - base.promp.weight_mean
    assert moved.mean() == pytest.approx(0.1, abs=0.03)
    collapsed = refine_primitive(base, shifted, np.ones(5), prior=None, **LIMITS).primitive.promp.weight_cov
    assert np.linalg.matrix_rank(collapsed, tol=1e-6 * np.abs(before).max()) < np.linalg.matrix_rank(
        before, tol=1e-6 * np.abs(before).max()
    )


def test_named_priors() -> None:
    base = _primitive(smooth_cov())
    assert named_prior("none", base) is None
    assert named_prior("empirical", base) == "empirical"
    hold = named_prior("hold", base)
    assert isinstance(hold, WeightPrior)
    mode = hold.scale / (hold.dof + hold.size + 1)
    assert mode == pytest.approx(base.promp.weight_cov)
    with pytest.raises(ValueError, match="'none', 'empirical' or 'hold'"):
        named_prior("strong", base)  # type: ignore[arg-type]
