"""robot_agent.ik.clipped_ik on the real robot model: convergence, limits at every iteration, hard cases, refusals."""

from __future__ import annotations

import dataclasses
import functools
import math
import re

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from courtside.kinematics import NOMINAL_HIT_CONFIGURATION, RobotModel
from robot_agent.ik import IKOptions, IKResult, clipped_ik, to_chair_frame

SEED = NOMINAL_HIT_CONFIGURATION[1:]
INF = math.inf
LIMIT_SLACK = 1e-12


@functools.cache
def _model() -> RobotModel:
    return RobotModel.from_urdf()


@pytest.fixture
def model() -> RobotModel:
    return _model()


def _nominal_racket_centre(model: RobotModel, offset: list[float]) -> NDArray[np.float64]:
    """The racket centre at the nominal hit configuration, moved by ``offset`` (m, chair frame)."""
    return model.fk(NOMINAL_HIT_CONFIGURATION).position + np.array(offset)


class _Recorder:
    """An IK callback that keeps every iterate [net_dr, net_dq] and its error."""

    def __init__(self) -> None:
        self.iterates: list[NDArray[np.float64]] = []
        self.errors: list[float] = []

    def __call__(self, iteration: int, net_dr: float, net_dq: NDArray[np.float64], error: float) -> None:
        assert iteration == len(self.iterates) + 1
        self.iterates.append(np.concatenate(([net_dr], net_dq)))
        self.errors.append(error)


