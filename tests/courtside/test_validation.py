"""courtside.validation: each check returns converted good values and refuses bad ones with a message naming them."""

from __future__ import annotations

import math
import re
from collections.abc import Callable

import numpy as np
import pytest

from courtside import validation


def exactly(message: str) -> str:
    return f"^{re.escape(message)}$"


NOT_NUMBERS: list[object] = [True, False, np.bool_(True), "1.5", "nan", None, [1.0], np.array(1.0), 1j, 10**400]
NOT_FINITE = [math.nan, math.inf, -math.inf, np.float64("nan"), np.float32("inf")]


@pytest.mark.parametrize(
    ("value", "expected"),
    [(0, 0.0), (-3, -3.0), (2.5, 2.5), (-1e300, -1e300), (np.int64(7), 7.0), (np.float32(0.5), 0.5)],
)
def test_finite_accepts_real_numbers_as_floats(value: object, expected: float) -> None:
    number = validation.finite(value, "x")
    assert number == expected and type(number) is float


@pytest.mark.parametrize("value", NOT_NUMBERS + NOT_FINITE)
def test_finite_refuses_what_is_not_a_finite_number(value: object) -> None:
    with pytest.raises(ValueError, match=exactly(f"chair velocity must be a finite number, got {value!r}")):
        validation.finite(value, "chair velocity")


@pytest.mark.parametrize(
    ("check", "good", "bad", "rule"),
    [
        (validation.positive, [1e-300, 1, 2.5, np.float64(3.0), np.int32(4)], [0, 0.0, -0.0, -1e-300, -2], "positive"),
        (
            validation.non_negative,
            [0, 0.0, -0.0, 1e-300, 7, np.int8(1)],
            [-1e-300, -1, np.float64(-2.0)],
            "non-negative",
        ),
    ],
)
def test_sign_checks_accept_their_numbers_and_refuse_the_rest(
    check: Callable[[object, str], float], good: list[object], bad: list[object], rule: str
) -> None:
    for value in good:
        number = check(value, "camera rate")
        assert number == float(value) and type(number) is float  # type: ignore[arg-type]
    for value in bad + NOT_NUMBERS + NOT_FINITE:
        with pytest.raises(ValueError, match=exactly(f"camera rate must be a {rule} number, got {value!r}")):
            check(value, "camera rate")


def test_finite_array_copies_into_fresh_c_ordered_float64() -> None:
    source = np.asfortranarray(np.arange(6, dtype=np.int32).reshape(2, 3))
    array = validation.finite_array(source, "estimate covariances")
    assert array.dtype == np.float64 and array.flags.c_contiguous and array.flags.writeable
    assert np.array_equal(array, source) and not np.shares_memory(array, source)
    mine = np.ones(3)
    copy = validation.finite_array(mine, "x", (3,))
    copy[0] = 5.0
    assert mine[0] == 1.0
    assert validation.finite_array([[1, 2.5]], "x", (1, 2)).tolist() == [[1.0, 2.5]]
    assert validation.finite_array(3, "x").shape == ()
    assert validation.finite_array([], "x", (0,)).shape == (0,)
    assert validation.finite_array(np.zeros((0, 3)), "x", (0, 3)).shape == (0, 3)


def test_finite_array_can_return_a_read_only_copy() -> None:
    array = validation.finite_array([1.0, 2.0], "x", read_only=True)
    assert not array.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        array[0] = 3.0


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ([1.0, np.nan, 2.0], "joint positions must be finite; found nan at index (1,)"),
        ([[0.0, 1.0], [-np.inf, 0.0]], "joint positions must be finite; found -inf at index (1, 0)"),
        (np.array([[0.0, 1.0], [2.0, np.inf]]), "joint positions must be finite; found inf at index (1, 1)"),
        ([1e308, 1e308], None),  # finite entries whose sum overflows are finite
    ],
)
def test_finite_array_names_the_first_nan_or_infinity(value: object, message: str | None) -> None:
    if message is None:
        assert np.isfinite(validation.finite_array(value, "joint positions")).all()  # type: ignore[arg-type]
        return
    with pytest.raises(ValueError, match=exactly(message)):
        validation.finite_array(value, "joint positions")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "value",
    [
        [True, False],
        np.array([True, False]),
        ["1.0", "2.0"],
        "1.5",
        [1.0, "x"],
        [1.0, None],
        None,
        [[1.0, 2.0], [3.0]],
        [1j, 2j],
        {"a": 1.0},
        object(),
    ],
)
def test_finite_array_refuses_what_is_not_an_array_of_numbers(value: object) -> None:
    with pytest.raises(ValueError, match=exactly("search mean must be an array of numbers")):
        validation.finite_array(value, "search mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=exactly("search mean must be an array of numbers with shape (2,)")):
        validation.finite_array(value, "search mean", (2,))  # type: ignore[arg-type]


def test_finite_array_refuses_a_wrong_shape_before_looking_at_the_entries() -> None:
    with pytest.raises(ValueError, match=exactly("search cov must have shape (2, 2), got (2, 3)")):
        validation.finite_array(np.full((2, 3), np.nan), "search cov", (2, 2))
    with pytest.raises(ValueError, match=exactly("search cov must have shape (2, 2), got (4,)")):
        validation.finite_array([1.0, 2.0, 3.0, 4.0], "search cov", (2, 2))


def test_vector_is_a_finite_array_of_one_size() -> None:
    array = validation.vector((1, 2, 3), "x_d", 3)
    assert array.tolist() == [1.0, 2.0, 3.0] and array.dtype == np.float64 and array.flags.writeable
    assert not validation.vector(np.zeros(7), "arm state positions", 7, read_only=True).flags.writeable
    with pytest.raises(ValueError, match=exactly("x_d must have shape (3,), got (2,)")):
        validation.vector([0.5, -0.8], "x_d", 3)
    with pytest.raises(ValueError, match=exactly("x_d must have shape (3,), got ()")):
        validation.vector(0.5, "x_d", 3)
    with pytest.raises(ValueError, match=exactly("x_d must have shape (3,), got (1, 3)")):
        validation.vector([[0.5, -0.8, 0.9]], "x_d", 3)
    with pytest.raises(ValueError, match=exactly("q_seed must be finite; found inf at index (3,)")):
        validation.vector([0, 0, 0, np.inf, 0, 0, 0], "q_seed", 7)
    with pytest.raises(ValueError, match=exactly("q_seed must be an array of numbers with shape (7,)")):
        validation.vector([False] * 7, "q_seed", 7)
