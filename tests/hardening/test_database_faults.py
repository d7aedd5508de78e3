"""PostgreSQL under the service: restarted under load, and shared by two workers and many evaluators at once.

- Restart: a server process on a PostgreSQL server of the test's own (:class:`tests.hardening.processes.
  PrivatePostgres`) carries evaluators scoring, a robot uploading and an operator listing while PostgreSQL is
  stopped, kept down and started again. Every answer is a success, a 5xx problem detail or a broken connection —
  never a 4xx that blames the caller, never a wrong success; afterwards the server answers again without being
  restarted (its pool pre-pings and reconnects), its embedded worker still runs jobs, every acknowledged score and
  recording is in the database, and the counters agree with the rows.
- Contention: two ``courtside-server worker`` processes and eight evaluator sessions (four evaluators, each in
  two tabs) on one database (the suite's PostgreSQL): no stroke handed to more evaluators than
  ``COURTSIDE_EVALUATORS_PER_STROKE``, no score update lost (each evaluator's latest acknowledged score is the
  stored one, the counters add up), and no job claimed or run twice (one claim, one attempt, one version each).
"""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from courtside.rubric import RUBRIC
from server.db import Database
from tests.hardening.conftest import Crew, Prepared, prepare
from tests.hardening.integrity import integrity_problems
from tests.hardening.processes import CourtsideProcess, PrivatePostgres, ServerProcess, wait_for
from tests.hardening.seed import ingest_bag, stroke_bags

SCORES = [level.score for level in RUBRIC]


@dataclass
class Outcome:
    """One request of the load: who, what, and how it ended (``status`` None: the connection broke)."""

    caller: str
    action: str
    status: int | None
    at: float
    data: dict[str, Any] = field(default_factory=dict)


@dataclass
class Load:
    """Callers hammering a server in threads, every outcome recorded."""

    base_url: str
    outcomes: list[Outcome] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _threads: list[threading.Thread] = field(default_factory=list)

    def record(self, outcome: Outcome) -> None:
        with self._lock:
            self.outcomes.append(outcome)

    def call(self, client: httpx.Client, caller: str, action: str, method: str, path: str, **kwargs: Any) -> Any:
        try:
            response = client.request(method, path, **kwargs)
        except httpx.TransportError:
            self.record(Outcome(caller, action, None, time.monotonic()))
            return None
        self.record(Outcome(caller, action, response.status_code, time.monotonic(), {"response": response}))
        return response

    def start(self, name: str, loop: Callable[[], None]) -> None:
        def run() -> None:
            while not self.stop.is_set():
                loop()

        thread = threading.Thread(target=run, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def finish(self) -> None:
        self.stop.set()
        for thread in self._threads:
            thread.join(60)


def _client(base_url: str, token: str | None) -> httpx.Client:
    return httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30)


def _evaluator(load: Load, client: httpx.Client, name: str, rng: np.random.Generator, acks: dict[Any, float]) -> None:
    batch = load.call(client, name, "next", "GET", "/api/v1/queue/next")
    if batch is None or batch.status_code != 200:
        time.sleep(0.05)
        return
    items = batch.json()["items"]
    if not items:
        time.sleep(0.05)
        return
    stroke = items[0]["stroke_id"]
    score = float(rng.choice(SCORES))
    response = load.call(client, name, "score", "PUT", f"/api/v1/strokes/{stroke}/score", json={"score": score})
    if response is not None and response.status_code == 200:
        acks[(stroke, name)] = score


def _acceptable(outcome: Outcome) -> str | None:
    """Why ``outcome`` is not a success, a clean 5xx or a broken connection (None when it is one of them)."""
    if outcome.status is None or 200 <= outcome.status < 300:
        return None
    response: httpx.Response = outcome.data["response"]
    if outcome.status >= 500:
        problem = response.json() if response.headers.get("content-type") == "application/problem+json" else {}
        return None if problem.get("detail") else f"{outcome.status} without a problem detail: {response.text[:200]}"
    return f"{outcome.status}: {response.text[:200]}"


