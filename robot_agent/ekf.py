"""Extended Kalman filter of the ball: asynchronous stereo measurements in, hit-plane predictions out.

State (court frame, SI): position and velocity, shape (6,), or with ``estimate_spin`` (the default) also the spin
vector, shape (9,), so that the filter models the Magnus lift and the spin-dependent bounce exactly as the flight
model does (``robot_agent.ball``). The mean is propagated with ``BallFlight``; the covariance with its linearised
transition, a white-acceleration process noise of density q and, at a bounce, the saltation matrix plus the
spread of restitution and friction.

Measurements are fused in capture-time order with their own stamps. A measurement that arrives late (its stamp
before the newest one already fused) is inserted where it belongs: the filter restores the snapshot it kept after
the measurement before it and re-fuses everything after, so the estimate is the one the sorted sequence gives. The
window of that history is ``max_delay`` seconds; a measurement older than the newest stamp minus ``max_delay`` is
*stale* and refused with ``StaleMeasurementError``.

Start-up: the first ``n_init`` measurements (with at least two distinct stamps) are fitted by weighted least
squares to a ballistic arc; a fit whose χ² fails the gate drops its oldest measurement and waits for more. Gating:
a measurement whose normalised innovation squared exceeds the χ²(3) quantile at ``gate_probability`` is rejected.
Reset: the track is dropped when no measurement has been accepted for ``lost_after`` seconds (the next one starts a
new track) or when ``max_gated`` measurements in a row were gated (a new ball, or the ball after a racket contact:
those measurements start the new track).

A filter is meant for one thread (the robot's control loop): updates and predictions are not locked.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from typing import Literal, NamedTuple, cast

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.stats import chi2

from courtside import validation
from courtside.frames import GRAVITY, Plane
from robot_agent.ball import BallFlight, BallMeasurement

logger = logging.getLogger(__name__)

_MAX_INIT_SPEED = 70.0  # m/s: faster than any tennis ball; a start-up fit above it holds an outlier


class StaleMeasurementError(ValueError):
    """A measurement captured more than ``max_delay`` seconds before the newest one the filter has fused."""


class UpdateStatus(StrEnum):
    """What an update did with its measurement."""

    ACCEPTED = "accepted"
    """Fused into the track."""
    GATED = "gated"
    """Rejected as an outlier by the χ² gate; the estimate is unchanged."""
    BUFFERED = "buffered"
    """Kept for the start-up fit; no estimate yet."""
    INITIALIZED = "initialized"
    """Completed the start-up fit: the track starts here."""
    RESET = "reset"
    """The ball was lost (timeout or persistent gating); this measurement begins a new track."""


class UpdateResult(NamedTuple):
    """Outcome of ``BallEKF.update``.

    Attributes
    ----------
    status : UpdateStatus
    nis : float or None
        Normalised innovation squared yᵀ S⁻¹ y of the measurement against the prediction (accepted and gated).
    replayed : int
        Later measurements re-fused because this one arrived out of order.
    """

    status: UpdateStatus
    nis: float | None = None
    replayed: int = 0


@dataclass(frozen=True, eq=False)
class CrossingPrediction:
    """Predicted crossing of the hit plane.

    Attributes
    ----------
    point : ndarray, shape (3,)
        Ball centre at the crossing, court frame, m.
    point_cov : ndarray, shape (3, 3)
        Its covariance, m² (singular along the plane normal).
    time : float
        Arrival time, s, robot clock.
    time_var : float
        Its variance, s².
    velocity : ndarray, shape (3,)
        Ball velocity at the crossing, m/s.
    n_bounces : int
        Bounces predicted between the current estimate and the plane.
    """

    point: NDArray[np.float64]
    point_cov: NDArray[np.float64]
    time: float
    time_var: float
    velocity: NDArray[np.float64]
    n_bounces: int


class _Snapshot(NamedTuple):
    state: tuple[float, ...] | None
    covariance: NDArray[np.float64] | None
    time: float | None
    buffer: tuple[BallMeasurement, ...]
    gated: tuple[BallMeasurement, ...]


_EMPTY = _Snapshot(None, None, None, (), ())


def _key(measurement: BallMeasurement) -> tuple[float, str, float]:
    return (measurement.stamp, measurement.camera, measurement.received)


class BallEKF:
    """Ball tracker fusing asynchronous, out-of-order camera measurements.

    Parameters
    ----------
    flight : BallFlight
        Flight model for the mean and the linearisation (default ``BallFlight()``).
    process_noise : float
        Spectral density q of a white acceleration per axis, m²/s³, for what the flight model leaves out.
    gate_probability : float
        Probability mass of the χ²(3) gate; innovations outside it are outliers.
    n_init : int
        Measurements of the start-up fit (≥ 3, so that the fit has residual degrees of freedom to test).
    lost_after : float
        Seconds without an accepted measurement after which the ball counts as lost.
    max_delay : float
        History window for late measurements, s: the longest capture-to-arrival spread the filter re-orders.
    max_gated : int
        Consecutive gated measurements that reset the track.
    estimate_spin : bool
        Track the spin (state (9,)) or not (state (6,), spin taken as zero).
    spin_std : tuple of two floats
        Prior standard deviation of the spin at start-up, rad/s: across the velocity (topspin, backspin,
        sidespin, which the Magnus curvature makes observable) and along it (rifle spin, which it does not).
    stamp_std : float
        Standard deviation of the error of a camera's time stamp, s (residual clock synchronisation): the filter
        adds σ_t² v vᵀ to each measurement covariance, v the predicted velocity.
    horizon : float
        Longest look-ahead of ``predict_crossing``, s.
    """

    def __init__(
        self,
        flight: BallFlight | None = None,
        *,
        process_noise: float = 0.001,
        gate_probability: float = 0.9999,
        n_init: int = 3,
        lost_after: float = 0.25,
        max_delay: float = 0.1,
        max_gated: int = 5,
        estimate_spin: bool = True,
        spin_std: tuple[float, float] = (100.0, 10.0),
        stamp_std: float = 2e-4,
        horizon: float = 3.0,
    ) -> None:
        self.flight = BallFlight() if flight is None else flight
        if not isinstance(self.flight, BallFlight):
            raise ValueError("flight must be a BallFlight")
        self.process_noise = validation.non_negative(process_noise, "process_noise")
        if not 0.0 < float(gate_probability) < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {gate_probability!r}")
        self.gate_probability = float(gate_probability)
        if not isinstance(n_init, int) or n_init < 3:
            raise ValueError(f"n_init must be an integer of at least 3, got {n_init!r}")
        self.n_init = n_init
        self.lost_after = validation.positive(lost_after, "lost_after")
        self.max_delay = validation.non_negative(max_delay, "max_delay")
        if not isinstance(max_gated, int) or max_gated < 1:
            raise ValueError(f"max_gated must be a positive integer, got {max_gated!r}")
        self.max_gated = max_gated
        self.estimate_spin = bool(estimate_spin)
        across, along = (validation.non_negative(s, "spin_std") for s in spin_std)
        self.spin_std = (across, along)
        self.stamp_std = validation.non_negative(stamp_std, "stamp_std")
        self._stamp_var = self.stamp_std**2
        self.horizon = validation.positive(horizon, "horizon")
        self.n_states = 9 if self.estimate_spin else 6
        self._gate = float(chi2.ppf(self.gate_probability, 3))
        self.reset()

    # ------------------------------------------------------------------ public state
    @property
    def initialized(self) -> bool:
        """Whether a track is running (state, covariance and time are set)."""
        return self._x is not None

    @property
    def state(self) -> NDArray[np.float64] | None:
        """Mean at ``time``: position (m), velocity (m/s)[, spin (rad/s)], shape (6,) or (9,); None before start-up."""
        return None if self._x is None else np.array(self._x)

    @property
    def covariance(self) -> NDArray[np.float64] | None:
        """Covariance of ``state``, shape (n, n); None before start-up."""
        return None if self._P is None else self._P.copy()

    @property
    def time(self) -> float | None:
        """Capture time of the last fused measurement, s; None before start-up."""
        return self._time

    def reset(self) -> None:
        """Forget everything: track, start-up buffer and the history of late measurements."""
        self._restore(_EMPTY)
        self._last_nis = 0.0
        self._replaying = False
        self._base = _EMPTY
        self._keys: list[tuple[float, str, float]] = []
        self._entries: list[tuple[BallMeasurement, _Snapshot]] = []
        self._seen: set[tuple[str, float]] = set()
        self._newest: float | None = None

    # ------------------------------------------------------------------ update
    def update(self, measurement: BallMeasurement) -> UpdateResult:
        """Fuse one measurement, whatever its arrival order.

        Raises
        ------
        StaleMeasurementError
            If it was captured more than ``max_delay`` before the newest measurement fused so far.
        ValueError
            If it is not a ``BallMeasurement`` or repeats a (camera, stamp) already fused.
        """
        if not isinstance(measurement, BallMeasurement):
            raise ValueError(f"update expects a BallMeasurement, got {type(measurement).__name__}")
        stamp = measurement.stamp
        newest = self._newest
        if newest is not None and stamp < newest - self.max_delay:
            raise StaleMeasurementError(
                f"measurement from {measurement.camera} captured at {stamp} s is stale: more than "
                f"{self.max_delay} s before the newest fused measurement ({newest} s)"
            )
        identity = (measurement.camera, stamp)
        if identity in self._seen:
            raise ValueError(f"duplicate measurement from {measurement.camera} at {stamp} s")
        key = _key(measurement)
        if not self._keys or key > self._keys[-1]:
            result = self._process(measurement)
            self._keys.append(key)
            self._entries.append((measurement, self._snapshot()))
            replayed = 0
        else:
            index = bisect.bisect(self._keys, key)
            self._restore(self._entries[index - 1][1] if index > 0 else self._base)
            result = self._process(measurement)
            self._keys.insert(index, key)
            self._entries.insert(index, (measurement, self._snapshot()))
            self._replaying = True  # the events of re-fused measurements were logged the first time
            try:
                for i in range(index + 1, len(self._entries)):
                    later = self._entries[i][0]
                    self._process(later)
                    self._entries[i] = (later, self._snapshot())
            finally:
                self._replaying = False
            replayed = len(self._entries) - index - 1
            if replayed:
                result = UpdateResult(result.status, result.nis, replayed)
        self._seen.add(identity)
        if newest is None or stamp > newest:
            self._newest = stamp
            self._prune(stamp - self.max_delay)
        return result

    def _prune(self, boundary: float) -> None:
        count = 0
        for key in self._keys:
            if key[0] >= boundary:
                break
            count += 1
        if count:
            self._base = self._entries[count - 1][1]
            for measurement, _ in self._entries[:count]:
                self._seen.discard((measurement.camera, measurement.stamp))
            del self._keys[:count]
            del self._entries[:count]

    def _snapshot(self) -> _Snapshot:
        return _Snapshot(self._x, self._P, self._time, self._buffer, self._gated)

    def _restore(self, snapshot: _Snapshot) -> None:
        self._x, self._P, self._time, self._buffer, self._gated = snapshot

    def _process(self, measurement: BallMeasurement) -> UpdateResult:
        """Fuse a measurement whose stamp is not before the current one (the state is advanced in place)."""
        if self._x is None or self._P is None or self._time is None:
            return self._start_up(measurement, UpdateStatus.BUFFERED)
        dt = measurement.stamp - self._time
        if dt > self.lost_after:
            if not self._replaying:
                logger.info("ball_ekf.reset", extra={"reason": "lost", "silence_s": dt, "camera": measurement.camera})
            self._drop_track()
            return self._start_up(measurement, UpdateStatus.RESET)
        x, P, _ = self.flight._gaussian_step(self._x, self._P, dt, self.process_noise)
        accepted = self._fuse(x, P, measurement)
        if accepted is None:
            gated = (*self._gated, measurement)
            if len(gated) >= self.max_gated:
                if not self._replaying:
                    logger.info("ball_ekf.reset", extra={"reason": "gated", "count": len(gated)})
                self._drop_track()
                self._buffer = gated[:-1]
                return self._start_up(measurement, UpdateStatus.RESET)
            self._gated = gated
            return UpdateResult(UpdateStatus.GATED, self._last_nis)
        self._x, self._P = accepted
        self._time = measurement.stamp
        self._gated = ()
        return UpdateResult(UpdateStatus.ACCEPTED, self._last_nis)

    def _drop_track(self) -> None:
        self._x = self._P = self._time = None
        self._buffer = self._gated = ()

    def _fuse(
        self, x: Sequence[float], P: NDArray[np.float64], measurement: BallMeasurement
    ) -> tuple[tuple[float, ...], NDArray[np.float64]] | None:
        """Joseph-form update with H = [I 0]; None (and ``_last_nis`` set) when the gate rejects it."""
        zx, zy, zz = measurement.position.tolist()
        yx, yy, yz = zx - x[0], zy - x[1], zz - x[2]
        # R + σ_t² v vᵀ: a stamp error δt displaces the measured ball by v δt
        (r11, r12, r13), (_, r22, r23), (_, _, r33) = measurement.covariance.tolist()
        st2 = self._stamp_var
        vx, vy, vz = x[3], x[4], x[5]
        r11, r12, r13 = r11 + st2 * vx * vx, r12 + st2 * vx * vy, r13 + st2 * vx * vz
        r22, r23, r33 = r22 + st2 * vy * vy, r23 + st2 * vy * vz, r33 + st2 * vz * vz
        (p11, p12, p13), (_, p22, p23), (_, _, p33) = P[0:3, 0:3].tolist()
        a, b, c, d, e, f = p11 + r11, p12 + r12, p13 + r13, p22 + r22, p23 + r23, p33 + r33
        # S = L Lᵀ (Cholesky), M = L⁻¹, S⁻¹ = Mᵀ M, NIS = |M y|²
        l11 = math.sqrt(a)
        l21, l31 = b / l11, c / l11
        l22 = math.sqrt(d - l21 * l21)
        l32 = (e - l21 * l31) / l22
        l33 = math.sqrt(f - l31 * l31 - l32 * l32)
        m11, m22, m33 = 1.0 / l11, 1.0 / l22, 1.0 / l33
        m21 = -l21 * m11 * m22
        m32 = -l32 * m22 * m33
        m31 = (l21 * l32 - l22 * l31) * m11 * m22 * m33
        w1 = m11 * yx
        w2 = m21 * yx + m22 * yy
        w3 = m31 * yx + m32 * yy + m33 * yz
        nis = w1 * w1 + w2 * w2 + w3 * w3
        self._last_nis = nis
        if nis > self._gate:
            return None
        s_inv = np.array(
            (
                (m11 * m11 + m21 * m21 + m31 * m31, m21 * m22 + m31 * m32, m31 * m33),
                (m21 * m22 + m31 * m32, m22 * m22 + m32 * m32, m32 * m33),
                (m31 * m33, m32 * m33, m33 * m33),
            )
        )
        K = P[:, 0:3] @ s_inv
        state = tuple((np.array(x) + K @ np.array((yx, yy, yz))).tolist())
        # Joseph form (I − KH) P (I − KH)ᵀ + K R Kᵀ with the products by I − KH written out for H = [I 0]:
        # with AP = (I − KH) P, it is AP − (AP Hᵀ − K R) Kᵀ
        AP = P - K @ P[0:3, :]
        R = np.array(((r11, r12, r13), (r12, r22, r23), (r13, r23, r33)))
        P = AP - (AP[:, 0:3] - K @ R) @ K.T
        return state, 0.5 * (P + P.T)

    # ------------------------------------------------------------------ start-up
    def _start_up(self, measurement: BallMeasurement, status: UpdateStatus) -> UpdateResult:
        horizon = measurement.stamp - self.lost_after
        buffer = [m for m in self._buffer if m.stamp >= horizon]
        buffer.append(measurement)
        while len(buffer) >= self.n_init:
            fit = self._fit(buffer)
            if fit is None:
                break
            if fit is not False:
                self._x, self._P = fit
                self._time = measurement.stamp
                self._buffer = self._gated = ()
                if not self._replaying:
                    logger.info("ball_ekf.initialized", extra={"stamp": measurement.stamp, "n": len(buffer)})
                return UpdateResult(UpdateStatus.INITIALIZED if status is UpdateStatus.BUFFERED else status)
            buffer.pop(0)
        self._buffer = tuple(buffer)
        return UpdateResult(status)

    def _fit(
        self, buffer: list[BallMeasurement]
    ) -> tuple[tuple[float, ...], NDArray[np.float64]] | Literal[False] | None:
        """Weighted least-squares ballistic fit at the newest stamp.

        Returns (state, covariance), False when the fit fails the χ² gate or is not a ball, None when the stamps
        do not yet determine a velocity.
        """
        t_ref = buffer[-1].stamp
        taus = [m.stamp - t_ref for m in buffer]
        if max(taus) - min(taus) <= 0.0:
            return None
        identity = np.eye(3)
        weights = [cho_solve(cho_factor(m.covariance), identity) for m in buffer]
        acceleration = GRAVITY.copy()
        for _ in range(2):  # the second pass includes the drag at the first pass's velocity
            info = np.zeros((6, 6))
            rhs = np.zeros(6)
            for m, tau, W in zip(buffer, taus, weights, strict=True):
                target = m.position - 0.5 * acceleration * tau * tau
                info[0:3, 0:3] += W
                info[0:3, 3:6] += tau * W
                info[3:6, 3:6] += tau * tau * W
                rhs[0:3] += W @ target
                rhs[3:6] += tau * (W @ target)
            info[3:6, 0:3] = info[0:3, 3:6].T
            try:
                factor = cho_factor(info)
            except np.linalg.LinAlgError:
                return None
            solution = cho_solve(factor, rhs)
            velocity = solution[3:6]
            speed = float(np.linalg.norm(velocity))
            acceleration = GRAVITY - self.flight.params.drag * speed * velocity
        residual = 0.0
        for m, tau, W in zip(buffer, taus, weights, strict=True):
            error = m.position - solution[0:3] - velocity * tau - 0.5 * acceleration * tau * tau
            residual += float(error @ W @ error)
        dof = 3 * len(buffer) - 6
        if residual > chi2.ppf(self.gate_probability, dof) or speed > _MAX_INIT_SPEED:
            return False
        covariance = cho_solve(factor, np.eye(6))
        if not self.estimate_spin:
            return tuple(solution.tolist()), 0.5 * (covariance + covariance.T)
        full = np.zeros((9, 9))
        full[0:6, 0:6] = 0.5 * (covariance + covariance.T)
        across, along = self.spin_std
        direction = velocity / speed if speed > 0.0 else np.array([1.0, 0.0, 0.0])
        ray = np.outer(direction, direction)
        # the axis "along the velocity" is only known to the fit's angular uncertainty θ: cross spin leaks into
        # it by σ_across² E|θ|², with E|θ|² the velocity variance across the velocity over speed²
        velocity_cov = full[3:6, 3:6]
        tilt = (np.trace(velocity_cov) - direction @ velocity_cov @ direction) / max(speed * speed, 1e-12)
        along_var = along * along + across * across * min(tilt, 1.0)
        full[6:9, 6:9] = across * across * (np.eye(3) - ray) + along_var * ray
        return (*solution.tolist(), 0.0, 0.0, 0.0), full

    # ------------------------------------------------------------------ prediction
    def predict(self, t: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mean and covariance at time ``t`` (≥ ``time``), bounces included; the filter is not changed."""
        x, P, now = self._require_track()
        target = validation.finite(t, "t")
        if target < now:
            raise ValueError(f"cannot predict backward: t={target} s is before the filter time {now} s")
        flow = self.flight._flow(list(x), now, target, covariance=P, q=self.process_noise)
        return np.array(flow.state), cast(NDArray[np.float64], flow.covariance)

    def predict_crossing(self, plane: Plane) -> CrossingPrediction | None:
        """Where and when the ball will cross ``plane`` (convention of ``BallFlight.crossing``), with covariances.

        None before start-up, or when the predicted ball does not cross within ``horizon`` seconds. For a vertical
        plane, a ball that is not on the normal's side moving against the normal (the returned ball, or one already
        past the plane) is answered None at once: drag and the floor do not reverse its horizontal velocity (only a
        check-back bounce would, with backspin above v/(α r), ≈ 270 rad/s at 5 m/s), so the search would only spend
        milliseconds integrating the whole horizon.
        """
        if not isinstance(plane, Plane):
            raise ValueError("plane must be a courtside.frames.Plane")
        if self._x is None or self._P is None or self._time is None:
            return None
        x, P, now = self._x, self._P, self._time
        nx, ny, nz = plane.normal.tolist()
        if abs(nz) < 1e-9:
            distance = float(plane.signed_distance(x[0:3]))
            if distance <= 0.0 or nx * x[3] + ny * x[4] >= 0.0:
                return None
        crossing = self.flight._crossing(list(x), now, plane, self.horizon, P, self.process_noise)
        if crossing is None or crossing.point_cov is None or crossing.time_var is None:
            return None
        return CrossingPrediction(
            crossing.point, crossing.point_cov, crossing.time, crossing.time_var, crossing.velocity, crossing.n_bounces
        )

    def _require_track(self) -> tuple[tuple[float, ...], NDArray[np.float64], float]:
        if self._x is None or self._P is None or self._time is None:
            raise ValueError("the filter has no track yet: no prediction before start-up")
        return self._x, self._P, self._time
