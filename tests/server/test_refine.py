"""Refinement through the API: scored strokes → a job → a candidate version with its dataset, fit and gate."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from courtside.primitive import StrokePrimitive
from courtside.refinement import importance_weights
from server.jobs import JobContext, Worker, claim
from server.models import PrimitiveVersion
from server.refine import REFINE, store_refinement
from tests.server.conftest import Stack, make_settings

SCORES = (0.0, 0.25, 0.5, 1.0, 2.0, 1.0)
EM = {"method": "weighted-em"}


def _scored_strokes(api: Stack, scores: tuple[float, ...] = SCORES) -> tuple[int, list[int]]:
    version_id, checksum = api.publish_base()
    ids = api.upload_strokes(len(scores), version_id=version_id, checksum=checksum)
    for stroke_id, score in zip(ids, scores, strict=True):
        response = api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score})
        assert response.status_code == 200
    return version_id, ids


def _work(api: Stack) -> None:
    assert Worker(api.database, api.settings, name="test").run_once() is True


def test_the_prior_decides_whether_the_exploration_covariance_moves(api: Stack) -> None:
    """``hold`` (the default) keeps the base's Σ_w and moves the mean; ``none`` (the paper's M-step) refits Σ_w to the
    few strokes; both candidates carry the gate's aiming check."""
    base_id, _ = _scored_strokes(api)
    base = StrokePrimitive.from_document(api.operator.get(f"/api/v1/primitives/{base_id}").json()["parameters"])
    candidates = {}
    for prior in ("hold", "none"):
        body = {"base_version_id": base_id, "method": "weighted-em"}
        if prior != "hold":
            body["prior"] = prior
        job = api.operator.post("/api/v1/jobs/refine", json=body).json()
        assert job["payload"]["prior"] == prior
        _work(api)
        done = api.operator.get(f"/api/v1/jobs/{job['id']}").json()
        version = api.operator.get(f"/api/v1/primitives/{done['result']['version_id']}").json()
        assert version["safety"]["conditioning"]["n_targets"] == len(SCORES)
        candidates[prior] = StrokePrimitive.from_document(version["parameters"]).promp
    scale = np.abs(base.promp.weight_cov).max()
    assert np.abs(candidates["hold"].weight_cov - base.promp.weight_cov).max() < 1e-3 * scale
    assert np.abs(candidates["none"].weight_cov - base.promp.weight_cov).max() > 0.1 * scale
    assert np.abs(candidates["hold"].weight_mean - base.promp.weight_mean).max() > 1e-3


def test_strokes_that_recorded_their_exploration_are_refitted_from_it(api: Stack) -> None:
    """With every stroke's exploration recorded, the job refits Φ(μ + δ) (source auto → exploration): under the
    hold prior the candidate's mean weights move to the α-weighted mean of the deviations; a stroke without one
    makes auto fall back to the measured strokes, and an explicit exploration request fail with the stroke named."""
    version_id, checksum = api.publish_base()
    base = StrokePrimitive.from_document(api.operator.get(f"/api/v1/primitives/{version_id}").json()["parameters"])
    rng = np.random.default_rng(21)
    deviations = rng.multivariate_normal(np.zeros(base.promp.n_weights), base.promp.weight_cov, size=4)
    ids = [
        api.upload(api.bag(version_id=version_id, checksum=checksum, weight_deviation=tuple(d)))["stroke_id"]
        for d in deviations
    ]
    rewards = [0.0, 0.5, 1.0, 2.0]
    for stroke_id, score in zip(ids, rewards, strict=True):
        assert api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200
    job = api.operator.post(
        "/api/v1/jobs/refine", json={"base_version_id": version_id, "method": "weighted-em", "beta": 2.0}
    ).json()
    _work(api)
    done = api.operator.get(f"/api/v1/jobs/{job['id']}").json()
    assert done["status"] == "succeeded", done["error"]
    assert done["result"]["source"] == "exploration"
    assert next(e for e in done["log"] if e["event"] == "refine.data")["data"]["source"] == "exploration"
    version = api.operator.get(f"/api/v1/primitives/{done['result']['version_id']}").json()
    assert (version["fit"]["source"], version["fit"]["prior"]) == ("exploration", "hold")
    alpha = np.array([d["weight"] for d in version["dataset"]])
    moved = StrokePrimitive.from_document(version["parameters"]).promp.weight_mean - base.promp.weight_mean
    expected = alpha @ deviations
    assert np.linalg.norm(moved - expected) < 0.1 * np.linalg.norm(expected)

    # One more scored stroke without a recorded exploration.
    plain = api.upload(api.bag(version_id=version_id, checksum=checksum))["stroke_id"]
    assert api.evaluator().put(f"/api/v1/strokes/{plain}/score", json={"score": 1.0}).status_code == 200
    auto = api.operator.post("/api/v1/jobs/refine", json={**EM, "base_version_id": version_id}).json()
    _work(api)
    assert api.operator.get(f"/api/v1/jobs/{auto['id']}").json()["result"]["source"] == "measured"
    strict = api.operator.post(
        "/api/v1/jobs/refine", json={**EM, "base_version_id": version_id, "source": "exploration"}
    ).json()
    _work(api)
    failed = api.operator.get(f"/api/v1/jobs/{strict['id']}").json()
    assert failed["status"] == "failed" and f"strokes [{plain}] recorded no exploration" in failed["error"]


