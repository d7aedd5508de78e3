"""Refinement by search through the API: the method and its settings, the first search of a version, an update
from strokes whose strike events carry search samples, reuse along the lineage, and jobs queued before methods."""

from __future__ import annotations

import numpy as np
import pytest
import sqlalchemy as sa

from courtside.primitive import StrokePrimitive
from courtside.refinement import start_search
from server.jobs import Worker, enqueue
from server.refine import DEFAULT_METHOD, method_of
from tests.factories import shared_primitive
from tests.server.conftest import Stack

# The face-pitch offsets of the strokes of the first round, and their scores: the more closed the face (negative
# pitch), the better the return.
PITCHES = (-0.08, -0.06, -0.04, -0.02, 0.0, 0.02, 0.04, 0.06)
ROUND_SCORES = (2.0, 2.0, 1.0, 1.0, 0.5, 0.5, 0.25, 0.0)


def _work(api: Stack) -> None:
    assert Worker(api.database, api.settings, name="test").run_once() is True


def _searching_base() -> StrokePrimitive:
    return start_search(shared_primitive())


def _samples(primitive: StrokePrimitive, pitches: tuple[float, ...], seed: int) -> list[tuple[float, ...]]:
    """θ draws of ``primitive``'s search distribution with their face pitch set to ``pitches``."""
    search = primitive.search
    assert search is not None
    rng = np.random.default_rng(seed)
    rows = []
    for pitch in pitches:
        theta = search.sample(rng)
        theta[0] = pitch
        rows.append(tuple(float(v) for v in theta))
    return rows


def _scored_round(
    api: Stack, version_id: int, checksum: str, samples: list[tuple[float, ...]], scores: tuple[float, ...]
) -> list[int]:
    ids = []
    for sample, score in zip(samples, scores, strict=True):
        aim = (("face_pitch", sample[0]), ("face_yaw", sample[1]), ("hit_time_offset", sample[2]), ("speed", sample[3]))
        bag = api.bag(version_id=version_id, checksum=checksum, search_sample=sample, aim=aim)
        stroke_id = api.upload(bag)["stroke_id"]
        assert api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200
        ids.append(stroke_id)
    return ids


def _finished(api: Stack, job_id: int) -> dict:
    done = api.operator.get(f"/api/v1/jobs/{job_id}").json()
    assert done["status"] == "succeeded", done["error"]
    return done


def _version(api: Stack, version_id: int) -> dict:
    return api.operator.get(f"/api/v1/primitives/{version_id}").json()


def test_bad_search_settings_are_refused_naming_the_field(api: Stack) -> None:
    base_id, _ = api.publish_base(_searching_base())
    cases = [
        ({"method": "cma"}, "body.method: Input should be 'weighted-em' or 'search'"),
        ({"weighting": "uniform"}, "body.weighting: Input should be 'rank', 'reps' or 'softmax'"),
        ({"kl_bound": 0}, "body.kl_bound: Input should be greater than 0"),
        ({"kl_bound": 11}, "body.kl_bound: Input should be less than or equal to 10"),
        ({"kl_bound": "inf"}, "body.kl_bound: Input should be a finite number"),
        ({"mean_rate": 0}, "body.mean_rate: Input should be greater than 0"),
        ({"mean_rate": 1.5}, "body.mean_rate: Input should be less than or equal to 1"),
        ({"reuse": 0}, "body.reuse: Input should be greater than or equal to 1"),
        ({"reuse": 11}, "body.reuse: Input should be less than or equal to 10"),
    ]
    for extra, detail in cases:
        response = api.operator.post("/api/v1/jobs/refine", json={"base_version_id": base_id, **extra})
        assert (response.status_code, response.json()["detail"]) == (422, detail), extra
    # A base that already searches needs scored strokes to update from.
    refused = api.operator.post("/api/v1/jobs/refine", json={"base_version_id": base_id})
    assert (refused.status_code, refused.json()["detail"]) == (
        422,
        f"version 1 (id {base_id}) has 0 scored stroke(s); a refinement needs at least 2",
    )
    with api.database.reading() as session:
        assert session.scalar(sa.text("SELECT count(*) FROM jobs")) == 0


