"""The operators' figures: the paper's per-version table and the agreement between evaluators.

Both are computed from the current scores only (``feedback``), aggregated in SQL: the table reads one count per
(version, stroke profile), the agreement one row per score of the strokes that have at least two.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import sqlalchemy as sa
from sqlalchemy.orm import Session

from courtside.rubric import (
    HIT_THRESHOLD,
    SUCCESS_THRESHOLD,
    AlphaLevel,
    Estimate,
    StrokeProfile,
    UndefinedAgreementError,
    krippendorff_alpha,
    performance_by_stroke,
)
from courtside.schemas import Agreement, EstimateOut, PerformanceTable, VersionPerformance
from server.models import Feedback, PrimitiveVersion, Stroke


def _estimate(estimate: Estimate) -> EstimateOut:
    return EstimateOut(value=estimate.value, low=estimate.low, high=estimate.high)


def performance_table(
    session: Session, robot_id: int, *, rng: np.random.Generator, n_bootstrap: int, confidence: float
) -> PerformanceTable:
    """Hit rate, success rate and average reward per version of ``robot_id``, with bootstrap intervals.

    Every current score counts in the point estimates (with several evaluators per stroke, each of their scores);
    the intervals resample strokes with all their scores (``courtside.rubric.performance_by_stroke``). ``n`` is the
    number of scored strokes, ``n_scores`` the number of scores.
    """
    versions = session.execute(
        sa.select(PrimitiveVersion.id, PrimitiveVersion.version, PrimitiveVersion.status)
        .where(PrimitiveVersion.robot_id == robot_id)
        .order_by(PrimitiveVersion.version)
    ).all()
    # One row per (version, stroke profile): the strokes grouped by their number of scores, hits, successes and
    # score sum, which is all the cluster bootstrap needs (a few rows per version, however many strokes).
    per_stroke = (
        sa.select(
            Stroke.primitive_version_id.label("version_id"),
            sa.func.count().label("n_scores"),
            sa.func.sum(sa.case((Feedback.score >= HIT_THRESHOLD, 1), else_=0)).label("n_hits"),
            sa.func.sum(sa.case((Feedback.score >= SUCCESS_THRESHOLD, 1), else_=0)).label("n_successes"),
            sa.func.sum(Feedback.score).label("total"),
        )
        .join(Feedback, Feedback.stroke_id == Stroke.id)
        .where(Stroke.robot_id == robot_id, Stroke.primitive_version_id.is_not(None))
        .group_by(Stroke.primitive_version_id, Stroke.id)
        .subquery()
    )
    profiles: dict[int, dict[StrokeProfile, int]] = defaultdict(dict)
    for version_id, n_scores, n_hits, n_successes, total, count in session.execute(
        sa.select(
            per_stroke.c.version_id,
            per_stroke.c.n_scores,
            per_stroke.c.n_hits,
            per_stroke.c.n_successes,
            per_stroke.c.total,
            sa.func.count(),
        ).group_by(
            per_stroke.c.version_id,
            per_stroke.c.n_scores,
            per_stroke.c.n_hits,
            per_stroke.c.n_successes,
            per_stroke.c.total,
        )
    ):
        # Scores are multiples of 0.25, so their sums are exact in binary floating point on either engine.
        profile = StrokeProfile(int(n_scores), int(n_hits), int(n_successes), float(total))
        profiles[version_id][profile] = profiles[version_id].get(profile, 0) + int(count)
    rows = []
    for version_id, number, status in versions:
        version_profiles = profiles.get(version_id, {})
        row = VersionPerformance(
            version_id=version_id,
            version=number,
            status=status,
            n=sum(version_profiles.values()),
            n_scores=sum(profile.n_scores * count for profile, count in version_profiles.items()),
            hit_rate=None,
            success_rate=None,
            average_reward=None,
        )
        if version_profiles:
            result = performance_by_stroke(version_profiles, rng=rng, n_bootstrap=n_bootstrap, confidence=confidence)
            row.hit_rate = _estimate(result.hit_rate)
            row.success_rate = _estimate(result.success_rate)
            row.average_reward = _estimate(result.average_reward)
        rows.append(row)
    return PerformanceTable(robot_id=robot_id, confidence=confidence, n_bootstrap=n_bootstrap, rows=rows)


def agreement(
    session: Session, robot_id: int, *, version_id: int | None = None, level: AlphaLevel = "interval"
) -> Agreement:
    """Krippendorff's α between the evaluators over the strokes of ``robot_id`` (of one version) scored twice+."""
    statement = (
        sa.select(Feedback.stroke_id, Feedback.evaluator_id, Feedback.score)
        .join(Stroke, Stroke.id == Feedback.stroke_id)
        .where(Stroke.robot_id == robot_id, Stroke.score_count >= 2)
    )
    if version_id is not None:
        statement = statement.where(Stroke.primitive_version_id == version_id)
    rows = session.execute(statement).all()
    units = {stroke_id: i for i, stroke_id in enumerate(sorted({r.stroke_id for r in rows}))}
    coders = {evaluator: j for j, evaluator in enumerate(sorted({r.evaluator_id for r in rows}))}
    ratings = np.full((len(units), len(coders)), np.nan)
    for stroke_id, evaluator_id, score in rows:
        ratings[units[stroke_id], coders[evaluator_id]] = score
    alpha: float | None = None
    if len(units) >= 2:
        try:
            alpha = krippendorff_alpha(ratings, level=level)
        except UndefinedAgreementError:
            alpha = None
    return Agreement(alpha=alpha, level=level, n_units=len(units), n_coders=len(coders), n_scores=len(rows))
