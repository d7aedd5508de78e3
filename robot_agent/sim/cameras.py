"""Simulated stereo camera units that watch the ball and deliver measurements late and out of order.

Each ``StereoCamera`` captures frames at its own rate on the true (simulated) clock, triangulates the ball with a
depth-dependent error, and delivers a ``BallMeasurement`` after its own latency. Because the units differ in rate,
latency and phase, measurements arrive out of capture order across cameras, as on the real rig.

Camera frame: OpenCV convention, x right, y down, z along the optical axis. ``rotation`` maps camera-frame vectors
to the court frame (its columns are the camera axes in court coordinates).

Noise model (first-order stereo triangulation). With Z the depth along the optical axis, ρ the range and û the
unit viewing ray from the camera to the ball, a disparity error σ_d (px) moves the point along its ray by
σ_ray = (Z² σ_d / (f b)) · ρ / Z, and a centroid error σ_u (px) moves it across the ray by σ_lat = Z σ_u / f. The
covariance is ``σ_ray² ûûᵀ + σ_lat² (I − ûûᵀ)``; the camera reports it evaluated at the point it measured (it
does not know the truth). A frame is lost with probability ``dropout_probability``; with probability
``outlier_probability`` the detection is a false one, displaced 0.3–1.5 m in a random direction, and still reports
the nominal covariance.

Clocks: frame k is captured at true time ``phase + k / rate``. Its stamp is the capture time on the robot's clock
as the unit believes it, ``capture + clock_offset`` (the residual synchronisation error), and it is received at
``capture + latency + U(0, latency_jitter)``.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside import validation
from robot_agent.ball import BallMeasurement

Trajectory = Callable[[float], ArrayLike | None]
"""A ball trajectory: true time (s) → ball centre in the court frame (shape (3,)), or None when there is no ball."""

_OUTLIER_DISTANCE = (0.3, 1.5)


class SampledTrajectory:
    """A ``Trajectory`` from samples: linear interpolation between them, None outside their span.

    Parameters
    ----------
    times : array, shape (n_steps,)
        Strictly increasing sample times, s.
    positions : array, shape (n_steps, 3) or (n_steps, k ≥ 3)
        Ball centres in the court frame (extra columns, e.g. velocities of ``BallFlight.simulate`` states, are
        ignored). Sample finely (≤ 1 ms: the chord is then within 2 µm of a ballistic arc), or through a bounce
        the interpolation cuts the corner; ``BallFlight.path`` has no such error.
    """

    def __init__(self, times: ArrayLike, positions: ArrayLike) -> None:
        t = np.array(times, dtype=float)
        p = np.array(positions, dtype=float)
        if t.ndim != 1 or t.size < 2:
            raise ValueError(f"times must have shape (n_steps,) with n_steps >= 2, got {t.shape}")
        if p.ndim != 2 or p.shape[0] != t.size or p.shape[1] < 3:
            raise ValueError(f"positions must have shape ({t.size}, 3), got {p.shape}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p[:, :3]))):
            raise ValueError("times and positions must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ValueError("times must be strictly increasing")
        self._times = t
        self._positions = np.ascontiguousarray(p[:, :3])

    def __call__(self, t: float) -> NDArray[np.float64] | None:
        times = self._times
        if not times[0] <= t <= times[-1]:
            return None
        i = min(int(np.searchsorted(times, t, side="right")), times.size - 1)
        t0, t1 = times[i - 1], times[i]
        w = (t - t0) / (t1 - t0)
        return (1.0 - w) * self._positions[i - 1] + w * self._positions[i]


@dataclass(frozen=True, eq=False)
class StereoCamera:
    """One stereo unit.

    Attributes
    ----------
    name : str
        Unit name, used as ``BallMeasurement.camera`` (and ``frame_id`` in recordings).
    position : ndarray, shape (3,)
        Optical centre in the court frame, m.
    rotation : ndarray, shape (3, 3)
        Court-from-camera rotation (orthonormal, det +1).
    rate : float
        Frame rate, Hz (25–200 on the rig).
    latency : float
        Capture-to-arrival delay, s, at least ``clock_offset``.
    latency_jitter : float
        Extra delay drawn uniformly from [0, latency_jitter] per frame, s.
    clock_offset : float
        Error of the unit's stamps against the robot clock, s.
    phase : float
        Capture time of frame 0, s.
    focal_length : float
        f, px.
    baseline : float
        b, m.
    disparity_noise : float
        σ_d, px.
    pixel_noise : float
        σ_u, px (centroid noise across the ray).
    half_fov : float
        Half-angle of the cone the unit sees around its optical axis, rad.
    max_range : float
        Farthest ball it detects, m.
    dropout_probability, outlier_probability : float
        Per-frame probabilities of no detection and of a false detection.
    """

    name: str
    position: NDArray[np.float64]
    rotation: NDArray[np.float64]
    rate: float = 100.0
    latency: float = 0.012
    latency_jitter: float = 0.002
    clock_offset: float = 0.0
    phase: float = 0.0
    focal_length: float = 1400.0
    baseline: float = 0.3
    disparity_noise: float = 0.25
    pixel_noise: float = 0.3
    half_fov: float = math.radians(50.0)
    max_range: float = 14.0
    dropout_probability: float = 0.02
    outlier_probability: float = 0.005

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("camera name must be a non-empty string")
        position = np.array(self.position, dtype=float)
        if position.shape != (3,) or not np.all(np.isfinite(position)):
            raise ValueError(f"camera {self.name}: position must be three finite numbers")
        rotation = np.array(self.rotation, dtype=float)
        if rotation.shape != (3, 3) or not np.all(np.isfinite(rotation)):
            raise ValueError(f"camera {self.name}: rotation must be a finite 3x3 matrix")
        if not np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-9) or np.linalg.det(rotation) < 0.0:
            raise ValueError(f"camera {self.name}: rotation must be orthonormal with determinant +1")
        position.setflags(write=False)
        rotation.setflags(write=False)
        object.__setattr__(self, "position", position)
        object.__setattr__(self, "rotation", rotation)
        for name in ("rate", "focal_length", "baseline", "disparity_noise", "pixel_noise", "max_range"):
            object.__setattr__(self, name, validation.positive(getattr(self, name), f"camera {name}"))
        for name in ("latency", "latency_jitter"):
            object.__setattr__(self, name, validation.non_negative(getattr(self, name), f"camera {name}"))
        for name in ("clock_offset", "phase"):
            object.__setattr__(self, name, validation.finite(getattr(self, name), f"camera {name}"))
        if self.latency < self.clock_offset:
            raise ValueError(
                f"camera {self.name}: latency {self.latency} s is shorter than its clock offset {self.clock_offset} s,"
                " so measurements would arrive before their stamps"
            )
        half_fov = float(self.half_fov)
        if not 0.0 < half_fov < 0.5 * math.pi:
            raise ValueError(f"camera half_fov must be in (0, pi/2), got {self.half_fov!r}")
        object.__setattr__(self, "half_fov", half_fov)
        for name in ("dropout_probability", "outlier_probability"):
            value = float(getattr(self, name))
            if not 0.0 <= value < 1.0:
                raise ValueError(f"camera {name} must be in [0, 1), got {value!r}")
            object.__setattr__(self, name, value)

    @classmethod
    def look_at(cls, name: str, position: ArrayLike, target: ArrayLike, **settings: float) -> StereoCamera:
        """A unit at ``position`` whose optical axis points at ``target`` (court frame, m), image x horizontal."""
        eye = np.asarray(position, dtype=float)
        forward = np.asarray(target, dtype=float) - eye
        norm = float(np.linalg.norm(forward))
        if norm == 0.0 or not math.isfinite(norm):
            raise ValueError(f"camera {name}: target must differ from the position")
        forward /= norm
        right = np.cross(forward, [0.0, 0.0, 1.0])
        if np.linalg.norm(right) < 1e-9:
            raise ValueError(f"camera {name}: cannot look straight up or down with look_at")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        return cls(name, eye, np.column_stack([right, down, forward]), **settings)

    def sees(self, point: ArrayLike) -> bool:
        """Whether the ball centre at ``point`` (court frame) is inside the unit's field of view and range."""
        ray = np.asarray(point, dtype=float) - self.position
        distance = float(np.linalg.norm(ray))
        if distance == 0.0 or distance > self.max_range:
            return False
        return float(ray @ self.rotation[:, 2]) >= distance * math.cos(self.half_fov)

    def _sigmas(self, ray: NDArray[np.float64]) -> tuple[float, float, NDArray[np.float64]]:
        distance = float(np.linalg.norm(ray))
        depth = max(float(ray @ self.rotation[:, 2]), 1e-6)
        along = depth * distance * self.disparity_noise / (self.focal_length * self.baseline)
        across = depth * self.pixel_noise / self.focal_length
        return along, across, ray / distance

    def noise_covariance(self, point: ArrayLike) -> NDArray[np.float64]:
        """Covariance (m², shape (3, 3), court frame) of a measurement at ``point`` under the unit's noise model."""
        along, across, u = self._sigmas(np.asarray(point, dtype=float) - self.position)
        ray = np.outer(u, u)
        return along * along * ray + across * across * (np.eye(3) - ray)

    def frame_times(self, after: float, until: float) -> NDArray[np.float64]:
        """True capture times in (after, until], s."""
        # one index of margin each side: the window test is made on the very floats that are returned, so a
        # frame on a window boundary belongs to exactly one of two adjacent windows
        first = math.floor((after - self.phase) * self.rate)
        last = math.floor((until - self.phase) * self.rate) + 1
        times = self.phase + np.arange(first, last + 1) / self.rate
        return times[(times > after) & (times <= until)]

    def measure(self, point: ArrayLike, capture: float, rng: np.random.Generator) -> BallMeasurement | None:
        """Measure the ball at ``point`` captured at true time ``capture``; None if not seen or dropped.

        The draws are always made in the same order (dropout, outlier, noise, latency) so that a seed reproduces
        a run.
        """
        truth = np.asarray(point, dtype=float)
        dropout, outlier = rng.random(2)
        noise = rng.standard_normal(4)
        jitter = rng.uniform(0.0, self.latency_jitter) if self.latency_jitter > 0.0 else 0.0
        if not self.sees(truth) or dropout < self.dropout_probability:
            return None
        if outlier < self.outlier_probability:
            direction = noise[:3] / max(float(np.linalg.norm(noise[:3])), 1e-12)
            distance = _OUTLIER_DISTANCE[0] + (_OUTLIER_DISTANCE[1] - _OUTLIER_DISTANCE[0]) * abs(math.tanh(noise[3]))
            measured = truth + distance * direction
        else:
            along, across, u = self._sigmas(truth - self.position)
            lateral = noise[1:] - (noise[1:] @ u) * u
            measured = truth + along * noise[0] * u + across * lateral
        return BallMeasurement(
            stamp=capture + self.clock_offset,
            camera=self.name,
            position=measured,
            covariance=self.noise_covariance(measured),
            received=capture + self.latency + jitter,
        )


