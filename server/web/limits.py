"""Login rate limiting: failed sign-ins are counted in a sliding window per (username, client address) and per
username.

Five failures within fifteen minutes lock that username for that address until the oldest of them leaves the
window; a successful sign-in clears that pair's count. Keying on the pair means one address cannot try many
passwords for one user, and a guesser at one address does not lock a colleague out everywhere. Failures are also
counted per username whatever the address: twenty within fifteen minutes lock the username for every address
until the oldest of them leaves the window (a success does not clear this count), so spreading guesses over many
addresses buys no more than twenty per window. Unknown usernames are counted and locked like existing ones, so a
lockout says nothing about whether the user exists. The client address is the peer's, or the one a trusted proxy
forwarded (``COURTSIDE_TRUSTED_PROXIES``). The counts live in the server process (each of several server
processes counts on its own) and are bounded in number, oldest evicted first.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

MAX_FAILURES = 5
MAX_FAILURES_PER_USERNAME = 20
WINDOW_SECONDS = 15 * 60.0
MAX_TRACKED = 10_000

K = TypeVar("K", str, tuple[str, str])


@dataclass(frozen=True)
class Lockout:
    """A refused sign-in: how long until the next attempt is allowed, s (> 0), and whether only the caller's
    address is locked out (or the username everywhere)."""

    retry_after: float
    per_address: bool = True

    @property
    def minutes(self) -> int:
        return max(1, math.ceil(self.retry_after / 60.0))

    def message(self, username: str) -> str:
        unit = "minute" if self.minutes == 1 else "minutes"
        where = " from your address" if self.per_address else ""
        return (
            f"Too many failed sign-ins for {username!r}{where}. "
            f"Try again in {self.minutes} {unit}, or ask an admin to reset the password."
        )


class LoginLimiter:
    """Counts failed sign-ins per ``(username, address)`` and per username.

    Parameters
    ----------
    max_failures
        Failures allowed for one (username, address) within ``window`` seconds; the next attempt is refused.
    max_failures_per_username
        Failures allowed for one username from all addresses together within ``window`` seconds; the next
        attempt is refused from every address.
    window
        Length of the sliding window, s.
    clock
        Monotonic time in seconds (tests pass their own).
    max_tracked
        Most (username, address) pairs remembered at once, and most usernames.
    """

    def __init__(
        self,
        *,
        max_failures: int = MAX_FAILURES,
        max_failures_per_username: int = MAX_FAILURES_PER_USERNAME,
        window: float = WINDOW_SECONDS,
        clock: Callable[[], float] = time.monotonic,
        max_tracked: int = MAX_TRACKED,
    ) -> None:
        if max_failures < 1:
            raise ValueError(f"max_failures must be at least 1, got {max_failures}")
        if max_failures_per_username < 1:
            raise ValueError(f"max_failures_per_username must be at least 1, got {max_failures_per_username}")
        if not window > 0:
            raise ValueError(f"window must be positive, got {window}")
        self.max_failures = max_failures
        self.max_failures_per_username = max_failures_per_username
        self.window = window
        self._clock = clock
        self._max_tracked = max_tracked
        self._failures: OrderedDict[tuple[str, str], deque[float]] = OrderedDict()
        self._by_username: OrderedDict[str, deque[float]] = OrderedDict()
        self._lock = threading.Lock()

    @staticmethod
    def _key(username: str, address: str) -> tuple[str, str]:
        return username.strip().casefold(), address

    def _recent(self, counts: OrderedDict[K, deque[float]], key: K, now: float) -> deque[float] | None:
        times = counts.get(key)
        if times is None:
            return None
        while times and times[0] <= now - self.window:
            times.popleft()
        if not times:
            del counts[key]
            return None
        return times

    def check(self, username: str, address: str) -> Lockout | None:
        """The lockout in force for this pair or this username, or None when a sign-in may be tried."""
        key = self._key(username, address)
        now = self._clock()
        with self._lock:
            times = self._recent(self._failures, key, now)
            if times is not None and len(times) >= self.max_failures:
                return Lockout(times[0] + self.window - now)
            times = self._recent(self._by_username, key[0], now)
            if times is not None and len(times) >= self.max_failures_per_username:
                return Lockout(times[0] + self.window - now, per_address=False)
            return None

    def _count(self, counts: OrderedDict[K, deque[float]], key: K, now: float, limit: int) -> None:
        times = self._recent(counts, key, now)
        if times is None:
            times = counts[key] = deque(maxlen=limit)
        times.append(now)
        counts.move_to_end(key)
        while len(counts) > self._max_tracked:
            counts.popitem(last=False)

    def failed(self, username: str, address: str) -> None:
        """Count a failed sign-in, for the pair and for the username."""
        key = self._key(username, address)
        now = self._clock()
        with self._lock:
            self._count(self._failures, key, now, self.max_failures)
            self._count(self._by_username, key[0], now, self.max_failures_per_username)

    def succeeded(self, username: str, address: str) -> None:
        """Forget the pair's failures (the username's count, from every address, stays until it leaves the window)."""
        with self._lock:
            self._failures.pop(self._key(username, address), None)
