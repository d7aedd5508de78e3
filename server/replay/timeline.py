"""A replay's timeline: real time except around the contact, which plays in slow motion.

A ball arrives at 10 m/s and the racket moves as fast: at real speed the contact is over in a frame. The timeline
therefore runs ``slow_motion`` times slower within ``contact_window`` of the hit and at real speed elsewhere, and
frames are spaced evenly in *replay* time, so the contact is sampled ``slow_motion`` times more densely in real
time than the approach. viser's player speed (0.5×–8×) scales the whole timeline on top of this.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from courtside import validation


@dataclass(frozen=True)
class ReplayOptions:
    """How a replay's timeline is laid out.

    Attributes
    ----------
    fps
        Frames per second of replay time.
    slow_motion
        How many times slower than real time the contact window plays.
    contact_window
        Half-width of the slowed window around the hit, s of real time.
    lead
        Real time shown before the stroke starts or the first ball measurement, whichever is earlier, s.
    max_approach
        At most this much real time before the stroke starts is shown (a long ball flight is cut), s.
    follow_through
        Real time shown after the stroke ends, s.
    """

    fps: float = 30.0
    slow_motion: float = 8.0
    contact_window: float = 0.12
    lead: float = 0.1
    max_approach: float = 1.5
    follow_through: float = 0.3

    def __post_init__(self) -> None:
        for name in ("fps", "slow_motion"):
            validation.positive(getattr(self, name), f"replay {name}")
        for name in ("contact_window", "lead", "max_approach", "follow_through"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and np.isfinite(value) and value >= 0):
                raise ValueError(f"replay {name} must be a number >= 0, got {value!r}")

    def as_dict(self) -> dict[str, float]:
        return {name: float(getattr(self, name)) for name in self.__dataclass_fields__}


DEFAULT_OPTIONS = ReplayOptions()


def frame_times(
    start: float, end: float, hit: float, *, fps: float, slow_motion: float, contact_window: float
) -> NDArray[np.float64]:
    """Real times (s) of a replay's frames, one every ``1/fps`` s of replay time.

    Replay time runs with real time on ``[start, hit - contact_window]`` and ``[hit + contact_window, end]`` and
    ``slow_motion`` times slower in between (the window is clipped to ``[start, end]``). The first frame is at
    ``start``; the last is the latest frame at or before ``end``. Times increase strictly.

    Returns
    -------
    array, shape (n_frames,)

    Raises
    ------
    ValueError
        When ``end <= start``, ``fps`` or ``slow_motion`` is not positive or ``contact_window`` is negative.
    """
    if not end > start:
        raise ValueError(f"a replay needs end > start, got start {start!r} and end {end!r}")
    if not (fps > 0 and slow_motion > 0 and contact_window >= 0):
        raise ValueError("fps and slow_motion must be positive and contact_window not negative")
    low = float(np.clip(hit - contact_window, start, end))
    high = float(np.clip(hit + contact_window, start, end))
    before, slowed, after = low - start, (high - low) * slow_motion, end - high
    n_frames = int(np.floor((before + slowed + after) * fps + 1e-9)) + 1
    replay = np.arange(n_frames) / fps
    return np.where(
        replay <= before,
        start + replay,
        np.where(replay <= before + slowed, low + (replay - before) / slow_motion, high + (replay - before - slowed)),
    )


def interpolate(times: NDArray[np.float64], values: NDArray[np.float64], at: NDArray[np.float64]) -> NDArray:
    """The columns of ``values`` (n, d), sampled at ``times`` (n,), linearly interpolated at ``at`` (f,).

    Returns shape (f, d); values are held constant outside ``times``.
    """
    values = np.asarray(values, dtype=float)
    return np.column_stack([np.interp(at, times, values[:, c]) for c in range(values.shape[1])])
