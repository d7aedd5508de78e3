"""Courts: a ball played on a ``HardwareCourt`` over doubles of a real robot's drivers (none of them the simulator's),
and the simulated lab as a court.

The doubles (``tests/robot_agent/hardware.py``): a clock that only counts, an arm one set point behind, a chair
driving at its speed limit, and a ball machine whose balls fly with ``BallFlight`` and are seen by two noisy, late
cameras.
"""

from __future__ import annotations

import ast
import inspect
import logging
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import robot_agent.court as court_module
from courtside.bags import EVENT_RECORDING, lab_geometry, read_bag, write_bag
from courtside.frames import JOINT_NAMES, Plane
from courtside.kinematics import RobotModel
from courtside.segment import segment_stroke
from robot_agent.controller import ControllerConfig, ControllerState
from robot_agent.court import Court, HardwareCourt, NoBallError, NotReadyError
from robot_agent.interfaces import Arm, BallSensor, Chair, Clock
from robot_agent.sim.court import SimulatedCourt
from robot_agent.sim.world import SimulatedLab
from robot_agent.stroke import EngineeredStroke
from tests.robot_agent import hardware
from tests.robot_agent.hardware import BallMachine, DrivenChair, FollowingArm, ManualClock

PERIOD = 0.002


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return RobotModel.from_urdf()


@pytest.fixture(scope="module")
def stroke(model: RobotModel) -> EngineeredStroke:
    return EngineeredStroke(model)


class Robot:
    """The four driver doubles and a court on them."""

    def __init__(
        self,
        model: RobotModel,
        arm_at: Any,
        *,
        balls: int = 1,
        first: float = 1.5,
        chair_at: float = 0.0,
        chair_speed: float | None = None,
        **court: Any,
    ) -> None:
        self.clock = ManualClock()
        self.arm = FollowingArm(self.clock, arm_at)
        speed = float(model.velocity_limits[0]) if chair_speed is None else chair_speed
        self.chair = DrivenChair(self.clock, speed=speed, position=chair_at)
        self.sensor = BallMachine(self.clock, first=first, balls=balls, rng=np.random.default_rng(3))
        geometry = hardware.lab_geometry()
        self.court = HardwareCourt(
            arm=self.arm,
            chair=self.chair,
            sensor=self.sensor,
            clock=self.clock,
            model=model,
            controller=ControllerConfig(hit_plane=geometry.hit_plane),
            geometry=geometry,
            robot="wam-hw",
            rng=np.random.default_rng(0),
            **court,
        )


def play(robot: Robot, stroke: EngineeredStroke, index: int = 0) -> Any:
    return robot.court.play(
        stroke, index=index, ball_id=f"hw-{index:06d}", primitive_version=4, primitive_checksum="c" * 64
    )


@pytest.fixture(scope="module")
def ball(model: RobotModel, stroke: EngineeredStroke) -> tuple[Robot, Any]:
    """One ball on a court whose arm starts 0.15 rad from the ready pose and whose chair starts 0.4 m from home."""
    robot = Robot(model, np.array(stroke.ready_positions) + 0.15, chair_at=0.4, chair_home=0.0)
    return robot, play(robot, stroke)


# ---------------------------------------------------------------------------------------------------------------


def test_the_doubles_are_the_hardware_interfaces_and_both_courts_are_courts(
    ball: tuple[Robot, Any], stroke: EngineeredStroke
) -> None:
    robot, _ = ball
    assert isinstance(robot.clock, Clock) and isinstance(robot.arm, Arm)
    assert isinstance(robot.chair, Chair) and isinstance(robot.sensor, BallSensor)
    assert isinstance(robot.court, Court)
    assert isinstance(SimulatedCourt(SimulatedLab(seed=0)), Court)


