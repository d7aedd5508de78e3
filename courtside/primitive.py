"""The stroke primitive: the document a primitive version is (stored by the server, pulled and executed by the robot).

A :class:`StrokePrimitive` is a ProMP over the 7 arm joints plus the two numbers that turn it into a stroke: its
nominal duration and the phase at which the racket should meet the ball. It may also carry how it is played
(its nominal :class:`courtside.aim.StrokeAim`) and what the robot explores around it
(a :class:`courtside.search.SearchDistribution`). It serialises to a versioned JSON document with a sha256
checksum over its canonical encoding; the embedded ProMP document carries its own.

Document versions: 1 has ``duration``, ``hit_phase``, ``joint_names`` and ``promp``; 2 adds ``aim`` and ``search``
(an object or null). A primitive with the nominal aim and no search is written as version 1, byte for byte as
before, so that every published checksum stays what it was; both versions load.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from courtside.aim import StrokeAim
from courtside.frames import ARM_JOINT_NAMES
from courtside.promp import ProMP, document, validation
from courtside.search import SearchDistribution

NOMINAL_AIM = StrokeAim()
FORMAT = "courtside.stroke_primitive"
VERSION = 2
"""The newest document version this library writes; :data:`READABLE_VERSIONS` are read."""
READABLE_VERSIONS = (1, 2)

DURATION_BOUNDS = (0.05, 10.0)
"""Nominal duration a document may give a stroke, s: a swing lasts tenths of a second; a few seconds at most."""
HIT_PHASE_BOUNDS = (0.05, 0.95)
"""Phase a document may put the hit at: inside the stroke, with some swing before and after it."""
CENTER_BOUNDS = (-1.0, 2.0)
"""Phase a basis centre may sit at: within one phase range of the stroke's [0, 1]."""
WIDTH_BOUNDS = (1e-3, 10.0)
"""Width (standard deviation) of a basis Gaussian, in phase units: from a thousandth of the stroke (narrower
than any fit uses) to ten strokes (a Gaussian wider than that is flat over the phase range)."""
MAX_ABS_WEIGHT = 1e3
"""Largest magnitude of a weight mean, rad (a joint's reach is a few rad)."""
MAX_ABS_VARIANCE = MAX_ABS_WEIGHT**2
"""Largest magnitude of an entry of the weight or noise covariance, rad² (a standard deviation of MAX_ABS_WEIGHT)."""


