"""The rubric, the Table 2 statistics with bootstrap intervals, and Krippendorff's alpha."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from courtside.rubric import (
    RUBRIC,
    SCORES,
    StrokeProfile,
    UndefinedAgreementError,
    is_hit,
    is_success,
    krippendorff_alpha,
    level_for_key,
    level_for_score,
    performance,
    performance_by_stroke,
    stroke_profile,
    validate_score,
)

NAN = math.nan

# Krippendorff (2011), "Computing Krippendorff's Alpha-Reliability", Annenberg School for Communication,
# University of Pennsylvania, example C (four observers, twelve units, missing values): the paper gives
# alpha = 0.743 (nominal), 0.815 (ordinal), 0.849 (interval). Rows are observers A-D, columns units 1-12.
KRIPPENDORFF_2011 = np.array(
    [
        [1, 2, 3, 3, 2, 1, 4, 1, 2, NAN, NAN, NAN],
        [1, 2, 3, 3, 2, 2, 4, 1, 2, 5, NAN, 3],
        [NAN, 3, 3, 3, 2, 3, 4, 2, 2, 5, 1, NAN],
        [1, 2, 3, 3, 2, 4, 4, 1, 2, 5, 1, NAN],
    ]
).T  # (n_units, n_coders)


def test_rubric_is_the_papers_table() -> None:
    assert [(level.score, level.key, level.label) for level in RUBRIC] == [
        (0.0, "1", "Miss by a large margin"),
        (0.25, "2", "Close miss (≤ 5 cm)"),
        (0.5, "3", "Hit, not good enough"),
        (1.0, "4", "Good hit — side pillar"),
        (2.0, "5", "Good hit — over the net"),
    ]
    assert SCORES == (0.0, 0.25, 0.5, 1.0, 2.0)


def test_levels_by_score_and_key() -> None:
    assert level_for_key("4").score == 1.0
    assert level_for_score(0.25).key == "2"
    with pytest.raises(ValueError, match=r"^a rubric key must be one of 1, 2, 3, 4, 5; got '6'$"):
        level_for_key("6")


@pytest.mark.parametrize("score", [0, 0.25, 0.5, 1, 2, np.float64(0.5), np.int64(2)])
def test_validate_score_accepts_the_rubric(score: object) -> None:
    assert validate_score(score) in SCORES
    assert isinstance(validate_score(score), float)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (0.3, "a score must be one of 0, 0.25, 0.5, 1, 2 (the rubric); got 0.3"),
        (NAN, "a score must be one of 0, 0.25, 0.5, 1, 2 (the rubric); got nan"),
        (math.inf, "a score must be one of 0, 0.25, 0.5, 1, 2 (the rubric); got inf"),
        (-1, "a score must be one of 0, 0.25, 0.5, 1, 2 (the rubric); got -1"),
        ("1", "a score must be a number, one of 0, 0.25, 0.5, 1, 2; got '1' (str)"),
        (True, "a score must be a number, one of 0, 0.25, 0.5, 1, 2; got True (bool)"),
        (None, "a score must be a number, one of 0, 0.25, 0.5, 1, 2; got None (NoneType)"),
        (np.bool_(False), "a score must be a number, one of 0, 0.25, 0.5, 1, 2; got np.False_ (bool)"),
    ],
)
def test_validate_score_refuses_everything_else(value: object, message: str) -> None:
    with pytest.raises(ValueError) as info:
        validate_score(value)
    assert str(info.value) == message


def test_hit_and_success_thresholds() -> None:
    assert [is_hit(score) for score in SCORES] == [False, False, True, True, True]
    assert [is_success(score) for score in SCORES] == [False, False, False, True, True]
    with pytest.raises(ValueError, match="the rubric"):
        is_hit(0.7)


def test_performance_point_estimates_are_the_sample_statistics() -> None:
    scores = [0, 0.25, 0.5, 1, 2, 2, 0, 0.5, 1, 0.25]
    result = performance(scores, rng=np.random.default_rng(0))
    assert result.n == 10
    assert result.hit_rate.value == pytest.approx(0.6)
    assert result.success_rate.value == pytest.approx(0.4)
    assert result.average_reward.value == pytest.approx(0.75)
    for estimate in (result.hit_rate, result.success_rate, result.average_reward):
        assert estimate.low <= estimate.value <= estimate.high


def test_performance_is_reproducible_from_the_generator() -> None:
    scores = np.array([0, 0.5, 1, 2, 0.25, 0.5])
    first = performance(scores, rng=np.random.default_rng(7))
    second = performance(scores, rng=np.random.default_rng(7))
    assert first == second


def test_arrays_and_lists_of_scores_give_the_same_result() -> None:
    scores = [0, 0.25, 0.5, 1, 2, 2, 1]
    from_list = performance(scores, rng=np.random.default_rng(5))
    assert performance(np.array(scores), rng=np.random.default_rng(5)) == from_list
    assert performance(np.array(scores, dtype=np.float32), rng=np.random.default_rng(5)) == from_list
    with pytest.raises(ValueError, match=r"^a score must be a number, one of 0, 0.25, 0.5, 1, 2; got True \(bool\)$"):
        performance(np.array([True, False]), rng=np.random.default_rng(5))
    with pytest.raises(ValueError, match=r"^a score must be one of 0, 0.25, 0.5, 1, 2 \(the rubric\); got 0.75$"):
        performance(np.array([0.5, 0.75]), rng=np.random.default_rng(5))


def test_bootstrap_matches_large_sample_binomial_and_normal_intervals() -> None:
    rng = np.random.default_rng(1)
    scores = rng.choice(SCORES, size=4000, p=[0.3, 0.2, 0.2, 0.2, 0.1])
    result = performance(scores, rng=np.random.default_rng(2), n_bootstrap=4000)
    z = 1.959963984540054
    for estimate, indicator in (
        (result.hit_rate, scores >= 0.5),
        (result.success_rate, scores >= 1.0),
        (result.average_reward, scores),
    ):
        half_width = z * np.std(indicator, ddof=1) / math.sqrt(len(scores))
        assert estimate.value == pytest.approx(float(np.mean(indicator)))
        assert estimate.low == pytest.approx(estimate.value - half_width, abs=0.1 * half_width)
        assert estimate.high == pytest.approx(estimate.value + half_width, abs=0.1 * half_width)


def test_bootstrap_intervals_cover_the_true_rate_about_as_often_as_promised() -> None:
    rng = np.random.default_rng(3)
    probabilities = np.array([0.3, 0.2, 0.2, 0.2, 0.1])
    true_hit_rate = probabilities[2:].sum()
    covered = 0
    for _ in range(300):
        scores = rng.choice(SCORES, size=200, p=probabilities)
        estimate = performance(scores, rng=rng, n_bootstrap=1000).hit_rate
        covered += estimate.low <= true_hit_rate <= estimate.high
    assert 0.90 <= covered / 300 <= 0.99


def test_narrower_confidence_gives_narrower_intervals() -> None:
    scores = [0, 0.5, 1, 2, 0.25] * 8
    wide = performance(scores, rng=np.random.default_rng(0), confidence=0.99).average_reward
    narrow = performance(scores, rng=np.random.default_rng(0), confidence=0.5).average_reward
    assert wide.high - wide.low > narrow.high - narrow.low


def test_identical_scores_give_a_collapsed_interval() -> None:
    result = performance([1.0] * 12, rng=np.random.default_rng(0))
    assert (result.success_rate.low, result.success_rate.value, result.success_rate.high) == (1.0, 1.0, 1.0)
    assert (result.average_reward.low, result.average_reward.high) == (1.0, 1.0)


def _profiles(strokes: list[list[float]]) -> dict[StrokeProfile, int]:
    profiles: dict[StrokeProfile, int] = {}
    for scores in strokes:
        profile = stroke_profile(scores)
        profiles[profile] = profiles.get(profile, 0) + 1
    return profiles


def test_stroke_profile_counts_hits_successes_and_the_sum() -> None:
    assert stroke_profile([0.25, 0.5, 2]) == StrokeProfile(n_scores=3, n_hits=2, n_successes=1, total=2.75)
    with pytest.raises(ValueError, match="at least one score"):
        stroke_profile([])
    with pytest.raises(ValueError, match="the rubric"):
        stroke_profile([0.5, 0.7])


def test_one_score_per_stroke_is_the_plain_bootstrap() -> None:
    scores = np.random.default_rng(4).choice(SCORES, size=300, p=[0.2, 0.1, 0.4, 0.2, 0.1])
    plain = performance(scores, rng=np.random.default_rng(5), n_bootstrap=20_000)
    clustered = performance_by_stroke(
        _profiles([[s] for s in scores]), rng=np.random.default_rng(5), n_bootstrap=20_000
    )
    assert clustered.n == plain.n == 300
    for name in ("hit_rate", "success_rate", "average_reward"):
        a, b = getattr(plain, name), getattr(clustered, name)
        assert a.value == pytest.approx(b.value, abs=1e-12)
        assert b.low == pytest.approx(a.low, abs=0.01) and b.high == pytest.approx(a.high, abs=0.01)


def test_evaluators_who_agree_do_not_narrow_the_interval() -> None:
    """Forty strokes each scored alike by three evaluators hold the information of forty scores, not 120: the
    stroke-level interval is as wide as that of the forty, while resampling the 120 scores would be ~1/√3 as wide."""
    scores = list(np.random.default_rng(6).choice(SCORES, size=40))
    once = performance(scores, rng=np.random.default_rng(7), n_bootstrap=20_000).average_reward
    thrice = performance_by_stroke(
        _profiles([[s, s, s] for s in scores]), rng=np.random.default_rng(7), n_bootstrap=20_000
    ).average_reward
    naive = performance(scores * 3, rng=np.random.default_rng(7), n_bootstrap=20_000).average_reward
    assert thrice.value == pytest.approx(once.value)
    assert thrice.high - thrice.low == pytest.approx(once.high - once.low, rel=0.05)
    assert naive.high - naive.low < 0.7 * (thrice.high - thrice.low)


def test_every_score_counts_in_the_point_estimate() -> None:
    result = performance_by_stroke(_profiles([[2, 0], [1], [0.5, 0.5, 0.25]]), rng=np.random.default_rng(0))
    assert result.n == 3
    assert result.average_reward.value == pytest.approx(4.25 / 6)
    assert result.hit_rate.value == pytest.approx(4 / 6)
    assert result.success_rate.value == pytest.approx(2 / 6)


def test_performance_by_stroke_refuses_bad_input() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="at least one scored stroke"):
        performance_by_stroke({}, rng=rng)
    with pytest.raises(ValueError, match="at least one score"):
        performance_by_stroke({StrokeProfile(0, 0, 0, 0.0): 2}, rng=rng)
    with pytest.raises(ValueError, match="non-negative"):
        performance_by_stroke({StrokeProfile(1, 1, 1, 1.0): -1}, rng=rng)
    with pytest.raises(ValueError, match="n_bootstrap"):
        performance_by_stroke({StrokeProfile(1, 1, 1, 1.0): 1}, rng=rng, n_bootstrap=0)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"scores": []}, "performance needs at least one score"),
        ({"scores": [0.5, 0.3]}, "a score must be one of 0, 0.25, 0.5, 1, 2 (the rubric); got 0.3"),
        ({"scores": "0.5"}, "scores must be a sequence of rubric scores, not a string"),
        ({"scores": 0.5}, "scores must be a sequence of rubric scores, not one number"),
        ({"scores": [1], "n_bootstrap": 0}, "n_bootstrap must be a positive integer, got 0"),
        ({"scores": [1], "confidence": 1.0}, "confidence must be a number in (0, 1), got 1.0"),
        ({"scores": [1], "rng": 42}, "rng must be a numpy.random.Generator, got int"),
    ],
)
def test_performance_refuses_bad_input(kwargs: dict[str, object], message: str) -> None:
    arguments: dict[str, object] = {"rng": np.random.default_rng(0), **kwargs}
    with pytest.raises(ValueError) as info:
        performance(**arguments)  # type: ignore[arg-type]
    assert str(info.value) == message


@pytest.mark.parametrize(("level", "published"), [("nominal", 0.743), ("ordinal", 0.815), ("interval", 0.849)])
def test_alpha_reproduces_krippendorffs_worked_example(level: str, published: float) -> None:
    assert round(krippendorff_alpha(KRIPPENDORFF_2011, level=level), 3) == published  # type: ignore[arg-type]


def test_alpha_is_one_for_perfect_agreement_and_ignores_singly_rated_units() -> None:
    ratings = np.array([[0.0, 0.0, NAN], [0.5, 0.5, 0.5], [2.0, NAN, 2.0], [1.0, NAN, NAN]])
    for level in ("interval", "ordinal", "nominal"):
        assert krippendorff_alpha(ratings, level=level) == pytest.approx(1.0)  # type: ignore[arg-type]


def test_alpha_is_negative_for_systematic_disagreement() -> None:
    ratings = np.array([[0.0, 2.0], [2.0, 0.0], [0.0, 2.0], [2.0, 0.0]])
    assert krippendorff_alpha(ratings) < 0.0


def test_alpha_edge_cases_fail_clearly() -> None:
    with pytest.raises(ValueError, match=r"^no unit has ratings from two or more coders"):
        krippendorff_alpha([[1.0, NAN], [NAN, 2.0]])
    with pytest.raises(UndefinedAgreementError, match=r"^every pairable rating has the same value"):
        krippendorff_alpha([[1.0, 1.0], [1.0, 1.0], [2.0, NAN]])
    with pytest.raises(ValueError, match=r"^ratings must have shape \(n_units, n_coders\), got \(3,\)$"):
        krippendorff_alpha([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="found an infinity"):
        krippendorff_alpha([[1.0, math.inf], [1.0, 2.0]])
    with pytest.raises(ValueError, match=r"^level must be 'interval', 'ordinal' or 'nominal', got 'ratio'$"):
        krippendorff_alpha(KRIPPENDORFF_2011, level="ratio")  # type: ignore[arg-type]


ratings_tables = st.integers(min_value=3, max_value=12).flatmap(
    lambda n_units: st.lists(
        st.lists(st.sampled_from([*SCORES, NAN]), min_size=3, max_size=3), min_size=n_units, max_size=n_units
    )
)


def _alpha_or_none(ratings: np.ndarray, level: str) -> float | None:
    try:
        return krippendorff_alpha(ratings, level=level)  # type: ignore[arg-type]
    except ValueError:
        return None


@settings(max_examples=60, deadline=None)
@given(table=ratings_tables, seed=st.integers(0, 2**16))
def test_alpha_does_not_depend_on_the_order_of_units_or_coders(table: list[list[float]], seed: int) -> None:
    ratings = np.array(table)
    rng = np.random.default_rng(seed)
    shuffled = ratings[rng.permutation(len(ratings))][:, rng.permutation(ratings.shape[1])]
    padded = np.column_stack([shuffled, np.full(len(shuffled), NAN)])  # a coder who rated nothing
    for level in ("interval", "ordinal", "nominal"):
        expected = _alpha_or_none(ratings, level)
        for variant in (shuffled, padded):
            got = _alpha_or_none(variant, level)
            assert (got is None) == (expected is None)
            if expected is not None:
                assert got == pytest.approx(expected, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(table=ratings_tables)
def test_alpha_invariances_of_each_level(table: list[list[float]]) -> None:
    ratings = np.array(table)
    interval = _alpha_or_none(ratings, "interval")
    if interval is not None:
        assert krippendorff_alpha(3.0 * ratings - 1.0, level="interval") == pytest.approx(interval, abs=1e-9)
    ordinal = _alpha_or_none(ratings, "ordinal")
    if ordinal is not None:  # any strictly increasing relabelling keeps the ranks
        assert krippendorff_alpha(np.exp(ratings), level="ordinal") == pytest.approx(ordinal, abs=1e-9)
    nominal = _alpha_or_none(ratings, "nominal")
    if nominal is not None:  # any one-to-one relabelling keeps the categories
        relabel = {0.0: 2.0, 0.25: 0.0, 0.5: 1.0, 1.0: 0.25, 2.0: 0.5}
        relabelled = np.vectorize(lambda value: relabel.get(value, NAN))(ratings)
        assert krippendorff_alpha(relabelled, level="nominal") == pytest.approx(nominal, abs=1e-9)
