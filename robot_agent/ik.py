"""Clipped inverse kinematics for conditioning the stroke on a hit point (the paper's Algorithm 2).

Given the predicted hit point in the chair's frame and a seed arm configuration (the ProMP mean at the hit phase),
find the chair move ``net_dr`` and the joint offsets ``net_dq`` that put the racket centre on the point, with both
clipped into limits at every iteration:

    repeat
        Δr, Δq ← J(net_dr, q_c)† (x_d − x_c)                         damped least squares
        net_dr, net_dq ← clip(net_dr + Δr, net_dq + Δq, LL, UL)
        q_c ← q_seed + net_dq;  x_c ← f(net_dr, q_c)
    until ‖x_c − x_d‖ ≤ ε or N iterations

The chair's frame is the court frame translated along y to the chair's current position, so ``f(net_dr, q)`` is the
court-frame forward kinematics with ``r = net_dr`` (:func:`to_chair_frame` converts a court-frame point).

Two refinements of the iteration are on by default, and ``error_damping=0, hold_saturated=False`` turns both off to
run the paper's iteration step for step: the damping grows with the remaining error (Levenberg–Marquardt, so far or
unreachable targets do not thrash), and a coordinate held at a limit while the error still pushes it outward is left
out of the next pseudo-inverse, so the free coordinates take up the motion it cannot make. Whatever the settings,
the result is the best iterate seen (for a converging run, the last), and the iteration stops early once a step no
longer moves anything (a fixed point: it would repeat itself until N). Options beyond the paper, off by default:
joint weights (which coordinates to prefer moving) and aligning the racket face normal with a desired direction.
docs/robot.md has the details and the measured figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from courtside import validation
from courtside.frames import ARM_JOINT_NAMES
from courtside.kinematics import RobotModel

__all__ = ["DEFAULT_OPTIONS", "IKOptions", "IKResult", "clipped_ik", "to_chair_frame"]

N_ARM = len(ARM_JOINT_NAMES)
N_DOF = N_ARM + 1

# A step that moves [net_dr, net_dq] by less than this (m, rad) changes nothing that matters: the iteration has
# reached its fixed point (typically every joint that could still help is held at a limit), so stop early.
STALL_STEP = 1e-10

# Below this damping (m) the rounding error of J Jᵀ at an exact singularity can outweigh λ² and break the Cholesky
# factorisation.
MIN_DAMPING = 1e-6

IterationCallback = Callable[[int, float, NDArray[np.float64], float], None]
"""Called after every iteration with (iteration, net_dr, net_dq copy (7,), position error in m)."""


@dataclass(frozen=True)
class IKOptions:
    """The tuning of :func:`clipped_ik`'s iteration; the problem itself (target, seed, limits) is passed apart.

    :func:`clipped_ik` checks the values and raises ValueError naming the field that is wrong.

    Attributes
    ----------
    tol : float
        ε: stop when the racket centre is within this distance of ``x_d``, m.
    max_iter : int
        N: at most this many increments.
    damping : float
        λ₀ of the damped pseudo-inverse ``Jᵀ (J Jᵀ + λ² I)⁻¹``, m: the damping left at the target. Keeps steps
        finite at singular configurations.
    error_damping : float
        c in ``λ² = λ₀² + c ‖e‖²`` (Levenberg–Marquardt damping after Sugihara 2011): far from the target the
        steps are damped more, which keeps unreachable targets from thrashing; near it the iteration is
        Gauss–Newton. 0 gives a constant λ = λ₀.
    hold_saturated : bool
        Leave out of the next pseudo-inverse every coordinate held at a limit while the error pushes it further
        out, so that the others make up for it. With ``error_damping=0``, False gives the paper's iteration.
    joint_weights : array, shape (8,), optional
        Positive weights ``W`` of ``[r, q1..q7]`` in the weighted pseudo-inverse ``W Jᵀ (J W Jᵀ + λ² I)⁻¹``: a
        coordinate with a larger weight takes a larger share of the motion (e.g. weight the chair up to prefer
        moving it). Default: all 1, the paper's pseudo-inverse.
    normal_weight : float
        With ``normal_target``: metres of position error that one unit of normal-vector error counts for.
    normal_tol : float
        With ``normal_target``: largest angle between normal and target that counts as converged, rad.
    """

    tol: float = 1e-3
    max_iter: int = 100
    damping: float = 1e-2
    error_damping: float = 0.5
    hold_saturated: bool = True
    joint_weights: ArrayLike | None = None
    normal_weight: float = 0.3
    normal_tol: float = 0.02


DEFAULT_OPTIONS = IKOptions()
"""The options :func:`clipped_ik` uses when given none."""


@dataclass(frozen=True)
class IKResult:
    """Outcome of :func:`clipped_ik`.

    Attributes
    ----------
    net_dr : float
        Chair move from its current position, m. ``chair_position + net_dr`` is on the rail.
    net_dq : array, shape (7,)
        Arm joint offsets from the seed, rad. ``q_seed + net_dq`` is within the joint limits.
    error : float
        Final distance from the racket centre to ``x_d``, m.
    converged : bool
        Whether ``error <= tol`` (and, with a normal target, ``normal_error <= normal_tol``).
    iterations : int
        Increments applied (0 when the seed already meets the target).
    position : array, shape (3,)
        Final racket centre in the chair's frame, m.
    normal_error : float or None
        Final angle between the face normal and ``normal_target``, rad; None without a normal target.
    """

    net_dr: float
    net_dq: NDArray[np.float64]
    error: float
    converged: bool
    iterations: int
    position: NDArray[np.float64]
    normal_error: float | None = None


def to_chair_frame(point: ArrayLike, chair_position: float) -> NDArray[np.float64]:
    """A court-frame point (3,) in the frame of the chair at ``chair_position`` (m along the rail)."""
    chair_point = np.array(point, dtype=float)
    if chair_point.shape != (3,):
        raise ValueError(f"point must have shape (3,), got shape {chair_point.shape}")
    chair_point[1] -= chair_position
    return chair_point


def _bound_vector(value: ArrayLike, name: str) -> NDArray[np.float64]:
    array = np.asarray(value, dtype=float)
    if array.ndim == 0:
        array = np.full(N_ARM, float(array))
    if array.shape != (N_ARM,):
        raise ValueError(f"dq_limits {name} bound must have shape (7,) or be a number, got shape {array.shape}")
    return array


def _limit_box(
    model: RobotModel,
    q_seed: NDArray[np.float64],
    r_limits: tuple[float, float],
    dq_limits: tuple[ArrayLike, ArrayLike],
    chair_position: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lower and upper bounds (8,) on ``[net_dr, net_dq]``: the caller's limits intersected with the URDF's."""
    try:
        r_low, r_high = (float(v) for v in r_limits)
    except (TypeError, ValueError) as exc:
        raise ValueError("r_limits must be two numbers (lower, upper), m") from exc
    if math.isnan(r_low) or math.isnan(r_high):
        raise ValueError("r_limits must not be NaN")
    if r_low > r_high:
        raise ValueError(f"r_limits must have lower <= upper, got ({r_low}, {r_high})")
    try:
        dq_low_in, dq_high_in = dq_limits
    except (TypeError, ValueError) as exc:
        raise ValueError("dq_limits must be a pair (lower, upper) of arrays of shape (7,), rad") from exc
    dq_low, dq_high = _bound_vector(dq_low_in, "lower"), _bound_vector(dq_high_in, "upper")
    lower = np.empty(N_DOF)
    upper = np.empty(N_DOF)
    lower[0] = max(r_low, float(model.lower[0]) - chair_position)
    upper[0] = min(r_high, float(model.upper[0]) - chair_position)
    if lower[0] > upper[0]:
        raise ValueError(
            f"r_limits ({r_low}, {r_high}) leave no chair move on the rail "
            f"[{model.lower[0]}, {model.upper[0]}] m from chair_position {chair_position}"
        )
    np.maximum(dq_low, model.lower[1:] - q_seed, out=lower[1:])
    np.minimum(dq_high, model.upper[1:] - q_seed, out=upper[1:])
    # One test for the common case (NaN compares false, and lower > upper also where dq_limits are inverted);
    # the exact reason only on the way out.
    if np.count_nonzero(lower <= upper) != N_DOF:
        raise ValueError(_dq_limits_problem(model, q_seed, dq_low, dq_high))
    return lower, upper


