"""The safety gate: the server runs it before publishing, the robot before adopting, the controller before moving.

Three checks:

- :func:`check_primitive` — docs/design.md §6.3: the mean and the ±n_sigma trajectories of a stroke primitive, positions
  and velocities at the primitive's duration, stay inside the joint position and velocity limits. The band at each
  phase is mean ± n_sigma · (per-joint marginal standard deviation of the movement Φ_t w).
- :func:`check_trajectory` — a commanded joint trajectory, before any motion: positions, velocities (given, or by
  finite differences) and accelerations (finite differences of the velocities) against the limits.
- :func:`check_conditioning` — whether the primitive can still be aimed: conditioned at the hit phase on each of a
  set of hit configurations (those its strokes reached), the conditioned mean stroke passes through the target
  (within a tolerance) and passes :func:`check_trajectory`, acceleration included. A primitive whose weight
  covariance has collapsed onto a few directions passes the band check and yet cannot reach a new hit configuration,
  or reaches it only with accelerations no arm has; the controller would refuse or miss every such stroke. The
  refinement gate runs it when given acceleration limits (:func:`courtside.refinement.refine_primitive`).

A NaN or infinite value is always a violation, never a pass, and so is whatever the gate cannot evaluate in finite
arithmetic (a band whose variance overflows, a duration whose square overflows or underflows). Limits come in as
arrays (the robot model lives in ``courtside.kinematics``; ``RobotModel.limits(names)`` gives them for the joints
named, in that order).
"""

from __future__ import annotations

import functools
import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside.frames import ARM_JOINT_NAMES, JOINT_NAMES
from courtside.primitive import StrokePrimitive
from courtside.promp import validation

logger = logging.getLogger(__name__)

Quantity = Literal["position", "velocity", "acceleration"]
DEFAULT_MIN_FEASIBLE = 0.9
"""Fraction of the hit configurations a new version must reach inside the limits (:func:`check_conditioning`)."""
DEFAULT_REACH_TOLERANCE = 0.01
"""How far a conditioned stroke may pass from its hit configuration, rad (about 1 cm at the racket per joint)."""


def _json_number(value: float) -> float | None:
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class Violation:
    """The worst excess of one joint's quantity over one of its limits.

    Attributes
    ----------
    joint : str
    quantity : "position", "velocity" or "acceleration"
    phase : float
        Phase in [0, 1] of the worst sample (the first non-finite one, if any).
    value : float
        The offending value there (rad, rad/s or rad/s²; for a primitive, the edge of the ±n_sigma band);
        NaN or ±inf for a non-finite sample.
    limit : float
        The limit it breaks: the lower or upper position limit, or ∓/± the velocity or acceleration limit.
    """

    joint: str
    quantity: Quantity
    phase: float
    value: float
    limit: float

    def to_dict(self) -> dict[str, Any]:
        """JSON values; a non-finite ``value`` becomes None."""
        return {
            "joint": self.joint,
            "quantity": self.quantity,
            "phase": self.phase,
            "value": _json_number(self.value),
            "limit": self.limit,
        }


@dataclass(frozen=True)
class JointMargin:
    """How close a joint comes to its limits: the smallest (limit − value) over the trajectory, per quantity.

    Negative when a limit is broken, −inf for a non-finite sample; ``acceleration`` is None when not checked.
    Units rad, rad/s, rad/s².
    """

    joint: str
    position: float
    velocity: float
    acceleration: float | None = None

    def to_dict(self) -> dict[str, float | None]:
        """The margins as a JSON object; ``acceleration`` only when it was checked."""
        values = {"position": self.position, "velocity": self.velocity}
        if self.acceleration is not None:
            values["acceleration"] = self.acceleration
        return {key: _json_number(value) for key, value in values.items()}