@dataclass(frozen=True, eq=False)
class StrokePrimitive:
    """A ProMP stroke with its timing.

    Attributes
    ----------
    promp : ProMP
        Over the joints of ``joint_names``, in that order (the 7 arm joints by default).
    duration : float
        Nominal stroke duration, s: phase 0 → 1 takes this long.
    hit_phase : float
        Phase z in (0, 1) at which the racket should meet the ball.
    joint_names : tuple of str
        Names of the modelled joints, ``courtside.frames.ARM_JOINT_NAMES`` by default.
    aim : StrokeAim
        How the stroke is played when it does not explore (nominal: face as the primitive holds it, on time, at
        its own speed).
    search : SearchDistribution or None
        What an exploring stroke draws (aim and weight-space directions); None: exploring strokes sample the
        conditioned ProMP, as the paper's do.
    """

    promp: ProMP
    duration: float
    hit_phase: float
    joint_names: tuple[str, ...] = ARM_JOINT_NAMES
    aim: StrokeAim = NOMINAL_AIM
    search: SearchDistribution | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.promp, ProMP):
            raise ValueError(f"promp must be a ProMP, got {type(self.promp).__name__}")
        duration = validation.positive_float(self.duration, "duration")
        hit_phase = validation.non_negative_float(self.hit_phase, "hit_phase")
        if not 0.0 < hit_phase < 1.0:
            raise ValueError(f"hit_phase must lie in (0, 1), got {hit_phase!r}")
        names = self.joint_names
        if isinstance(names, str) or not all(isinstance(name, str) and name for name in names):
            raise ValueError("joint_names must be a sequence of non-empty strings")
        names = tuple(names)
        if len(set(names)) != len(names):
            raise ValueError("joint_names must not repeat a joint")
        if len(names) != self.promp.n_dofs:
            raise ValueError(f"the ProMP models {self.promp.n_dofs} joints but joint_names names {len(names)}")
        if not isinstance(self.aim, StrokeAim):
            raise ValueError(f"aim must be a StrokeAim, got {type(self.aim).__name__}")
        if self.search is not None:
            if not isinstance(self.search, SearchDistribution):
                raise ValueError(f"search must be a SearchDistribution, got {type(self.search).__name__}")
            if self.search.basis.shape[1] != self.promp.n_weights:
                raise ValueError(
                    f"search basis has {self.search.basis.shape[1]} weights per direction, the ProMP "
                    f"{self.promp.n_weights}"
                )
        object.__setattr__(self, "duration", duration)
        object.__setattr__(self, "hit_phase", hit_phase)
        object.__setattr__(self, "joint_names", names)

    @property
    def played_duration(self) -> float:
        """The stroke's duration as played with its nominal aim (``duration / aim.speed``), s."""
        return self.aim.played_duration(self.duration)

    def as_played(self) -> StrokePrimitive:
        """The same stroke at the timing its nominal aim plays it (duration ``duration / aim.speed``), without aim
        or search: what the safety gate checks positions, velocities and accelerations of."""
        if self.aim.speed == 1.0 and self.search is None and self.aim.is_nominal:
            return self
        return StrokePrimitive(self.promp, self.played_duration, self.hit_phase, self.joint_names)

    def with_play(self, aim: StrokeAim, search: SearchDistribution | None) -> StrokePrimitive:
        """The same ProMP and timing with another aim and search distribution."""
        return StrokePrimitive(self.promp, self.duration, self.hit_phase, self.joint_names, aim, search)

    @property
    def hit_time(self) -> float:
        """Time from the start of the stroke to the hit, s."""
        return self.hit_phase * self.duration

    def condition_at_hit(
        self, position: ArrayLike, *, velocity: ArrayLike | None = None, cov: ArrayLike = 0.0
    ) -> StrokePrimitive:
        """The same stroke with its ProMP conditioned to pass through ``position`` (n_dofs,) at the hit phase.

        ``velocity`` (rad/s, at this primitive's duration) and ``cov`` as for :meth:`ProMP.condition`.
        """
        conditioned = self.promp.condition(self.hit_phase, position, velocity=velocity, cov=cov, duration=self.duration)
        return StrokePrimitive(conditioned, self.duration, self.hit_phase, self.joint_names, self.aim)

    def mean_trajectory(self, n_steps: int) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """The mean stroke sampled at ``n_steps`` equally spaced times.

        Returns
        -------
        times : array, shape (n_steps,)
            s from the start of the stroke.
        positions, velocities : arrays, shape (n_steps, n_dofs)
            rad and rad/s.
        """
        n_steps = validation.count(n_steps, "n_steps", minimum=2)
        phase = np.linspace(0.0, 1.0, n_steps)
        positions, velocities = self.promp.mean_trajectory(phase, duration=self.duration)
        return phase * self.duration, positions, velocities

    @property
    def document_version(self) -> int:
        """1 for a primitive with the nominal aim and no search (written as before aim parameters existed), else 2."""
        return 1 if self.aim.is_nominal and self.search is None else VERSION

    def _content(self) -> dict[str, Any]:
        content: dict[str, Any] = {
            "format": FORMAT,
            "version": self.document_version,
            "duration": self.duration,
            "hit_phase": self.hit_phase,
            "joint_names": list(self.joint_names),
            "promp": self.promp.to_document(),
        }
        if content["version"] >= 2:
            content["aim"] = self.aim.to_document()
            content["search"] = None if self.search is None else self.search.to_document()
        return content

    @functools.cached_property
    def checksum(self) -> str:
        """sha256 (hex) of the canonical encoding of the document without its checksum."""
        return document.content_checksum(self._content())

    def to_document(self) -> dict[str, Any]:
        """The versioned document as JSON values."""
        return {**self._content(), "checksum": self.checksum}

    def to_json(self) -> str:
        """The canonical JSON encoding (sorted keys, no whitespace, floats as their exact repr)."""
        return document.canonical_json(self.to_document())

    @classmethod
    def from_document(cls, data: Any) -> StrokePrimitive:
        """Inverse of :meth:`to_document`.

        Raises
        ------
        ValueError
            Wrong format or version, checksum mismatch (of the primitive or of its ProMP), missing or unexpected
            fields, shape mismatches, non-finite numbers, ``duration`` <= 0, ``hit_phase`` outside (0, 1), and any
            quantity outside what a real stroke can have (:func:`check_bounds`).
        """
        version = data.get("version") if isinstance(data, dict) else None
        if isinstance(version, bool) or version not in READABLE_VERSIONS:
            version = VERSION  # open_sealed names the unsupported version
        fields = {"duration", "hit_phase", "joint_names", "promp"} | ({"aim", "search"} if version >= 2 else set())
        content = document.open_sealed(
            data,
            what="stroke primitive",
            format_name=FORMAT,
            version=int(version),
            fields=fields,
            readable=READABLE_VERSIONS,
        )
        duration = document.number(content["duration"], "duration")
        hit_phase = document.number(content["hit_phase"], "hit_phase")
        names = content["joint_names"]
        if not isinstance(names, list) or not all(isinstance(name, str) for name in names):
            raise ValueError("joint_names must be a list of strings")
        promp = ProMP.from_document(content["promp"])
        aim, search = StrokeAim(), None
        if version >= 2:
            aim = StrokeAim.from_document(content["aim"])
            if content["search"] is not None:
                search = SearchDistribution.from_document(content["search"], n_weights=promp.n_weights)
        primitive = cls(promp, duration, hit_phase, tuple(names), aim, search)
        if version >= 2 and primitive.document_version == 1:
            raise ValueError("a version 2 stroke primitive must carry a non-nominal aim or a search")
        check_bounds(primitive)
        return primitive

    @classmethod
    def from_json(cls, text: str | bytes) -> StrokePrimitive:
        """Load and verify a document written by :meth:`to_json` (see :meth:`from_document`)."""
        return cls.from_document(document.parse(text, "stroke primitive"))

    def __repr__(self) -> str:
        return (
            f"StrokePrimitive(n_dofs={self.promp.n_dofs}, n_basis={self.promp.n_basis}, "
            f"duration={self.duration!r}, hit_phase={self.hit_phase!r}, checksum={self.checksum[:12]}…)"
        )