def _dq_limits_problem(
    model: RobotModel, q_seed: NDArray[np.float64], dq_low: NDArray[np.float64], dq_high: NDArray[np.float64]
) -> str:
    """Why ``dq_limits`` leave an empty box, for the error message."""
    for name, bound in (("lower", dq_low), ("upper", dq_high)):
        if np.isnan(bound).any():
            return f"dq_limits {name} bound must not be NaN"
    for i in range(N_ARM):
        if dq_low[i] > dq_high[i]:
            return f"dq_limits must have lower <= upper, but {ARM_JOINT_NAMES[i]} has {dq_low[i]} > {dq_high[i]}"
    for i in range(N_ARM):
        if max(dq_low[i], model.lower[i + 1] - q_seed[i]) > min(dq_high[i], model.upper[i + 1] - q_seed[i]):
            return (
                f"dq_limits leave no offset of {ARM_JOINT_NAMES[i]} within its joint limits "
                f"[{model.lower[i + 1]}, {model.upper[i + 1]}] rad from the seed {q_seed[i]}"
            )
    return "dq_limits leave no feasible joint offsets"


def _solve_spd3(matrix: NDArray[np.float64], shift: float, rhs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Solve ``(matrix + shift I) y = rhs`` for a 3×3 symmetric positive-definite left side by Cholesky.

    Unrolled in Python: LAPACK through numpy or scipy costs 5–20 µs of call overhead for a 3×3 system.
    """
    (a00, a01, a02), (_, a11, a12), (_, _, a22) = matrix.tolist()
    b0, b1, b2 = rhs.tolist()
    l00 = math.sqrt(a00 + shift)
    l10 = a01 / l00
    l20 = a02 / l00
    l11 = math.sqrt(a11 + shift - l10 * l10)
    l21 = (a12 - l20 * l10) / l11
    l22 = math.sqrt(a22 + shift - l20 * l20 - l21 * l21)
    z0 = b0 / l00
    z1 = (b1 - l10 * z0) / l11
    z2 = (b2 - l20 * z0 - l21 * z1) / l22
    y2 = z2 / l22
    y1 = (z1 - l21 * y2) / l11
    y0 = (z0 - l10 * y1 - l20 * y2) / l00
    return np.array([y0, y1, y2])


def _solve_spd(matrix: NDArray[np.float64], shift: float, rhs: NDArray[np.float64]) -> NDArray[np.float64]:
    """Solve ``(matrix + shift I) y = rhs``, the left side symmetric positive definite, by Cholesky."""
    if matrix.shape == (3, 3):
        return _solve_spd3(matrix, shift, rhs)
    matrix = matrix + shift * np.eye(matrix.shape[0])
    return scipy.linalg.cho_solve(scipy.linalg.cho_factor(matrix, check_finite=False), rhs, check_finite=False)


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _joint_weights(joint_weights: ArrayLike | None) -> NDArray[np.float64] | None:
    """The weights ``W`` of ``[r, q1..q7]``, checked; None (the plain pseudo-inverse) without them."""
    if joint_weights is None:
        return None
    weights = validation.vector(joint_weights, "joint_weights", N_DOF)
    if not np.all((weights >= 1e-6) & (weights <= 1e6)):
        raise ValueError("joint_weights must all be positive, between 1e-6 and 1e6")
    return weights


def _normal_goal(
    normal_target: ArrayLike | None, normal_weight: float, normal_tol: float
) -> tuple[NDArray[np.float64] | None, float, float]:
    """The unit normal target, its weight and the cosine of its tolerance; (None, 0, 1) without a target."""
    if normal_target is None:
        return None, 0.0, 1.0
    goal = validation.vector(normal_target, "normal_target", 3)
    length = float(np.linalg.norm(goal))
    if length < 1e-12:
        raise ValueError("normal_target must not be zero")
    return (
        goal / length,
        validation.positive(normal_weight, "normal_weight"),
        math.cos(validation.positive(normal_tol, "normal_tol")),
    )


def clipped_ik(
    model: RobotModel,
    x_d: ArrayLike,
    q_seed: ArrayLike,
    r_limits: tuple[float, float],
    dq_limits: tuple[ArrayLike, ArrayLike],
    *,
    chair_position: float = 0.0,
    normal_target: ArrayLike | None = None,
    options: IKOptions = DEFAULT_OPTIONS,
    callback: IterationCallback | None = None,
) -> IKResult:
    """Chair move and arm offsets that put the racket centre on ``x_d``, clipped into limits (Algorithm 2).

    Parameters
    ----------
    model : RobotModel
        The robot (:meth:`courtside.kinematics.RobotModel.from_urdf`).
    x_d : array, shape (3,)
        Desired racket-centre position in the chair's frame, m (:func:`to_chair_frame`).
    q_seed : array, shape (7,)
        Seed arm configuration, rad (by default the ProMP mean at the hit phase).
    r_limits : (float, float)
        Lower and upper limit on ``net_dr``, m (±inf for none).
    dq_limits : (array (7,), array (7,))
        Lower and upper limits on ``net_dq``, rad (numbers apply to every joint; ±inf for none).
    chair_position : float
        Where the chair is now, m; ``chair_position + net_dr`` stays on the URDF's rail.
    normal_target : array, shape (3,), optional
        Also turn the racket face normal toward this direction (chair frame = court axes; normalised here).
    options : IKOptions
        The iteration's tuning: tolerances, iteration cap, damping, joint weights, the normal's weight and
        tolerance. Default: :data:`DEFAULT_OPTIONS`.
    callback : callable, optional
        Called after each iteration as ``callback(iteration, net_dr, net_dq, error)``.

    Returns
    -------
    IKResult
        The best clipped effort (the iterate closest to the target); ``converged`` says whether it reaches it.
        Every iterate, the returned one included, satisfies ``r_limits``, ``dq_limits``, the rail and the joint
        limits. Unreachable targets give ``converged=False``, never an exception or NaN.

    Raises
    ------
    ValueError
        On a non-finite target or seed, wrong shapes, limits with lower > upper, limits that leave no feasible
        move, or options with non-positive tolerances, damping below 1e-6 m, or weights outside [1e-6, 1e6].
    """
    tol, max_iter, damping = options.tol, options.max_iter, options.damping
    error_damping, hold_saturated, joint_weights = options.error_damping, options.hold_saturated, options.joint_weights
    normal_weight, normal_tol = options.normal_weight, options.normal_tol
    target = validation.vector(x_d, "x_d", 3)
    seed = validation.vector(q_seed, "q_seed", N_ARM)
    chair = float(chair_position)
    if not math.isfinite(chair):
        raise ValueError("chair_position must be finite")
    tolerance = validation.positive(tol, "tol")
    lam = float(damping)
    if not (math.isfinite(lam) and lam >= MIN_DAMPING):
        raise ValueError(f"damping must be at least {MIN_DAMPING} m (it keeps singular steps finite), got {damping!r}")
    error_damping = validation.non_negative(error_damping, "error_damping")
    if isinstance(max_iter, bool) or not isinstance(max_iter, int | np.integer) or max_iter < 0:
        raise ValueError(f"max_iter must be a non-negative integer, got {max_iter!r}")
    lower, upper = _limit_box(model, seed, r_limits, dq_limits, chair)
    weights = _joint_weights(joint_weights)
    normal_axis = model.racket_head.normal_axis
    normal_goal, normal_gain, cos_tolerance = _normal_goal(normal_target, normal_weight, normal_tol)

    base = np.zeros(N_DOF)
    base[1:] = seed
    net = np.minimum(np.maximum(0.0, lower), upper)
    q = base + net
    tol2 = tolerance * tolerance
    lam2 = lam * lam
    iterations = 0
    stalled = False
    # Whether any coordinate has touched a limit yet: until then there is nothing to hold.
    saturation_seen = bool(np.count_nonzero(net <= lower) or np.count_nonzero(net >= upper))
    best: tuple[float, float, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None

    while True:
        position, rotation, jacobian6 = model.pose_and_jacobian6(q, check=False)
        error = target - position
        err2 = float(error @ error)
        if normal_goal is None:
            done = err2 <= tol2
            task_error, task_jacobian, task_err2 = error, jacobian6[:3], err2
        else:
            normal = rotation[:, normal_axis]
            done = err2 <= tol2 and float(normal @ normal_goal) >= cos_tolerance
            # d normal = ω × normal = −[normal]× ω: only the two directions across the normal can be corrected.
            task_error = np.concatenate((error, normal_gain * (normal_goal - normal)))
            task_jacobian = np.vstack((jacobian6[:3], (-normal_gain * _skew(normal)) @ jacobian6[3:]))
            task_err2 = float(task_error @ task_error)
        if done or best is None or task_err2 < best[0]:
            best = (task_err2, err2, net, position, rotation)
        if callback is not None and iterations > 0:
            callback(iterations, float(net[0]), net[1:].copy(), math.sqrt(err2))
        if done or stalled or iterations >= max_iter:
            break

        scaled = task_jacobian if weights is None else task_jacobian * weights
        if hold_saturated and saturation_seen:
            descent = task_jacobian.T @ task_error
            held = ((net <= lower) & (descent < 0.0)) | ((net >= upper) & (descent > 0.0))
            if np.count_nonzero(held):
                scaled = scaled * ~held
        shift = lam2 + error_damping * task_err2
        step = scaled.T @ _solve_spd(scaled @ task_jacobian.T, shift, task_error)
        unclipped = net + step
        clipped = np.minimum(np.maximum(unclipped, lower), upper)
        if not saturation_seen:
            saturation_seen = bool(np.count_nonzero(clipped != unclipped))
        change = clipped - net
        stalled = float(change @ change) < STALL_STEP * STALL_STEP
        net = clipped
        q = base + net
        iterations += 1

    _, err2, net, position, rotation = best
    net_dq = net[1:].copy()
    net_dq.setflags(write=False)
    position.setflags(write=False)
    normal_error = None
    if normal_goal is not None:
        normal_error = math.acos(max(-1.0, min(1.0, float(rotation[:, normal_axis] @ normal_goal))))
    return IKResult(
        net_dr=float(net[0]),
        net_dq=net_dq,
        error=math.sqrt(err2),
        converged=bool(done),
        iterations=iterations,
        position=position,
        normal_error=normal_error,
    )
