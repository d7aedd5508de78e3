"""The lab geometry carried by the ``recording`` event: the net, the side pillar and the hit plane."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from courtside import validation
from courtside.bags.model import EVENT_RECORDING, TOPIC_EVENTS, BagError, Recording, StrokeEvent
from courtside.frames import Plane


@dataclass(frozen=True)
class Net:
    """The net: a vertical band across the court at ``x`` (m), from ``y_min`` to ``y_max`` (m), ``height`` m tall."""

    x: float
    height: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        for name in ("x", "height", "y_min", "y_max"):
            object.__setattr__(self, name, validation.finite(getattr(self, name), f"net {name}"))
        if self.height <= 0.0:
            raise ValueError(f"net height must be positive, got {self.height}")
        if self.y_min >= self.y_max:
            raise ValueError(f"net y_min must be below y_max, got {self.y_min} and {self.y_max}")

    def to_dict(self) -> dict[str, float]:
        """The net as a JSON object (m, lab frame)."""
        return {"x": self.x, "height": self.height, "y_min": self.y_min, "y_max": self.y_max}


@dataclass(frozen=True, eq=False)
class Pillar:
    """The side-pillar target: a vertical cylinder standing on the floor at ``position`` (x, y), m, court frame."""

    position: NDArray[np.float64]
    radius: float
    height: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", validation.vector(self.position, "pillar position", 2, read_only=True))
        for name in ("radius", "height"):
            value = validation.finite(getattr(self, name), f"pillar {name}")
            if value <= 0.0:
                raise ValueError(f"pillar {name} must be positive, got {value}")
            object.__setattr__(self, name, value)

    def to_dict(self) -> dict[str, Any]:
        """The pillar as a JSON object (m, lab frame)."""
        return {"position": self.position.tolist(), "radius": self.radius, "height": self.height}


@dataclass(frozen=True, eq=False)
class LabGeometry:
    """What the server needs to segment a stroke and draw its replay without the simulator."""

    hit_plane: Plane
    net: Net
    pillar: Pillar

    def to_dict(self) -> dict[str, Any]:
        """The geometry as a JSON object, its parts by name."""
        return {"hit_plane": self.hit_plane.to_dict(), "net": self.net.to_dict(), "pillar": self.pillar.to_dict()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> LabGeometry:
        """Parse the ``hit_plane``, ``net`` and ``pillar`` fields; raises ValueError naming what is wrong."""
        try:
            plane, net, pillar = data["hit_plane"], data["net"], data["pillar"]
        except KeyError as exc:
            raise ValueError(f"lab geometry needs 'hit_plane', 'net' and 'pillar'; {exc.args[0]!r} is missing") from exc
        if not isinstance(plane, Mapping) or not isinstance(net, Mapping) or not isinstance(pillar, Mapping):
            raise ValueError("lab geometry 'hit_plane', 'net' and 'pillar' must be JSON objects")
        try:
            return cls(
                hit_plane=Plane.from_dict(dict(plane)),
                net=Net(net["x"], net["height"], net["y_min"], net["y_max"]),
                pillar=Pillar(pillar["position"], pillar["radius"], pillar["height"]),
            )
        except KeyError as exc:
            raise ValueError(f"lab geometry field {exc.args[0]!r} is missing") from exc


def recording_event(
    stamp: float,
    *,
    robot: str,
    ball_id: str,
    primitive_version: str | int | None,
    primitive_checksum: str | None,
    geometry: LabGeometry,
) -> StrokeEvent:
    """The ``recording`` event that opens every recording the robot writes.

    ``primitive_version`` and ``primitive_checksum`` are None for strokes not produced by a primitive (the
    engineered demonstrations).
    """
    if not isinstance(robot, str) or not robot:
        raise ValueError(f"robot must be a non-empty string, got {robot!r}")
    if not isinstance(ball_id, str) or not ball_id:
        raise ValueError(f"ball_id must be a non-empty string, got {ball_id!r}")
    return StrokeEvent(
        stamp,
        EVENT_RECORDING,
        {
            "robot": robot,
            "ball_id": ball_id,
            "primitive_version": primitive_version,
            "primitive_checksum": primitive_checksum,
            **geometry.to_dict(),
        },
    )


def lab_geometry(recording: Recording) -> LabGeometry:
    """The lab geometry of the recording's first ``recording`` event.

    Raises
    ------
    BagError
        When the recording has no ``recording`` event or its geometry is malformed.
    """
    event = recording.first_event(EVENT_RECORDING)
    if event is None:
        raise BagError(f"the recording has no {EVENT_RECORDING!r} event, so it carries no lab geometry")
    try:
        return LabGeometry.from_dict(event.data)
    except ValueError as exc:
        raise BagError(f"{TOPIC_EVENTS}: the {EVENT_RECORDING!r} event: {exc}") from exc
