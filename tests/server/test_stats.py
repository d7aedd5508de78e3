"""The per-version table and the evaluators' agreement, checked against the rubric's own statistics."""

from __future__ import annotations

import numpy as np
import pytest

from courtside.rubric import StrokeProfile, krippendorff_alpha, performance_by_stroke, stroke_profile
from server import versions
from server.api.stats import BOOTSTRAP_SEED
from server.audit import CLI
from tests.factories import shared_primitive
from tests.server.conftest import Stack


def _score(api: Stack, stroke_id: int, score: float, evaluator: int = 0) -> None:
    assert api.evaluator(evaluator).put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200


def test_the_table_has_a_row_per_version_with_the_rubric_statistics(api: Stack) -> None:
    base_id, checksum = api.publish_base()
    with api.database.transaction() as session:
        child = versions.create_version(
            session,
            robot_id=api.team.robot_id,
            primitive=shared_primitive(),
            source="import",
            safety={"ok": True},
            actor=CLI,
            parent_id=base_id,
        ).id
    scores = [0.0, 0.5, 1.0, 2.0, 2.0]
    ids = api.upload_strokes(len(scores), version_id=base_id, checksum=checksum)
    for stroke_id, score in zip(ids, scores, strict=True):
        _score(api, stroke_id, score)
    _score(api, ids[0], 0.25, evaluator=1)  # a second opinion: every score counts, strokes are resampled
    table = api.operator.get(f"/api/v1/robots/{api.team.robot_id}/performance").json()
    assert (table["confidence"], table["n_bootstrap"]) == (0.95, api.settings.stats_bootstrap_samples)
    base_row, child_row = table["rows"]
    assert (child_row["version_id"], child_row["n"], child_row["hit_rate"]) == (child, 0, None)
    strokes = [[0.0, 0.25], *[[score] for score in scores[1:]]]
    profiles: dict[StrokeProfile, int] = {}
    for profile in map(stroke_profile, strokes):
        profiles[profile] = profiles.get(profile, 0) + 1
    expected = performance_by_stroke(
        profiles,
        rng=np.random.default_rng(BOOTSTRAP_SEED),
        n_bootstrap=api.settings.stats_bootstrap_samples,
        confidence=0.95,
    )
    assert (base_row["version_id"], base_row["n"], base_row["n_scores"]) == (base_id, 5, 6)
    assert base_row["hit_rate"]["value"] == pytest.approx(4 / 6)
    assert base_row["success_rate"]["value"] == pytest.approx(3 / 6)
    assert base_row["average_reward"]["value"] == pytest.approx(np.mean([*scores, 0.25]))
    for name in ("hit_rate", "success_rate", "average_reward"):
        estimate = getattr(expected, name)
        assert base_row[name] == pytest.approx({"value": estimate.value, "low": estimate.low, "high": estimate.high})
        assert base_row[name]["low"] <= base_row[name]["value"] <= base_row[name]["high"]


def test_agreement_is_krippendorffs_alpha_over_strokes_scored_twice(api: Stack) -> None:
    ids = api.upload_strokes(4)
    first = [0.0, 1.0, 2.0, 0.5]
    second = [0.25, 1.0, 2.0, 1.0]
    for stroke_id, a, b in zip(ids[:3], first, second, strict=False):
        _score(api, stroke_id, a, 0)
        _score(api, stroke_id, b, 1)
    _score(api, ids[3], first[3], 0)  # scored once: carries no agreement
    agreement = api.operator.get(f"/api/v1/robots/{api.team.robot_id}/agreement").json()
    expected = krippendorff_alpha(np.array([first[:3], second[:3]]).T, level="interval")
    assert agreement == {
        "alpha": pytest.approx(expected),
        "level": "interval",
        "n_units": 3,
        "n_coders": 2,
        "n_scores": 6,
    }
    ordinal = api.operator.get(f"/api/v1/robots/{api.team.robot_id}/agreement", params={"level": "ordinal"}).json()
    assert ordinal["alpha"] == pytest.approx(krippendorff_alpha(np.array([first[:3], second[:3]]).T, level="ordinal"))


def test_agreement_without_overlap_is_none(api: Stack) -> None:
    [stroke_id] = api.upload_strokes(1)
    _score(api, stroke_id, 1.0)
    agreement = api.operator.get(f"/api/v1/robots/{api.team.robot_id}/agreement").json()
    assert agreement == {"alpha": None, "level": "interval", "n_units": 0, "n_coders": 0, "n_scores": 0}


def test_statistics_of_an_unknown_robot_are_404(stack: Stack) -> None:
    for path in ("performance", "agreement"):
        response = stack.operator.get(f"/api/v1/robots/999999/{path}")
        assert (response.status_code, response.json()["detail"]) == (404, "no robot with id 999999")