def _within(value: float, bounds: tuple[float, float], name: str, unit: str) -> None:
    low, high = bounds
    if not low <= value <= high:
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}]{unit}, got {value!r}")


def _entries_within(values: NDArray[np.float64], bounds: tuple[float, float], name: str, unit: str) -> None:
    low, high = bounds
    outside = ~((values >= low) & (values <= high))
    if outside.any():
        index = tuple(int(i) for i in np.argwhere(outside)[0])
        where = index[0] if len(index) == 1 else index
        raise ValueError(f"{name} must lie in [{low:g}, {high:g}]{unit}, got {float(values[index])!r} at index {where}")


def check_bounds(primitive: StrokePrimitive) -> None:
    """Refuse a primitive with a physical quantity outside what a real stroke can have.

    Every document is held to these bounds when it is read (:meth:`StrokePrimitive.from_document`): the duration
    (:data:`DURATION_BOUNDS`), the hit phase (:data:`HIT_PHASE_BOUNDS`), the basis centres and widths
    (:data:`CENTER_BOUNDS`, :data:`WIDTH_BOUNDS`), the weight means (±:data:`MAX_ABS_WEIGHT`) and the entries of
    the weight and noise covariances (±:data:`MAX_ABS_VARIANCE`). A finite number beyond them is no stroke, and
    the arithmetic of the safety gate and the controller on it can overflow or lose every digit.

    Raises
    ------
    ValueError
        Naming the first field out of bounds, its bounds and its value.
    """
    _within(primitive.duration, DURATION_BOUNDS, "duration", " s")
    _within(primitive.hit_phase, HIT_PHASE_BOUNDS, "hit_phase", "")
    promp = primitive.promp
    basis = promp.basis_functions
    _entries_within(basis.centers, CENTER_BOUNDS, "promp basis centers", " (phase)")
    _entries_within(basis.widths, WIDTH_BOUNDS, "promp basis widths", " (phase)")
    weight = (-MAX_ABS_WEIGHT, MAX_ABS_WEIGHT)
    variance = (-MAX_ABS_VARIANCE, MAX_ABS_VARIANCE)
    _entries_within(promp.weight_mean, weight, "promp weight_mean", " rad")
    _entries_within(promp.weight_cov, variance, "promp weight_cov", " rad²")
    _entries_within(promp.noise_cov, variance, "promp noise_cov", " rad²")
