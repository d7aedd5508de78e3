"""The operator's pages for refinement methods: the form offers the method and its settings, the version page shows
how a version is played (aim and search) and what made it."""

from __future__ import annotations

import json
import re

import numpy as np

from courtside.refinement import start_search
from server import versions
from server.audit import CLI
from server.jobs import Worker, load_job_kinds
from server.refine import DEFAULT_METHOD
from tests.server.factories import model
from tests.webui.conftest import OPERATOR, Browserless, Populated, csrf_of, primitive


def _checked(page: str, name: str) -> list[str]:
    """The values of the checked radio buttons named ``name``."""
    return re.findall(rf'<input type="radio" name="{name}" value="([^"]+)" checked', page)


def test_the_refinement_form_offers_the_method_and_its_settings(users: Browserless, populated: Populated) -> None:
    client = users.signed_in(OPERATOR)
    page = client.get("/operator/refine").text
    assert re.findall(r'<input type="radio" name="method" value="([^"]+)"', page) == ["search", "weighted-em"]
    assert _checked(page, "method") == [DEFAULT_METHOD] and _checked(page, "weighting") == ["rank"]
    assert re.findall(r'<input type="radio" name="weighting" value="([^"]+)"', page) == ["rank", "reps", "softmax"]
    for field, value in (("kl_bound", "1"), ("mean_rate", "1"), ("reuse", "3")):
        assert re.search(rf'name="{field}" [^>]*value="{value}"', page), field
    assert re.search(r'<input id="adapt-step" name="adapt_step" type="checkbox" value="on" checked aria', page)
    assert 'id="method-search-help"' in page and "reward-weighted regression on the mean" in page
    assert 'id="kl-bound-help"' in page and 'id="reuse-help"' in page

    token = csrf_of(client, "/operator/refine")
    base = populated.base_version_id
    form = {"csrf_token": token, "base_version_id": str(base), "strokes": "all", "method": "search"}
    jobs_before = populated.scalar("SELECT count(*) FROM jobs")
    for field, value, message in (
        ("kl_bound", "0", "Input should be greater than 0"),
        ("mean_rate", "2", "Input should be less than or equal to 1"),
        ("reuse", "11", "Input should be less than or equal to 10"),
    ):
        refused = client.post("/operator/refine", data={**form, field: value})
        assert refused.status_code == 422 and message in refused.text, field
        assert f'value="{value}"' in refused.text  # the operator's input is kept
    assert client.post("/operator/refine", data={**form, "method": "cma"}).status_code == 422
    assert client.post("/operator/refine", data={**form, "weighting": "uniform"}).status_code == 422
    assert populated.scalar("SELECT count(*) FROM jobs") == jobs_before

    # The base has no search distribution: the search job starts one, whatever the strokes.
    queued = client.post(
        "/operator/refine", data={**form, "weighting": "reps", "kl_bound": "0.5", "reuse": "2", "adapt_step": "on"}
    )
    assert queued.status_code == 303
    job_id = int(queued.headers["location"].rsplit("/", 1)[1])
    payload = json.loads(populated.scalar("SELECT payload FROM jobs WHERE id = :i", i=job_id))
    assert (payload["method"], payload["weighting"], payload["kl_bound"], payload["reuse"], payload["adapt_step"]) == (
        "search",
        "reps",
        0.5,
        2,
        True,
    )
    job_page = client.get(f"/operator/jobs/{job_id}").text
    assert "<dt>Method</dt><dd>search</dd>" in job_page and "KL bound ε = 0.5" in job_page
    assert "<dt>Step size adapts</dt><dd>yes</dd>" in job_page
    worker = Worker(populated.database, populated.settings(), kinds={"refine": load_job_kinds()["refine"]})
    assert worker.run_once() is True
    finished = client.get(f"/operator/jobs/{job_id}?fragment=1").text
    assert 'data-status="succeeded"' in finished and "the version's first search distribution" in finished
    candidate = int(re.search(r'<a href="/operator/versions/(\d+)" id="candidate-link">', finished).group(1))  # type: ignore[union-attr]
    version_page = client.get(f"/operator/versions/{candidate}").text
    assert "refine (search: its first search distribution)" in version_page and 'id="search-table"' in version_page


def test_a_version_page_shows_its_aim_its_search_and_the_method_that_made_it(
    users: Browserless, populated: Populated
) -> None:
    searching = start_search(primitive())
    assert searching.search is not None
    with populated.database.transaction() as session:
        made = versions.create_version(
            session,
            robot_id=populated.team.robot_id,
            primitive=searching,
            source="refine",
            safety=versions.safety_report(searching, model()),
            actor=CLI,
            parent_id=populated.base_version_id,
            dataset=[],
            fit={"method": "search", "weighting": "rank", "started": True, "reuse": 3, "mean_rate": 1.0},
        )
        old = versions.create_version(
            session,
            robot_id=populated.team.robot_id,
            primitive=primitive(),
            source="refine",
            safety=versions.safety_report(primitive(), model()),
            actor=CLI,
            parent_id=populated.base_version_id,
            dataset=[],
            fit={"beta": 1.0, "n_eff": 3.0, "n_eff_mode": "n", "n_iterations": 4, "converged": True},
        )
        made_id, old_id = made.id, old.id
    client = users.signed_in(OPERATOR)
    page = client.get(f"/operator/versions/{made_id}").text
    assert "refine (search: its first search distribution)" in page
    aim = re.search(r'<table class="data" id="aim-table">(.*?)</table>', page, re.S)
    assert aim is not None and "<td>Racket-face pitch</td><td>+0.0°</td>" in aim.group(1)
    assert "<td>Swing speed</td><td>×1.000</td>" in aim.group(1)
    table = re.search(r'<table class="data" id="search-table">(.*?)</table>', page, re.S)
    assert table is not None
    pitch_std = np.degrees(searching.search.std()[0])
    assert f"<td>Racket-face pitch</td><td>+0.0°</td><td>{pitch_std:.1f}°</td>" in table.group(1)
    assert table.group(1).count("weight direction z") == searching.search.n_directions

    legacy = client.get(f"/operator/versions/{old_id}").text
    assert "refine (weighted-em)" in legacy and "<dt>Method</dt><dd>weighted-em</dd>" in legacy
    assert 'id="aim-table"' not in legacy  # played as before aim parameters existed
    base_page = client.get(f"/operator/versions/{populated.base_version_id}").text
    assert "<dt>Method</dt>" not in base_page  # fitted from demonstrations, not refined
