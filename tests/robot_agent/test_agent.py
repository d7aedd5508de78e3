"""The robot agent's loop against a real server app: play, spool, upload, ledger; adoption between balls; refusal
by the robot's own safety gate (logged and recorded in the next recording); waiting while nothing is published; a
withdrawn version; playing on while the server is away and a full spool; the simulated evaluator; and the agent on
a real robot's court (docs/agent.md's example, run on doubles of the drivers)."""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa

from courtside.bags import TOPIC_EVENTS, read_bag
from courtside.kinematics import DEFAULT_URDF, RobotModel
from courtside.primitive import StrokePrimitive
from courtside.promp import ProMP
from robot_agent.agent import EVENT_PRIMITIVE_ADOPTED, EVENT_PRIMITIVE_REFUSED, AgentConfig, local_gate_problem
from robot_agent.cli import simulated_agent
from robot_agent.client import EvaluatorClient, RobotClient
from robot_agent.controller import PrimitiveStroke
from robot_agent.lock import SpoolBusyError, claim_slot
from robot_agent.sim.evaluator import SimulatedEvaluator, outcome_from_dict
from robot_agent.sim.ledger import GroundTruthLedger
from robot_agent.sim.outcome import rubric_score
from robot_agent.state import AgentState
from server import accounts, versions
from server.audit import CLI
from server.db import Database
from server.models import GroundTruth, Stroke
from server.models import Recording as RecordingRow
from tests.e2e.harness import (
    REPO,
    LiveApp,
    faster,
    free_port,
    lab_primitive,
    migrated,
    publish,
    settings_for,
    wait_for,
)
from tests.factories import Team, make_team
from tests.robot_agent.hardware import BallMachine, DrivenChair, FollowingArm, ManualClock, lab_geometry
from tests.server.factories import write_stroke


def _wide_urdf() -> str:
    """The bundled URDF with every arm joint's velocity limit tripled (a server-side copy that is out of date)."""
    text = DEFAULT_URDF.read_text(encoding="utf-8")
    for limit in ("3.5", "6.3", "10.0", "24.0", "19.0", "27.0"):
        text = text.replace(f'velocity="{limit}"', f'velocity="{3 * float(limit)}"')
    return text


@dataclass
class Live:
    database: Database
    url: str
    team: Team
    secret: str
    wide_robot_id: int
    wide_token: str

    def recordings(self, robot_id: int | None = None) -> list[tuple[str | None, str, int | None]]:
        """(ball id, sha256, primitive version id) of the stored recordings, in upload order."""
        statement = (
            sa.select(RecordingRow.ball_id, RecordingRow.sha256, Stroke.primitive_version_id)
            .join(Stroke, Stroke.recording_id == RecordingRow.id)
            .order_by(RecordingRow.id)
        )
        if robot_id is not None:
            statement = statement.where(RecordingRow.robot_id == robot_id)
        with self.database.reading() as session:
            return [tuple(row) for row in session.execute(statement)]  # type: ignore[misc]

    def retire_published(self, robot_id: int) -> None:
        with self.database.transaction() as session:
            current = versions.published(session, robot_id)
            if current is not None:
                versions.retire(session, current.id, actor=CLI)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    settings = settings_for(tmp_path_factory.mktemp("server"), embedded_worker=False)
    database = migrated(settings)
    secret = settings.secret_key.get_secret_value()
    team = make_team(database, secret, n_evaluators=1)
    with database.transaction() as session:
        wide = accounts.create_robot(session, name="wam-wide", urdf=_wide_urdf(), actor=CLI)
        wide_token = accounts.issue_robot_token(session, secret, wide, name="robot", actor=CLI).secret
        wide_id = wide.id
    app = LiveApp(settings, database)
    url = app.start()
    try:
        yield Live(database, url, team, secret, wide_id, wide_token)
    finally:
        app.stop()
        database.dispose()


