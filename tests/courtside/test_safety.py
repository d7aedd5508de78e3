"""The safety gate: primitive bands and commanded trajectories against the WAM's joint limits."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from courtside.aim import StrokeAim
from courtside.frames import ARM_JOINT_NAMES, JOINT_NAMES
from courtside.kinematics import RobotModel
from courtside.primitive import StrokePrimitive
from courtside.promp import ProMP, RBFBasis
from courtside.safety import GateLimits, Violation, check_primitive, check_trajectory, gate_version


def exactly(message: str) -> str:
    return f"^{re.escape(message)}$"


# docs/design.md §3, the WAM's arm joints J1..J7.
LOWER = np.array([-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0])
UPPER = np.array([2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0])
VELOCITY = np.array([3.5, 6.3, 10.0, 10.0, 24.0, 19.0, 27.0])
ACCELERATION = np.array([6.82, 11.5, 17.0, 21.5, 84.0, 110.0, 100.0])
LIMITS = {"lower": LOWER, "upper": UPPER, "velocity_limits": VELOCITY}
N_RBF = 6


def primitive(
    offsets: np.ndarray | None = None,
    slopes: np.ndarray | None = None,
    stds: np.ndarray | None = None,
    duration: float = 0.5,
) -> StrokePrimitive:
    """A primitive with exactly known bands: position_j(z) = offset_j + slope_j z, a constant std_j per joint.

    The basis is 6 normalised RBFs plus the term z. Equal RBF weights give a constant (they sum to one) and the
    polynomial weight the slope; a fully correlated RBF block s² 11ᵀ gives position variance s² at every phase
    and no velocity variance.
    """
    offsets = np.zeros(7) if offsets is None else offsets
    slopes = np.zeros(7) if slopes is None else slopes
    stds = np.full(7, 1e-3) if stds is None else stds
    n_basis = N_RBF + 1
    mean = np.zeros((7, n_basis))
    mean[:, :N_RBF] = offsets[:, None]
    mean[:, N_RBF] = slopes
    cov = np.zeros((7 * n_basis, 7 * n_basis))
    for joint in range(7):
        block = slice(joint * n_basis, joint * n_basis + N_RBF)
        cov[block, block] = stds[joint] ** 2
    promp = ProMP(RBFBasis.uniform(n_basis, polynomial_degree=1), mean.reshape(-1), cov, 1e-6 * np.eye(7))
    return StrokePrimitive(promp, duration=duration, hit_phase=0.5)


def test_a_primitive_well_inside_the_limits_passes() -> None:
    report = check_primitive(
        primitive(offsets=np.full(7, 0.1), slopes=np.full(7, 0.5), stds=np.full(7, 0.05)), **LIMITS
    )
    assert report.ok and report.violations == ()
    assert report.n_sigma == 2.0 and report.n_steps == 200
    margin = report.margins[0]
    assert margin.joint == ARM_JOINT_NAMES[0]
    # J1 spans 0.1 → 0.6 rad with a 2σ band of 0.1 rad: 2.6 − 0.7 = 1.9 rad to the upper limit.
    assert margin.position == pytest.approx(1.9)
    assert margin.velocity == pytest.approx(3.5 - 1.0)  # 0.5 rad per 0.5 s
    assert margin.acceleration is None
    json.dumps(report.to_dict(), allow_nan=False)


def test_the_two_sigma_band_is_checked_not_only_the_mean() -> None:
    offsets = np.zeros(7)
    offsets[3] = UPPER[3] - 0.15  # mean 0.15 rad under J4's upper limit, std 0.1 rad
    stds = np.full(7, 1e-3)
    stds[3] = 0.1
    near = primitive(offsets=offsets, stds=stds)

    report = check_primitive(near, **LIMITS)
    assert not report.ok
    (violation,) = report.violations
    assert violation.joint == "wam/elbow_pitch_joint" and violation.quantity == "position"
    assert violation.value == pytest.approx(UPPER[3] + 0.05) and violation.limit == UPPER[3]
    assert report.margins[3].position == pytest.approx(-0.05)
    assert check_primitive(near, n_sigma=1.0, **LIMITS).ok


def test_the_lower_position_limit_is_checked() -> None:
    offsets = np.zeros(7)
    offsets[5] = LOWER[5] + 0.01
    report = check_primitive(primitive(offsets=offsets, stds=np.full(7, 0.02)), **LIMITS)
    (violation,) = report.violations
    assert violation.joint == "wam/wrist_pitch_joint"
    assert violation.value == pytest.approx(LOWER[5] - 0.03) and violation.limit == LOWER[5]


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_velocities_are_checked_at_the_primitive_duration(sign: float) -> None:
    slopes = np.zeros(7)
    slopes[0] = 2.0 * sign  # 2 rad over the stroke
    fast = primitive(slopes=slopes, duration=0.5)  # 4 rad/s > 3.5 rad/s
    report = check_primitive(fast, **LIMITS)
    (violation,) = report.violations
    assert (violation.joint, violation.quantity, violation.limit) == ("wam/base_yaw_joint", "velocity", 3.5 * sign)
    assert violation.value == pytest.approx(4.0 * sign)
    assert check_primitive(primitive(slopes=slopes, duration=1.0), **LIMITS).ok  # 2 rad/s


def test_limits_from_the_robot_model_apply_to_the_arm_part() -> None:
    model = RobotModel.from_urdf()
    arm = slice(1, None)  # JOINT_NAMES order, the chair first
    report = check_primitive(
        primitive(), lower=model.lower[arm], upper=model.upper[arm], velocity_limits=model.velocity_limits[arm]
    )
    assert report.ok
    np.testing.assert_allclose(model.lower[arm], LOWER)


def test_the_version_gate_checks_the_primitive_as_played_with_the_model_limits() -> None:
    slopes = np.zeros(7)
    slopes[0] = 1.6  # 3.2 rad/s at 0.5 s, inside 3.5 rad/s; 3.84 rad/s played 20 % faster
    fast = primitive(slopes=slopes).with_play(StrokeAim(speed=1.2), None)
    limits = RobotModel.from_urdf().limits(ARM_JOINT_NAMES)
    assert check_primitive(fast, lower=limits.lower, upper=limits.upper, velocity_limits=limits.velocity).ok
    report = gate_version(fast, limits, n_sigma=2.0)
    assert not report.ok
    assert report.conditioning is None
    assert gate_version(primitive(), GateLimits(LOWER, UPPER, VELOCITY), n_sigma=2.0, targets=[]).conditioning is None
    with pytest.raises(ValueError, match="acceleration"):
        gate_version(primitive(), GateLimits(LOWER, UPPER, VELOCITY), n_sigma=2.0, targets=np.zeros((1, 7)))
    aimed = gate_version(primitive(), limits, n_sigma=2.0, targets=np.zeros((1, 7)))
    assert aimed.conditioning is not None
    assert aimed.ok == aimed.conditioning.ok


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    wide=st.floats(0.5, 4.0),
    narrow_fraction=st.floats(0.0, 1.0),
)
def test_a_wider_band_never_passes_where_a_narrower_one_fails(seed: int, wide: float, narrow_fraction: float) -> None:
    rng = np.random.default_rng(seed)
    candidate = primitive(
        offsets=rng.uniform(LOWER, UPPER) * 0.8, slopes=rng.normal(0, 1.0, 7), stds=rng.uniform(0.01, 0.5, 7)
    )
    narrow = narrow_fraction * wide
    wide_report = check_primitive(candidate, n_sigma=wide, n_steps=50, **LIMITS)
    narrow_report = check_primitive(candidate, n_sigma=narrow, n_steps=50, **LIMITS)
    assert narrow_report.ok or not wide_report.ok
    for wide_margin, narrow_margin in zip(wide_report.margins, narrow_report.margins, strict=True):
        assert wide_margin.position <= narrow_margin.position + 1e-12


def smooth_trajectory(n_steps: int = 101, duration: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    times = np.linspace(0.0, duration, n_steps)
    shape = 0.5 - 0.5 * np.cos(np.pi * times / duration)
    return times, 0.2 + 0.5 * shape[:, None] * np.ones(7)


ALL_LIMITS = {**LIMITS, "acceleration_limits": ACCELERATION}


def test_a_smooth_commanded_trajectory_passes() -> None:
    times, positions = smooth_trajectory()
    report = check_trajectory(times, positions, **ALL_LIMITS)
    assert report.ok and report.n_sigma == 0.0 and report.n_steps == 101
    # Peak speed 0.5 π / 2 rad/s, peak acceleration 0.5 π² / 2 rad/s² (finite differences, to ~0.3 %).
    assert report.margins[0].velocity == pytest.approx(3.5 - 0.25 * np.pi, abs=1e-3)
    assert report.margins[0].acceleration == pytest.approx(6.82 - 0.25 * np.pi**2, abs=1e-2)
    assert set(report.to_dict()["margins"]) == set(ARM_JOINT_NAMES)


def test_finite_difference_accelerations_are_checked() -> None:
    times, positions = smooth_trajectory(duration=0.4)  # peak acceleration 0.25 π² / 0.16 = 15.4 rad/s²
    report = check_trajectory(times, positions, **ALL_LIMITS)
    names = {(v.joint, v.quantity) for v in report.violations}
    assert names == {("wam/base_yaw_joint", "acceleration"), ("wam/shoulder_pitch_joint", "acceleration")}
    first = next(v for v in report.violations if v.joint == "wam/base_yaw_joint" and v.limit > 0)
    assert (
        first.value == pytest.approx(0.25 * np.pi**2 / 0.16, rel=5e-3) and first.phase < 0.05
    )  # the peak is at the start


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_position_is_a_violation_never_a_pass(bad: float) -> None:
    times, positions = smooth_trajectory()
    positions[40, 2] = bad
    report = check_trajectory(times, positions, **ALL_LIMITS)
    assert not report.ok
    position = next(v for v in report.violations if v.quantity == "position")
    assert position.joint == "wam/shoulder_yaw_joint" and position.phase == pytest.approx(0.4)
    assert not np.isfinite(position.value)
    assert report.margins[2].position == -np.inf
    data = report.to_dict()
    assert data["violations"][0]["value"] is None and data["margins"]["wam/shoulder_yaw_joint"]["position"] is None
    json.dumps(data, allow_nan=False)


def test_given_velocities_are_checked_instead_of_differences() -> None:
    times, positions = smooth_trajectory()
    velocities = np.zeros_like(positions)
    velocities[10, 1] = -7.0
    report = check_trajectory(times, positions, velocities=velocities, **ALL_LIMITS)
    velocity = [v for v in report.violations if v.quantity == "velocity"]
    assert velocity == [Violation("wam/shoulder_pitch_joint", "velocity", 0.1, -7.0, -6.3)]
    velocities[:] = np.nan
    assert not check_trajectory(times, positions, velocities=velocities, **ALL_LIMITS).ok


def test_a_whole_body_trajectory_uses_the_robot_model_limits() -> None:
    model = RobotModel.from_urdf()
    times, arm = smooth_trajectory()
    chair = np.linspace(0.0, 0.5, times.size)[:, None]
    report = check_trajectory(
        times,
        np.hstack([chair, arm]),
        lower=model.lower,
        upper=model.upper,
        velocity_limits=model.velocity_limits,
        acceleration_limits=model.acceleration_limits,
    )
    assert report.ok
    assert tuple(margin.joint for margin in report.margins) == JOINT_NAMES


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"times": np.zeros(101)}, "times must be strictly increasing: sample 1 (0.0 s) is not after sample 0 (0.0 s)"),
        (
            {"times": np.linspace(0, 1, 100)},
            "positions must have shape (n_steps, n_joints) with n_steps=100, got (101, 7)",
        ),
        (
            {"positions": np.zeros((101, 5))},
            "joint_names are needed for a trajectory of 5 joints (7 and 8 have defaults)",
        ),
        ({"lower": LOWER[:6]}, "lower must have shape (7,), got (6,)"),
        ({"upper": LOWER}, "lower must be below upper for every joint (joint 0: -2.6 >= -2.6)"),
        ({"velocity_limits": -VELOCITY}, "velocity_limits must be > 0 for every joint"),
        ({"acceleration_limits": np.full(7, np.nan)}, "acceleration_limits must be finite (found NaN or inf)"),
        ({"velocities": np.zeros((101, 6))}, "velocities must have the shape of positions (101, 7), got (101, 6)"),
        ({"joint_names": ("a", "b")}, "joint_names must name 7 joints, got 2"),
    ],
)
def test_malformed_trajectory_checks_are_refused(change: dict, message: str) -> None:
    times, positions = smooth_trajectory()
    arguments = {"times": times, "positions": positions, **ALL_LIMITS, **change}
    with pytest.raises(ValueError, match=exactly(message)):
        check_trajectory(**arguments)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"n_sigma": -1.0}, "n_sigma must be >= 0, got -1.0"),
        ({"n_steps": 1}, "n_steps must be >= 2, got 1"),
        ({"velocity_limits": VELOCITY[:3]}, "velocity_limits must have shape (7,), got (3,)"),
    ],
)
def test_malformed_primitive_checks_are_refused(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=exactly(message)):
        check_primitive(primitive(), **{**LIMITS, **change})
    with pytest.raises(ValueError, match=exactly("primitive must be a StrokePrimitive, got ProMP")):
        check_primitive(primitive().promp, **LIMITS)  # type: ignore[arg-type]


@pytest.mark.parametrize("duration", [1e200, 1e-200])
def test_a_timing_the_gate_cannot_evaluate_in_finite_arithmetic_is_refused(duration: float) -> None:
    """duration² overflows (velocities would come out as exactly 0) or underflows (they would overflow): the gate
    refuses, never raises and never passes."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = check_primitive(primitive(duration=duration), **LIMITS)
    assert not report.ok
    assert {v.quantity for v in report.violations} == {"velocity"}
    assert {v.joint for v in report.violations} == set(ARM_JOINT_NAMES)
    json.dumps(report.to_dict(), allow_nan=False)
    assert not gate_version(primitive(duration=duration), GateLimits(LOWER, UPPER, VELOCITY)).ok


@pytest.mark.parametrize("n_sigma", [0.0, 2.0, 1e-300])
def test_a_primitive_whose_bands_overflow_is_refused(n_sigma: float) -> None:
    """A weight covariance of 1e307 rad² is finite, its velocity variance is not: the band is a violation, found
    without a floating-point warning or error escaping the gate."""
    base = primitive()
    cov = 1e307 * np.eye(base.promp.n_weights)
    promp = ProMP(base.promp.basis_functions, base.promp.weight_mean, cov, 1e-6 * np.eye(7))
    huge = StrokePrimitive(promp, duration=0.5, hit_phase=0.5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report = check_primitive(huge, n_sigma=n_sigma, **LIMITS)
        assert not gate_version(huge, GateLimits(LOWER, UPPER, VELOCITY), n_sigma=n_sigma).ok
    assert not report.ok
    assert "velocity" in {v.quantity for v in report.violations}
    json.dumps(report.to_dict(), allow_nan=False)