def test_a_search_from_a_version_without_one_starts_it_without_strokes(api: Stack) -> None:
    """The server's default is a rank-weighted search; a base without a search distribution gets its first (the
    base's ProMP and aim, a search around them), gated like any candidate."""
    assert DEFAULT_METHOD == "search"
    base_id, checksum = api.publish_base()
    for score in (0.0, 2.0):  # strokes of the base: they carry no search sample, and the start needs none
        stroke_id = api.upload(api.bag(version_id=base_id, checksum=checksum))["stroke_id"]
        assert api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200
    started = api.operator.post("/api/v1/jobs/refine", json={"base_version_id": base_id})
    assert started.status_code == 202, started.text
    job = started.json()
    defaults = job["payload"]
    assert (defaults["method"], defaults["weighting"], defaults["beta"]) == ("search", "rank", 1.0)
    assert (defaults["adapt_step"], defaults["reuse"]) == (True, 3)
    _work(api)
    done = _finished(api, job["id"])
    assert done["result"]["method"] == "search" and done["result"]["started"] is True
    assert done["result"]["n_strokes"] == 0 and done["result"]["safety_ok"] is True
    assert "refine.search_started" in [e["event"] for e in done["log"]]
    version = _version(api, done["result"]["version_id"])
    candidate = StrokePrimitive.from_document(version["parameters"])
    expected = start_search(shared_primitive())
    assert candidate.search is not None and expected.search is not None
    np.testing.assert_allclose(candidate.search.mean, expected.search.mean)
    np.testing.assert_allclose(candidate.promp.weight_mean, shared_primitive().promp.weight_mean)
    fit = version["fit"]
    assert (fit["method"], fit["started"], fit["weighting"], fit["adapt_step"]) == ("search", True, "rank", True)
    assert fit["std"]["face_pitch"] == pytest.approx(float(expected.search.std()[0]))
    assert version["safety"]["ok"] is True and "conditioning" in version["safety"]
    # The base's strokes are outside the new search's window (its parent has no search distribution).
    refused = api.operator.post("/api/v1/jobs/refine", json={"base_version_id": version["id"], "reuse": 3})
    assert (refused.status_code, refused.json()["detail"]) == (
        422,
        f"version 2 (id {version['id']}) has 0 scored stroke(s); a refinement needs at least 2",
    )


def test_a_search_moves_the_aim_toward_the_better_scored_samples(api: Stack) -> None:
    """Strokes whose strike events carry θ are weighted by rank; the candidate's face closes (as the better-scored
    strokes did), the gate checks it, and strokes without a usable sample are ignored and counted."""
    primitive = _searching_base()
    base_id, checksum = api.publish_base(primitive)
    samples = _samples(primitive, PITCHES, seed=3)
    ids = _scored_round(api, base_id, checksum, samples, ROUND_SCORES)
    short = api.upload(api.bag(version_id=base_id, checksum=checksum, search_sample=(0.0, 0.0, 0.0)))["stroke_id"]
    plain = api.upload(api.bag(version_id=base_id, checksum=checksum))["stroke_id"]
    for stroke_id in (short, plain):
        assert api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": 2.0}).status_code == 200
    job = api.operator.post(
        "/api/v1/jobs/refine",
        json={"base_version_id": base_id, "method": "search", "weighting": "rank", "reuse": 3, "adapt_step": True},
    ).json()
    _work(api)
    done = _finished(api, job["id"])
    result = done["result"]
    assert (result["method"], result["started"], result["n_used"], result["n_ignored"]) == ("search", False, 8, 2)
    assert sorted(result["ignored"]) == sorted([short, plain])
    version = _version(api, result["version_id"])
    candidate = StrokePrimitive.from_document(version["parameters"])
    assert candidate.search is not None and candidate.search.generation == 1
    assert candidate.aim.face_pitch < -0.02  # the better half closed the face
    assert version["safety"]["ok"] is True and version["safety"]["conditioning"]["n_targets"] >= 8
    weights = {entry["stroke_id"]: entry["weight"] for entry in version["dataset"]}
    assert set(weights) == set(ids) and sum(weights.values()) == pytest.approx(1.0)
    assert weights[ids[0]] > weights[ids[3]] > 0.0 and weights[ids[-1]] == 0.0  # rank weights: the better half
    fit = version["fit"]
    assert fit["method"] == "search" and fit["reuse"] == 3 and fit["versions"] == [base_id]
    assert len(fit["importance_ratios"]) == 8 and sum(fit["importance_ratios"]) == pytest.approx(1.0)
    assert fit["mu_eff"] == pytest.approx(1.0 / sum(w * w for w in weights.values()))
    assert fit["aim"]["face_pitch"] == pytest.approx(candidate.aim.face_pitch)
    assert set(fit["std"]) == set(candidate.search.names)
    assert fit["step"] == pytest.approx(candidate.search.step)
    moved = candidate.promp.weight_mean - primitive.promp.weight_mean
    expected = candidate.search.basis.T @ (candidate.search.mean[4:] - primitive.search.mean[4:])  # type: ignore[union-attr]
    np.testing.assert_allclose(moved, expected, atol=1e-12)
    audited = api.admin.get("/api/v1/audit", params={"action": "job.refine"}).json()["items"]
    assert audited[0]["detail"]["method"] == "search" and audited[0]["detail"]["weighting"] == "rank"


