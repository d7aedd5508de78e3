"""The recording in memory: topics, message types, event kinds, the series, :class:`Recording`, :class:`BagError`."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside import validation

TOPIC_JOINT_STATES = "/joint_states"
TOPIC_JOINT_COMMANDS = "/joint_commands"
TOPIC_BALL_MEASUREMENTS = "/ball/measurements"
TOPIC_BALL_ESTIMATE = "/ball/estimate"
TOPIC_EVENTS = "/stroke/events"
TOPIC_GROUND_TRUTH = "/sim/ground_truth"

JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
POINT_STAMPED_TYPE = "geometry_msgs/msg/PointStamped"
ODOMETRY_TYPE = "nav_msgs/msg/Odometry"
STRING_TYPE = "std_msgs/msg/String"

TOPIC_TYPES: Mapping[str, str] = {
    TOPIC_JOINT_STATES: JOINT_STATE_TYPE,
    TOPIC_JOINT_COMMANDS: JOINT_STATE_TYPE,
    TOPIC_BALL_MEASUREMENTS: POINT_STAMPED_TYPE,
    TOPIC_BALL_ESTIMATE: ODOMETRY_TYPE,
    TOPIC_EVENTS: STRING_TYPE,
    TOPIC_GROUND_TRUTH: STRING_TYPE,
}
"""Every topic of a Courtside recording and its message type. Other topics in a bag are ignored."""

COURT_FRAME = "court"
BALL_FRAME = "ball"

EVENT_RECORDING = "recording"
EVENT_STATE = "state"
EVENT_PREDICTION = "prediction"
EVENT_IK = "ik"
EVENT_STRIKE = "strike"
EVENT_ABORT = "abort"
EVENT_CONTACT = "contact"
EVENT_KINDS: tuple[str, ...] = (
    EVENT_RECORDING,
    EVENT_STATE,
    EVENT_PREDICTION,
    EVENT_IK,
    EVENT_STRIKE,
    EVENT_ABORT,
    EVENT_CONTACT,
)
"""The event kinds the robot writes (fields in docs/recordings.md). Readers accept other kinds too."""

StorageKind = Literal["mcap", "sqlite3", "ros1"]
STORAGE_SUFFIXES: Mapping[StorageKind, str] = {"mcap": ".mcap", "sqlite3": ".db3", "ros1": ".bag"}

MAX_STAMP = float(2**31 - 1)
"""Largest representable stamp, s: ``builtin_interfaces/Time.sec`` is an int32."""

_NS = 1_000_000_000


class BagError(ValueError):
    """A bag that cannot be read or does not satisfy the recording contract; the message says what and where."""


# --------------------------------------------------------------------------------------------------------------
# Validation helpers shared by the dataclasses


def _stamp_array(value: ArrayLike, what: str = "stamps") -> NDArray[np.float64]:
    """Validated stamps, s: one-dimensional, finite, within ``[0, MAX_STAMP]`` and non-decreasing."""
    try:
        stamps = np.array(value, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a one-dimensional array of seconds") from exc
    if stamps.ndim != 1:
        raise ValueError(f"{what} must be one-dimensional, got shape {stamps.shape}")
    if not np.all(np.isfinite(stamps)):
        i = int(np.argmax(~np.isfinite(stamps)))
        raise ValueError(f"{what} must be finite; sample {i} is {stamps[i]}")
    out_of_range = (stamps < 0.0) | (stamps > MAX_STAMP)
    if np.any(out_of_range):
        i = int(np.argmax(out_of_range))
        raise ValueError(f"{what} must lie in [0, {MAX_STAMP:.0f}] s; sample {i} is {float(stamps[i])!r} s")
    backwards = np.diff(stamps) < 0.0
    if np.any(backwards):
        i = int(np.argmax(backwards)) + 1
        raise ValueError(
            f"{what} must be non-decreasing; sample {i} ({stamps[i]:.9f} s) comes before "
            f"sample {i - 1} ({stamps[i - 1]:.9f} s)"
        )
    stamps.setflags(write=False)
    return stamps


def _names(value: Sequence[str], what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        raise ValueError(f"{what} must be a sequence of strings, not one string")
    names = tuple(value)
    for name in names:
        if not isinstance(name, str) or not name:
            raise ValueError(f"{what} must be non-empty strings; got {name!r}")
    return names


def _unique_names(value: Sequence[str], what: str) -> tuple[str, ...]:
    names = _names(value, what)
    if len(set(names)) != len(names):
        duplicate = next(name for i, name in enumerate(names) if name in names[:i])
        raise ValueError(f"{what} must be unique; {duplicate!r} appears {names.count(duplicate)} times")
    return names


def _finite_json(value: Any) -> Any:
    """Convert numpy values for JSON; anything else not serialisable is refused."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON-serialisable")


