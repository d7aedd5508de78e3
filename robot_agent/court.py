"""Where the robot plays its balls: one ball per call, with its recording and what the controller did.

The agent plays every ball through a :class:`Court`. :class:`HardwareCourt` is the court of a real robot: it runs
the ordinary :class:`robot_agent.controller.StrokeController` against the robot's drivers (the four interfaces of
``robot_agent.interfaces``) in the robot's own time, and records through the ordinary
:class:`robot_agent.recorder.Recorder`. The simulated lab is a court too (``robot_agent.sim.court``); only it
knows what really happened to a ball (:class:`SimulationTruth`), which a real robot never does.

One ball on a :class:`HardwareCourt`:

1. **Get ready.** The arm moves from where it is to the stroke's ready pose at rest — a rest-to-rest quintic at
   ``recovery_scale`` of the limits, checked against the joint limits before its first set point — and the chair
   drives to its home when one is set; the court waits until both are measured at rest there. Measurements that
   arrived before the ball's recording are dropped.
2. **Wait for the ball.** The controller runs from its IDLE state, one cycle every control period on the clock's
   grid, and everything it sees is recorded from here on. A ball it has not detected within ``ball_timeout`` is a
   :class:`NoBallError`; the recording is discarded.
3. **Play it.** The controller tracks, aims and strikes; the ball is over when the controller is back in IDLE (or
   STOPPED, after a refused stroke) — or ``max_duration`` after the detection at the latest.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from courtside import validation
from courtside.frames import ARM_JOINT_NAMES
from courtside.kinematics import RobotModel
from courtside.safety import check_trajectory
from robot_agent.ball import BallFlight
from robot_agent.controller import (
    ControllerConfig,
    ControllerState,
    JointTrajectory,
    Stroke,
    StrokeController,
    move_to_rest,
)
from robot_agent.ekf import BallEKF
from robot_agent.interfaces import Arm, ArmState, BallSensor, Chair, Clock
from robot_agent.recorder import Recorder

if TYPE_CHECKING:
    from courtside.bags import LabGeometry, Recording

logger = logging.getLogger(__name__)

_SETTLED = (ControllerState.IDLE, ControllerState.STOPPED)
# The arm counts as waiting at the ready pose within a few mrad of it and nearly at rest: the servos' own tracking
# error, so that a ball right after the previous one's recovery costs no extra move.
_READY_POSITION_TOLERANCE = 0.005  # rad
_READY_VELOCITY_TOLERANCE = 0.05  # rad/s
_HOME_POSITION_TOLERANCE = 0.01  # m
_HOME_VELOCITY_TOLERANCE = 0.01  # m/s


class NoBallError(RuntimeError):
    """No ball came within the court's ``ball_timeout``: nothing was played and nothing is recorded."""


class NotReadyError(RuntimeError):
    """The robot could not be brought to the stroke's ready pose (and its chair home): a person must look."""


@dataclass(frozen=True)
class SimulationTruth:
    """What only a simulator knows about a ball.

    Attributes
    ----------
    true_score : float
        The rubric level of the ball's outcome.
    outcome : mapping
        The outcome, ``robot_agent.sim.outcome.Outcome.to_dict()``.
    ground_truth : mapping
        The ``/sim/ground_truth`` document the recording carries.
    """

    true_score: float
    outcome: Mapping[str, Any]
    ground_truth: Mapping[str, Any]


@dataclass(frozen=True, eq=False)
class PlayedStroke:
    """One ball played on a court.

    Attributes
    ----------
    ball_id : str
    recorder : Recorder
        Everything the controller saw and did; events may still be added before :meth:`recording`.
    final_state : ControllerState
        The controller's state when the ball was over.
    n_replans, n_strikes, n_aborts : int
        Plans made, strokes started and strokes (or recoveries) refused by the limit check.
    truth : SimulationTruth or None
        The simulator's truth about the ball; None on a real robot.
    """

    ball_id: str
    recorder: Recorder
    final_state: ControllerState
    n_replans: int
    n_strikes: int
    n_aborts: int
    truth: SimulationTruth | None = None

    def recording(self) -> Recording:
        """The ball's recording, with the ``/sim/ground_truth`` document when there is a truth."""
        return self.recorder.recording(None if self.truth is None else self.truth.ground_truth)


@runtime_checkable
class Court(Protocol):
    """Where the robot plays balls, one at a time."""

    def play(
        self,
        stroke: Stroke,
        *,
        index: int,
        ball_id: str,
        primitive_version: str | int | None,
        primitive_checksum: str | None,
    ) -> PlayedStroke:
        """Play one ball with ``stroke`` and return its recording and what the controller did.

        Parameters
        ----------
        stroke : Stroke
            What to play.
        index : int
            The agent's count of balls, from 0 (in simulation it selects the ball's random streams).
        ball_id : str
            The ball's id in its recording.
        primitive_version, primitive_checksum
            The version played, as the recording names it.

        Raises
        ------
        NoBallError
            When no ball came (a real court waits for one only so long).
        """
        ...