@dataclass(frozen=True, eq=False)
class CameraArray:
    """The set of stereo units around the lab."""

    cameras: tuple[StereoCamera, ...]

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        if not cameras:
            raise ValueError("a camera array needs at least one camera")
        if not all(isinstance(c, StereoCamera) for c in cameras):
            raise ValueError("a camera array holds StereoCamera units only")
        names = [c.name for c in cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"camera names must be unique, got {names}")
        object.__setattr__(self, "cameras", cameras)

    @property
    def max_delay(self) -> float:
        """Longest capture-to-arrival delay of any unit, s."""
        return max(c.latency + c.latency_jitter for c in self.cameras)

    def stream(self, rng: np.random.Generator, *, start: float = 0.0) -> CameraStream:
        """An incremental observer: frames are captured from ``start`` on as simulated time advances."""
        return CameraStream(self, rng, start)

    def observe(
        self, trajectory: Trajectory, t_from: float, t_to: float, rng: np.random.Generator
    ) -> list[BallMeasurement]:
        """Every measurement of the frames captured in (t_from, t_to], in order of arrival."""
        stream = self.stream(rng, start=t_from)
        measurements = stream.advance(trajectory, t_to)
        measurements.extend(stream.flush())
        return measurements


@dataclass(eq=False)
class CameraStream:
    """Measurements of a moving ball delivered as simulated time goes on.

    ``advance(trajectory, t)`` captures every frame up to true time t (so ``trajectory`` must be known up to t),
    and returns the measurements that have arrived by t, in order of arrival; later arrivals stay pending for the
    next call. The simulated lab calls it once per tick with the trajectory as it stands (it may change after a
    racket contact: only frames captured after the previous call read it).
    """

    array: CameraArray
    rng: np.random.Generator
    start: float
    _captured_until: float = field(init=False)
    _pending: list[tuple[float, int, BallMeasurement]] = field(init=False, default_factory=list)
    _sequence: int = field(init=False, default=0)

    def __post_init__(self) -> None:
        if not isinstance(self.rng, np.random.Generator):
            raise ValueError("rng must be a numpy.random.Generator")
        start = float(self.start)
        if not math.isfinite(start):
            raise ValueError(f"stream start must be finite, got {self.start!r}")
        self._captured_until = start

    @property
    def time(self) -> float:
        """True time up to which frames have been captured, s."""
        return self._captured_until

    @property
    def pending(self) -> int:
        """Measurements captured but not yet arrived."""
        return len(self._pending)

    def advance(self, trajectory: Trajectory, until: float) -> list[BallMeasurement]:
        """Capture the frames in (time, until] and return the measurements received by ``until``, by arrival."""
        end = float(until)
        if not math.isfinite(end):
            raise ValueError(f"until must be finite, got {until!r}")
        if end < self._captured_until:
            raise ValueError(f"cannot go back in time: until={end} is before the stream time {self._captured_until}")
        frames: list[tuple[float, StereoCamera]] = []
        for camera in self.array.cameras:
            frames.extend((float(t), camera) for t in camera.frame_times(self._captured_until, end))
        frames.sort(key=lambda frame: frame[0])
        for capture, camera in frames:
            point = trajectory(capture)
            if point is None:
                continue
            measurement = camera.measure(point, capture, self.rng)
            if measurement is not None:
                heapq.heappush(self._pending, (measurement.received, self._sequence, measurement))
                self._sequence += 1
        self._captured_until = end
        arrived = []
        while self._pending and self._pending[0][0] <= end:
            arrived.append(heapq.heappop(self._pending)[2])
        return arrived

    def flush(self) -> list[BallMeasurement]:
        """Every pending measurement, by arrival (for the end of a run)."""
        arrived = [heapq.heappop(self._pending)[2] for _ in range(len(self._pending))]
        return arrived