@dataclass(frozen=True)
class SafetyReport:
    """The gate's verdict.

    Attributes
    ----------
    ok : bool
        True when there is no violation.
    violations : tuple of Violation
        At most one per joint, quantity and side (lower/upper), at the worst sample.
    n_sigma : float
        Width of the checked band in standard deviations (0 for a commanded trajectory).
    n_steps : int
        Samples checked.
    margins : tuple of JointMargin
        One per joint, in joint order.
    """

    ok: bool
    violations: tuple[Violation, ...]
    n_sigma: float
    n_steps: int
    margins: tuple[JointMargin, ...]
    conditioning: ConditioningReport | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON values (non-finite numbers become None), as the server stores and the API returns them."""
        data = {
            "ok": self.ok,
            "n_sigma": self.n_sigma,
            "n_steps": self.n_steps,
            "violations": [violation.to_dict() for violation in self.violations],
            "margins": {margin.joint: margin.to_dict() for margin in self.margins},
        }
        if self.conditioning is not None:
            data["conditioning"] = self.conditioning.to_dict()
        return data

    def with_conditioning(self, conditioning: ConditioningReport) -> SafetyReport:
        """The report with a conditioning check added: ok only when both pass."""
        return SafetyReport(
            self.ok and conditioning.ok, self.violations, self.n_sigma, self.n_steps, self.margins, conditioning
        )


@dataclass(frozen=True)
class ConditioningReport:
    """Whether a primitive can still be aimed at the hit configurations it is expected to reach.

    Attributes
    ----------
    ok : bool
        ``n_feasible >= required``.
    n_targets : int
        Hit configurations tried.
    n_feasible : int
        Those whose conditioned mean stroke is inside every limit.
    required : int
        How many must be.
    violations : tuple of Violation
        The limit violations of the worst target (the one with the most), empty when none has any.
    max_reach_error : float
        The largest distance, over targets and joints, between a target and the conditioned mean stroke at the hit
        phase, rad (a covariance with no variance where the target lies cannot bend the stroke to it).
    """

    ok: bool
    n_targets: int
    n_feasible: int
    required: int
    violations: tuple[Violation, ...]
    max_reach_error: float = 0.0

    @property
    def feasible_fraction(self) -> float:
        """Share of the targets the candidate reaches inside every limit; 1 with no target."""
        return self.n_feasible / self.n_targets if self.n_targets else 1.0

    def to_dict(self) -> dict[str, Any]:
        """The report as a JSON object."""
        return {
            "ok": self.ok,
            "n_targets": self.n_targets,
            "n_feasible": self.n_feasible,
            "required": self.required,
            "violations": [violation.to_dict() for violation in self.violations],
            "max_reach_error": _json_number(self.max_reach_error),
        }


def check_primitive(
    primitive: StrokePrimitive,
    *,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    n_sigma: float = 2.0,
    n_steps: int = 200,
) -> SafetyReport:
    """Check a primitive's mean and ±n_sigma position and velocity bands against joint limits.

    Parameters
    ----------
    primitive : StrokePrimitive
    lower, upper : arrays, shape (n_dofs,)
        Position limits, rad, lower < upper, in ``primitive.joint_names`` order.
    velocity_limits : array, shape (n_dofs,)
        Speed limits, rad/s, > 0 (|velocity| must stay within).
    n_sigma : float
        Band half-width in marginal standard deviations, >= 0.
    n_steps : int
        Equally spaced phases checked, from 0 to 1 inclusive, >= 2.
    """
    if not isinstance(primitive, StrokePrimitive):
        raise ValueError(f"primitive must be a StrokePrimitive, got {type(primitive).__name__}")
    n_dofs = primitive.promp.n_dofs
    low, high = _position_limits(lower, upper, n_dofs)
    speed = _rate_limits(velocity_limits, n_dofs, "velocity_limits")
    n_sigma = validation.non_negative_float(n_sigma, "n_sigma")
    n_steps = validation.count(n_steps, "n_steps", minimum=2)
    phase = np.linspace(0.0, 1.0, n_steps)
    duration = primitive.duration
    squared = duration * duration  # a float: inf when it overflows, 0 when it underflows (no exception)
    timing_evaluable = math.isfinite(squared) and squared >= sys.float_info.min
    # Whatever overflows is a non-finite band, hence a violation: no warning, no exception, never a pass.
    with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
        dist = primitive.promp.distribution(phase, duration=duration if timing_evaluable else 1.0)
        position_band = n_sigma * dist.position_std
        position_low, position_high = dist.position_mean - position_band, dist.position_mean + position_band
        if timing_evaluable:
            velocity_band = n_sigma * dist.velocity_std
            velocity_low, velocity_high = dist.velocity_mean - velocity_band, dist.velocity_mean + velocity_band
        else:
            # Velocities scale by 1/duration and their variance by 1/duration², which float64 cannot hold: a
            # velocity divided by an overflowed duration² would come out as exactly 0 and pass.
            velocity_low = velocity_high = np.full_like(dist.velocity_mean, np.nan)
        names = primitive.joint_names
        position = _band(names, "position", phase, position_low, position_high, low, high)
        velocity = _band(names, "velocity", phase, velocity_low, velocity_high, -speed, speed)
    margins = tuple(
        JointMargin(name, float(p), float(v)) for name, p, v in zip(names, position[1], velocity[1], strict=True)
    )
    return _report(position[0] + velocity[0], n_sigma, n_steps, margins, "primitive")


def check_trajectory(
    times: ArrayLike,
    positions: ArrayLike,
    *,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    acceleration_limits: ArrayLike,
    velocities: ArrayLike | None = None,
    joint_names: Sequence[str] | None = None,
) -> SafetyReport:
    """Check a commanded joint trajectory against position, velocity and acceleration limits before any motion.

    Parameters
    ----------
    times : array, shape (n_steps,)
        s, finite and strictly increasing, n_steps >= 2.
    positions : array, shape (n_steps, n_joints)
        rad (m for the chair); NaN/inf are reported as violations.
    lower, upper, velocity_limits, acceleration_limits : arrays, shape (n_joints,)
        Limits in the same joint order (|velocity| and |acceleration| must stay within theirs).
    velocities : array, shape (n_steps, n_joints), optional
        Commanded velocities; by default the finite-difference derivative of ``positions``
        (``numpy.gradient``: second-order central differences inside, first-order at the ends). Accelerations are
        always the finite-difference derivative of the velocities.
    joint_names : sequence of str, optional
        Names for the report; by default ``ARM_JOINT_NAMES`` for 7 joints and ``JOINT_NAMES`` for 8.

    Raises
    ------
    ValueError
        Malformed input (shapes, times, limits); non-finite trajectory values are violations, not errors.
    """
    stamps = validation.time_stamps(times, "times")
    values = _trajectory_array(positions, "positions", stamps.size)
    n_joints = values.shape[1]
    names = _joint_names(joint_names, n_joints)
    low, high = _position_limits(lower, upper, n_joints)
    speed = _rate_limits(velocity_limits, n_joints, "velocity_limits")
    acceleration_limit = _rate_limits(acceleration_limits, n_joints, "acceleration_limits")
    with np.errstate(invalid="ignore", over="ignore"):
        if velocities is None:
            rates = np.gradient(values, stamps, axis=0)
        else:
            rates = _trajectory_array(velocities, "velocities", stamps.size)
            if rates.shape != values.shape:
                raise ValueError(f"velocities must have the shape of positions {values.shape}, got {rates.shape}")
        accelerations = np.gradient(rates, stamps, axis=0)
    phase = (stamps - stamps[0]) / (stamps[-1] - stamps[0])
    position = _band(names, "position", phase, values, values, low, high)
    velocity = _band(names, "velocity", phase, rates, rates, -speed, speed)
    acceleration = _band(
        names, "acceleration", phase, accelerations, accelerations, -acceleration_limit, acceleration_limit
    )
    margins = tuple(
        JointMargin(name, float(p), float(v), float(a))
        for name, p, v, a in zip(names, position[1], velocity[1], acceleration[1], strict=True)
    )
    return _report(position[0] + velocity[0] + acceleration[0], 0.0, stamps.size, margins, "trajectory")


def feasible_targets(
    primitive: StrokePrimitive,
    targets: ArrayLike,
    *,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    acceleration_limits: ArrayLike,
    condition_cov: float = 1e-6,
    n_steps: int = 200,
    reach_tolerance: float = DEFAULT_REACH_TOLERANCE,
) -> tuple[NDArray[np.bool_], tuple[Violation, ...], float]:
    """Which hit configurations the primitive's conditioned mean stroke reaches inside every limit.

    Parameters
    ----------
    primitive : StrokePrimitive
    targets : array, shape (n_targets, n_dofs)
        Hit configurations (rad, ``primitive.joint_names`` order), each a conditioning on the hit phase.
    lower, upper, velocity_limits, acceleration_limits : arrays, shape (n_dofs,)
        The arm's limits.
    condition_cov : float
        Observation variance of the hit configuration, rad² (the controller's default, 1e-6).
    n_steps : int
        Samples of the stroke at the primitive's duration, >= 2.
    reach_tolerance : float
        How far (rad, on any joint) the conditioned mean may pass from the target at the hit phase.

    Returns
    -------
    feasible : bool array, shape (n_targets,)
        Reached within ``reach_tolerance`` and inside every limit.
    worst : tuple of Violation
        The limit violations of the target with the most of them (empty when none has any).
    max_reach_error : float
        The largest miss over targets, rad.
    """
    if not isinstance(primitive, StrokePrimitive):
        raise ValueError(f"primitive must be a StrokePrimitive, got {type(primitive).__name__}")
    promp = primitive.promp
    points = validation.float_array(targets, "targets", ndim=2)
    if points.shape[1] != promp.n_dofs:
        raise ValueError(f"targets must have {promp.n_dofs} columns (one per joint), got {points.shape[1]}")
    n_steps = validation.count(n_steps, "n_steps", minimum=2)
    condition_cov = validation.non_negative_float(condition_cov, "condition_cov")
    reach_tolerance = validation.non_negative_float(reach_tolerance, "reach_tolerance")
    phases = np.linspace(0.0, 1.0, n_steps)
    # The stroke's samples and, last, the hit phase: one evaluation of each conditioned mean.
    evaluated = np.append(phases, primitive.hit_phase)
    max_reach_error = 0.0
    times = phases * primitive.duration
    feasible = np.zeros(len(points), dtype=bool)
    worst: tuple[Violation, ...] = ()
    for i, target in enumerate(points):
        aimed = promp.condition(primitive.hit_phase, target, cov=condition_cov, duration=primitive.duration)
        samples, rates = aimed.mean_trajectory(evaluated, duration=primitive.duration)
        positions, velocities = samples[:-1], rates[:-1]
        miss = float(np.max(np.abs(samples[-1] - target)))
        max_reach_error = max(max_reach_error, miss)
        report = check_trajectory(
            times,
            positions,
            lower=lower,
            upper=upper,
            velocity_limits=velocity_limits,
            acceleration_limits=acceleration_limits,
            velocities=velocities,
            joint_names=primitive.joint_names,
        )
        feasible[i] = report.ok and miss <= reach_tolerance
        if len(report.violations) > len(worst):
            worst = report.violations
    return feasible, worst, max_reach_error


def check_conditioning(
    primitive: StrokePrimitive,
    targets: ArrayLike,
    *,
    lower: ArrayLike,
    upper: ArrayLike,
    velocity_limits: ArrayLike,
    acceleration_limits: ArrayLike,
    required: int | None = None,
    min_feasible: float = DEFAULT_MIN_FEASIBLE,
    reference: StrokePrimitive | None = None,
    condition_cov: float = 1e-6,
    n_steps: int = 200,
    reach_tolerance: float = DEFAULT_REACH_TOLERANCE,
) -> ConditioningReport:
    """:func:`feasible_targets`, passed when at least ``required`` targets are feasible.

    ``required`` defaults to ⌈``min_feasible`` · n_targets⌉, or to as many as ``reference`` (the version in use)
    reaches where that is fewer: a new version must do as well as the one it replaces, not meet a standard the
    robot never met.
    """
    check = functools.partial(
        feasible_targets,
        targets=targets,
        lower=lower,
        upper=upper,
        velocity_limits=velocity_limits,
        acceleration_limits=acceleration_limits,
        condition_cov=condition_cov,
        n_steps=n_steps,
        reach_tolerance=reach_tolerance,
    )
    feasible, worst, max_reach_error = check(primitive)
    if required is None:
        if not 0.0 <= float(min_feasible) <= 1.0:
            raise ValueError(f"min_feasible must lie in [0, 1], got {min_feasible!r}")
        required = math.ceil(float(min_feasible) * len(feasible) - 1e-9)
        if reference is not None:
            reached, _, _ = check(reference)
            required = min(required, int(np.count_nonzero(reached)))
    required = validation.count(required, "required", minimum=0)
    n_feasible = int(np.count_nonzero(feasible))
    report = ConditioningReport(n_feasible >= required, len(feasible), n_feasible, required, worst, max_reach_error)
    logger.info(
        "safety.conditioning",
        extra={"ok": report.ok, "n_targets": report.n_targets, "n_feasible": n_feasible, "required": required},
    )
    return report


class Limits(Protocol):
    """Joint limits the gate checks, in the primitive's ``joint_names`` order (``RobotModel.limits`` gives them,
    :class:`GateLimits` holds arrays given by hand)."""

    @property
    def lower(self) -> ArrayLike:
        """Position lower limits, rad."""
        ...

    @property
    def upper(self) -> ArrayLike:
        """Position upper limits, rad."""
        ...

    @property
    def velocity(self) -> ArrayLike:
        """Velocity limits, rad/s."""
        ...

    @property
    def acceleration(self) -> ArrayLike | None:
        """Acceleration limits, rad/s², needed for the aiming check."""
        ...


@dataclass(frozen=True)
class GateLimits:
    """Joint limits as arrays, shape (n_dofs,), for :func:`gate_version` (see :class:`Limits`)."""

    lower: ArrayLike
    upper: ArrayLike
    velocity: ArrayLike
    acceleration: ArrayLike | None = None


def gate_version(
    candidate: StrokePrimitive,
    limits: Limits,
    *,
    n_sigma: float = 2.0,
    targets: ArrayLike | None = None,
    reference: StrokePrimitive | None = None,
    min_feasible: float = DEFAULT_MIN_FEASIBLE,
    condition_cov: float = 1e-6,
) -> SafetyReport:
    """The safety gate of a version: the one check the refinement, the server and the robot run before a
    primitive may be stored as safe or played.

    The candidate is checked as played (:meth:`StrokePrimitive.as_played`, velocities at the duration its aim plays
    it): :func:`check_primitive` always and, given hit configurations, :func:`check_conditioning` against
    ``reference`` as played, its report attached (:meth:`SafetyReport.with_conditioning`).

    Parameters
    ----------
    candidate : StrokePrimitive
        The primitive to gate.
    limits : Limits
        Its joints' limits, in ``candidate.joint_names`` order; ``acceleration`` is needed with ``targets``.
    n_sigma : float
        Band width of :func:`check_primitive`.
    targets : array, shape (m, n_dofs), optional
        Hit configurations the candidate must still be aimed at; None or empty skips the aiming check.
    reference : StrokePrimitive, optional
        The version it would replace; the candidate need reach no more targets than it does.
    min_feasible, condition_cov
        As for :func:`check_conditioning`.

    Returns
    -------
    SafetyReport
        ok only when every check run passes.

    Raises
    ------
    ValueError
        If targets are given without acceleration limits.
    """
    played = candidate.as_played()
    report = check_primitive(
        played, lower=limits.lower, upper=limits.upper, velocity_limits=limits.velocity, n_sigma=n_sigma
    )
    if targets is None or len(np.asarray(targets)) == 0:
        return report
    if limits.acceleration is None:
        raise ValueError("the aiming check needs acceleration limits")
    aimed = check_conditioning(
        played,
        targets,
        lower=limits.lower,
        upper=limits.upper,
        velocity_limits=limits.velocity,
        acceleration_limits=limits.acceleration,
        min_feasible=min_feasible,
        reference=None if reference is None else reference.as_played(),
        condition_cov=condition_cov,
    )
    return report.with_conditioning(aimed)


def _report(
    violations: list[Violation], n_sigma: float, n_steps: int, margins: tuple[JointMargin, ...], kind: str
) -> SafetyReport:
    report = SafetyReport(not violations, tuple(violations), n_sigma, n_steps, margins)
    logger.info(
        "safety.checked",
        extra={"kind": kind, "ok": report.ok, "n_violations": len(violations), "n_sigma": n_sigma},
    )
    return report


def _band(
    names: Sequence[str],
    quantity: Quantity,
    phase: NDArray[np.float64],
    low_values: NDArray[np.float64],
    high_values: NDArray[np.float64],
    lower: NDArray[np.float64],
    upper: NDArray[np.float64],
) -> tuple[list[Violation], NDArray[np.float64]]:
    """Violations and per-joint margins of a band [low_values, high_values] (n_steps, n_joints) against limits."""
    bad = ~(np.isfinite(low_values) & np.isfinite(high_values))
    with np.errstate(invalid="ignore"):
        over = np.where(bad, np.inf, high_values - upper)  # > 0: above the upper limit
        under = np.where(bad, -np.inf, lower - low_values)  # > 0: below the lower limit
    margins = np.where(bad.any(axis=0), -np.inf, np.minimum(-over, -under).min(axis=0))
    violations: list[Violation] = []
    for joint, name in enumerate(names):
        worst = int(np.argmax(over[:, joint]))
        if over[worst, joint] > 0.0:
            high, low = high_values[worst, joint], low_values[worst, joint]
            # A non-finite sample is reported with its non-finite value, whichever edge of the band holds it.
            value = low if np.isfinite(high) and not np.isfinite(low) else high
            violations.append(Violation(name, quantity, float(phase[worst]), float(value), float(upper[joint])))
        worst = int(np.argmax(under[:, joint]))
        if under[worst, joint] > 0.0:
            violations.append(
                Violation(name, quantity, float(phase[worst]), float(low_values[worst, joint]), float(lower[joint]))
            )
    return violations, margins


def _trajectory_array(value: ArrayLike, name: str, n_steps: int) -> NDArray[np.float64]:
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be an array of numbers") from exc
    if array.ndim != 2 or array.shape[0] != n_steps or array.shape[1] < 1:
        raise ValueError(f"{name} must have shape (n_steps, n_joints) with n_steps={n_steps}, got {array.shape}")
    return array


def _joint_names(joint_names: Sequence[str] | None, n_joints: int) -> tuple[str, ...]:
    if joint_names is None:
        if n_joints == len(ARM_JOINT_NAMES):
            return ARM_JOINT_NAMES
        if n_joints == len(JOINT_NAMES):
            return JOINT_NAMES
        raise ValueError(f"joint_names are needed for a trajectory of {n_joints} joints (7 and 8 have defaults)")
    names = tuple(joint_names)
    if len(names) != n_joints:
        raise ValueError(f"joint_names must name {n_joints} joints, got {len(names)}")
    return names


def _limit_array(value: ArrayLike, n_joints: int, name: str) -> NDArray[np.float64]:
    array = validation.float_array(value, name)
    if array.shape != (n_joints,):
        raise ValueError(f"{name} must have shape ({n_joints},), got {array.shape}")
    return array


def _position_limits(
    lower: ArrayLike, upper: ArrayLike, n_joints: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    low = _limit_array(lower, n_joints, "lower")
    high = _limit_array(upper, n_joints, "upper")
    if np.any(low >= high):
        joint = int(np.argmax(low >= high))
        raise ValueError(
            f"lower must be below upper for every joint "
            f"(joint {joint}: {float(low[joint])!r} >= {float(high[joint])!r})"
        )
    return low, high


def _rate_limits(value: ArrayLike, n_joints: int, name: str) -> NDArray[np.float64]:
    array = _limit_array(value, n_joints, name)
    if np.any(array <= 0.0):
        raise ValueError(f"{name} must be > 0 for every joint")
    return array
