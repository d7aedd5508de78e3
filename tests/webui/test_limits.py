"""Sign-in rate limiting per (username, address) and per username."""

from __future__ import annotations

import pytest

from server.web.limits import LoginLimiter


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_five_failures_lock_the_pair_until_the_first_leaves_the_window() -> None:
    clock = Clock()
    limiter = LoginLimiter(clock=clock)
    for _ in range(4):
        limiter.failed("Ann", "10.0.0.1")
        clock.now += 60
    assert limiter.check("ann", "10.0.0.1") is None
    limiter.failed("ann ", "10.0.0.1")
    lockout = limiter.check("ANN", "10.0.0.1")
    assert lockout is not None
    assert lockout.retry_after == pytest.approx(15 * 60 - 4 * 60)
    assert lockout.message("ann") == (
        "Too many failed sign-ins for 'ann' from your address. Try again in 11 minutes, "
        "or ask an admin to reset the password."
    )
    assert limiter.check("ann", "10.0.0.2") is None, "another address is not locked out"
    assert limiter.check("bob", "10.0.0.1") is None, "another user is not locked out"
    clock.now += lockout.retry_after
    assert limiter.check("ann", "10.0.0.1") is None


def test_a_success_forgets_the_failures_and_the_last_minute_says_so() -> None:
    clock = Clock()
    limiter = LoginLimiter(clock=clock, max_failures=2, window=90)
    limiter.failed("ann", "a")
    limiter.succeeded("ann", "a")
    limiter.failed("ann", "a")
    assert limiter.check("ann", "a") is None
    limiter.failed("ann", "a")
    clock.now += 60
    lockout = limiter.check("ann", "a")
    assert lockout is not None and "Try again in 1 minute," in lockout.message("ann")


def test_failures_spread_over_many_addresses_lock_the_username_everywhere() -> None:
    clock = Clock()
    limiter = LoginLimiter(clock=clock)
    for i in range(19):
        limiter.failed("ann", f"10.0.{i}.1")
        clock.now += 30
    assert limiter.check("ann", "10.9.9.9") is None
    limiter.failed("Ann", "10.0.19.1")
    limiter.succeeded("ann", "10.0.19.1")  # a success clears the pair, not the username's count
    lockout = limiter.check("ann", "10.9.9.9")
    assert lockout is not None and not lockout.per_address
    assert lockout.retry_after == pytest.approx(15 * 60 - 19 * 30)
    assert lockout.message("ann") == (
        "Too many failed sign-ins for 'ann'. Try again in 6 minutes, or ask an admin to reset the password."
    )
    assert limiter.check("bob", "10.0.0.1") is None, "another user is not locked out"
    clock.now += lockout.retry_after
    assert limiter.check("ann", "10.9.9.9") is None, "the oldest failure left the window"


def test_the_limiter_remembers_a_bounded_number_of_pairs() -> None:
    limiter = LoginLimiter(clock=Clock(), max_failures=1, max_tracked=3)
    for user in ("a", "b", "c", "d"):
        limiter.failed(user, "x")
    assert limiter.check("a", "x") is None, "the oldest pair was evicted"
    assert all(limiter.check(user, "x") is not None for user in ("b", "c", "d"))


def test_bad_limits_are_refused() -> None:
    with pytest.raises(ValueError, match="max_failures must be at least 1, got 0"):
        LoginLimiter(max_failures=0)
    with pytest.raises(ValueError, match="window must be positive, got 0"):
        LoginLimiter(window=0)
    with pytest.raises(ValueError, match="max_failures_per_username must be at least 1, got 0"):
        LoginLimiter(max_failures_per_username=0)
