"""The demo's hands-free operator: it asks for the server's default method, and a first search at once when the
published version has none."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from courtside.primitive import StrokePrimitive
from server import demo
from server.demo import AutoRefiner
from server.jobs import Worker
from server.refine import DEFAULT_METHOD
from tests.server.conftest import Stack, make_settings


def test_the_demo_starts_a_search_at_once_then_refines_every_n_scores(
    stack: Stack, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    assert DEFAULT_METHOD == "search"
    stack.reset()
    monkeypatch.setattr(demo, "ROBOT", "wam1")
    monkeypatch.setattr(demo, "_say", lambda text: None)
    base_id, _ = stack.publish_base()
    settings = make_settings(tmp_path, stack.settings.database_url, auto_publish=True)
    refiner = AutoRefiner(stack.database, settings, every=3, beta=1.0)

    first = refiner.tick()  # no scores yet: the base has no search, so the first job starts one
    assert first is not None
    assert refiner.tick() is None  # one job at a time
    job = stack.operator.get(f"/api/v1/jobs/{first}").json()
    assert (job["payload"]["method"], job["payload"]["base_version_id"]) == ("search", base_id)
    assert Worker(stack.database, settings).run_once() is True
    started = stack.operator.get(f"/api/v1/jobs/{first}").json()["result"]
    assert started["started"] is True and started["status"] == "published"
    pulled = stack.robot.get("/api/v1/robots/me/primitive").json()
    assert pulled["id"] == started["version_id"]
    searching = StrokePrimitive.from_document(pulled["parameters"])
    assert searching.search is not None

    assert refiner.tick() is None  # the searching version waits for its scores
    rng = np.random.default_rng(8)
    for score in (2.0, 1.0, 0.0):
        theta = tuple(float(v) for v in searching.search.sample(rng))
        bag = stack.bag(version_id=pulled["id"], checksum=pulled["checksum"], search_sample=theta)
        stroke_id = stack.upload(bag)["stroke_id"]
        assert stack.evaluator().put(f"/api/v1/strokes/{stroke_id}/score", json={"score": score}).status_code == 200
    second = refiner.tick()
    assert second is not None
    payload = stack.operator.get(f"/api/v1/jobs/{second}").json()["payload"]
    assert (payload["method"], payload["base_version_id"], payload["weighting"]) == ("search", pulled["id"], "rank")
    assert Worker(stack.database, settings).run_once() is True
    result = stack.operator.get(f"/api/v1/jobs/{second}").json()["result"]
    assert (result["started"], result["n_used"]) == (False, 3)