def default_camera_array(units: Sequence[str] | None = None) -> CameraArray:
    """The lab's four stereo units (poses and settings in docs/ball.md).

    Two units on the side walls near the robot (100 Hz), one on the left wall near the ball machine (200 Hz) and
    one behind the robot looking down the court (50 Hz), all 3 m up; between them every point of the flights from
    the machine to the robot and back is seen by at least two units. ``units`` selects a subset by name.
    """
    cameras = (
        StereoCamera.look_at(
            "left_near", [2.0, 4.5, 3.0], [4.0, 0.0, 0.8], rate=100.0, latency=0.010, clock_offset=0.0002, phase=0.0
        ),
        StereoCamera.look_at(
            "right_near",
            [2.0, -4.5, 3.0],
            [4.0, 0.0, 0.8],
            rate=100.0,
            latency=0.014,
            clock_offset=-0.0003,
            phase=0.0043,
        ),
        StereoCamera.look_at(
            "left_far", [8.0, 4.5, 3.0], [5.0, 0.0, 0.8], rate=200.0, latency=0.008, clock_offset=0.0001, phase=0.0011
        ),
        StereoCamera.look_at(
            "behind",
            [-2.0, 0.0, 3.0],
            [5.0, 0.0, 0.8],
            rate=50.0,
            latency=0.022,
            latency_jitter=0.004,
            clock_offset=0.0004,
            phase=0.0071,
            baseline=0.5,
        ),
    )
    if units is not None:
        wanted = list(units)
        unknown = sorted(set(wanted) - {c.name for c in cameras})
        if unknown:
            raise ValueError(f"unknown camera units {unknown}; the default array has {[c.name for c in cameras]}")
        return CameraArray(tuple(c for c in cameras if c.name in wanted))
    return CameraArray(cameras)
