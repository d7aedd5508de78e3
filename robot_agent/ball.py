"""Tennis-ball physics shared by the simulated lab and the EKF: flight, floor bounce, plane crossings, measurements.

Frame and units: the court frame of docs/design.md §3 (x from the robot toward the ball machine, y left along the rail,
z up, floor at z = 0), SI units. A ball state is an array of shape (6,) — position (m) then velocity (m/s) — or
(9,) with the spin vector (rad/s) appended. A (6,) state is a ball whose spin is not tracked: it flies without
Magnus lift and meets the floor without spin.

Flight (docs/design.md §4)::

    dp/dt = v
    dv/dt = g − k_D |v| v + k_M (ω × v)
    dω/dt = 0

with k_D = ρ C_D A / (2 m) and k_M = ρ c_L A r / (2 m): the lift coefficient is taken linear in the spin parameter,
C_L = c_L r|ω|/|v|, so that the lift force ½ ρ A C_L |v|² (ω̂ × v̂) becomes m k_M (ω × v). Spin decay in the air
(a time constant of several seconds) is neglected over a flight of ~1.5 s.

Integration is classical RK4 with steps of at most ``max_step``. A floor contact (ball centre at z = radius) is
located inside the step that crosses it (safeguarded Newton on the RK4 sub-step), the bounce map is applied at that
instant and the rest of the step is integrated after it, so a bounce never lands between samples or late.

Bounce: the normal velocity is reversed and scaled by the restitution e. The tangential impulse opposes the slip of
the contact point (v_t + ω × r_c, r_c = (0, 0, −r)): if the Coulomb bound μ j_n suffices to stop the slip the ball
leaves rolling (grip), otherwise it slides throughout and receives μ j_n. Spin changes by the angular impulse with
the moment of inertia α m r². A bounce that would leave the ball slower than ``rest_speed`` upward leaves it rolling
on the floor (no further bounces), which keeps the integrator from chattering.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside import validation
from courtside.frames import BALL_RADIUS, GRAVITY, Plane

BALL_MASS = 0.0577
"""Tennis ball mass, kg (ITF: 56.0–59.4 g)."""
AIR_DENSITY = 1.204
"""Air density ρ at 20 °C and sea level, kg/m³."""
DRAG_COEFFICIENT = 0.507
"""Drag coefficient C_D of a tennis ball at groundstroke speeds."""
BALL_AREA = math.pi * BALL_RADIUS**2
"""Cross-section A = π r², m²."""
DRAG_CONSTANT = AIR_DENSITY * DRAG_COEFFICIENT * BALL_AREA / (2.0 * BALL_MASS)
"""k_D = ρ C_D A / (2 m) ≈ 0.01865 1/m."""
LIFT_SLOPE = 0.8
"""c_L in C_L = c_L S (S = r|ω|/|v| the spin parameter): a linear fit of C_L = 1/(2 + 1/S) for S ≤ 0.2."""
MAGNUS_CONSTANT = AIR_DENSITY * LIFT_SLOPE * BALL_AREA * BALL_RADIUS / (2.0 * BALL_MASS)
"""k_M = ρ c_L A r / (2 m) ≈ 9.9e-4 (dimensionless): Magnus acceleration k_M (ω × v)."""
RESTITUTION = 0.75
"""Normal coefficient of restitution on the floor."""
FRICTION = 0.6
"""Sliding (Coulomb) friction coefficient between ball and floor, typical of a medium-pace hard court."""
INERTIA_FACTOR = 0.55
"""α in I = α m r² for a tennis ball (a thick shell: between 2/5 for a solid and 2/3 for a thin sphere)."""

_GZ = float(GRAVITY[2])
# flat indices of the white-acceleration noise in an n × n covariance: (p, p) ×3, (p, v) and (v, p) ×6, (v, v) ×3
_NOISE_INDEX = {
    n: np.array(
        [i * n + i for i in range(3)]
        + [i * n + i + 3 for i in range(3)]
        + [(i + 3) * n + i for i in range(3)]
        + [(i + 3) * n + i + 3 for i in range(3)]
    )
    for n in (6, 9)
}
_SPIN_BLOCK_INDEX = np.array([i * 9 + j for i in range(6) for j in range(3, 9)])
_EYE9 = np.eye(9)
_EYE9.setflags(write=False)
_CROSS_TOL = 1e-12
_MAX_EVENTS_PER_STEP = 64


@dataclass(frozen=True)
class BallParameters:
    """Physical parameters of the ball and the floor (defaults: docs/design.md §4).

    Attributes
    ----------
    drag : float
        k_D, 1/m.
    magnus : float
        k_M, dimensionless; only acts on states that carry spin.
    restitution : float
        Normal coefficient of restitution e, in [0, 1].
    friction : float
        Sliding friction coefficient μ, ≥ 0.
    inertia_factor : float
        α in I = α m r², in (0, 1].
    radius : float
        Ball radius r, m: the ball touches the floor when its centre is at z = r.
    rest_speed : float
        Upward speed (m/s) below which a bounce leaves the ball rolling instead of bouncing again.
    restitution_std, friction_std : float
        Ball-to-ball spread of e and μ. The deterministic flight uses the nominal values; a filter inflates its
        covariance at a bounce by this uncertainty (``BallFlight.propagate_gaussian``).
    """

    drag: float = DRAG_CONSTANT
    magnus: float = MAGNUS_CONSTANT
    restitution: float = RESTITUTION
    friction: float = FRICTION
    inertia_factor: float = INERTIA_FACTOR
    radius: float = BALL_RADIUS
    rest_speed: float = 0.05
    restitution_std: float = 0.02
    friction_std: float = 0.05

    def __post_init__(self) -> None:
        for name in (
            "drag",
            "magnus",
            "restitution",
            "friction",
            "inertia_factor",
            "radius",
            "rest_speed",
            "restitution_std",
            "friction_std",
        ):
            value = validation.finite(getattr(self, name), f"ball parameter {name}")
            if value < 0.0:
                raise ValueError(f"ball parameter {name} must not be negative, got {value}")
            object.__setattr__(self, name, value)
        if self.restitution > 1.0:
            raise ValueError(f"ball parameter restitution must be at most 1, got {self.restitution}")
        if not 0.0 < self.inertia_factor <= 1.0:
            raise ValueError(f"ball parameter inertia_factor must be in (0, 1], got {self.inertia_factor}")
        if self.radius == 0.0:
            raise ValueError("ball parameter radius must be positive, got 0.0")


@dataclass(frozen=True, eq=False)
class PlaneCrossing:
    """Where and when a ball trajectory crosses a plane.

    Attributes
    ----------
    time : float
        Crossing time, s (same clock as the state's time).
    point : ndarray, shape (3,)
        Ball centre at the crossing, court frame, m.
    velocity : ndarray, shape (3,)
        Ball velocity at the crossing, m/s.
    state : ndarray, shape (6,) or (9,)
        Full state at the crossing.
    n_bounces : int
        Floor bounces between the start state and the crossing.
    point_cov : ndarray, shape (3, 3), or None
        Covariance of the hit point (m²), when the start state came with a covariance. It is singular along the
        plane normal: the point lies in the plane.
    time_var : float or None
        Variance of the crossing time (s²), when the start state came with a covariance.
    """

    time: float
    point: NDArray[np.float64]
    velocity: NDArray[np.float64]
    state: NDArray[np.float64]
    n_bounces: int
    point_cov: NDArray[np.float64] | None = None
    time_var: float | None = None


@dataclass(frozen=True, eq=False)
class BallMeasurement:
    """One ball position measured by one camera.

    Attributes
    ----------
    stamp : float
        Capture time, s, on the robot's clock.
    camera : str
        Name of the camera unit that measured it.
    position : ndarray, shape (3,)
        Measured ball centre, court frame, m.
    covariance : ndarray, shape (3, 3)
        Measurement covariance reported by the camera's noise model, m², symmetric positive definite.
    received : float
        Time the measurement arrived at the robot (capture + latency), s, robot clock; not before ``stamp``.

    The arrays are stored as read-only copies: the caller's arrays are never kept or changed.
    """

    stamp: float
    camera: str
    position: NDArray[np.float64]
    covariance: NDArray[np.float64]
    received: float

    def __post_init__(self) -> None:
        stamp = validation.finite(self.stamp, "measurement stamp")
        received = validation.finite(self.received, "measurement received time")
        if received < stamp:
            raise ValueError(f"measurement received at {received} s, before its capture stamp {stamp} s")
        if not isinstance(self.camera, str) or not self.camera:
            raise ValueError("measurement camera must be a non-empty string")
        position = np.array(self.position, dtype=float)
        if position.shape != (3,):
            raise ValueError(f"measurement position must have shape (3,), got {position.shape}")
        if not np.all(np.isfinite(position)):
            raise ValueError("measurement position must be finite")
        covariance = np.array(self.covariance, dtype=float)
        if covariance.shape != (3, 3):
            raise ValueError(f"measurement covariance must have shape (3, 3), got {covariance.shape}")
        if not np.all(np.isfinite(covariance)):
            raise ValueError("measurement covariance must be finite")
        if not np.allclose(covariance, covariance.T, rtol=1e-9, atol=1e-15):
            raise ValueError("measurement covariance must be symmetric")
        try:
            np.linalg.cholesky(covariance)
        except np.linalg.LinAlgError:
            raise ValueError("measurement covariance must be positive definite") from None
        position.setflags(write=False)
        covariance.setflags(write=False)
        object.__setattr__(self, "stamp", stamp)
        object.__setattr__(self, "received", received)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "covariance", covariance)

    @property
    def latency(self) -> float:
        """Time from capture to arrival, s."""
        return self.received - self.stamp


def _accel(
    vx: float, vy: float, vz: float, wx: float, wy: float, wz: float, k: float, km: float, rolling: bool
) -> tuple[float, float, float]:
    s = math.sqrt(vx * vx + vy * vy + vz * vz)
    ax = -k * s * vx + km * (wy * vz - wz * vy)
    ay = -k * s * vy + km * (wz * vx - wx * vz)
    if rolling:
        return ax, ay, 0.0
    return ax, ay, _GZ - k * s * vz + km * (wx * vy - wy * vx)


def _rk4(x: Sequence[float], h: float, k: float, km: float, rolling: bool) -> list[float]:
    """One classical RK4 step of length h (no events). The spin of a (9,) state is constant."""
    px, py, pz, vx, vy, vz = x[0], x[1], x[2], x[3], x[4], x[5]
    if len(x) == 9:
        wx, wy, wz = x[6], x[7], x[8]
    else:
        wx = wy = wz = 0.0
        km = 0.0
    hh = 0.5 * h
    a1x, a1y, a1z = _accel(vx, vy, vz, wx, wy, wz, k, km, rolling)
    v2x, v2y, v2z = vx + hh * a1x, vy + hh * a1y, vz + hh * a1z
    a2x, a2y, a2z = _accel(v2x, v2y, v2z, wx, wy, wz, k, km, rolling)
    v3x, v3y, v3z = vx + hh * a2x, vy + hh * a2y, vz + hh * a2z
    a3x, a3y, a3z = _accel(v3x, v3y, v3z, wx, wy, wz, k, km, rolling)
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    a4x, a4y, a4z = _accel(v4x, v4y, v4z, wx, wy, wz, k, km, rolling)
    h6 = h / 6.0
    out = [
        px + h6 * (vx + 2.0 * (v2x + v3x) + v4x),
        py + h6 * (vy + 2.0 * (v2y + v3y) + v4y),
        pz + h6 * (vz + 2.0 * (v2z + v3z) + v4z),
        vx + h6 * (a1x + 2.0 * (a2x + a3x) + a4x),
        vy + h6 * (a1y + 2.0 * (a2y + a3y) + a4y),
        vz + h6 * (a1z + 2.0 * (a2z + a3z) + a4z),
    ]
    if len(x) == 9:
        out.extend((wx, wy, wz))
    return out


@dataclass
class _Flow:
    """Result of a propagation: state, time, optional covariance / Jacobian, bounces, and crossing flag."""

    state: Sequence[float]
    time: float
    covariance: NDArray[np.float64] | None
    jacobian: NDArray[np.float64] | None
    n_bounces: int
    crossed: bool


class BallFlight:
    """The ball's flight: RK4 integration with floor bounces located inside the step.

    Parameters
    ----------
    params : BallParameters
        Ball and floor parameters.
    max_step : float
        Longest RK4 step, s. The flow is smooth between bounces (drag time constant 1/(k_D |v|) ≈ 2.7 s at
        20 m/s) and events are located inside the step, so 50 ms steps put the hit point within 0.1 µm of a
        1 ms-step integration over a 1.5 s flight (see docs/ball.md).
    """

    def __init__(self, params: BallParameters | None = None, *, max_step: float = 0.05) -> None:
        self.params = BallParameters() if params is None else params
        if not isinstance(self.params, BallParameters):
            raise ValueError("params must be a BallParameters")
        step = validation.finite(max_step, "max_step")
        if step <= 0.0:
            raise ValueError(f"max_step must be positive, got {step}")
        self.max_step = step
        self._noise_cache: dict[tuple[int, float, float], NDArray[np.float64]] = {}

    # ------------------------------------------------------------------ validation
    @staticmethod
    def _state_list(state: ArrayLike) -> list[float]:
        array = np.asarray(state, dtype=float)
        if array.shape not in ((6,), (9,)):
            raise ValueError(f"ball state must have shape (6,) or (9,), got {array.shape}")
        if not np.all(np.isfinite(array)):
            raise ValueError("ball state must be finite")
        return array.tolist()

    @staticmethod
    def _interval(t0: float, t1: float) -> tuple[float, float]:
        start = validation.finite(t0, "t0")
        end = validation.finite(t1, "t1")
        if end < start:
            raise ValueError(f"t1 must not be before t0 (t0={start}, t1={end})")
        return start, end

    @staticmethod
    def _covariance(covariance: ArrayLike, n: int) -> NDArray[np.float64]:
        cov = np.array(covariance, dtype=float)
        if cov.shape != (n, n):
            raise ValueError(f"covariance must have shape ({n}, {n}) to match the state, got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise ValueError("covariance must be finite")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-15):
            raise ValueError("covariance must be symmetric")
        return cov

    # ------------------------------------------------------------------ public API
    def derivative(self, state: ArrayLike) -> NDArray[np.float64]:
        """Time derivative of a state, shape like ``state`` (velocity, acceleration, and zero spin change)."""
        x = self._state_list(state)
        return np.array(self._derivative(x, self._rolling(x)))

    def step(self, state: ArrayLike, dt: float) -> NDArray[np.float64]:
        """State after ``dt`` seconds (dt ≥ 0), bounces included. ``state`` has shape (6,) or (9,)."""
        x = self._state_list(state)
        h = validation.finite(dt, "dt")
        if h < 0.0:
            raise ValueError(f"dt must not be negative, got {h}")
        return np.array(self._flow(x, 0.0, h).state)

    def propagate(self, state: ArrayLike, t0: float, t1: float) -> NDArray[np.float64]:
        """State at time ``t1`` of a ball in ``state`` at time ``t0`` (t1 ≥ t0)."""
        start, end = self._interval(t0, t1)
        return np.array(self._flow(self._state_list(state), start, end).state)

    def simulate(
        self, state: ArrayLike, t0: float, t1: float, dt: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Sampled trajectory from ``t0`` to ``t1``.

        Returns
        -------
        times : ndarray, shape (n_steps,)
            t0, t0 + dt, …, the last sample at or before t1 (t1 itself when it falls on the grid).
        states : ndarray, shape (n_steps, 6) or (n_steps, 9)
            States at those times; bounces between samples are located exactly inside the integration.
        """
        start, end = self._interval(t0, t1)
        interval = validation.finite(dt, "dt")
        if interval <= 0.0:
            raise ValueError(f"dt must be positive, got {interval}")
        n_steps = math.floor((end - start) / interval * (1.0 + 1e-12)) + 1
        times = start + interval * np.arange(n_steps)
        x: Sequence[float] = self._state_list(state)
        states = np.empty((n_steps, len(x)))
        states[0] = x
        for i in range(1, n_steps):
            x = self._flow(x, float(times[i - 1]), float(times[i])).state
            states[i] = x
        return times, states

    def jacobian(self, state: ArrayLike, t0: float, t1: float) -> NDArray[np.float64]:
        """∂x(t1)/∂x(t0), shape (n, n), through bounces (saltation matrix at each bounce).

        Each RK4 step is linearised at its mid-step velocity and its transition matrix is the third-order
        expansion of exp(A h); at a bounce the saltation matrix accounts for the bounce map and for the
        perturbation of the contact time.
        """
        start, end = self._interval(t0, t1)
        x = self._state_list(state)
        flow = self._flow(x, start, end, jacobian=np.eye(len(x)))
        return cast(NDArray[np.float64], flow.jacobian)

    def propagate_gaussian(
        self,
        state: ArrayLike,
        covariance: ArrayLike,
        t0: float,
        t1: float,
        *,
        process_noise: float = 0.0,
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and covariance at ``t1`` of a Gaussian ball state at ``t0`` (linearised propagation).

        ``process_noise`` is the spectral density q (m²/s³) of a white acceleration on each axis; at each bounce
        the covariance is inflated by the spread of restitution and friction (``BallParameters.*_std``).
        """
        start, end = self._interval(t0, t1)
        x = self._state_list(state)
        q = validation.finite(process_noise, "process_noise")
        if q < 0.0:
            raise ValueError(f"process_noise must not be negative, got {q}")
        flow = self._flow(x, start, end, covariance=self._covariance(covariance, len(x)), q=q)
        return np.array(flow.state), cast(NDArray[np.float64], flow.covariance)

    def crossing(
        self,
        state: ArrayLike,
        t0: float,
        plane: Plane,
        *,
        horizon: float = 3.0,
        covariance: ArrayLike | None = None,
        process_noise: float = 0.0,
    ) -> PlaneCrossing | None:
        """The first crossing of ``plane`` by the ball in ``state`` at ``t0``, within ``horizon`` seconds.

        Sign convention: a crossing is the ball passing from the side the normal points to (signed distance
        > 0) to the other side (≤ 0), i.e. moving against the normal. For the incoming ball (from +x toward
        −x) use a normal of (1, 0, 0); for the returned ball flying toward +x use (−1, 0, 0). A ball that starts
        on the negative side must first come back before it can cross.

        The crossing time is located inside the RK4 step (Newton on the sub-step), through any number of
        bounces. With ``covariance`` (shape (n, n)) the hit-point covariance and arrival-time variance are
        propagated linearly: with P the position covariance at the crossing, v the velocity and n the normal,
        ``point_cov = Π P Πᵀ`` with ``Π = I − v nᵀ / (n·v)`` and ``time_var = nᵀ P n / (n·v)²``.

        Returns None when the ball does not cross within the horizon.
        """
        if not isinstance(plane, Plane):
            raise ValueError("plane must be a courtside.frames.Plane")
        start = validation.finite(t0, "t0")
        span = validation.finite(horizon, "horizon")
        if span <= 0.0:
            raise ValueError(f"horizon must be positive, got {span}")
        x = self._state_list(state)
        cov = None if covariance is None else self._covariance(covariance, len(x))
        q = validation.finite(process_noise, "process_noise")
        if q < 0.0:
            raise ValueError(f"process_noise must not be negative, got {q}")
        return self._crossing(x, start, plane, span, cov, q)

    def path(self, state: ArrayLike, t0: float, t1: float) -> FlightPath:
        """The flight as a function of time on [t0, t1] (see ``FlightPath``), e.g. for the cameras."""
        return FlightPath(self, state, t0, t1)

    # ------------------------------------------------------------------ internals
    def _rolling(self, x: Sequence[float]) -> bool:
        return x[5] == 0.0 and abs(x[2] - self.params.radius) <= 1e-9

    def _derivative(self, x: Sequence[float], rolling: bool) -> list[float]:
        p = self.params
        spin = len(x) == 9
        w = (x[6], x[7], x[8]) if spin else (0.0, 0.0, 0.0)
        ax, ay, az = _accel(x[3], x[4], x[5], *w, p.drag, p.magnus if spin else 0.0, rolling)
        vz = 0.0 if rolling else x[5]
        out = [x[3], x[4], vz, ax, ay, az]
        if spin:
            out.extend((0.0, 0.0, 0.0))
        return out

    def _transition(self, x0: Sequence[float], x1: Sequence[float], h: float, rolling: bool) -> NDArray[np.float64]:
        """Transition matrix of one RK4 step, the flow linearised at the mid-step velocity.

        Without spin and off the floor the linearised flow is exp(A h) with A = [[0, I], [0, D]] and
        D = −k s (I + û ûᵀ) (s = |v|, û = v/s), whose exponential is closed-form: rates k s across û and 2 k s
        along it. With spin (Magnus terms) or while rolling, exp(A h) is expanded to third order.
        """
        p = self.params
        n = len(x0)
        vx, vy, vz = 0.5 * (x0[3] + x1[3]), 0.5 * (x0[4] + x1[4]), 0.5 * (x0[5] + x1[5])
        s = math.sqrt(vx * vx + vy * vy + vz * vz)
        k = p.drag
        if n == 6 and not rolling:
            rate = k * s
            if rate * h < 1e-12:
                phi = np.eye(6)
                phi[0, 3] = phi[1, 4] = phi[2, 5] = h
                return phi
            e1, e2 = math.exp(-rate * h), math.exp(-2.0 * rate * h)
            c1, c2 = (1.0 - e1) / rate, (1.0 - e2) / (2.0 * rate)
            ux, uy, uz = vx / s, vy / s, vz / s
            xx, yy, zz, xy, xz, yz = ux * ux, uy * uy, uz * uz, ux * uy, ux * uz, uy * uz
            dc, de = c2 - c1, e2 - e1
            # Φ = [[I, c1 I + (c2 − c1) û ûᵀ], [0, e1 I + (e2 − e1) û ûᵀ]]
            return np.array(
                (
                    1.0, 0.0, 0.0, c1 + dc * xx, dc * xy, dc * xz,
                    0.0, 1.0, 0.0, dc * xy, c1 + dc * yy, dc * yz,
                    0.0, 0.0, 1.0, dc * xz, dc * yz, c1 + dc * zz,
                    0.0, 0.0, 0.0, e1 + de * xx, de * xy, de * xz,
                    0.0, 0.0, 0.0, de * xy, e1 + de * yy, de * yz,
                    0.0, 0.0, 0.0, de * xz, de * yz, e1 + de * zz,
                )
            ).reshape(6, 6)  # fmt: skip
        if n == 9 and not rolling and s > 0.0:
            return self._transition_spin(vx, vy, vz, s, x0[6], x0[7], x0[8], h)
        A = np.zeros((n, n))
        A[0, 3] = A[1, 4] = A[2, 5] = 1.0
        if s > 0.0:
            c = -k / s
            A[3:6, 3:6] = [
                [c * (s * s + vx * vx), c * vx * vy, c * vx * vz],
                [c * vx * vy, c * (s * s + vy * vy), c * vy * vz],
                [c * vx * vz, c * vy * vz, c * (s * s + vz * vz)],
            ]
        if n == 9:
            km = p.magnus
            wx, wy, wz = x0[6], x0[7], x0[8]
            # d(ω × v)/dv = [ω]×, d(ω × v)/dω = −[v]×
            A[3:6, 3:6] += [[0.0, -km * wz, km * wy], [km * wz, 0.0, -km * wx], [-km * wy, km * wx, 0.0]]
            A[3:6, 6:9] = [[0.0, km * vz, -km * vy], [-km * vz, 0.0, km * vx], [km * vy, -km * vx, 0.0]]
        if rolling:
            A[2, 5] = 0.0
            A[5, :] = 0.0
        Ah = A * h
        eye = np.eye(n)
        return eye + Ah @ (eye + 0.5 * Ah @ (eye + Ah / 3.0 @ (eye + 0.25 * Ah)))

    def _transition_spin(
        self, vx: float, vy: float, vz: float, s: float, wx: float, wy: float, wz: float, h: float
    ) -> NDArray[np.float64]:
        """Transition of a (9,) state: the closed-form drag part plus the Magnus terms to first order in k_M.

        With K = k_M [ω]× and M = −k_M [v]× (so that D M = −k s M, since ûᵀ[v]× = 0): Φ_vv = E + h K,
        Φ_pv = Ψ + h²/2 K, Φ_vω = (h − k s h²/2) M, Φ_pω = (h²/2 − k s h³/6) M. The terms left out are of order
        h² k_M |ω| k s: about 1e-4 for a 50 ms step at 200 rad/s, far below 1e-6 at the filter's millisecond steps.
        """
        p = self.params
        k, km = p.drag, p.magnus
        rate = k * s
        e1, e2 = math.exp(-rate * h), math.exp(-2.0 * rate * h)
        if rate * h < 1e-12:
            c1 = c2 = h
        else:
            c1, c2 = (1.0 - e1) / rate, (1.0 - e2) / (2.0 * rate)
        ux, uy, uz = vx / s, vy / s, vz / s
        xx, yy, zz, xy, xz, yz = ux * ux, uy * uy, uz * uz, ux * uy, ux * uz, uy * uz
        dc, de = c2 - c1, e2 - e1
        kx, ky, kz = km * wx, km * wy, km * wz
        mx, my, mz = km * vx, km * vy, km * vz
        hk, h2k = h, 0.5 * h * h
        fv, fp = h - 0.5 * rate * h * h, 0.5 * h * h - rate * h * h * h / 6.0
        phi = _EYE9.copy()  # np.eye is a Python-level function: a copy of a template is several times cheaper
        # rows 0–5, columns 3–8: the only entries that differ from the identity
        phi.flat[_SPIN_BLOCK_INDEX] = (
            c1 + dc * xx, dc * xy - h2k * kz, dc * xz + h2k * ky, 0.0, fp * mz, -fp * my,
            dc * xy + h2k * kz, c1 + dc * yy, dc * yz - h2k * kx, -fp * mz, 0.0, fp * mx,
            dc * xz - h2k * ky, dc * yz + h2k * kx, c1 + dc * zz, fp * my, -fp * mx, 0.0,
            e1 + de * xx, de * xy - hk * kz, de * xz + hk * ky, 0.0, fv * mz, -fv * my,
            de * xy + hk * kz, e1 + de * yy, de * yz - hk * kx, -fv * mz, 0.0, fv * mx,
            de * xz - hk * ky, de * yz + hk * kx, e1 + de * zz, fv * my, -fv * mx, 0.0,
        )  # fmt: skip
        return phi

    def _process_noise(self, n: int, h: float, q: float) -> NDArray[np.float64]:
        """Discrete covariance of a white acceleration of density q (m²/s³) per axis over h seconds."""
        key = (n, h, q)
        cached = self._noise_cache.get(key)
        if cached is not None:
            return cached
        Q = self._white_acceleration(n, h, q)
        Q.setflags(write=False)
        if len(self._noise_cache) >= 16:
            self._noise_cache.clear()
        self._noise_cache[key] = Q
        return Q

    @staticmethod
    def _white_acceleration(n: int, h: float, q: float) -> NDArray[np.float64]:
        a, b, c = q * h * h * h / 3.0, q * h * h / 2.0, q * h
        if n == 6:
            return np.array(
                (
                    a, 0.0, 0.0, b, 0.0, 0.0,
                    0.0, a, 0.0, 0.0, b, 0.0,
                    0.0, 0.0, a, 0.0, 0.0, b,
                    b, 0.0, 0.0, c, 0.0, 0.0,
                    0.0, b, 0.0, 0.0, c, 0.0,
                    0.0, 0.0, b, 0.0, 0.0, c,
                )
            ).reshape(6, 6)  # fmt: skip
        return np.array(
            (
                a, 0.0, 0.0, b, 0.0, 0.0, 0.0, 0.0, 0.0,
                0.0, a, 0.0, 0.0, b, 0.0, 0.0, 0.0, 0.0,
                0.0, 0.0, a, 0.0, 0.0, b, 0.0, 0.0, 0.0,
                b, 0.0, 0.0, c, 0.0, 0.0, 0.0, 0.0, 0.0,
                0.0, b, 0.0, 0.0, c, 0.0, 0.0, 0.0, 0.0,
                0.0, 0.0, b, 0.0, 0.0, c, 0.0, 0.0, 0.0,
            )
            + (0.0,) * 27
        ).reshape(9, 9)  # fmt: skip

    def _gaussian_step(
        self, x: Sequence[float], covariance: NDArray[np.float64], h: float, q: float
    ) -> tuple[Sequence[float], NDArray[np.float64], int]:
        """Mean and covariance after h seconds: the filter's prediction (same result as ``_flow``, faster path)."""
        r = self.params.radius
        if h <= self.max_step and x[2] >= r and not self._rolling(x):
            y = _rk4(x, h, self.params.drag, self.params.magnus, False)
            if y[2] >= r:
                phi = self._transition(x, y, h, False)
                covariance = phi @ covariance @ phi.T
                if q > 0.0:
                    a, b, c = q * h * h * h / 3.0, q * h * h / 2.0, q * h
                    covariance.flat[_NOISE_INDEX[len(x)]] += (a, a, a, b, b, b, b, b, b, c, c, c)
                return y, covariance, 0
        flow = self._flow(x, 0.0, h, covariance=covariance, q=q)
        return flow.state, cast(NDArray[np.float64], flow.covariance), flow.n_bounces

    def _bounce_map(self, x: Sequence[float], restitution: float, friction: float) -> list[float]:
        """State just after a floor contact of state ``x`` (position unchanged, z at the floor)."""
        p = self.params
        r = p.radius
        vx, vy, vz = x[3], x[4], x[5]
        spin = len(x) == 9
        wx, wy = (x[6], x[7]) if spin else (0.0, 0.0)
        j_n = (1.0 + restitution) * max(-vz, 0.0)
        # slip of the contact point r_c = (0, 0, −r): v_t + ω × r_c
        ux, uy = vx - r * wy, vy + r * wx
        slip = math.hypot(ux, uy)
        alpha = p.inertia_factor
        if slip > 0.0:
            j_stop = slip * alpha / (1.0 + alpha)
            j_t = min(friction * j_n, j_stop)
            ex, ey = ux / slip, uy / slip
        else:
            j_t, ex, ey = 0.0, 0.0, 0.0
        out_vz = -restitution * vz
        out = list(x)
        out[3] = vx - j_t * ex
        out[4] = vy - j_t * ey
        out[5] = out_vz
        if out_vz < p.rest_speed:
            out[2] = r
            out[5] = 0.0
        if spin:
            out[6] = wx - j_t * ey / (alpha * r)
            out[7] = wy + j_t * ex / (alpha * r)
        return out

    def _bounce_jacobian(
        self, x: Sequence[float]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """Jacobian of the bounce map at the contact state ``x`` and its sensitivities to e and μ.

        The tangential impulse per unit mass is T = β u (grip, β = α / (1 + α)) or μ (1 + e)(−v_z) û (sliding),
        with u = (v_x − r ω_y, v_y + r ω_x) the slip; the outputs are v_t − T, −e v_z and ω ± T/(α r). In the
        sliding regime ∂T/∂u = |T| (I − ûûᵀ)/|u|. Returns D (n, n), ∂x⁺/∂e (n,) and ∂x⁺/∂μ (n,).
        """
        p = self.params
        n = len(x)
        r, alpha, e, mu = p.radius, p.inertia_factor, p.restitution, p.friction
        vx, vy, vz = x[3], x[4], x[5]
        spin = n == 9
        wx, wy = (x[6], x[7]) if spin else (0.0, 0.0)
        ux, uy = vx - r * wy, vy + r * wx
        slip = math.hypot(ux, uy)
        beta = alpha / (1.0 + alpha)
        j_n = (1.0 + e) * max(-vz, 0.0)
        D = np.eye(n)
        d_e, d_mu = np.zeros(n), np.zeros(n)
        if slip > 0.0 and mu * j_n < slip * beta:  # sliding throughout the contact
            j_t = mu * j_n
            ex, ey = ux / slip, uy / slip
            g = j_t / slip
            # ∂T/∂u = g (I − ê êᵀ); ∂T/∂v_z = −μ (1 + e) ê
            dTu = ((g * (1.0 - ex * ex), -g * ex * ey), (-g * ex * ey, g * (1.0 - ey * ey)))
            dTvz = (-mu * (1.0 + e) * ex, -mu * (1.0 + e) * ey)
            dTe = (mu * max(-vz, 0.0) * ex, mu * max(-vz, 0.0) * ey)
            dTmu = ((1.0 + e) * max(-vz, 0.0) * ex, (1.0 + e) * max(-vz, 0.0) * ey)
        else:  # grip: the ball leaves rolling, T = β u
            dTu = ((beta, 0.0), (0.0, beta))
            dTvz = dTe = dTmu = (0.0, 0.0)
        # u = U (v_x, v_y, ω_x, ω_y) with U = [[1, 0, 0, −r], [0, 1, r, 0]]
        dT = [(row[0], row[1], row[1] * r, -row[0] * r) for row in dTu]  # ∂T/∂(v_x, v_y, ω_x, ω_y)
        columns = (3, 4, 6, 7) if spin else (3, 4)
        rows = ((3, -1.0, 0), (4, -1.0, 1)) + (((6, -1.0 / (alpha * r), 1), (7, 1.0 / (alpha * r), 0)) if spin else ())
        for row, sign, component in rows:
            for k, column in enumerate(columns):
                D[row, column] += sign * dT[component][k]
            D[row, 5] += sign * dTvz[component]
            d_e[row] = sign * dTe[component]
            d_mu[row] = sign * dTmu[component]
        if -e * vz < p.rest_speed:  # left rolling: v_z⁺ = 0 whatever the perturbation
            D[5, 5] = 0.0
        else:
            D[5, 5] = -e
            d_e[5] = -vz
        return D, d_e, d_mu

    def _bounce_linearisation(
        self, before: Sequence[float], after: Sequence[float], want_noise: bool
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Saltation matrix of the bounce and, if asked, the covariance it adds from the spread of e and μ."""
        p = self.params
        D, d_e, d_mu = self._bounce_jacobian(before)
        f_minus = np.array(self._derivative(before, False))
        f_plus = np.array(self._derivative(after, self._rolling(after)))
        vz = before[5]
        saltation = D.copy()
        if vz < 0.0:
            saltation[:, 2] += (f_plus - D @ f_minus) / vz
        noise = None
        if want_noise:
            noise = p.restitution_std**2 * np.outer(d_e, d_e) + p.friction_std**2 * np.outer(d_mu, d_mu)
        return saltation, noise

    def _locate(
        self,
        x: Sequence[float],
        h: float,
        y_end: Sequence[float],
        rolling: bool,
        g: Callable[[Sequence[float]], tuple[float, float]],
    ) -> tuple[float, Sequence[float]]:
        """Sub-step τ in (0, h] where g goes from > 0 to ≤ 0 along the RK4 flow from x (safeguarded Newton).

        ``y_end`` is the RK4 state after the whole step h. Returns τ and the state there.
        """
        p = self.params
        lo, hi, y_hi = 0.0, h, y_end
        g_lo, g_hi = g(x)[0], g(y_end)[0]
        tau = h * g_lo / (g_lo - g_hi) if g_lo > g_hi else h
        for _ in range(60):
            y = _rk4(x, tau, p.drag, p.magnus, rolling)
            value, slope = g(y)
            if abs(value) <= _CROSS_TOL:
                return tau, y
            if value > 0.0:
                lo = tau
            else:
                hi, y_hi = tau, y
            if hi - lo <= 1e-15 * max(1.0, h):
                break
            newton = tau - value / slope if slope != 0.0 else lo
            tau = newton if lo < newton < hi else 0.5 * (lo + hi)
        return hi, y_hi

    def _flow(
        self,
        x: Sequence[float],
        t0: float,
        t1: float,
        *,
        covariance: NDArray[np.float64] | None = None,
        q: float = 0.0,
        jacobian: NDArray[np.float64] | None = None,
        plane: Plane | None = None,
    ) -> _Flow:
        """Integrate from (t0, x) to t1 or, with ``plane``, to its first crossing (then ``crossed`` is True)."""
        p = self.params
        r, k, km = p.radius, p.drag, p.magnus
        t = t0
        n_bounces = 0
        events = 0
        want_linear = covariance is not None or jacobian is not None
        if plane is not None:
            nx, ny, nz = (float(c) for c in plane.normal)
            offset = float(plane.normal @ plane.point)

            def distance(state: Sequence[float]) -> tuple[float, float]:
                return (
                    nx * state[0] + ny * state[1] + nz * state[2] - offset,
                    nx * state[3] + ny * state[4] + nz * state[5],
                )

        while t < t1:
            final = t1 - t <= self.max_step
            h = t1 - t if final else self.max_step
            rolling = self._rolling(x)
            bounce = False
            if not rolling and x[2] < r and x[5] < 0.0:
                y, h, bounce = x, 0.0, True  # already at or below the floor and moving down: bounce now
            else:
                y = _rk4(x, h, k, km, rolling)
                if not rolling and y[2] < r:
                    if x[2] > r:

                        def floor(state: Sequence[float]) -> tuple[float, float]:
                            return state[2] - r, state[5]

                        h, y = self._locate(x, h, y, rolling, floor)
                        bounce = True
                    elif x[5] > 0.0 and x[5] < -_GZ * h:
                        # leaving the floor slowly: it comes down again inside this step, so step to the apex first
                        h = x[5] / -_GZ
                        y = _rk4(x, h, k, km, rolling)
                        final = False
            if plane is not None and h > 0.0 and distance(x)[0] > 0.0 >= distance(y)[0]:
                h, y = self._locate(x, h, y, rolling, distance)
                if want_linear:
                    covariance, jacobian = self._linear_step(x, y, h, rolling, covariance, q, jacobian)
                return _Flow(y, t + h, covariance, jacobian, n_bounces, True)
            if want_linear and h > 0.0:
                covariance, jacobian = self._linear_step(x, y, h, rolling, covariance, q, jacobian)
            t = t1 if (final and not bounce) else t + h
            if bounce:
                events += 1
                if events > _MAX_EVENTS_PER_STEP * max(1.0, (t1 - t0) / self.max_step):
                    raise RuntimeError("ball flight: too many floor contacts; the state is inconsistent")
                y, covariance, jacobian = self._bounce(y, covariance, jacobian, want_linear)
                n_bounces += 1
            x = y
        return _Flow(x, t, covariance, jacobian, n_bounces, False)

    def _bounce(
        self,
        y: Sequence[float],
        covariance: NDArray[np.float64] | None,
        jacobian: NDArray[np.float64] | None,
        want_linear: bool,
    ) -> tuple[list[float], NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """The state just after a floor contact at ``y``, and the covariance and Jacobian carried across it."""
        p = self.params
        after = self._bounce_map(y, p.restitution, p.friction)
        if want_linear:
            saltation, noise = self._bounce_linearisation(y, after, covariance is not None)
            if covariance is not None and noise is not None:
                covariance = saltation @ covariance @ saltation.T + noise
            if jacobian is not None:
                jacobian = saltation @ jacobian
        return after, covariance, jacobian

    def _linear_step(
        self,
        x: Sequence[float],
        y: Sequence[float],
        h: float,
        rolling: bool,
        covariance: NDArray[np.float64] | None,
        q: float,
        jacobian: NDArray[np.float64] | None,
    ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64] | None]:
        phi = self._transition(x, y, h, rolling)
        if covariance is not None:
            covariance = phi @ covariance @ phi.T
            if q > 0.0:
                covariance += self._process_noise(len(x), h, q)
        if jacobian is not None:
            jacobian = phi @ jacobian
        return covariance, jacobian

    def _crossing(
        self,
        x: Sequence[float],
        t0: float,
        plane: Plane,
        horizon: float,
        covariance: NDArray[np.float64] | None,
        q: float,
    ) -> PlaneCrossing | None:
        flow = self._flow(x, t0, t0 + horizon, covariance=covariance, q=q, plane=plane)
        if not flow.crossed:
            return None
        state = np.array(flow.state)
        point, velocity = state[0:3].copy(), state[3:6].copy()
        point_cov = time_var = None
        if flow.covariance is not None:
            normal = plane.normal
            closing = float(normal @ velocity)
            position_cov = flow.covariance[0:3, 0:3]
            projector = np.eye(3) - np.outer(velocity, normal) / closing
            point_cov = projector @ position_cov @ projector.T
            point_cov = 0.5 * (point_cov + point_cov.T)
            time_var = float(normal @ position_cov @ normal) / (closing * closing)
        for array in (state, point, velocity):
            array.setflags(write=False)
        return PlaneCrossing(flow.time, point, velocity, state, flow.n_bounces, point_cov, time_var)


class FlightPath:
    """A ball flight as a function of time, for cameras and the simulated lab.

    ``path(t)`` is the ball centre (shape (3,)) at time t in [t0, t1], and None outside (no ball to see).
    Knots are stored every ``knot_interval`` seconds; a query integrates from the knot before it (bounces
    included), so it is the integrator's solution, not an interpolation between samples that would cut the
    corner at a bounce.
    """

    def __init__(
        self, flight: BallFlight, state: ArrayLike, t0: float, t1: float, *, knot_interval: float = 0.02
    ) -> None:
        self.flight = flight
        self.t0, self.t1 = BallFlight._interval(t0, t1)
        self.knot_interval = validation.finite(knot_interval, "knot_interval")
        if self.knot_interval <= 0.0:
            raise ValueError(f"knot_interval must be positive, got {self.knot_interval}")
        self._times, self._states = flight.simulate(state, self.t0, self.t1, self.knot_interval)

    def state(self, t: float) -> NDArray[np.float64] | None:
        """Full state at time t, or None outside [t0, t1]."""
        time = validation.finite(t, "t")
        if time < self.t0 or time > self.t1:
            return None
        i = min(int((time - self.t0) / self.knot_interval), len(self._times) - 1)
        while i > 0 and self._times[i] > time:
            i -= 1
        knot = self._states[i].tolist()
        return np.array(self.flight._flow(knot, float(self._times[i]), time).state)

    def __call__(self, t: float) -> NDArray[np.float64] | None:
        state = self.state(t)
        return None if state is None else state[0:3]