def test_the_court_module_knows_nothing_of_the_simulator() -> None:
    tree = ast.parse(inspect.getsource(court_module))
    imported = {
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module is not None
    } | {alias.name for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    assert imported and not any(name.startswith("robot_agent.sim") for name in imported)


def test_the_controller_tracks_the_ball_strikes_and_the_racket_meets_it(
    ball: tuple[Robot, Any], model: RobotModel
) -> None:
    robot, played = ball
    assert played.truth is None  # a real robot knows no ground truth
    assert (played.n_strikes, played.n_aborts) == (1, 0) and played.n_replans > 10
    assert played.final_state is ControllerState.IDLE
    recording = played.recording()
    transitions = [(e.data["from"], e.data["to"]) for e in recording.events if e.kind == "state"]
    assert transitions == [
        ("idle", "tracking"),
        ("tracking", "conditioning"),
        ("conditioning", "striking"),
        ("striking", "recovering"),
        ("recovering", "idle"),
    ]
    # The measured racket centre is on the ball's true crossing when the ball gets there.
    (launch,) = robot.sensor.launches
    states = recording.joint_states
    at_hit = int(np.argmin(np.abs(states.stamps - launch.crossing.time)))
    racket = model.fk(states.positions[at_hit]).position
    assert np.linalg.norm(racket - launch.crossing.point) < 0.05


def test_the_recording_has_every_topic_and_segments_at_the_true_crossing(
    ball: tuple[Robot, Any], model: RobotModel, tmp_path: Path
) -> None:
    robot, played = ball
    path = write_bag(tmp_path / "ball.mcap", played.recording())
    recording = read_bag(path)
    first = recording.events[0]
    assert first.kind == EVENT_RECORDING
    assert (first.data["robot"], first.data["ball_id"]) == ("wam-hw", "hw-000000")
    assert (first.data["primitive_version"], first.data["primitive_checksum"]) == (4, "c" * 64)
    assert {"state", "prediction", "ik", "strike"} <= {event.kind for event in recording.events}
    assert recording.ground_truth is None
    states = recording.joint_states
    assert states.names == JOINT_NAMES
    assert np.allclose(np.diff(states.stamps), PERIOD)
    assert recording.joint_commands is not None and len(recording.joint_commands) == len(states)
    # Every measurement that arrived while the ball was recorded, and the filter's estimates from them.
    start = first.stamp
    arrived = [m for m in robot.sensor.delivered if m.received > start]
    assert len(recording.measurements) == len(arrived) > 200
    assert set(recording.measurements.cameras) == {"left", "right"}
    assert len(recording.estimates) > 100
    segment = segment_stroke(states, model=model, hit_plane=lab_geometry(recording).hit_plane)
    assert abs(segment.hit_time - robot.sensor.launches[0].crossing.time) < 0.01


def test_the_robot_is_brought_to_its_ready_pose_within_its_limits_before_the_recording(
    ball: tuple[Robot, Any], model: RobotModel, stroke: EngineeredStroke
) -> None:
    robot, played = ball
    start = played.recorder.events[0].stamp
    move = [c for c in robot.arm.commands if c.stamp < start]
    ready = np.array(stroke.ready_positions)
    assert np.allclose(move[0].positions, ready + 0.15)
    assert np.allclose(move[-1].positions, ready, atol=1e-6) and np.allclose(move[-1].velocities, 0.0, atol=1e-3)
    velocities = np.array([c.velocities for c in move])
    scale = ControllerConfig(hit_plane=hardware.lab_geometry().hit_plane).recovery_scale
    assert np.all(np.abs(velocities) <= scale * model.velocity_limits[1:] + 1e-9)
    # The recording opens with the arm at rest at the ready pose and the chair at home.
    states = played.recording().joint_states
    assert np.allclose(states.positions[0], np.concatenate(([0.0], ready)), atol=1e-6)
    assert np.allclose(states.velocities[0], 0.0, atol=1e-3)


def test_a_ball_that_never_comes_is_no_ball_with_the_arm_held_at_the_ready_pose(
    model: RobotModel, stroke: EngineeredStroke
) -> None:
    ready = np.array(stroke.ready_positions)
    robot = Robot(model, ready, balls=0, ball_timeout=0.5)
    with pytest.raises(NoBallError, match=r"^no ball came within 0\.5 s$"):
        play(robot, stroke)
    assert robot.clock.now() == pytest.approx(0.5)
    assert robot.arm.commands and all(np.array_equal(c.positions, ready) for c in robot.arm.commands)
    assert all(np.allclose(c.velocities, 0.0) for c in robot.arm.commands)


def test_a_ball_is_cut_off_at_the_courts_max_duration_after_its_detection(
    model: RobotModel, stroke: EngineeredStroke, caplog: pytest.LogCaptureFixture
) -> None:
    robot = Robot(model, stroke.ready_positions, max_duration=0.1)
    with caplog.at_level(logging.WARNING, logger="robot_agent.court"):
        played = play(robot, stroke)
    assert played.final_state is ControllerState.CONDITIONING and played.n_strikes == 0
    detected = next(e.stamp for e in played.recorder.events if e.kind == "state")
    assert robot.clock.now() == pytest.approx(detected + 0.1 + PERIOD)
    (warning,) = [r for r in caplog.records if r.getMessage() == "court.max_duration"]
    assert warning.state == "conditioning"  # type: ignore[attr-defined]


def test_an_arm_outside_its_limits_or_a_chair_that_does_not_get_home_is_refused_before_the_ball(
    model: RobotModel, stroke: EngineeredStroke
) -> None:
    beyond = np.array(stroke.ready_positions)
    beyond[3] = float(model.upper[4]) + 0.1
    robot = Robot(model, beyond)
    with pytest.raises(NotReadyError, match=r"^the move to the ready pose would violate the joint limits: wam/"):
        play(robot, stroke)
    assert robot.arm.commands == []  # nothing moved

    stuck = Robot(model, stroke.ready_positions, chair_speed=0.0, chair_home=0.5, ready_timeout=1.0)
    message = r"^the chair is not at rest at its home 0\.5 m after 1 s \(at 0\.000 m, 0\.000 m/s\)$"
    with pytest.raises(NotReadyError, match=message):
        play(stuck, stroke)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"geometry_x": 0.6}, r"^the controller's hit plane must be the lab geometry's hit plane$"),
        ({"ball_timeout": 0.0}, r"^ball timeout must be a positive number, got 0\.0$"),
        ({"max_duration": float("inf")}, r"^max duration must be a positive number, got inf$"),
        ({"chair_home": 2.0}, r"^chair home 2\.0 m is outside the rail \[-1\.5, 1\.5\] m$"),
    ],
)
def test_bad_court_settings_are_refused(model: RobotModel, overrides: dict[str, Any], message: str) -> None:
    clock = ManualClock()
    geometry = hardware.lab_geometry()
    controller = ControllerConfig(hit_plane=geometry.hit_plane)
    if "geometry_x" in overrides:
        controller = ControllerConfig(hit_plane=Plane([overrides.pop("geometry_x"), 0.0, 0.0], [1.0, 0.0, 0.0]))
    with pytest.raises(ValueError, match=message):
        HardwareCourt(
            arm=FollowingArm(clock, np.zeros(7)),
            chair=DrivenChair(clock, speed=1.0),
            sensor=BallMachine(clock, first=0.0, balls=0, rng=np.random.default_rng(0)),
            clock=clock,
            model=model,
            controller=controller,
            geometry=geometry,
            robot="wam-hw",
            rng=np.random.default_rng(0),
            **overrides,
        )


def test_the_simulated_court_plays_the_labs_ball_of_the_index_with_its_truth(
    model: RobotModel, stroke: EngineeredStroke
) -> None:
    court = SimulatedCourt(SimulatedLab(model=model, seed=11, robot="wam1"))
    played = court.play(stroke, index=2, ball_id="b-2", primitive_version=None, primitive_checksum=None)
    ball = SimulatedLab(model=model, seed=11, robot="wam1").play(stroke, index=2, ball_id="b-2")
    recording, expected = played.recording(), ball.recorder.recording(ball.ground_truth)
    assert np.array_equal(recording.joint_states.positions, expected.joint_states.positions)
    assert np.array_equal(recording.measurements.positions, expected.measurements.positions)
    assert recording.ground_truth == expected.ground_truth and recording.ground_truth is not None
    assert recording.ground_truth["ball_index"] == 2
    assert played.truth is not None
    assert (played.truth.true_score, played.truth.outcome) == (ball.true_score, ball.outcome.to_dict())
    assert (played.n_strikes, played.n_aborts, played.final_state) == (ball.n_strikes, ball.n_aborts, ball.final_state)
    assert recording.events[0].data["robot"] == "wam1"
