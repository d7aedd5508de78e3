"""Test data for the server: real recordings (written with ``courtside.bags``) and fitted primitives.

A synthetic stroke is a minimum-jerk swing of the 7 arm joints through :data:`NOMINAL_HIT_CONFIGURATION`, sampled
at 250 Hz between two rests, with the chair standing at ``r``. The hit plane is vertical through the racket
centre at the hit sample, facing along the racket's horizontal velocity, so segmentation finds exactly one
crossing. Variation comes from an explicit ``rng``. Users, robots and published versions come from
:mod:`tests.factories`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from courtside.bags import (
    BallEstimateSeries,
    BallMeasurementSeries,
    JointStateSeries,
    LabGeometry,
    Net,
    Pillar,
    Recording,
    StrokeEvent,
    recording_event,
    write_bag,
)
from courtside.frames import JOINT_NAMES, Plane
from courtside.kinematics import NOMINAL_HIT_CONFIGURATION, RobotModel
from courtside.primitive import StrokePrimitive
from courtside.refinement import Demonstration, fit_primitive

RATE = 250.0
SWING = np.array([0.42, 0.245, 0.175, -0.315, 0.105, 0.21, 0.175])
"""Swing amplitude of each arm joint over the stroke, rad: small enough that a primitive fitted to a few such strokes
can be aimed at their hit configurations within the arm's acceleration limits (the refinement gate checks it)."""
T0 = 1_750_000_000.0
"""Wall-clock start of synthetic recordings, s."""

_MODEL: RobotModel | None = None


def model() -> RobotModel:
    global _MODEL
    if _MODEL is None:
        _MODEL = RobotModel.from_urdf()
    return _MODEL


@dataclass(frozen=True)
class SyntheticStroke:
    recording: Recording
    hit_phase: float
    hit_plane: Plane


def _min_jerk(s: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    s = np.clip(s, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5, 30 * s**2 - 60 * s**3 + 30 * s**4


def synthetic_stroke(
    rng: np.random.Generator,
    *,
    robot: str = "wam1",
    version_id: int | None = None,
    checksum: str | None = None,
    ball_id: str | None = None,
    score: float | None = None,
    t0: float = T0,
    stroke_duration: float | None = None,
    hit_fraction: float | None = None,
    weight_deviation: tuple[float, ...] | None = None,
    search_sample: tuple[float, ...] | None = None,
    aim: tuple[tuple[str, float], ...] | None = None,
) -> SyntheticStroke:
    """One recording of a stroke (joint states, commands, ball, events, ground truth); with ``weight_deviation``
    its ``strike`` event records that exploration (the sampled weights minus the conditioned mean's), with
    ``search_sample`` the θ it played from its version's search distribution and with ``aim`` the aim parameters
    it was played with (name, value pairs)."""
    duration = stroke_duration if stroke_duration is not None else float(rng.uniform(0.5, 0.7))
    fraction = hit_fraction if hit_fraction is not None else float(rng.uniform(0.45, 0.6))
    rest = 0.4
    times = t0 + np.arange(0.0, 2 * rest + duration, 1.0 / RATE)
    s = (times - t0 - rest) / duration
    progress, rate = _min_jerk(s)
    swing = SWING * (1.0 + 0.1 * rng.standard_normal(7))
    hit_progress, _ = _min_jerk(np.array([fraction]))
    arm = NOMINAL_HIT_CONFIGURATION[1:] + (progress[:, None] - hit_progress[0]) * swing
    arm_velocity = rate[:, None] * swing / duration
    chair = np.full(len(times), float(rng.uniform(-0.2, 0.2)))
    positions = np.column_stack([chair, arm])
    velocities = np.column_stack([np.zeros(len(times)), arm_velocity])
    poses = model().fk_trajectory(positions).positions
    hit_index = int(np.argmin(np.abs(times - (t0 + rest + fraction * duration))))
    direction = poses[hit_index + 1] - poses[hit_index - 1]
    direction[2] = 0.0
    plane = Plane(poses[hit_index], direction)
    noise = rng.normal(0.0, 1e-4, positions.shape)
    states = JointStateSeries(times, JOINT_NAMES, positions + noise, velocities + rng.normal(0, 1e-3, positions.shape))
    commands = JointStateSeries(times, JOINT_NAMES, positions, velocities)
    ball_times = t0 + np.linspace(0.0, rest + fraction * duration, 40)
    ball = np.column_stack([8.0 - 12.0 * (ball_times - t0), np.full(40, poses[hit_index, 1]), np.full(40, 0.9)])
    measurements = BallMeasurementSeries(ball_times, tuple("cam0" if i % 2 else "cam1" for i in range(40)), ball)
    estimates = BallEstimateSeries(
        ball_times, ball, np.tile([-12.0, 0.0, 0.0], (40, 1)), np.tile(np.eye(6) * 1e-4, (40, 1, 1))
    )
    geometry = LabGeometry(plane, Net(4.0, 0.914, -3.0, 3.0), Pillar(np.array([6.0, -2.0]), 0.1, 1.5))
    events: tuple[StrokeEvent, ...] = (
        recording_event(
            t0,
            robot=robot,
            ball_id=ball_id or f"ball-{int(rng.integers(1_000_000_000))}",
            primitive_version=version_id,
            primitive_checksum=checksum,
            geometry=geometry,
        ),
        StrokeEvent(t0 + rest, "state", {"state": "STRIKING"}),
    )
    if weight_deviation is not None or search_sample is not None or aim is not None:
        strike: dict[str, Any] = {"start_time": t0 + rest, "duration": duration, "sampled": True}
        if weight_deviation is not None:
            strike["weight_deviation"] = list(weight_deviation)
        if search_sample is not None:
            strike["search_sample"] = list(search_sample)
        if aim is not None:
            strike["aim"] = dict(aim)
        events += (StrokeEvent(t0 + rest, "strike", strike),)
    truth: dict[str, Any] = {"score": score if score is not None else 0.5, "miss_distance": 0.0}
    recording = Recording(states, commands, measurements, estimates, events, truth)
    return SyntheticStroke(recording, fraction, plane)


def write_stroke(directory: Path, rng: np.random.Generator, *, storage: str = "mcap", **kwargs: Any) -> Path:
    """Write a synthetic stroke as a bag in ``directory``; returns its path."""
    suffix = {"mcap": ".mcap", "sqlite3": ".db3", "ros1": ".bag"}[storage]
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"stroke-{int(rng.integers(1 << 62)):x}{suffix}"
    return write_bag(path, synthetic_stroke(rng, **kwargs).recording, storage=storage)  # type: ignore[arg-type]


def base_primitive(rng: np.random.Generator, *, n_demos: int = 8, n_basis: int = 8) -> StrokePrimitive:
    """A primitive fitted to synthetic demonstrations (times relative to each stroke's start)."""
    demos = []
    for _ in range(n_demos):
        duration = float(rng.uniform(0.5, 0.7))
        times = np.arange(0.0, duration, 1.0 / RATE)
        progress, _ = _min_jerk(times / duration)
        swing = SWING * (1.0 + 0.1 * rng.standard_normal(7))
        arm = NOMINAL_HIT_CONFIGURATION[1:] + (progress[:, None] - 0.5) * swing
        demos.append(Demonstration(times, arm + rng.normal(0, 1e-3, arm.shape), float(rng.uniform(0.45, 0.6))))
    primitive, _ = fit_primitive(demos, n_basis=n_basis, max_iter=30)
    return primitive