def test_a_search_reuses_the_strokes_of_ancestor_versions(api: Stack) -> None:
    """``reuse`` counts versions along the parent chain: the base's own strokes, then its parent's, each weighted
    with the density of its θ under the distribution it was played with."""
    primitive = _searching_base()
    first_id, first_checksum = api.publish_base(primitive)
    first_ids = _scored_round(api, first_id, first_checksum, _samples(primitive, PITCHES, seed=5), ROUND_SCORES)
    job = api.operator.post("/api/v1/jobs/refine", json={"base_version_id": first_id, "method": "search"}).json()
    _work(api)
    second_id = _finished(api, job["id"])["result"]["version_id"]
    second_version = _version(api, second_id)
    second = StrokePrimitive.from_document(second_version["parameters"])
    pitches = (-0.1, -0.09, -0.08, -0.07)
    second_ids = _scored_round(
        api, second_id, second_version["checksum"], _samples(second, pitches, seed=6), (2.0, 1.0, 1.0, 0.5)
    )

    outcomes = {}
    for reuse in (1, 2):
        job = api.operator.post(
            "/api/v1/jobs/refine", json={"base_version_id": second_id, "method": "search", "reuse": reuse}
        ).json()
        _work(api)
        outcomes[reuse] = _version(api, _finished(api, job["id"])["result"]["version_id"])
    own, reused = outcomes[1], outcomes[2]
    assert [e["stroke_id"] for e in own["dataset"]] == second_ids and own["fit"]["versions"] == [second_id]
    assert sorted(e["stroke_id"] for e in reused["dataset"]) == sorted(first_ids + second_ids)
    assert reused["fit"]["versions"] == sorted([first_id, second_id]) and reused["fit"]["n_used"] == 12
    played_with = reused["fit"]["played_with"]
    assert played_with.count(first_id) == 8 and played_with.count(second_id) == 4
    ratios = np.array(reused["fit"]["importance_ratios"])
    assert not np.allclose(ratios, ratios[0])  # the first round's strokes count by p(θ)/q(θ)

    # Named strokes must lie in the window reuse opens.
    refused = api.operator.post(
        "/api/v1/jobs/refine",
        json={"base_version_id": second_id, "method": "search", "reuse": 1, "stroke_ids": first_ids[:2]},
    )
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        f"strokes {first_ids[:2]} are not scored strokes executed with version 2 (id {second_id})"
    )
    allowed = api.operator.post(
        "/api/v1/jobs/refine",
        json={"base_version_id": second_id, "method": "search", "reuse": 2, "stroke_ids": first_ids[:2]},
    )
    assert allowed.status_code == 202, allowed.text


def test_a_job_queued_without_a_method_runs_as_weighted_em(api: Stack) -> None:
    """Payloads written before refinements had methods (no ``method`` key) still run, as the weighted EM they
    asked for, and a version's fit without a method reads as weighted-em."""
    base_id, checksum = api.publish_base()
    for score in (0.0, 1.0, 2.0):
        stroke_id = api.upload(api.bag(version_id=base_id, checksum=checksum))["stroke_id"]
        assert api.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200
    legacy = {
        "base_version_id": base_id,
        "stroke_ids": "all scored",
        "beta": 1.0,
        "n_eff": "n",
        "max_iter": 20,
        "tol": 1e-4,
        "n_sigma": 2.0,
        "source": "auto",
        "prior": "hold",
    }
    with api.database.transaction() as session:
        job_id = enqueue(session, "refine", legacy, max_attempts=1, created_by_id=None).id
    _work(api)
    done = _finished(api, job_id)
    assert done["result"]["method"] == "weighted-em" and done["result"]["n_iterations"] >= 1
    version = _version(api, done["result"]["version_id"])
    assert version["fit"]["method"] == "weighted-em" and len(version["dataset"]) == 3
    assert StrokePrimitive.from_document(version["parameters"]).search is None
    assert method_of({"beta": 1.0, "n_eff": 3.0}) == "weighted-em" and method_of(None) == "weighted-em"


def test_the_step_size_adapts_unless_held_and_old_search_jobs_adapt_it(api: Stack) -> None:
    """By default a search adapts σ (CSA); ``adapt_step: false`` holds it (only the mean and covariance move), and
    a search payload queued before the setting existed runs with CSA, as it did then."""
    primitive = _searching_base()
    base_id, checksum = api.publish_base(primitive)
    _scored_round(api, base_id, checksum, _samples(primitive, PITCHES, seed=7), ROUND_SCORES)
    steps, jobs = {}, {}
    for name, body in (("held", {"adapt_step": False}), ("adapting", {})):
        job = api.operator.post(
            "/api/v1/jobs/refine", json={"base_version_id": base_id, "method": "search", "weighting": "rank", **body}
        ).json()
        _work(api)
        steps[name] = _version(api, _finished(api, job["id"])["result"]["version_id"])["fit"]["step"]
        jobs[name] = job["id"]
    legacy = api.operator.get(f"/api/v1/jobs/{jobs['held']}").json()["payload"]
    assert legacy["adapt_step"] is False
    del legacy["adapt_step"]
    with api.database.transaction() as session:
        job_id = enqueue(session, "refine", legacy, max_attempts=1, created_by_id=None).id
    _work(api)
    old = _version(api, _finished(api, job_id)["result"]["version_id"])["fit"]
    assert steps["held"] == primitive.search.step  # type: ignore[union-attr]
    assert steps["adapting"] != primitive.search.step  # type: ignore[union-attr]
    assert (old["adapt_step"], old["step"]) == (True, steps["adapting"])
