"""Doubles of a real robot's four drivers, none of them the simulator's: a clock that only counts, an arm that is
where it was commanded one control cycle earlier, a chair that drives toward its target at its speed limit, and a
ball machine whose balls fly with ``robot_agent.ball.BallFlight`` and are seen by two noisy, late cameras."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside.bags import LabGeometry, Net, Pillar
from courtside.frames import Plane
from robot_agent.ball import BallFlight, BallMeasurement, PlaneCrossing
from robot_agent.interfaces import ArmCommand, ArmState, ChairState

HIT_PLANE_X = 0.552
CAMERA_PERIOD = 0.01  # s between the frames of one camera (100 Hz)
CAMERA_LATENCY = 0.015  # s from capture to arrival
CAMERA_SIGMA = 0.004  # m, per axis


def lab_geometry() -> LabGeometry:
    """The lab as measured: the hit plane at x = 0.552 m, the net 6 m ahead, the pillar on the right."""
    return LabGeometry(
        hit_plane=Plane([HIT_PLANE_X, 0.0, 0.0], [1.0, 0.0, 0.0]),
        net=Net(x=6.0, height=0.914, y_min=-5.0, y_max=5.0),
        pillar=Pillar(position=np.array([5.0, -2.5]), radius=0.3, height=3.0),
    )


class ManualClock:
    """A ``Clock`` whose ``sleep_until`` jumps to the time asked for."""

    def __init__(self, start: float = 0.0) -> None:
        self.time = float(start)

    def now(self) -> float:
        return self.time

    def sleep_until(self, time: float) -> None:
        self.time = max(self.time, float(time))


class FollowingArm:
    """An ``Arm`` whose measured sample is the set point it received before the newest one."""

    def __init__(self, clock: ManualClock, positions: ArrayLike) -> None:
        self.clock = clock
        self.commands: list[ArmCommand] = []
        self._measured = ArmCommand.hold(clock.now(), positions)
        self._newest = self._measured

    def read(self) -> ArmState:
        return ArmState(self.clock.now(), self._measured.positions, self._measured.velocities)

    def command(self, command: ArmCommand) -> None:
        self.commands.append(command)
        self._measured, self._newest = self._newest, command


class DrivenChair:
    """A ``Chair`` that drives toward its newest target at ``speed`` (m/s) and stops there."""

    def __init__(self, clock: ManualClock, *, speed: float, position: float = 0.0) -> None:
        self.clock = clock
        self.speed = speed
        self.position = float(position)
        self.velocity = 0.0
        self.target = self.position
        self._time = clock.now()

    def _advance(self) -> None:
        now = self.clock.now()
        dt = now - self._time
        if dt > 0.0:
            step = float(np.clip(self.target - self.position, -self.speed * dt, self.speed * dt))
            self.position += step
            self.velocity = step / dt
            self._time = now

    def read(self) -> ChairState:
        self._advance()
        return ChairState(self.clock.now(), self.position, self.velocity)

    def command(self, target: float) -> None:
        self._advance()
        self.target = float(target)


@dataclass(frozen=True)
class Launch:
    """One ball of the machine: when it leaves, and where and when it crosses the hit plane."""

    time: float
    crossing: PlaneCrossing


class BallMachine:
    """A ``BallSensor``: a ball launched every ``period`` s from ``first`` on, ``balls`` of them, each aimed at a
    point of the hit plane drawn from ``rng`` (y in [-0.9, -0.6] m, 0.8 to 0.95 m high: the forehand of a chair at
    the rail's centre), flown with ``BallFlight`` and measured by two cameras at 100 Hz."""

    def __init__(
        self,
        clock: ManualClock,
        *,
        first: float,
        period: float = 4.0,
        balls: int = 1,
        rng: np.random.Generator,
    ) -> None:
        self.clock = clock
        self.launches: list[Launch] = []
        self.delivered: list[BallMeasurement] = []
        self._pending: list[BallMeasurement] = []
        flight = BallFlight()
        plane = lab_geometry().hit_plane
        for k in range(balls):
            launch = first + k * period
            state = np.array([6.0, rng.uniform(-0.9, -0.6), 1.3, -7.0, 0.0, 3.0])
            crossing = flight.crossing(state, launch, plane)
            assert crossing is not None
            state[2] += rng.uniform(0.8, 0.95) - crossing.point[2]
            crossing = flight.crossing(state, launch, plane)
            assert crossing is not None
            self.launches.append(Launch(launch, crossing))
            # The two cameras take their frames in turn, half a period apart.
            times, states = flight.simulate(state, launch, crossing.time + 0.3, 0.5 * CAMERA_PERIOD)
            for camera, frames in (("left", slice(0, None, 2)), ("right", slice(1, None, 2))):
                self._pending.extend(_measurements(camera, times[frames], states[frames, :3], rng))
        self._pending.sort(key=lambda m: m.received)

    def poll(self) -> list[BallMeasurement]:
        now = self.clock.now()
        arrived = 0
        while arrived < len(self._pending) and self._pending[arrived].received <= now:
            arrived += 1
        out, self._pending = self._pending[:arrived], self._pending[arrived:]
        self.delivered.extend(out)
        return out


def _measurements(
    camera: str, times: NDArray[np.float64], positions: NDArray[np.float64], rng: np.random.Generator
) -> list[BallMeasurement]:
    noisy = positions + rng.normal(0.0, CAMERA_SIGMA, positions.shape)
    return [
        BallMeasurement(
            stamp=float(t),
            camera=camera,
            position=p,
            covariance=CAMERA_SIGMA**2 * np.eye(3),
            received=float(t) + CAMERA_LATENCY,
        )
        for t, p in zip(times, noisy, strict=True)
    ]
