"""Checks of numbers and arrays shared by every package: one argument order and one message for each rule.

Every check takes ``(value, name, ...)``: the value, then the name its message gives it (``"camera rate"``,
``"x_d"``), then whatever the rule needs. A value that keeps the rule comes back converted — a float, or a fresh
float64 array that never aliases the caller's; one that breaks it raises :class:`ValueError` with a message that
starts with ``name``.

Booleans and strings are not numbers here, although Python and numpy would convert them: ``True`` and ``"1.5"``
are refused where a float is expected, and so are arrays of booleans or strings.

The ProMP library keeps its own checks, whose exact messages its documents and tests pin, in
:mod:`courtside.promp.validation`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

_REAL_TYPES = (int, float, np.integer, np.floating)
_NUMBER_KINDS = "iuf"
"""numpy dtype kinds of numbers: signed and unsigned integers, floats (not booleans, strings, objects, complex)."""


def _real(value: object) -> float | None:
    """``value`` as a float when it is a real number (a boolean is not), else None."""
    if isinstance(value, bool) or not isinstance(value, _REAL_TYPES):
        return None
    try:
        return float(value)
    except OverflowError:  # an int beyond the float range
        return None


def _number(value: object, name: str, rule: str, holds: Callable[[float], bool]) -> float:
    """``value`` as a finite float for which ``holds`` is true, else ValueError "{name} must be a {rule} number"."""
    number = _real(value)
    if number is None or not (math.isfinite(number) and holds(number)):
        raise ValueError(f"{name} must be a {rule} number, got {value!r}")
    return number


def finite(value: object, name: str) -> float:
    """``value`` as a float, required to be a finite real number.

    Parameters
    ----------
    value : int or float
        The number; numpy scalars are numbers, booleans, strings and arrays are not.
    name : str
        What ``value`` is, for the message.

    Returns
    -------
    float
        ``value`` converted.

    Raises
    ------
    ValueError
        ``"{name} must be a finite number, got {value!r}"`` for NaN, ±inf or anything that is not a real number.
    """
    return _number(value, name, "finite", lambda number: True)


def positive(value: object, name: str) -> float:
    """``value`` as a float, required to be a finite real number > 0.

    Parameters
    ----------
    value : int or float
        The number; numpy scalars are numbers, booleans, strings and arrays are not.
    name : str
        What ``value`` is, for the message.

    Returns
    -------
    float
        ``value`` converted.

    Raises
    ------
    ValueError
        ``"{name} must be a positive number, got {value!r}"`` for zero, a negative number, NaN, ±inf or anything
        that is not a real number.
    """
    return _number(value, name, "positive", lambda number: number > 0.0)


def non_negative(value: object, name: str) -> float:
    """``value`` as a float, required to be a finite real number >= 0.

    Parameters
    ----------
    value : int or float
        The number; numpy scalars are numbers, booleans, strings and arrays are not.
    name : str
        What ``value`` is, for the message.

    Returns
    -------
    float
        ``value`` converted.

    Raises
    ------
    ValueError
        ``"{name} must be a non-negative number, got {value!r}"`` for a negative number, NaN, ±inf or anything that
        is not a real number.
    """
    return _number(value, name, "non-negative", lambda number: number >= 0.0)


def finite_array(
    value: ArrayLike, name: str, shape: tuple[int, ...] | None = None, *, read_only: bool = False
) -> NDArray[np.float64]:
    """A fresh C-ordered float64 copy of ``value``, every entry finite, optionally of exactly ``shape``.

    Parameters
    ----------
    value : array_like
        Numbers: an array of integers or floats, or (nested) lists of them. An array of booleans, strings or
        other objects is refused; a boolean mixed among numbers in a list is converted by numpy like a number.
    name : str
        What ``value`` is, for the messages.
    shape : tuple of int, optional
        The shape required; any shape when omitted.
    read_only : bool
        Return the copy with its ``writeable`` flag cleared, for values stored in frozen objects.

    Returns
    -------
    ndarray of float64
        The copy; it never shares memory with ``value``.

    Raises
    ------
    ValueError
        In this order: ``"{name} must be an array of numbers"`` (``" with shape {shape}"`` added when ``shape`` is
        given), ``"{name} must have shape {shape}, got {found}"``, ``"{name} must be finite; found {entry} at index
        {index}"`` naming the first NaN or infinity.
    """
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError) as exc:  # ragged nesting, objects numpy cannot hold
        raise ValueError(_not_numbers(name, shape)) from exc
    if raw.dtype.kind not in _NUMBER_KINDS:
        raise ValueError(_not_numbers(name, shape))
    if shape is not None and raw.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {raw.shape}")
    array = np.array(raw, dtype=np.float64, order="C", copy=True)
    if not np.isfinite(array).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
        raise ValueError(f"{name} must be finite; found {array[index]} at index {index}")
    if read_only:
        array.setflags(write=False)
    return array


def vector(value: ArrayLike, name: str, size: int, *, read_only: bool = False) -> NDArray[np.float64]:
    """A fresh float64 copy of ``value`` with shape ``(size,)``, every entry finite.

    Parameters
    ----------
    value : array_like
        ``size`` numbers (see :func:`finite_array` for what counts as a number).
    name : str
        What ``value`` is, for the messages.
    size : int
        The number of entries required.
    read_only : bool
        Return the copy with its ``writeable`` flag cleared.

    Returns
    -------
    ndarray of float64, shape (size,)
        The copy.

    Raises
    ------
    ValueError
        As :func:`finite_array` with ``shape=(size,)``.
    """
    return finite_array(value, name, (size,), read_only=read_only)


def _not_numbers(name: str, shape: tuple[int, ...] | None) -> str:
    return f"{name} must be an array of numbers" + ("" if shape is None else f" with shape {shape}")