def _json_copy(data: Mapping[str, Any], what: str) -> dict[str, Any]:
    """A deep copy of ``data`` as plain JSON values (numpy arrays become lists); NaN and infinity are refused."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{what} must be a mapping, got {type(data).__name__}")
    for key in data:
        if not isinstance(key, str):
            raise ValueError(f"{what} keys must be strings; got {key!r}")
    try:
        text = json.dumps(dict(data), default=_finite_json, allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be JSON-serialisable with finite numbers: {exc}") from exc
    return cast(dict[str, Any], json.loads(text))


def _refuse_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(f"number {text} is out of range")
    return value


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    result: dict[str, Any] = {}
    for key, value in pairs:
        if key in result:
            raise ValueError(f"duplicate key {key!r}")
        result[key] = value
    return result


def parse_json_object(text: str, what: str) -> dict[str, Any]:
    """Parse ``text`` as one JSON object with unique keys and finite numbers.

    Raises
    ------
    ValueError
        Naming ``what`` when the text is not such an object (NaN, Infinity, 1e999, duplicate keys, nesting so deep
        the parser gives up).
    """
    try:
        value = json.loads(
            text, parse_constant=_refuse_constant, parse_float=_finite_float, object_pairs_hook=_unique_keys
        )
    except (ValueError, RecursionError) as exc:
        raise ValueError(f"{what} is not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise ValueError(f"{what} must be a JSON object, got {type(value).__name__}")
    return value


# --------------------------------------------------------------------------------------------------------------
# The in-memory recording


@dataclass(frozen=True, eq=False)
class JointStateSeries:
    """Joint states over time, as on ``/joint_states`` or ``/joint_commands``.

    Attributes
    ----------
    stamps : array, shape (n_samples,)
        Header stamps (measurement times), s, non-decreasing.
    names : tuple of str, length n_joints
        Joint names, unique, in column order (any order; select by name with :meth:`select`).
    positions : array, shape (n_samples, n_joints)
        Joint positions, rad (m for the prismatic ``chair_lateral``).
    velocities : array, shape (n_samples, n_joints)
        Joint velocities, rad/s (m/s).
    efforts : array, shape (n_samples, n_joints), or None
        Joint efforts, N·m (N), when recorded.

    All arrays are read-only copies; every value is finite.
    """

    stamps: NDArray[np.float64]
    names: tuple[str, ...]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    efforts: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        stamps = _stamp_array(self.stamps)
        names = _unique_names(self.names, "joint names")
        shape = (len(stamps), len(names))
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "names", names)
        arrays = ("positions", "velocities") if self.efforts is None else ("positions", "velocities", "efforts")
        for name in arrays:
            array = validation.finite_array(getattr(self, name), f"joint {name}", shape, read_only=True)
            object.__setattr__(self, name, array)

    def __len__(self) -> int:
        return len(self.stamps)

    def select(self, names: Sequence[str]) -> JointStateSeries:
        """The same samples with only the joints ``names``, in that order (matched by name, never by position).

        Raises
        ------
        ValueError
            When a requested joint is not in the series (the message lists the missing and the present names).
        """
        wanted = _unique_names(names, "selected joint names")
        column = {name: j for j, name in enumerate(self.names)}
        missing = [name for name in wanted if name not in column]
        if missing:
            raise ValueError(
                f"joint-state series has no joint {', '.join(map(repr, missing))}; "
                f"it has {', '.join(map(repr, self.names)) or 'no joints'}"
            )
        columns = [column[name] for name in wanted]
        return JointStateSeries(
            stamps=self.stamps,
            names=wanted,
            positions=self.positions[:, columns],
            velocities=self.velocities[:, columns],
            efforts=None if self.efforts is None else self.efforts[:, columns],
        )


@dataclass(frozen=True, eq=False)
class BallMeasurementSeries:
    """Raw camera measurements of the ball, as on ``/ball/measurements``.

    Attributes
    ----------
    stamps : array, shape (n_measurements,)
        Capture times, s, non-decreasing (the reader sorts the cameras' interleaved streams by capture time).
    cameras : tuple of str, length n_measurements
        The camera that measured each sample (the message's ``frame_id``).
    positions : array, shape (n_measurements, 3)
        Measured ball centre, m, in the ``court`` frame.
    """

    stamps: NDArray[np.float64]
    cameras: tuple[str, ...]
    positions: NDArray[np.float64]

    def __post_init__(self) -> None:
        stamps = _stamp_array(self.stamps, "measurement stamps")
        cameras = _names(self.cameras, "camera names")
        if len(cameras) != len(stamps):
            raise ValueError(f"need one camera name per measurement: {len(cameras)} names for {len(stamps)} stamps")
        object.__setattr__(self, "stamps", stamps)
        object.__setattr__(self, "cameras", cameras)
        positions = validation.finite_array(self.positions, "measured positions", (len(stamps), 3), read_only=True)
        object.__setattr__(self, "positions", positions)

    def __len__(self) -> int:
        return len(self.stamps)

    @classmethod
    def empty(cls) -> BallMeasurementSeries:
        """A series with no measurement."""
        return cls(np.zeros(0), (), np.zeros((0, 3)))


@dataclass(frozen=True, eq=False)
class BallEstimateSeries:
    """The ball EKF's state over time, as on ``/ball/estimate``.

    Attributes
    ----------
    stamps : array, shape (n_estimates,)
        Times the estimates refer to, s, non-decreasing.
    positions : array, shape (n_estimates, 3)
        Estimated ball centre, m, ``court`` frame.
    velocities : array, shape (n_estimates, 3)
        Estimated ball velocity, m/s, ``court`` frame.
    covariances : array, shape (n_estimates, 6, 6)
        Covariance of the state (position, velocity), symmetric, SI units squared.
    """

    stamps: NDArray[np.float64]
    positions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    covariances: NDArray[np.float64]

    def __post_init__(self) -> None:
        stamps = _stamp_array(self.stamps, "estimate stamps")
        n = len(stamps)
        covariances = validation.finite_array(self.covariances, "estimate covariances", (n, 6, 6), read_only=True)
        scale = np.maximum(np.max(np.abs(covariances), axis=(1, 2)), 1.0) if n else np.zeros(0)
        asymmetry = np.max(np.abs(covariances - covariances.transpose(0, 2, 1)), axis=(1, 2)) if n else np.zeros(0)
        if np.any(asymmetry > 1e-6 * scale):
            i = int(np.argmax(asymmetry > 1e-6 * scale))
            raise ValueError(f"estimate covariances must be symmetric; estimate {i} is not")
        object.__setattr__(self, "stamps", stamps)
        for name in ("positions", "velocities"):
            array = validation.finite_array(getattr(self, name), f"estimated {name}", (n, 3), read_only=True)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "covariances", covariances)

    def __len__(self) -> int:
        return len(self.stamps)

    @classmethod
    def empty(cls) -> BallEstimateSeries:
        """A series with no estimate."""
        return cls(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 6, 6)))


@dataclass(frozen=True, eq=False)
class StrokeEvent:
    """One decision or state change of the robot, as on ``/stroke/events``.

    On the wire the message is the JSON object ``{"kind": kind, **data}`` and :attr:`stamp` is its log time.

    Attributes
    ----------
    stamp : float
        When it happened, s (same clock as the series stamps).
    kind : str
        What happened: one of :data:`EVENT_KINDS` for events the robot writes.
    data : mapping
        The event's fields, as plain JSON values (numpy arrays are converted to lists); never contains ``kind``.
    """

    stamp: float
    kind: str
    data: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.stamp, bool) or not isinstance(self.stamp, int | float | np.integer | np.floating):
            raise ValueError(f"event stamp must be a number of seconds, got {self.stamp!r}")
        stamp = float(self.stamp)
        if not (math.isfinite(stamp) and 0.0 <= stamp <= MAX_STAMP):
            raise ValueError(f"event stamp must be finite seconds in [0, {MAX_STAMP:.0f}], got {self.stamp!r}")
        if not isinstance(self.kind, str) or not self.kind:
            raise ValueError(f"event kind must be a non-empty string, got {self.kind!r}")
        data = _json_copy(self.data, f"data of the {self.kind!r} event")
        if "kind" in data:
            raise ValueError("event data must not contain the key 'kind' (it carries the event's kind)")
        object.__setattr__(self, "stamp", stamp)
        object.__setattr__(self, "data", data)

    def to_json(self) -> str:
        """The message text: ``{"kind": ..., **data}``."""
        return json.dumps({"kind": self.kind, **self.data}, allow_nan=False, separators=(",", ":"))

    @classmethod
    def from_json(cls, stamp: float, text: str) -> StrokeEvent:
        """Parse a message text; raises ValueError unless it is a JSON object with a non-empty string ``kind``."""
        data = parse_json_object(text, "event")
        kind = data.pop("kind", None)
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"event must have a non-empty string 'kind', got {kind!r}")
        return cls(stamp, kind, data)


@dataclass(frozen=True, eq=False)
class Recording:
    """Everything recorded for one launched ball.

    Attributes
    ----------
    joint_states : JointStateSeries
        Measured joint states, at least 2 samples.
    joint_commands : JointStateSeries or None
        Commanded joint states, when recorded.
    measurements : BallMeasurementSeries
        Raw camera measurements (empty when none were recorded or read).
    estimates : BallEstimateSeries
        EKF estimates (empty when none were recorded or read).
    events : tuple of StrokeEvent
        The robot's events in time order.
    ground_truth : mapping or None
        The simulator's ground truth (true ball trajectory, outcome, score); never shown to evaluators.
    """

    joint_states: JointStateSeries
    joint_commands: JointStateSeries | None = None
    measurements: BallMeasurementSeries = field(default_factory=BallMeasurementSeries.empty)
    estimates: BallEstimateSeries = field(default_factory=BallEstimateSeries.empty)
    events: tuple[StrokeEvent, ...] = ()
    ground_truth: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.joint_states, JointStateSeries):
            raise ValueError("joint_states must be a JointStateSeries")
        if len(self.joint_states) < 2:
            raise ValueError(f"a recording needs at least 2 joint-state samples, got {len(self.joint_states)}")
        if self.joint_commands is not None and not isinstance(self.joint_commands, JointStateSeries):
            raise ValueError("joint_commands must be a JointStateSeries or None")
        if not isinstance(self.measurements, BallMeasurementSeries):
            raise ValueError("measurements must be a BallMeasurementSeries")
        if not isinstance(self.estimates, BallEstimateSeries):
            raise ValueError("estimates must be a BallEstimateSeries")
        events = tuple(self.events)
        for event in events:
            if not isinstance(event, StrokeEvent):
                raise ValueError(f"events must be StrokeEvent objects, got {type(event).__name__}")
        for i in range(1, len(events)):
            if events[i].stamp < events[i - 1].stamp:
                raise ValueError(f"events must be in time order; event {i} comes before event {i - 1}")
        object.__setattr__(self, "events", events)
        if self.ground_truth is not None:
            object.__setattr__(self, "ground_truth", _json_copy(self.ground_truth, "ground truth"))

    def events_of(self, kind: str) -> tuple[StrokeEvent, ...]:
        """All events of ``kind``, in time order."""
        return tuple(event for event in self.events if event.kind == kind)

    def first_event(self, kind: str) -> StrokeEvent | None:
        """The first event of ``kind``, or None."""
        return next((event for event in self.events if event.kind == kind), None)