CourtFactory = Callable[[str], Court]
"""Builds the court of the robot with the given name (the name every recording carries)."""


class HardwareCourt:
    """The court of a real robot: the stroke controller on the robot's drivers, in the robot's time.

    Parameters
    ----------
    arm, chair, sensor, clock
        The robot's drivers (``robot_agent.interfaces``). The clock is the one the drivers stamp with.
    model : RobotModel
        Kinematics and limits of the robot (its own URDF).
    controller : ControllerConfig
        The stroke controller's constants; its hit plane must be the lab's (``geometry.hit_plane``).
    geometry : courtside.bags.LabGeometry
        The lab as measured: hit plane, net and pillar. Every recording carries it; the server segments the stroke
        and draws its replay with it.
    robot : str
        The robot's name, written into every recording.
    rng : numpy.random.Generator
        Source of the exploration samples.
    flight : BallFlight, optional
        The ball model of the EKF (default: the nominal ball, ``BallFlight()``).
    ball_timeout : float
        How long one :meth:`play` waits for the controller to detect a ball, s.
    max_duration : float
        Longest play of one ball from its detection, s.
    chair_home : float or None
        Where the chair is driven before each ball, m along the rail (None: it stays where the last ball left it).
    ready_timeout : float
        Longest wait, after the arm's move to the ready pose, for the arm to rest there and the chair at home, s.
    """

    def __init__(
        self,
        *,
        arm: Arm,
        chair: Chair,
        sensor: BallSensor,
        clock: Clock,
        model: RobotModel,
        controller: ControllerConfig,
        geometry: LabGeometry,
        robot: str,
        rng: np.random.Generator,
        flight: BallFlight | None = None,
        ball_timeout: float = 10.0,
        max_duration: float = 6.0,
        chair_home: float | None = None,
        ready_timeout: float = 10.0,
    ) -> None:
        plane, lab_plane = controller.hit_plane, geometry.hit_plane
        if not (
            np.allclose(plane.normal, lab_plane.normal, atol=1e-9)
            and abs(float(plane.signed_distance(lab_plane.point))) <= 1e-9
        ):
            raise ValueError("the controller's hit plane must be the lab geometry's hit plane")
        if chair_home is not None:
            rail = (float(model.lower[0]), float(model.upper[0]))
            if not (math.isfinite(chair_home) and rail[0] <= chair_home <= rail[1]):
                raise ValueError(f"chair home {chair_home!r} m is outside the rail [{rail[0]:g}, {rail[1]:g}] m")
        self.arm, self.chair, self.sensor, self.clock = arm, chair, sensor, clock
        self.model = model
        self.controller_config = controller
        self.geometry = geometry
        self.robot = robot
        self.rng = rng
        self.flight = BallFlight() if flight is None else flight
        self.ball_timeout = validation.positive(ball_timeout, "ball timeout")
        self.max_duration = validation.positive(max_duration, "max duration")
        self.chair_home = None if chair_home is None else float(chair_home)
        self.ready_timeout = validation.positive(ready_timeout, "ready timeout")

    def play(
        self,
        stroke: Stroke,
        *,
        index: int,
        ball_id: str,
        primitive_version: str | int | None,
        primitive_checksum: str | None,
    ) -> PlayedStroke:
        """Get ready, wait for a ball and play it with ``stroke`` (the module docstring); ``index`` is only logged.

        Raises
        ------
        NoBallError
            When the controller detected no ball within ``ball_timeout``.
        NotReadyError
            When the move to the ready pose would leave the joint limits, or the arm does not come to rest there
            or the chair at home within ``ready_timeout``.
        """
        self._get_ready(stroke)
        clock = self.clock
        period = self.controller_config.control_period
        start = clock.now()
        recorder = Recorder(
            robot=self.robot,
            ball_id=ball_id,
            primitive_version=primitive_version,
            primitive_checksum=primitive_checksum,
            geometry=self.geometry,
            start=start,
        )
        controller = StrokeController(
            arm=self.arm,
            chair=self.chair,
            sensor=self.sensor,
            clock=clock,
            model=self.model,
            stroke=stroke,
            ekf=BallEKF(self.flight),
            config=self.controller_config,
            rng=self.rng,
            log=recorder,
        )
        detected: float | None = None
        cycle = 0
        while True:
            controller.step()
            cycle += 1
            clock.sleep_until(start + cycle * period)  # the clock's grid: a late cycle does not shift the rest
            now = clock.now()
            if detected is None:
                if controller.state is not ControllerState.IDLE:
                    detected = now
                elif now - start >= self.ball_timeout:
                    raise NoBallError(f"no ball came within {self.ball_timeout:g} s")
            elif controller.state in _SETTLED:
                break
            elif now - detected >= self.max_duration:
                logger.warning(
                    "court.max_duration",
                    extra={"ball_id": ball_id, "state": controller.state.value, "max_duration": self.max_duration},
                )
                break
        logger.debug("court.played", extra={"ball_id": ball_id, "index": index, "state": controller.state.value})
        return PlayedStroke(
            ball_id=ball_id,
            recorder=recorder,
            final_state=controller.state,
            n_replans=controller.n_replans,
            n_strikes=controller.n_strikes,
            n_aborts=controller.n_aborts,
        )

    # -- getting ready -----------------------------------------------------------------------------------------

    def _get_ready(self, stroke: Stroke) -> None:
        """Bring the arm to rest at the stroke's ready pose and the chair home (when set), as measured, then drop
        what the sensor delivered meanwhile."""
        ready = np.array(stroke.ready_positions, dtype=float)
        move = self._move_to(self.arm.read(), ready)
        if move is not None or self.chair_home is not None:
            clock = self.clock
            period = self.controller_config.control_period
            start = clock.now()
            deadline = start + (0.0 if move is None else move.duration) + self.ready_timeout
            cycle = 0
            while True:
                now = clock.now()
                if move is not None:
                    self.arm.command(move.trajectory.command_at(now))
                if self.chair_home is not None:
                    self.chair.command(self.chair_home)
                arm_ready = move is None or (now >= move.trajectory.end - 1e-9 and _at_rest(self.arm.read(), ready))
                chair_ready = self._chair_at_home()
                if arm_ready and chair_ready:
                    break
                if now >= deadline:
                    raise NotReadyError(self._not_ready(arm_ready, ready))
                cycle += 1
                clock.sleep_until(start + cycle * period)
        self.sensor.poll()  # measurements from before this ball's recording (the last ball's return, say)

    def _chair_at_home(self) -> bool:
        if self.chair_home is None:
            return True
        chair = self.chair.read()
        return (
            abs(chair.position - self.chair_home) <= _HOME_POSITION_TOLERANCE
            and abs(chair.velocity) <= _HOME_VELOCITY_TOLERANCE
        )

    def _not_ready(self, arm_ready: bool, ready: NDArray[np.float64]) -> str:
        if not arm_ready:
            arm = self.arm.read()
            return (
                f"the arm is not at rest at the ready pose {self.ready_timeout:g} s after its move (up to "
                f"{np.max(np.abs(arm.positions - ready)):.3g} rad from it, at up to "
                f"{np.max(np.abs(arm.velocities)):.3g} rad/s)"
            )
        chair = self.chair.read()
        return (
            f"the chair is not at rest at its home {self.chair_home:g} m after {self.ready_timeout:g} s "
            f"(at {chair.position:.3f} m, {chair.velocity:.3f} m/s)"
        )

    def _move_to(self, state: ArmState, goal: NDArray[np.float64]) -> _Move | None:
        """The checked rest-to-rest move from the measured ``state`` to ``goal`` (7,), or None when the arm is
        already there at rest."""
        if _at_rest(state, goal):
            return None
        arm = self.model.limits(ARM_JOINT_NAMES)
        velocity_limits, acceleration_limits = arm.velocity, arm.acceleration
        trajectory = move_to_rest(  # as the controller's recovery
            state.positions,
            state.velocities,
            goal,
            self.clock.now(),
            config=self.controller_config,
            velocity_limits=velocity_limits,
            acceleration_limits=acceleration_limits,
        )
        report = check_trajectory(
            trajectory.times,
            trajectory.positions,
            lower=arm.lower,
            upper=arm.upper,
            velocity_limits=velocity_limits,
            acceleration_limits=acceleration_limits,
            velocities=trajectory.velocities,
        )
        if not report.ok:
            worst = "; ".join(f"{v.joint} {v.quantity} {v.value:.3g} beyond {v.limit:.3g}" for v in report.violations)
            raise NotReadyError(f"the move to the ready pose would violate the joint limits: {worst}")
        return _Move(trajectory, trajectory.end - trajectory.start)


def _at_rest(state: ArmState, goal: NDArray[np.float64]) -> bool:
    return bool(
        np.max(np.abs(goal - state.positions)) <= _READY_POSITION_TOLERANCE
        and np.max(np.abs(state.velocities)) <= _READY_VELOCITY_TOLERANCE
    )


@dataclass(frozen=True, eq=False)
class _Move:
    trajectory: JointTrajectory
    duration: float