def config(live: Live, spool: Path, **overrides: object) -> AgentConfig:
    values: dict[str, object] = {
        "server": live.url,
        "token": live.team.robot_token,
        "spool_dir": spool,
        "explore": True,
        "seed": 7,
        "poll_wait": 0.5,
        "retry_cap": 0.5,
        "drain_timeout": 30.0,
    }
    values.update(overrides)
    return AgentConfig(**values)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def played(live: Live, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """Two balls played and delivered by a run of the agent with the robot's published version 1."""
    spool = tmp_path_factory.mktemp("agent")
    version_id = publish(live.database, live.team.robot_id, lab_primitive())
    report = simulated_agent(config(live, spool, balls=2)).run(threading.Event())
    assert (report.played, report.delivered, report.left, report.rejected) == (2, 2, 0, 0)
    assert report.adopted == [version_id]
    return spool, version_id


def recorded_events(path: Path) -> list[tuple[str, dict[str, object]]]:
    return [(event.kind, dict(event.data)) for event in read_bag(path, topics=[TOPIC_EVENTS]).events]


# --- playing -----------------------------------------------------------------------------------------------------


def test_the_agent_plays_spools_delivers_and_keeps_the_truth_in_its_ledger(
    live: Live, played: tuple[Path, int]
) -> None:
    spool, version_id = played
    stored = live.recordings(live.team.robot_id)
    agent_id = AgentState.load(spool / "agent.json").agent_id
    assert len(agent_id) == 8
    assert [(ball, version) for ball, _, version in stored[:2]] == [
        (f"{agent_id}-7-000000", version_id),
        (f"{agent_id}-7-000001", version_id),
    ]
    ledger = GroundTruthLedger(spool / "ledger.jsonl")
    assert ledger.refresh() == 2
    for ball, sha256, _ in stored[:2]:
        assert ball is not None
        entry = ledger.lookup("wam1", ball)
        assert entry is not None and entry.sha256 == sha256 and entry.primitive_version == version_id
        assert rubric_score(outcome_from_dict(entry.outcome)) == entry.true_score
    assert AgentState.load(spool / "agent.json").next_ball == 2
    assert sorted(path.name for path in spool.glob("*.mcap")) == []


def test_a_new_version_is_adopted_between_balls_and_named_in_the_next_recording(
    live: Live, played: tuple[Path, int], tmp_path: Path
) -> None:
    _, first = played
    agent = simulated_agent(config(live, tmp_path / "agent"))
    stop = threading.Event()
    assert agent.identify(stop)
    agent.pull(0.0)
    assert agent.current is not None and agent.current.version_id == first
    second_primitive = faster(lab_primitive(), 1.02)
    second = publish(live.database, live.team.robot_id, second_primitive)
    result = agent.pull(0.0)
    assert result is not None and result.status == "new"
    assert agent.current.version_id == second
    entry = agent.play_one()
    assert entry.primitive_version == second
    recording = next((tmp_path / "agent").glob("*.mcap"))
    events = recorded_events(recording)
    assert events[0][0] == "recording"
    assert events[0][1]["primitive_version"] == second
    assert events[0][1]["primitive_checksum"] == second_primitive.checksum
    adopted = [data for kind, data in events if kind == EVENT_PRIMITIVE_ADOPTED]
    assert adopted == [  # both adoptions since the last ball, in order
        {"version_id": first, "version": 1, "checksum": lab_primitive().checksum, "previous_version_id": None},
        {"version_id": second, "version": 2, "checksum": second_primitive.checksum, "previous_version_id": first},
    ]
    assert agent.pull(0.0).status == "unchanged"  # type: ignore[union-attr]
    agent.uploader.drain_once()
    assert live.recordings(live.team.robot_id)[-1][2] == second


def test_a_version_failing_the_robots_own_safety_gate_is_refused_loudly(
    live: Live, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    base = lab_primitive()
    too_fast = faster(base, 2.0)
    bundled = RobotModel.from_urdf()
    assert local_gate_problem(base, bundled, n_sigma=2.0) is None
    problem = local_gate_problem(too_fast, bundled, n_sigma=2.0)
    assert problem is not None and problem.startswith(
        "the local safety gate (mean ± 2σ inside this robot's limits) fails: "
    )
    wide = RobotModel.from_urdf(_write(tmp_path / "wide.urdf", _wide_urdf()))
    first = publish(live.database, live.wide_robot_id, base, model=wide)
    agent = simulated_agent(config(live, tmp_path / "agent", token=live.wide_token))
    assert agent.identify(threading.Event())
    agent.pull(0.0)
    assert agent.current is not None and agent.current.version_id == first

    refused = publish(live.database, live.wide_robot_id, too_fast, model=wide)  # the server's gate passes it
    with caplog.at_level(logging.ERROR, logger="robot_agent"):
        assert agent.pull(0.0).status == "new"  # type: ignore[union-attr]
    assert agent.current.version_id == first
    errors = [record for record in caplog.records if record.getMessage() == "primitive.refused"]
    assert len(errors) == 1
    assert errors[0].reason == problem  # type: ignore[attr-defined]
    assert agent.pull(0.0).status == "unchanged"  # type: ignore[union-attr]

    agent.play_one()
    events = recorded_events(next((tmp_path / "agent").glob("*.mcap")))
    assert events[0][1]["primitive_version"] == first
    assert [data for kind, data in events if kind == EVENT_PRIMITIVE_REFUSED] == [
        {
            "checksum": too_fast.checksum,
            "reason": problem,
            "kept_version_id": first,
            "version_id": refused,
            "version": 2,
        }
    ]
    assert agent.report.refused == [too_fast.checksum]


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_without_a_published_version_the_agent_waits_says_so_and_starts_once_one_is(
    live: Live, played: tuple[Path, int], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    live.retire_published(live.team.robot_id)
    agent = simulated_agent(config(live, tmp_path / "agent", balls=1, seed=9))
    results = []

    def waiting() -> list[logging.LogRecord]:
        return [r for r in caplog.records if r.getMessage() == "agent.waiting_for_primitive"]

    with caplog.at_level(logging.INFO, logger="robot_agent"):
        runner = threading.Thread(target=lambda: results.append(agent.run(threading.Event())))
        runner.start()
        try:
            said = wait_for(waiting, "the agent to say it waits", timeout=60)
            assert said[0].reason == "no primitive version is published for this robot"  # type: ignore[attr-defined]
            assert agent.report.played == 0
            version_id = publish(live.database, live.team.robot_id, lab_primitive())
        finally:
            runner.join(120)
    assert results[0].played == 1
    assert results[0].adopted == [version_id]


def test_a_withdrawn_version_stops_play(live: Live, played: tuple[Path, int], tmp_path: Path) -> None:
    publish(live.database, live.team.robot_id, faster(lab_primitive(), 1.01))
    agent = simulated_agent(config(live, tmp_path / "agent"))
    assert agent.identify(threading.Event())
    agent.pull(0.0)
    assert agent.current is not None
    live.retire_published(live.team.robot_id)
    assert agent.pull(0.0).status == "none"  # type: ignore[union-attr]
    assert agent.current is None
    assert AgentState.load(tmp_path / "agent" / "agent.json").version is None
    with pytest.raises(RuntimeError, match=r"^play_one needs an adopted primitive and the robot's name$"):
        agent.play_one()


def test_the_agent_plays_on_while_the_server_is_away_pauses_when_its_spool_is_full_and_delivers_later(
    live: Live, played: tuple[Path, int], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    version_id = publish(live.database, live.team.robot_id, faster(lab_primitive(), 1.03))
    spool = tmp_path / "agent"
    agent = simulated_agent(config(live, spool, seed=8))
    assert agent.identify(threading.Event())  # the robot's name and the adopted version are saved in the spool
    agent.pull(0.0)
    assert agent.current is not None and agent.current.version_id == version_id
    with pytest.raises(SpoolBusyError, match=r"^another agent is using .*agent \(it holds .*agent/lock\)$"):
        simulated_agent(config(live, spool, seed=8))
    agent.close()
    before = len(live.recordings())

    away = config(
        live, spool, server=f"http://127.0.0.1:{free_port()}", spool_max_bytes=1, balls=3, seed=8, drain_timeout=0.5
    )
    stop = threading.Event()
    offline = simulated_agent(away)
    with caplog.at_level(logging.INFO, logger="robot_agent"):
        runner = threading.Thread(target=lambda: offline.run(stop))
        runner.start()
        for _ in range(600):
            if any(r.getMessage() == "spool.full" for r in caplog.records):
                break
            stop.wait(0.1)
        stop.set()
        runner.join(60)
    messages = [r.getMessage() for r in caplog.records]
    assert "server.unreachable_at_start" in messages
    assert "spool.full" in messages
    assert offline.report.played == 1  # the spool took one recording, then play paused: nothing dropped
    assert offline.report.left == 1
    assert len(live.recordings()) == before

    back = simulated_agent(config(live, spool, balls=1, seed=8)).run(threading.Event())  # continues with the next ball
    assert (back.played, back.left) == (1, 0)
    delivered = live.recordings()[before:]
    agent_id = AgentState.load(spool / "agent.json").agent_id
    assert [(ball, version) for ball, _, version in delivered] == [
        (f"{agent_id}-8-000000", version_id),
        (f"{agent_id}-8-000001", version_id),
    ]


# --- the simulated evaluator -------------------------------------------------------------------------------------


def test_the_simulated_evaluator_scores_from_the_ledger_and_passes_on_strokes_it_cannot_know(
    live: Live, played: tuple[Path, int], tmp_path: Path
) -> None:
    spool, _ = played
    upload = RobotClient(live.url, live.team.robot_token).upload(write_stroke(tmp_path, np.random.default_rng(1)))
    ledger = GroundTruthLedger(spool / "ledger.jsonl")
    client = EvaluatorClient(live.url, live.team.evaluator_tokens[0])
    evaluator = SimulatedEvaluator(client, ledger, rng=np.random.default_rng(0), confusion=0.0, poll=0.1)
    while evaluator.score_next() is not None:
        pass
    report = evaluator.report
    assert upload.stroke_id in {handled.stroke_id for handled in report.passed}
    assert all(handled.score is None and "is not in the ledger" in handled.reason for handled in report.passed)
    with live.database.reading() as session:
        scored = dict(session.execute(sa.select(Stroke.id, Stroke.score_sum).where(Stroke.score_count > 0)).all())
    assert scored == {handled.stroke_id: handled.true_score for handled in report.scores}
    assert all(handled.score == handled.true_score for handled in report.scores)
    in_ledger = {ball for ball, _, _ in live.recordings(live.team.robot_id)} & {e.ball_id for e in ledger.entries()}
    assert report.scored == len(in_ledger) >= 2


def test_outcomes_rebuilt_from_the_ledger_score_as_recorded(played: tuple[Path, int]) -> None:
    spool, _ = played
    ledger = GroundTruthLedger(spool / "ledger.jsonl")
    ledger.refresh()
    for entry in ledger.entries():
        assert rubric_score(outcome_from_dict(entry.outcome)) == entry.true_score
    with pytest.raises(ValueError, match=r"^not an outcome document: KeyError\('contact'\)$"):
        outcome_from_dict({"miss_distance": 0.0})


def test_bad_agent_settings_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^balls must be a positive integer or None, got 0$"):
        AgentConfig(server="http://x", token="t", spool_dir=tmp_path, balls=0)
    with pytest.raises(ValueError, match=r"^poll_wait must be a positive number, got 0.0$"):
        AgentConfig(server="http://x", token="t", spool_dir=tmp_path, poll_wait=0.0)
    with pytest.raises(ValueError, match=r"^interval must be a non-negative number, got -1.0$"):
        AgentConfig(server="http://x", token="t", spool_dir=tmp_path, interval=-1.0)
    (tmp_path / "agent.json").write_text('{"robot": "wam1"}')
    with pytest.raises(ValueError, match=r"agent.json is not the agent's state file"):
        AgentState.load(tmp_path / "agent.json")


def test_agents_sharing_a_volume_each_claim_a_directory_of_their_own(tmp_path: Path) -> None:
    first, first_slot, first_lock = claim_slot(tmp_path)
    second, second_slot, second_lock = claim_slot(tmp_path)
    assert (first, first_slot) == (tmp_path / "agent-0", 0)
    assert (second, second_slot) == (tmp_path / "agent-1", 1)
    first_lock.release()
    again, slot, lock = claim_slot(tmp_path)  # a restarted agent takes the free slot back, with what it holds
    assert (again, slot) == (tmp_path / "agent-0", 0)
    lock.release()
    second_lock.release()


# --- on a real robot ---------------------------------------------------------------------------------------------


def documented_example() -> str:
    """The code block of docs/agent.md's "On a real robot"."""
    section = (REPO / "docs" / "agent.md").read_text(encoding="utf-8").split("\n## On a real robot\n", 1)[1]
    return section.split("```python\n", 1)[1].split("```", 1)[0]


def test_the_documented_hardware_court_plays_spools_and_uploads_without_a_ledger(
    live: Live, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with live.database.transaction() as session:
        robot = accounts.create_robot(session, name="wam-hw", actor=CLI)
        token = accounts.issue_robot_token(session, live.secret, robot, name="robot", actor=CLI).secret
        robot_id = robot.id
    version_id = publish(live.database, robot_id, lab_primitive())
    model = RobotModel.from_urdf()
    clock = ManualClock()
    spool = tmp_path / "agent"
    drivers = {
        "arm": FollowingArm(clock, PrimitiveStroke(lab_primitive()).ready_positions),
        "chair": DrivenChair(clock, speed=float(model.velocity_limits[0])),
        # The machine's first ball leaves after the court's first 10 s wait for one, the second 4 s later.
        "sensor": BallMachine(clock, first=11.0, period=4.0, balls=2, rng=np.random.default_rng(5)),
        "clock": clock,
    }
    namespace = {
        **drivers,
        "config": config(live, spool, token=token, urdf=DEFAULT_URDF, balls=2, explore=False),
        "geometry": lab_geometry(),
        "stop": threading.Event(),
    }
    with caplog.at_level(logging.INFO, logger="robot_agent"):
        exec(compile(documented_example(), "docs/agent.md", "exec"), namespace)
    report = namespace["report"]
    assert (report.robot, report.played, report.delivered, report.left, report.rejected) == ("wam-hw", 2, 2, 0, 0)
    assert report.adopted == [version_id]
    (none,) = [r for r in caplog.records if r.getMessage() == "ball.none"]
    assert none.reason == "no ball came within 10 s"  # type: ignore[attr-defined]
    agent_id = AgentState.load(spool / "agent.json").agent_id
    stored = live.recordings(robot_id)
    assert [(ball, version) for ball, _, version in stored] == [  # ball 0 never came
        (f"{agent_id}-7-000001", version_id),
        (f"{agent_id}-7-000002", version_id),
    ]
    assert not (spool / "ledger.jsonl").exists()
    with live.database.reading() as session:
        truths = session.scalar(
            sa.select(sa.func.count())
            .select_from(GroundTruth)
            .join(RecordingRow, RecordingRow.id == GroundTruth.recording_id)
            .where(RecordingRow.robot_id == robot_id)
        )
    assert truths == 0


def test_the_local_gate_refuses_a_version_that_cannot_be_aimed_at_the_robots_recent_hits() -> None:
    """A version whose Σ_w has no variance where the robot's recent hit configurations lie cannot bend its stroke to
    them: the robot refuses it, though it passes the band check; the version it plays now reaches them."""
    base = lab_primitive()
    model = RobotModel.from_urdf()
    stroke = PrimitiveStroke(base)
    targets = stroke.hit_seed + np.random.default_rng(4).normal(0.0, 0.02, (12, 7))
    promp = base.promp
    rigid = ProMP(promp.basis_functions, promp.weight_mean, 1e-10 * np.eye(promp.n_weights), promp.noise_cov)
    collapsed = StrokePrimitive(rigid, base.duration, base.hit_phase, base.joint_names)
    assert local_gate_problem(collapsed, model, n_sigma=2.0) is None  # the band check alone passes it
    assert local_gate_problem(base, model, n_sigma=2.0, targets=targets.tolist()) is None
    problem = local_gate_problem(collapsed, model, n_sigma=2.0, targets=targets.tolist(), reference=base)
    assert problem is not None and problem.startswith(
        "it cannot be aimed: conditioned on this robot's 12 most recent hit configurations it reaches 0 inside the "
        "limits, 11 needed"
    )
    # What the robot plays now cannot do better: then nothing more is asked of the new version.
    assert local_gate_problem(collapsed, model, n_sigma=2.0, targets=targets.tolist(), reference=collapsed) is None


def test_the_agent_keeps_the_hit_configurations_it_aimed_at(live: Live, tmp_path: Path) -> None:
    publish(live.database, live.team.robot_id, lab_primitive())
    agent = simulated_agent(config(live, tmp_path / "agent"))
    assert agent.identify(threading.Event())
    agent.pull(0.0)
    for _ in range(2):
        agent.play_one()
    assert 1 <= len(agent.state.targets) <= 2 and all(len(row) == 7 for row in agent.state.targets)
    assert AgentState.load(tmp_path / "agent" / "agent.json").targets == agent.state.targets