def test_a_refinement_makes_a_candidate_with_its_dataset_fit_and_safety(api: Stack) -> None:
    base_id, ids = _scored_strokes(api)
    api.evaluator(1).put(f"/api/v1/strokes/{ids[0]}/score", json={"score": 1})  # stroke 0: mean of 0 and 1
    started = api.operator.post(
        "/api/v1/jobs/refine", json={**EM, "base_version_id": base_id, "beta": 2.0, "max_iter": 15}
    )
    assert started.status_code == 202
    job = started.json()
    assert (job["kind"], job["status"], job["payload"]["stroke_ids"]) == ("refine", "queued", "all scored")
    _work(api)
    done = api.operator.get(f"/api/v1/jobs/{job['id']}").json()
    assert done["status"] == "succeeded", done["error"]
    assert [e["event"] for e in done["log"]] == [
        "job.queued",
        "job.claimed",
        "refine.data",
        "refine.fitted",
        "job.succeeded",
    ]
    version = api.operator.get(f"/api/v1/primitives/{done['result']['version_id']}").json()
    assert (version["status"], version["source"], version["parent_id"], version["job_id"]) == (
        "candidate",
        "refine",
        base_id,
        job["id"],
    )
    rewards = [0.5, *SCORES[1:]]
    assert [(d["stroke_id"], d["reward"]) for d in version["dataset"]] == list(zip(ids, rewards, strict=True))
    weights = np.array([d["weight"] for d in version["dataset"]])
    np.testing.assert_allclose(weights, importance_weights(np.array(rewards), beta=2.0))
    fit = version["fit"]
    assert fit["beta"] == 2.0 and fit["n_eff_mode"] == "n" and fit["n_eff"] == pytest.approx(len(ids))
    curve = np.array(fit["log_likelihoods"])
    assert len(curve) >= 1 and np.all(np.diff(curve) >= -1e-6 * np.abs(curve[:-1]))  # EM never lowers it
    assert version["safety"]["ok"] is True and version["safety_ok"] is True
    assert StrokePrimitive.from_document(version["parameters"]).checksum == version["checksum"]
    assert done["result"]["safety_ok"] is True and done["result"]["n_strokes"] == len(ids)
    assert api.robot.get("/api/v1/robots/me/primitive").json()["id"] == base_id  # not published without approval
    audited = api.admin.get("/api/v1/audit", params={"action": "job.refine"}).json()["items"]
    assert [(e["target_id"], e["actor"], e["detail"]["n_strokes"]) for e in audited] == [
        (job["id"], "wam1-operator", len(ids))
    ]


def test_a_refinement_of_chosen_strokes_uses_only_those(api: Stack) -> None:
    base_id, ids = _scored_strokes(api)
    chosen = ids[1:4]
    job = api.operator.post(
        "/api/v1/jobs/refine", json={**EM, "base_version_id": base_id, "stroke_ids": chosen, "n_eff": "kish", "beta": 0}
    ).json()
    _work(api)
    result = api.operator.get(f"/api/v1/jobs/{job['id']}").json()["result"]
    version = api.operator.get(f"/api/v1/primitives/{result['version_id']}").json()
    assert [d["stroke_id"] for d in version["dataset"]] == chosen
    np.testing.assert_allclose([d["weight"] for d in version["dataset"]], 1 / 3)  # β = 0: uniform
    assert version["fit"]["n_eff"] == pytest.approx(3.0)  # Kish of uniform weights is N


