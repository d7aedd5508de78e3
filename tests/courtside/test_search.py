"""The search distribution, its weights and its CMA-ES-style update (courtside.search), the aim parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from courtside.aim import AIM_PARAMETERS, StrokeAim, turn_normal
from courtside.search import (
    SearchDistribution,
    importance_ratios,
    initial_search,
    rank_weights,
    reps_temperature,
    search_weights,
    update_search,
)


def _search(k: int = 2, n_weights: int = 6) -> SearchDistribution:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(n_weights, n_weights))
    return initial_search(a @ a.T, n_directions=k)


def test_turning_the_face_normal_opens_closes_and_turns_it() -> None:
    normal = np.array([1.0, 0.0, 0.0])
    opened = turn_normal(normal, 0.1, 0.0)
    assert opened[2] == pytest.approx(math.sin(0.1))  # tilted up
    closed = turn_normal(normal, -0.1, 0.0)
    assert closed[2] == pytest.approx(-math.sin(0.1))
    left = turn_normal(normal, 0.0, 0.2)
    assert left[1] == pytest.approx(math.sin(0.2))  # toward +y
    assert np.linalg.norm(turn_normal(normal, 0.3, -0.2)) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="vertical face normal"):
        turn_normal([0.0, 0.0, 1.0], 0.1, 0.0)


def test_an_aim_outside_what_a_stroke_can_have_is_refused_by_name() -> None:
    with pytest.raises(ValueError, match=r"aim speed must lie in \[0.8, 1.2\], got 5.0"):
        StrokeAim(speed=5.0)
    with pytest.raises(ValueError, match="aim face_pitch must lie in"):
        StrokeAim(face_pitch=float("nan"))
    with pytest.raises(ValueError, match="aim hit_time_offset must be a number"):
        StrokeAim(hit_time_offset=True)  # type: ignore[arg-type]
    aim = StrokeAim(face_pitch=-0.1, speed=0.9)
    assert StrokeAim.from_document(aim.to_document()) == aim
    assert StrokeAim.from_vector(aim.vector()) == aim
    assert aim.played_duration(0.9) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="aim fields: missing"):
        StrokeAim.from_document({"speed": 1.0})


def test_the_initial_basis_spans_the_leading_directions_scaled_by_their_spread() -> None:
    cov = np.diag([9.0, 4.0, 1.0, 0.25])
    search = initial_search(cov, n_directions=2)
    assert search.basis.shape == (2, 4)
    assert np.abs(search.basis[0]) == pytest.approx([3.0, 0.0, 0.0, 0.0])
    assert np.abs(search.basis[1]) == pytest.approx([0.0, 2.0, 0.0, 0.0])
    assert search.names == (*AIM_PARAMETERS, "z1", "z2")
    assert search.aim == StrokeAim()


def test_samples_stay_inside_the_bounds_and_follow_the_distribution() -> None:
    search = _search()
    rng = np.random.default_rng(1)
    samples = np.array([search.sample(rng) for _ in range(4000)])
    assert np.all(np.abs(samples[:, 0]) <= 0.35)
    assert samples.mean(axis=0) == pytest.approx(search.mean, abs=0.05)
    assert samples.std(axis=0) == pytest.approx(search.std(), rel=0.1)


def test_a_document_round_trips_and_bad_ones_are_refused() -> None:
    search = _search()
    again = SearchDistribution.from_document(search.to_document(), n_weights=6)
    assert np.array_equal(again.mean, search.mean) and np.array_equal(again.cov, search.cov)
    bad = search.to_document() | {"step": float("inf")}
    with pytest.raises(ValueError, match="search step must be a finite number, got inf"):
        SearchDistribution.from_document(bad, n_weights=6)
    with pytest.raises(ValueError, match="positive definite"):
        SearchDistribution.from_document(search.to_document() | {"cov": (-np.eye(6)).tolist()}, n_weights=6)
    with pytest.raises(ValueError, match="search basis must be a list of rows of 7 weights"):
        SearchDistribution.from_document(search.to_document(), n_weights=7)


def test_rank_weights_favour_the_better_half_and_share_ties() -> None:
    weights = rank_weights([2.0, 0.5, 2.0, 0.0, 0.5, 0.5])
    assert weights[0] == weights[2] > weights[1] == weights[4] >= 0.0
    assert weights[3] == 0.0


def test_reps_temperature_keeps_the_kl_divergence_at_its_bound() -> None:
    rewards = np.array([0.0, 0.5, 0.5, 1.0, 2.0, 2.0, 0.5, 0.25])
    prior = np.full(rewards.size, 1.0 / rewards.size)
    for bound in (0.1, 0.5, 1.0):
        eta = reps_temperature(rewards, prior, bound)
        weights = search_weights(rewards, prior, weighting="reps", kl_bound=bound)
        kl = float(np.sum(weights * np.log(weights / prior)))
        assert kl == pytest.approx(bound, abs=0.02), eta
    assert math.isinf(reps_temperature(np.ones(4), np.full(4, 0.25), 0.5))


def test_importance_ratios_are_one_for_the_same_distribution_and_truncated() -> None:
    assert importance_ratios(np.zeros(4), np.zeros(4)) == pytest.approx(np.full(4, 0.25))
    ratios = importance_ratios(np.array([0.0, 0.0, -1.0, 20.0]), np.zeros(4))
    assert ratios[3] / ratios[0] == pytest.approx(3.0)  # clipped
    assert ratios[2] / ratios[0] == pytest.approx(math.exp(-1.0))
    assert ratios.sum() == pytest.approx(1.0)


def test_the_update_moves_toward_better_strokes_on_a_noisy_objective() -> None:
    """On r = 2 − |θ − θ*|² plus noise, rounds of ten strokes bring the mean close to θ* in a few generations."""
    search = _search(k=1)
    optimum = search.mean + 2.5 * search.std()
    optimum[3] = 1.0 + 2.5 * search.std()[3]
    rng = np.random.default_rng(3)
    history: list[tuple[np.ndarray, float, SearchDistribution]] = []
    start = float(np.linalg.norm((search.mean - optimum) / search.std()))
    scale = search.std()
    for _ in range(15):
        batch = [search.sample(rng) for _ in range(10)]
        for theta in batch:
            reward = 2.0 - float(np.sum(((theta - optimum) / scale) ** 2)) / 4.0 + rng.normal(0.0, 0.3)
            history.append((theta, reward, search))
        pool = history[-30:]
        samples = np.array([h[0] for h in pool])
        behaviour = np.array([float(h[2].log_density(h[0])[0]) for h in pool])
        update = update_search(search, samples, np.array([h[1] for h in pool]), behaviour, weighting="rank")
        search = update.distribution
    end = float(np.linalg.norm((search.mean - optimum) / scale))
    assert end < 0.4 * start


def test_centred_weights_leave_the_mean_where_equal_scores_cannot_move_it() -> None:
    """With zero-sum weights, strokes that all score alike do not move the mean by their sample mean; plain weights
    do. With unequal scores, the centred step points from the worse strokes toward the better ones."""
    search = _search(k=1)
    rng = np.random.default_rng(5)
    samples = np.array([search.sample(rng) for _ in range(10)])
    behaviour = search.log_density(samples)
    equal = np.full(10, 1.0)
    plain = update_search(search, samples, equal, behaviour, weighting="softmax", adapt_step=False)
    centred = update_search(search, samples, equal, behaviour, weighting="softmax", adapt_step=False, centred=True)
    assert np.linalg.norm(plain.mean_shift) > 1e-3
    np.testing.assert_allclose(centred.mean_shift, 0.0, atol=1e-12)
    better = samples[:, 0] > search.mean[0]  # strokes with the face opened score 2, the others 0
    rewards = np.where(better, 2.0, 0.0)
    moved = update_search(search, samples, rewards, behaviour, weighting="rank", adapt_step=False, centred=True)
    assert moved.mean_shift[0] > 0.0
    assert moved.distribution.step == search.step


def test_the_update_refuses_bad_input() -> None:
    search = _search()
    samples = np.zeros((3, search.dimension)) + search.mean
    with pytest.raises(ValueError, match="one reward per sample"):
        update_search(search, samples, np.ones(2), np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        update_search(search, samples, np.array([1.0, np.nan, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="weighting must be one of"):
        update_search(search, samples, np.ones(3), np.zeros(3), weighting="best")  # type: ignore[arg-type]
