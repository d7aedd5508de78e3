"""The narrow hardware interfaces the stroke controller runs against.

A real robot's drivers implement these four protocols; so does the simulated lab (``robot_agent.sim.world``).
Nothing above them — the controller, the recorder — knows which one is running.

Time is float seconds on the robot's clock (``Clock.now()``). Joint arrays of the arm are (7,) in
``courtside.frames.ARM_JOINT_NAMES`` order, radians and rad/s; the wheelchair is one prismatic joint
(``courtside.frames.CHAIR_JOINT``), metres along the court's y axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside import validation
from courtside.frames import ARM_JOINT_NAMES

if TYPE_CHECKING:
    from robot_agent.ball import BallMeasurement

N_ARM_JOINTS = len(ARM_JOINT_NAMES)


@dataclass(frozen=True, eq=False)
class ArmState:
    """One measured sample of the arm.

    Attributes
    ----------
    stamp : float
        Capture time of the sample, s on the robot's clock.
    positions : array, shape (7,)
        Joint positions, rad, ``ARM_JOINT_NAMES`` order.
    velocities : array, shape (7,)
        Joint velocities, rad/s.
    """

    stamp: float
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp", validation.finite(self.stamp, "arm state stamp"))
        for name in ("positions", "velocities"):
            array = validation.vector(getattr(self, name), f"arm state {name}", N_ARM_JOINTS, read_only=True)
            object.__setattr__(self, name, array)


@dataclass(frozen=True, eq=False)
class ArmCommand:
    """One set point for the arm's joint servos: position, velocity and feed-forward acceleration.

    Attributes
    ----------
    stamp : float
        Time the set point is meant for, s on the robot's clock.
    positions : array, shape (7,)
        Commanded joint positions, rad.
    velocities : array, shape (7,)
        Commanded joint velocities, rad/s.
    accelerations : array, shape (7,)
        Feed-forward joint accelerations, rad/s².
    """

    stamp: float
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    accelerations: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp", validation.finite(self.stamp, "arm command stamp"))
        for name in ("positions", "velocities", "accelerations"):
            array = validation.vector(getattr(self, name), f"arm command {name}", N_ARM_JOINTS, read_only=True)
            object.__setattr__(self, name, array)

    @classmethod
    def hold(cls, stamp: float, positions: ArrayLike) -> ArmCommand:
        """A set point that holds ``positions`` (7,) at rest."""
        zeros = np.zeros(N_ARM_JOINTS)
        return cls(stamp, np.asarray(positions, dtype=float), zeros, zeros)


@dataclass(frozen=True)
class ChairState:
    """One measured sample of the wheelchair: position r along the rail (m, court y) and its velocity (m/s)."""

    stamp: float
    position: float
    velocity: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "stamp", validation.finite(self.stamp, "chair state stamp"))
        object.__setattr__(self, "position", validation.finite(self.position, "chair position"))
        object.__setattr__(self, "velocity", validation.finite(self.velocity, "chair velocity"))


@runtime_checkable
class Arm(Protocol):
    """The 7-DOF arm's joint servos, streamed one set point per control cycle."""

    def read(self) -> ArmState:
        """The newest measured sample (it may be the same sample as the previous call's)."""
        ...

    def command(self, command: ArmCommand) -> None:
        """Send a set point; the servos track the newest one they have received."""
        ...


@runtime_checkable
class Chair(Protocol):
    """The wheelchair's lateral drive. It moves toward the commanded position under its own speed and
    acceleration limits, and stops there."""

    def read(self) -> ChairState:
        """The newest measured sample."""
        ...

    def command(self, target: float) -> None:
        """Drive toward ``target`` (m along the rail); a later command replaces an earlier one."""
        ...


@runtime_checkable
class BallSensor(Protocol):
    """The ball tracking cameras: measurements delivered in order of arrival, each with its own capture stamp."""

    def poll(self) -> Sequence[BallMeasurement]:
        """Every measurement that arrived since the previous call, in order of arrival (capture stamps may be out
        of order across cameras)."""
        ...


@runtime_checkable
class Clock(Protocol):
    """The robot's clock. A real clock sleeps; the simulator's advances its physics."""

    def now(self) -> float:
        """Current time, s."""
        ...

    def sleep_until(self, time: float) -> None:
        """Return once ``now() >= time`` (immediately when that already holds)."""
        ...