def test_requests_that_cannot_be_refined_are_refused_with_a_reason(api: Stack) -> None:
    base_id, ids = _scored_strokes(api, (1.0,))
    [unscored] = api.upload_strokes(1)
    cases = [
        ({"base_version_id": 999999}, 404, "no primitive version with id 999999"),
        (
            {**EM, "base_version_id": base_id},
            422,
            f"version 1 (id {base_id}) has 1 scored stroke(s); a refinement needs at least 2",
        ),
        (
            {**EM, "base_version_id": base_id, "stroke_ids": [ids[0], unscored]},
            422,
            f"strokes [{unscored}] are not scored strokes executed with version 1 (id {base_id})",
        ),
        (
            {"base_version_id": base_id, "stroke_ids": [ids[0]]},
            422,
            "body.stroke_ids: a refinement needs at least 2 strokes",
        ),
        (
            {"base_version_id": base_id, "prior": "strong"},
            422,
            "body.prior: Input should be 'none', 'empirical' or 'hold'",
        ),
        (
            {"base_version_id": base_id, "n_eff": -1},
            422,
            "body.n_eff: n_eff must be 'n', 'kish' or a finite number > 0",
        ),
        (
            {"base_version_id": base_id, "n_sigma": 1e-300},
            422,
            "body.n_sigma: Input should be greater than or equal to 0.5",
        ),
    ]
    for body, status, detail in cases:
        response = api.operator.post("/api/v1/jobs/refine", json=body)
        assert (response.status_code, response.json()["detail"]) == (status, detail), body
    with api.database.reading() as session:
        assert session.scalar(sa.text("SELECT count(*) FROM jobs")) == 0


def test_auto_publish_publishes_a_safe_candidate(stack: Stack, tmp_path: Path) -> None:
    stack.reset()
    base_id, _ = _scored_strokes(stack)
    job = stack.operator.post("/api/v1/jobs/refine", json={**EM, "base_version_id": base_id}).json()
    settings = make_settings(tmp_path, stack.settings.database_url, auto_publish=True)
    assert Worker(stack.database, settings).run_once() is True
    result = stack.operator.get(f"/api/v1/jobs/{job['id']}").json()["result"]
    assert result["status"] == "published"
    pulled = stack.robot.get("/api/v1/robots/me/primitive").json()
    assert (pulled["id"], pulled["parent_id"]) == (result["version_id"], base_id)
    events = stack.admin.get("/api/v1/audit", params={"action": "version.publish"}).json()["items"]
    assert events[0]["actor"] == "system:worker" and events[0]["target_id"] == result["version_id"]


def test_a_refinement_rerun_after_its_worker_died_makes_one_version(api: Stack) -> None:
    base_id, _ = _scored_strokes(api)
    job = api.operator.post("/api/v1/jobs/refine", json={**EM, "base_version_id": base_id}).json()
    doomed = claim(api.database, "doomed", lease_seconds=0.05, kinds=["refine"])
    assert doomed is not None
    context = JobContext(
        doomed.id, "refine", doomed.payload, doomed.attempt, api.database, api.settings, doomed.lease_token
    )
    outcome = REFINE.run(context)  # the doomed worker computed the refinement, then stalled past its lease
    time.sleep(0.1)
    _work(api)  # another worker reclaims and completes the job
    with api.database.transaction() as session:
        store_refinement(session, context, outcome)  # storing again (same job id) adds nothing
    with api.database.reading() as session:
        made = session.scalars(sa.select(PrimitiveVersion.id).where(PrimitiveVersion.job_id == job["id"])).all()
    assert len(made) == 1
    done = api.operator.get(f"/api/v1/jobs/{job['id']}").json()
    assert (done["status"], done["attempts"], done["result"]["version_id"]) == ("succeeded", 2, made[0])


def test_jobs_are_listed_newest_first_and_filtered(api: Stack) -> None:
    base_id, _ = _scored_strokes(api, (1.0, 2.0))
    first = api.operator.post("/api/v1/jobs/refine", json={**EM, "base_version_id": base_id}).json()["id"]
    second = api.operator.post("/api/v1/jobs/refine", json={**EM, "base_version_id": base_id}).json()["id"]
    _work(api)
    listed = api.operator.get("/api/v1/jobs").json()["items"]
    assert [(j["id"], j["status"], j["log"]) for j in listed] == [(second, "queued", None), (first, "succeeded", None)]
    queued = api.operator.get("/api/v1/jobs", params={"status": "queued", "kind": "refine"}).json()["items"]
    assert [j["id"] for j in queued] == [second]