def _configuration(result: IKResult, seed: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.concatenate(([result.net_dr], seed + result.net_dq))


def _reachable_targets(model: RobotModel, n: int, spread: float, seed: int) -> list[NDArray[np.float64]]:
    """Racket-centre positions (chair frame) of random configurations within ``spread`` of the nominal one."""
    rng = np.random.default_rng(seed)
    low = np.maximum(model.lower[1:], SEED - spread)
    high = np.minimum(model.upper[1:], SEED + spread)
    targets = []
    for _ in range(n):
        q = np.concatenate(([rng.uniform(-0.5, 0.5)], rng.uniform(low, high)))
        targets.append(model.fk(q).position.copy())
    return targets


def test_reachable_targets_converge_within_tolerance(model: RobotModel) -> None:
    dq = np.full(7, 1.0)
    for x_d in _reachable_targets(model, 200, spread=1.0, seed=1):
        result = clipped_ik(model, x_d, SEED, (-1.0, 1.0), (-dq, dq))
        assert result.converged
        assert result.error <= 1e-3
        # Independently of what the solver reports: the racket centre really is there.
        pose = model.fk(_configuration(result, SEED))
        assert np.linalg.norm(pose.position - x_d) <= 1e-3
        np.testing.assert_allclose(result.position, pose.position, atol=1e-12)
        assert -1.0 <= result.net_dr <= 1.0
        assert np.all(np.abs(result.net_dq) <= 1.0)


def test_tighter_tolerance_is_met(model: RobotModel) -> None:
    for x_d in _reachable_targets(model, 20, spread=0.5, seed=2):
        result = clipped_ik(model, x_d, SEED, (-1.0, 1.0), (-1.0, 1.0), options=IKOptions(tol=1e-6))
        assert result.converged and result.error <= 1e-6


def test_seed_already_on_target_takes_no_iteration(model: RobotModel) -> None:
    x_d = model.fk(NOMINAL_HIT_CONFIGURATION).position
    result = clipped_ik(model, x_d, SEED, (-0.5, 0.5), (-0.5, 0.5))
    assert result.converged and result.iterations == 0
    assert result.net_dr == 0.0
    np.testing.assert_array_equal(result.net_dq, np.zeros(7))


def test_no_iterations_allowed_reports_the_seed(model: RobotModel) -> None:
    x_d = _nominal_racket_centre(model, [0.1, 0.0, 0.0])
    result = clipped_ik(model, x_d, SEED, (-0.5, 0.5), (-0.5, 0.5), options=IKOptions(max_iter=0))
    assert not result.converged and result.iterations == 0
    assert result.error == pytest.approx(0.1, abs=1e-12)


def _reference_algorithm_2(
    model: RobotModel,
    x_d: NDArray[np.float64],
    q_seed: NDArray[np.float64],
    low: NDArray[np.float64],
    high: NDArray[np.float64],
    damping: float,
    tol: float,
    n_iter: int,
) -> list[NDArray[np.float64]]:
    """The paper's Algorithm 2 written plainly: DLS step, clip the accumulated increments, repeat."""
    net = np.zeros(8)
    iterates = []
    x_c = model.fk(np.concatenate(([0.0], q_seed))).position
    for _ in range(n_iter):
        if np.linalg.norm(x_c - x_d) <= tol:
            break
        jacobian = model.jacobian(np.concatenate(([net[0]], q_seed + net[1:])))
        lhs = jacobian @ jacobian.T + damping**2 * np.eye(3)
        net = np.clip(net + jacobian.T @ np.linalg.solve(lhs, x_d - x_c), low, high)
        iterates.append(net.copy())
        x_c = model.fk(np.concatenate(([net[0]], q_seed + net[1:]))).position
    return iterates


def test_without_refinements_it_is_the_papers_iteration_step_for_step(model: RobotModel) -> None:
    low = np.array([-0.2, -0.3, -0.3, -0.3, -0.4, -0.4, -0.4, -0.4])
    high = -low
    for x_d in _reachable_targets(model, 10, spread=0.6, seed=3):
        recorder = _Recorder()
        result = clipped_ik(
            model,
            x_d,
            SEED,
            (low[0], high[0]),
            (low[1:], high[1:]),
            options=IKOptions(damping=0.05, error_damping=0.0, hold_saturated=False, max_iter=15),
            callback=recorder,
        )
        expected = _reference_algorithm_2(model, x_d, SEED, low, high, 0.05, 1e-3, 15)
        assert len(recorder.iterates) == len(expected) == result.iterations
        for ours, theirs in zip(recorder.iterates, expected, strict=True):
            np.testing.assert_allclose(ours, theirs, rtol=0.0, atol=1e-12)


def _assert_within(
    dr: float,
    dq: NDArray[np.float64],
    model: RobotModel,
    seed: NDArray[np.float64],
    chair: float,
    r_limits: tuple[float, float],
    dq_limits: tuple[NDArray[np.float64], NDArray[np.float64]],
) -> None:
    assert math.isfinite(dr) and np.isfinite(dq).all()
    assert r_limits[0] - LIMIT_SLACK <= dr <= r_limits[1] + LIMIT_SLACK
    assert model.lower[0] - LIMIT_SLACK <= chair + dr <= model.upper[0] + LIMIT_SLACK
    assert np.all(dq >= dq_limits[0] - LIMIT_SLACK) and np.all(dq <= dq_limits[1] + LIMIT_SLACK)
    q = seed + dq
    assert np.all(q >= model.lower[1:] - LIMIT_SLACK) and np.all(q <= model.upper[1:] + LIMIT_SLACK)


unit = st.floats(min_value=0.0, max_value=1.0)


@settings(max_examples=80, deadline=None)
@given(
    seed_fraction=st.lists(unit, min_size=7, max_size=7),
    chair=st.floats(min_value=-1.5, max_value=1.5),
    r_span=st.tuples(st.floats(-1.0, 0.5), st.floats(0.0, 1.0)),
    dq_low=st.lists(st.floats(-1.5, 0.2), min_size=7, max_size=7),
    dq_width=st.lists(st.floats(0.0, 1.5), min_size=7, max_size=7),
    target=st.tuples(st.floats(-1.0, 2.0), st.floats(-2.5, 2.5), st.floats(-0.5, 2.8)),
    hold=st.booleans(),
    weighted=st.booleans(),
    aimed=st.booleans(),
)
def test_every_iterate_respects_every_limit(
    seed_fraction: list[float],
    chair: float,
    r_span: tuple[float, float],
    dq_low: list[float],
    dq_width: list[float],
    target: tuple[float, float, float],
    hold: bool,
    weighted: bool,
    aimed: bool,
) -> None:
    model = _model()
    seed = model.lower[1:] + np.array(seed_fraction) * (model.upper[1:] - model.lower[1:])
    r_limits = (r_span[0], r_span[0] + r_span[1])
    low = np.array(dq_low)
    dq_limits = (low, low + np.array(dq_width))
    # Boxes that leave no move at all are refused (tested below), not solved.
    assume(max(r_limits[0], model.lower[0] - chair) <= min(r_limits[1], model.upper[0] - chair))
    assume(np.all(np.maximum(dq_limits[0], model.lower[1:] - seed) <= np.minimum(dq_limits[1], model.upper[1:] - seed)))
    recorder = _Recorder()
    result = clipped_ik(
        model,
        np.array(target),
        seed,
        r_limits,
        dq_limits,
        chair_position=chair,
        normal_target=[1.0, 0.0, 0.3] if aimed else None,
        options=IKOptions(
            max_iter=30,
            hold_saturated=hold,
            joint_weights=[5.0, 1, 1, 1, 1, 1, 0.5, 0.5] if weighted else None,
        ),
        callback=recorder,
    )
    assert len(recorder.iterates) == result.iterations
    for dr, *dq in [*recorder.iterates, (result.net_dr, *result.net_dq)]:
        _assert_within(float(dr), np.array(dq), model, seed, chair, r_limits, dq_limits)
    assert math.isfinite(result.error) and np.isfinite(result.position).all()
    np.testing.assert_allclose(result.position, model.fk(_configuration(result, seed)).position, rtol=0.0, atol=1e-12)


def test_unreachable_target_returns_the_best_clipped_effort(model: RobotModel) -> None:
    # 3 m straight ahead at shoulder height: the best the arm can do is to stretch toward it. Its reach from the
    # shoulder is at most |(0.045, 0.55)| + |(−0.045, 0.3)| + 0.06 + 0.53 ≈ 1.445 m.
    shoulder_height = 0.75 + 0.346
    x_d = np.array([3.0, 0.0, shoulder_height])
    seed_error = np.linalg.norm(model.fk(NOMINAL_HIT_CONFIGURATION).position - x_d)
    result = clipped_ik(model, x_d, SEED, (-INF, INF), (-INF, INF))
    assert not result.converged
    assert result.iterations > 0
    assert result.error < seed_error
    assert 3.0 - 1.446 <= result.error <= 3.0 - 1.445 + 0.02
    _assert_within(result.net_dr, result.net_dq, model, SEED, 0.0, (-INF, INF), (np.full(7, -INF), np.full(7, INF)))


def test_target_outside_the_clip_box_stops_at_the_box(model: RobotModel) -> None:
    # 0.3 m along the rail but the chair may move 0.1 m and the arm not at all: the chair goes to its limit.
    x_d = _nominal_racket_centre(model, [0.0, 0.3, 0.0])
    result = clipped_ik(model, x_d, SEED, (-0.1, 0.1), (0.0, 0.0))
    assert not result.converged
    assert result.net_dr == pytest.approx(0.1)
    np.testing.assert_array_equal(result.net_dq, np.zeros(7))
    assert result.error == pytest.approx(0.2, abs=1e-9)
    assert result.iterations < 100  # stops once nothing moves any more


def test_rail_end_limits_the_chair(model: RobotModel) -> None:
    x_d = _nominal_racket_centre(model, [0.0, 0.3, 0.0])
    result = clipped_ik(model, x_d, SEED, (-1.0, 1.0), (0.0, 0.0), chair_position=1.4)
    assert result.net_dr == pytest.approx(0.1)
    assert result.error == pytest.approx(0.2, abs=1e-9)
    assert not result.converged


@pytest.mark.parametrize(
    "x_d",
    [
        [0.0, 0.0, 2.7],  # straight above the stretched arm, out of reach: the Jacobian has no z row
        [0.0, 0.0, 2.536],  # exactly where the stretched arm already is
        [0.2, -0.1, 2.45],  # just inside the reach, near the singularity
    ],
)
@pytest.mark.parametrize("damping", [1e-6, 1e-2])
def test_stretched_arm_stays_finite(model: RobotModel, x_d: list[float], damping: float) -> None:
    recorder = _Recorder()
    result = clipped_ik(
        model,
        np.array(x_d),
        np.zeros(7),
        (-1.0, 1.0),
        (-1.0, 1.0),
        options=IKOptions(damping=damping, error_damping=0.0),
        callback=recorder,
    )
    assert np.isfinite(recorder.errors).all() and np.isfinite(recorder.iterates).all()
    assert math.isfinite(result.error) and np.isfinite(result.net_dq).all() and math.isfinite(result.net_dr)
    _assert_within(result.net_dr, result.net_dq, model, np.zeros(7), 0.0, (-1.0, 1.0), (np.full(7, -1), np.full(7, 1)))
    if x_d[2] < 2.5:
        assert result.converged


def test_joint_weights_choose_who_moves(model: RobotModel) -> None:
    x_d = _nominal_racket_centre(model, [0.0, -0.3, 0.0])
    chair_first = clipped_ik(
        model, x_d, SEED, (-1.0, 1.0), (-1.0, 1.0), options=IKOptions(joint_weights=[100, 1, 1, 1, 1, 1, 1, 1])
    )
    arm_first = clipped_ik(
        model, x_d, SEED, (-1.0, 1.0), (-1.0, 1.0), options=IKOptions(joint_weights=[0.01, 1, 1, 1, 1, 1, 1, 1])
    )
    assert chair_first.converged and arm_first.converged
    assert chair_first.net_dr == pytest.approx(-0.3, abs=0.01)
    assert np.abs(chair_first.net_dq).max() < 0.01
    assert abs(arm_first.net_dr) < 0.05
    assert np.abs(arm_first.net_dq).max() > 0.1


def test_normal_target_turns_the_face_as_well(model: RobotModel) -> None:
    x_d = _nominal_racket_centre(model, [0.05, -0.1, 0.05])
    aim = np.array([1.0, 0.0, 0.5])
    result = clipped_ik(
        model, x_d, SEED, (-1.0, 1.0), (-1.0, 1.0), normal_target=aim, options=IKOptions(normal_tol=0.01)
    )
    assert result.converged
    assert result.normal_error is not None and result.normal_error <= 0.01
    pose = model.fk(_configuration(result, SEED))
    assert np.linalg.norm(pose.position - x_d) <= 1e-3
    assert math.acos(pose.normal @ aim / np.linalg.norm(aim)) <= 0.01
    plain = clipped_ik(model, x_d, SEED, (-1.0, 1.0), (-1.0, 1.0))
    assert plain.normal_error is None
    assert math.acos(model.fk(_configuration(plain, SEED)).normal @ aim / np.linalg.norm(aim)) > 0.05


def test_unreachable_normal_is_reported_not_converged(model: RobotModel) -> None:
    x_d = model.fk(NOMINAL_HIT_CONFIGURATION).position
    result = clipped_ik(model, x_d, SEED, (-0.1, 0.1), (-0.1, 0.1), normal_target=[0.0, 1.0, 0.0])
    assert not result.converged
    assert result.normal_error is not None and result.normal_error > 0.5


def test_seed_outside_the_joint_limits_is_clipped_from_the_start(model: RobotModel) -> None:
    seed = SEED.copy()
    seed[3] = model.upper[4] + 0.2  # elbow beyond its limit
    x_d = model.fk(NOMINAL_HIT_CONFIGURATION).position
    result = clipped_ik(model, x_d, seed, (-1.0, 1.0), (-1.0, 1.0))
    assert seed[3] + result.net_dq[3] <= model.upper[4] + LIMIT_SLACK
    assert result.converged


def test_inputs_are_not_modified_and_results_are_read_only(model: RobotModel) -> None:
    x_d = _nominal_racket_centre(model, [0.1, 0.1, 0.0])
    seed = SEED.copy()
    low, high = np.full(7, -0.5), np.full(7, 0.5)
    result = clipped_ik(model, x_d.copy(), seed, (-0.5, 0.5), (low, high))
    np.testing.assert_array_equal(seed, SEED)
    np.testing.assert_array_equal(low, np.full(7, -0.5))
    np.testing.assert_array_equal(high, np.full(7, 0.5))
    assert not result.net_dq.flags.writeable and not result.position.flags.writeable


def test_to_chair_frame_subtracts_the_chair_position() -> None:
    point = np.array([0.6, -0.4, 0.9])
    np.testing.assert_array_equal(to_chair_frame(point, 0.5), [0.6, -0.9, 0.9])
    np.testing.assert_array_equal(point, [0.6, -0.4, 0.9])
    with pytest.raises(ValueError, match=re.escape("point must have shape (3,), got shape (2,)")):
        to_chair_frame([0.0, 1.0], 0.0)


OPTION_FIELDS = frozenset(field.name for field in dataclasses.fields(IKOptions))

GOOD = {"x_d": [0.5, -0.8, 0.9], "q_seed": SEED, "r_limits": (-0.5, 0.5), "dq_limits": (-0.5, 0.5)}


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"x_d": [0.5, np.nan, 0.9]}, "x_d must be finite"),
        ({"x_d": [0.5, -0.8]}, "x_d must have shape (3,), got (2,)"),
        ({"q_seed": np.zeros(8)}, "q_seed must have shape (7,), got (8,)"),
        ({"q_seed": [0, 0, 0, np.inf, 0, 0, 0]}, "q_seed must be finite"),
        ({"r_limits": (0.5, -0.5)}, "r_limits must have lower <= upper, got (0.5, -0.5)"),
        ({"r_limits": (np.nan, 0.5)}, "r_limits must not be NaN"),
        ({"r_limits": (0.5,)}, "r_limits must be two numbers (lower, upper), m"),
        (
            {"dq_limits": (np.full(7, 0.1), np.full(7, -0.1))},
            "dq_limits must have lower <= upper, but wam/base_yaw_joint has 0.1 > -0.1",
        ),
        ({"dq_limits": (np.zeros(6), np.zeros(7))}, "dq_limits lower bound must have shape (7,) or be a number"),
        ({"dq_limits": (-0.5, [0.5, 0.5, 0.5, np.nan, 0.5, 0.5, 0.5])}, "dq_limits upper bound must not be NaN"),
        ({"dq_limits": np.zeros(7)}, "dq_limits must be a pair (lower, upper) of arrays of shape (7,), rad"),
        (
            {"dq_limits": (3.0, 4.0)},
            "dq_limits leave no offset of wam/base_yaw_joint within its joint limits [-2.6, 2.6] rad",
        ),
        (
            {"r_limits": (2.0, 3.0)},
            "r_limits (2.0, 3.0) leave no chair move on the rail [-1.5, 1.5] m from chair_position 0.0",
        ),
        ({"tol": 0.0}, "tol must be a positive number, got 0.0"),
        ({"damping": -1.0}, "damping must be at least 1e-06 m (it keeps singular steps finite), got -1.0"),
        ({"damping": 1e-9}, "damping must be at least 1e-06 m"),
        ({"error_damping": np.nan}, "error_damping must be a non-negative number, got nan"),
        ({"max_iter": 2.5}, "max_iter must be a non-negative integer, got 2.5"),
        ({"max_iter": -1}, "max_iter must be a non-negative integer, got -1"),
        ({"chair_position": np.nan}, "chair_position must be finite"),
        ({"joint_weights": [1, 1, 1, 0, 1, 1, 1, 1]}, "joint_weights must all be positive, between 1e-6 and 1e6"),
        ({"joint_weights": [1, 1, 1, 1e9, 1, 1, 1, 1]}, "joint_weights must all be positive, between 1e-6 and 1e6"),
        ({"joint_weights": [1, 1, 1]}, "joint_weights must have shape (8,), got (3,)"),
        ({"normal_target": [0.0, 0.0, 0.0]}, "normal_target must not be zero"),
        ({"normal_target": [1.0, 0.0, 0.0], "normal_tol": 0.0}, "normal_tol must be a positive number, got 0.0"),
    ],
)
def test_bad_input_is_refused_with_a_clear_message(model: RobotModel, changes: dict[str, object], message: str) -> None:
    arguments = {**GOOD, **changes}
    positional = [arguments.pop(key) for key in ("x_d", "q_seed", "r_limits", "dq_limits")]
    tuning = {key: arguments.pop(key) for key in list(arguments) if key in OPTION_FIELDS}
    options = IKOptions(**tuning)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=re.escape(message)):
        clipped_ik(model, *positional, options=options, **arguments)  # type: ignore[arg-type]
