"""The whole loop on SQLite, the server and the robot each a process of its real console script.

``courtside-server serve`` and ``courtside-agent run`` run side by side. The robot plays balls with the published
version and uploads them; the server is stopped in the middle (SIGTERM) while the robot keeps playing and
spooling, and started again; the simulated evaluator scores the ingested strokes through the API from the lab's
ledger (the demo's test runs it as a process); an operator asks for a refinement through the API, the embedded
worker runs it, the operator approves and publishes the candidate, and the robot adopts it on its next pull. At
the end every recording the robot played is in the database exactly once, in the order it was played, and its
spool is empty.
"""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from robot_agent.client import EvaluatorClient
from robot_agent.sim.evaluator import SimulatedEvaluator
from robot_agent.sim.ledger import GroundTruthLedger
from robot_agent.spool import sha256_of
from server.db import Database
from server.models import Recording, Stroke
from tests.e2e.harness import (
    Process,
    console_script,
    count,
    environment,
    free_port,
    lab_primitive,
    migrated,
    publish,
    server_process,
    settings_for,
    wait_for,
    wait_ready,
)
from tests.factories import Team, make_team

pytestmark = pytest.mark.slow

SERVER_STOPPED = (0, -signal.SIGTERM)
"""uvicorn shuts down gracefully on SIGTERM, then re-raises the signal, so the exit status may name it."""


def log_events(process: Process) -> list[dict[str, object]]:
    events = []
    for line in process.text().splitlines():
        if line.startswith("{"):
            try:
                events.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return events


def spooled(spool: Path) -> list[Path]:
    return sorted(spool.glob("*.mcap"))


@pytest.fixture
def processes() -> Iterator[list[Process]]:
    started: list[Process] = []
    try:
        yield started
    finally:
        for process in started:
            process.kill()


def test_the_robot_and_the_server_close_the_loop_across_a_server_restart(
    tmp_path: Path, processes: list[Process]
) -> None:
    settings = settings_for(tmp_path / "server", worker_poll_seconds=0.1, log_format="json")
    database: Database = migrated(settings)
    team: Team = make_team(database, settings.secret_key.get_secret_value(), n_evaluators=1)
    base = publish(database, team.robot_id, lab_primitive())
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    spool = tmp_path / "robot"
    logs = tmp_path / "logs"

    server = server_process(settings, port, logs / "server-1.log").start()
    processes.append(server)
    wait_ready(url, server)
    agent_argv = [*console_script("courtside-agent"), "run", "--server", url, "--spool", str(spool), "--explore"]
    agent_argv += ["--seed", "5", "--retry-max", "1", "--poll-wait", "1", "--drain-timeout", "30"]
    agent = Process(agent_argv, environment(settings, COURTSIDE_AGENT_TOKEN=team.robot_token), logs / "agent.log")
    processes.append(agent.start())

    # Balls are played and ingested; then the server goes away in the middle of the robot's work.
    wait_for(lambda: count(database, "recordings") >= 1, "a recording ingested", timeout=120)
    assert server.stop() in SERVER_STOPPED

    def kept_while_down() -> bool:
        return bool(spooled(spool)) and any(event["event"] == "server.unreachable" for event in log_events(agent))

    wait_for(kept_while_down, "a ball played and kept in the spool while the server is down", timeout=120)
    assert agent.running()

    server = server_process(settings, port, logs / "server-2.log").start()
    processes.append(server)
    wait_ready(url, server)
    wait_for(lambda: not spooled(spool), "the spool delivered after the restart", timeout=120)

    # An evaluator scores what is there, through the API, from the lab's ground truth.
    to_score = count(database, "strokes", f"WHERE primitive_version_id = {base}")
    assert to_score >= 2
    evaluator = SimulatedEvaluator(
        EvaluatorClient(url, team.evaluator_tokens[0]),
        GroundTruthLedger(spool / "ledger.jsonl"),
        rng=np.random.default_rng(0),
        poll=0.1,
    )
    assert evaluator.run(threading.Event(), strokes=to_score).scored == to_score
    assert count(database, "strokes", "WHERE score_count > 0") == to_score

    # The operator refines the base version from the scores; the worker runs the job; the operator publishes.
    operator = httpx.Client(base_url=f"{url}/api/v1", headers=Team.header(team.operator_token), timeout=30)
    job = operator.post("/jobs/refine", json={"base_version_id": base, "method": "weighted-em", "beta": 1.0}).json()
    finished = wait_for(
        lambda: (reply := operator.get(f"/jobs/{job['id']}").json())["status"] in ("succeeded", "failed") and reply,
        "the refinement job",
        timeout=120,
    )
    assert finished["status"] == "succeeded", finished
    candidate = finished["result"]["version_id"]
    assert finished["result"]["n_strokes"] == to_score
    assert finished["result"]["safety_ok"] is True
    assert operator.post(f"/primitives/{candidate}/approve").status_code == 200
    assert operator.post(f"/primitives/{candidate}/publish").status_code == 200

    # The robot adopts it on its next pull and plays with it (a stroke the controller aborts is refused by the
    # server as unsegmentable and kept in the robot's rejected/ directory; either way it was played with it).
    def played_with_candidate() -> bool:
        return any(e["event"] == "ball.played" and e["version_id"] == candidate for e in log_events(agent))

    wait_for(played_with_candidate, "a ball played with the refined version", timeout=120)
    adoptions = [event for event in log_events(agent) if event["event"] == "primitive.adopted"]
    assert [event["version_id"] for event in adoptions] == [base, candidate]
    assert agent.stop() == 0
    summary = [event for event in log_events(agent) if event["event"] == "agent.stopped"]
    assert len(summary) == 1

    # Exactly once, in order: what the robot played is what the server holds.
    ledger = GroundTruthLedger(spool / "ledger.jsonl")
    ledger.refresh()
    played = ledger.entries()
    assert len(played) == summary[0]["played"] >= 5
    assert spooled(spool) == []
    refused = {sha256_of(path) for path in (spool / "rejected").glob("*.mcap")}
    with database.reading() as session:
        stored = session.execute(sa.select(Recording.sha256, Recording.ball_id).order_by(Recording.id)).all()
        strokes = session.scalar(sa.select(sa.func.count()).select_from(Stroke))
    expected = [(entry.sha256, entry.ball_id) for entry in played if entry.sha256 not in refused]
    assert [tuple(row) for row in stored] == expected
    assert strokes == len(expected)
    assert len(refused) == summary[0]["rejected"]
    assert server.stop() in SERVER_STOPPED
    operator.close()
    database.dispose()