@pytest.fixture
def restartable(private_postgres: PrivatePostgres, tmp_path: Path) -> Iterator[Prepared]:
    """A prepared database on the private PostgreSQL server."""
    name = f"courtside_restart_{time.monotonic_ns()}"
    admin = sa.create_engine(private_postgres.admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(sa.text(f'CREATE DATABASE "{name}"'))
    admin.dispose()
    url = private_postgres.url(name)
    crew, version_id, checksum = prepare(url)
    database = Database(url)
    try:
        yield Prepared(url, database, crew, version_id, checksum, tmp_path / "var", "postgresql")
    finally:
        database.dispose()


def test_postgresql_restarted_under_load_fails_requests_cleanly_and_the_server_reconnects(
    restartable: Prepared, private_postgres: PrivatePostgres, tmp_path: Path, rng: np.random.Generator
) -> None:
    prepared = restartable
    for bag in stroke_bags(prepared, tmp_path / "bags", rng, 10):
        ingest_bag(prepared, bag)
    uploads = stroke_bags(prepared, tmp_path / "uploads", rng, 12)
    server = ServerProcess(prepared.environment(evaluators_per_stroke="3"), tmp_path / "server.log")
    load = Load(server.base_url)
    acknowledged_scores: dict[Any, float] = {}
    acknowledged_uploads: dict[str, int] = {}
    try:
        server.start_and_wait()
        crew: Crew = prepared.crew
        for index in range(3):
            client = _client(server.base_url, crew.team.evaluator_tokens[index])
            generator = np.random.default_rng([7, index])
            load.start(
                f"evaluator{index}",
                lambda c=client, n=f"evaluator{index}", g=generator: _evaluator(load, c, n, g, acknowledged_scores),
            )
        robot = _client(server.base_url, crew.token("robot"))
        queue = list(uploads)

        def upload() -> None:
            if not queue:
                time.sleep(0.05)
                return
            bag = queue[0]
            response = load.call(robot, "robot", "upload", "POST", "/api/v1/recordings", content=bag.read_bytes())
            if response is not None and response.status_code in (200, 201):
                acknowledged_uploads[response.json()["sha256"]] = response.json()["recording_id"]
                queue.pop(0)
            else:
                time.sleep(0.1)

        load.start("robot", upload)
        operator = _client(server.base_url, crew.token("operator"))
        load.start("operator", lambda: load.call(operator, "operator", "list", "GET", "/api/v1/strokes") and None)
        wait_for(lambda: len(acknowledged_scores) >= 5, "scores before the restart", timeout=60)
        restarted_at = time.monotonic()
        private_postgres.restart(down_for=1.5)
        back_at = time.monotonic()
        wait_for(
            lambda: any(o.at > back_at and o.status == 200 and o.action == "score" for o in load.outcomes),
            "a score acknowledged after PostgreSQL came back",
            timeout=60,
        )
        time.sleep(1.0)
        load.finish()
        refine = operator.post("/api/v1/jobs/refine", json={"base_version_id": prepared.base_version_id})
        assert refine.status_code == 202, refine.text
        job_id = refine.json()["id"]
        wait_for(
            lambda: operator.get(f"/api/v1/jobs/{job_id}").json()["status"] in ("succeeded", "failed"),
            "the embedded worker to run a job after the restart",
            timeout=60,
        )
        assert operator.get(f"/api/v1/jobs/{job_id}").json()["status"] == "succeeded"
    finally:
        load.finish()
        server.stop()
    wrong = [f"{o.caller} {o.action}: {why}" for o in load.outcomes if (why := _acceptable(o)) is not None]
    assert wrong == []
    during = [o for o in load.outcomes if restarted_at <= o.at <= back_at + 0.5]
    assert any(o.status is None or o.status >= 500 for o in during), "the restart went unnoticed: no load hit it"
    stored = {
        (stroke, f"evaluator{crew.team.evaluator_ids.index(evaluator)}"): score
        for stroke, evaluator, score in prepared.rows("SELECT stroke_id, evaluator_id, score FROM feedback")
    }
    assert {key: stored.get(key) for key in acknowledged_scores} == acknowledged_scores
    recordings = dict(prepared.rows("SELECT sha256, id FROM recordings"))
    assert {sha: recordings.get(sha) for sha in acknowledged_uploads} == acknowledged_uploads
    assert integrity_problems(prepared.database, prepared.data_dir) == []


def test_two_workers_and_eight_evaluators_lose_no_score_share_no_stroke_and_run_no_job_twice(
    prepared_postgres: Prepared, tmp_path: Path, rng: np.random.Generator
) -> None:
    prepared = prepared_postgres
    overlap = 2
    n_strokes = 10
    for bag in stroke_bags(prepared, tmp_path / "bags", rng, n_strokes):
        ingest_bag(prepared, bag)
    environment = prepared.environment(evaluators_per_stroke=str(overlap), log_level="WARNING")
    server = ServerProcess(environment, tmp_path / "server.log", worker=False)
    workers = [CourtsideProcess(["worker", "--name", f"w{i}"], environment, tmp_path / f"w{i}.log") for i in range(2)]
    handed: dict[int, set[str]] = defaultdict(set)
    acknowledged: dict[tuple[int, str], tuple[str, float]] = {}
    """The acknowledged score of each (stroke, evaluator) with the latest ``updated_at`` (an evaluator's two
    sessions race each other, so their answers may arrive in another order than their commits)."""
    lock = threading.Lock()
    try:
        server.start_and_wait()
        for worker in workers:
            worker.start()
        team = prepared.crew.team
        assert len(team.evaluator_tokens) >= 4

        def evaluate(index: int) -> None:
            token = team.evaluator_tokens[index % len(team.evaluator_tokens)]
            name = f"evaluator{index % len(team.evaluator_tokens)}"
            generator = np.random.default_rng([11, index])
            with _client(server.base_url, token) as client:
                while True:
                    items = client.get("/api/v1/queue/next", params={"count": 2}).json()["items"]
                    if not items:
                        return
                    for item in items:
                        stroke = item["stroke_id"]
                        with lock:
                            handed[stroke].add(name)
                        for _ in range(int(generator.integers(1, 4))):  # score, then change it, racing itself
                            score = float(generator.choice(SCORES))
                            response = client.put(f"/api/v1/strokes/{stroke}/score", json={"score": score})
                            assert response.status_code == 200, response.text
                            reply = response.json()
                            with lock:
                                latest = acknowledged.get((stroke, name))
                                if latest is None or reply["updated_at"] >= latest[0]:
                                    acknowledged[(stroke, name)] = (reply["updated_at"], reply["score"])

        # Eight sessions: each of the four evaluators scores from two tabs at once, racing itself as well.
        evaluators = [threading.Thread(target=evaluate, args=(index,)) for index in range(8)]
        for thread in evaluators:
            thread.start()
        with _client(server.base_url, prepared.crew.token("operator")) as operator:
            wait_for(
                lambda: prepared.scalar("SELECT count(*) FROM strokes WHERE score_count > 0") >= 2,
                "scored strokes to refine from",
            )
            jobs = []
            for _ in range(4):
                response = operator.post("/api/v1/jobs/refine", json={"base_version_id": prepared.base_version_id})
                assert response.status_code == 202, response.text
                jobs.append(response.json()["id"])
            for thread in evaluators:
                thread.join(120)
            wait_for(
                lambda: all(
                    operator.get(f"/api/v1/jobs/{job}").json()["status"] in ("succeeded", "failed") for job in jobs
                ),
                "the workers to run every job",
                timeout=120,
            )
    finally:
        for worker in workers:
            worker.stop()
        server.stop()
    beyond = {stroke: names for stroke, names in handed.items() if len(names) > overlap}
    assert beyond == {}, "strokes handed out beyond the overlap"
    stored = {
        (stroke, name): score
        for stroke, name, score in prepared.rows(
            "SELECT f.stroke_id, u.username, f.score FROM feedback f JOIN users u ON u.id = f.evaluator_id"
        )
    }
    expected = {(stroke, f"wam1-{name}"): score for (stroke, name), (_, score) in acknowledged.items()}
    assert stored == expected, "a score update was lost"
    assert prepared.scalar("SELECT max(score_count) FROM strokes") <= overlap
    assert prepared.scalar("SELECT count(*) FROM strokes WHERE score_count = :n", n=overlap) == n_strokes
    for job in jobs:
        row = prepared.rows("SELECT status, attempts, error FROM jobs WHERE id = :job", job=job)[0]
        assert (row.status, row.attempts) == ("succeeded", 1), row.error
        claims = prepared.scalar(
            "SELECT count(*) FROM job_events WHERE job_id = :job AND event = 'job.claimed'", job=job
        )
        made = prepared.scalar("SELECT count(*) FROM primitive_versions WHERE job_id = :job", job=job)
        assert (claims, made) == (1, 1), job
    assert integrity_problems(prepared.database, prepared.data_dir) == []
