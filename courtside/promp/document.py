"""Versioned JSON documents with a sha256 content checksum, shared by ProMPs and stroke primitives.

The canonical encoding is ``json.dumps`` with sorted keys, no whitespace, ASCII only and no NaN/inf. Python encodes
a float as its shortest round-tripping ``repr``, so decoding and re-encoding a canonical document reproduces it
byte for byte, and every float comes back bit-exactly. The checksum is the sha256 of the canonical encoding of the
document without its ``checksum`` field: it covers the content, not the whitespace a person may have added.
"""

from __future__ import annotations

import hashlib
import json
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from courtside import validation


def canonical_json(value: Any) -> str:
    """The canonical encoding of a JSON value."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)


def content_checksum(content: dict[str, Any]) -> str:
    """sha256 (hex) of the canonical encoding of ``content`` (a document without its checksum)."""
    return hashlib.sha256(canonical_json(content).encode("ascii")).hexdigest()


def seal(content: dict[str, Any]) -> dict[str, Any]:
    """``content`` with its ``checksum`` field added."""
    if "checksum" in content:
        raise ValueError("document content must not already hold a checksum")
    return {**content, "checksum": content_checksum(content)}


def _refuse_constant(constant: str) -> float:
    raise ValueError(f"non-finite number {constant}")


def _finite_float(text: str) -> float:
    number = float(text)
    if not math.isfinite(number):
        raise ValueError(f"non-finite number {text}")
    return number


def parse(text: str | bytes, what: str) -> Any:
    """Decode JSON text, refusing NaN, Infinity and numbers that overflow a float."""
    if not isinstance(text, str | bytes | bytearray):
        raise ValueError(f"{what} document must be JSON text, got {type(text).__name__}")
    try:
        return json.loads(text, parse_constant=_refuse_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{what} document is not valid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})"
        ) from None
    except UnicodeDecodeError:
        raise ValueError(f"{what} document is not valid UTF-8 text") from None
    except ValueError as exc:
        raise ValueError(f"{what} document holds a {exc}") from None


def open_sealed(
    data: Any, *, what: str, format_name: str, version: int, fields: set[str], readable: tuple[int, ...] = ()
) -> dict[str, Any]:
    """Check a decoded document's format, version, checksum and field names; return it without the checksum.

    ``version`` is the version whose ``fields`` are expected; ``readable`` (default: ``version`` alone) are all
    versions the caller reads, for the message that refuses another one.

    Raises
    ------
    ValueError
        In this order: not an object, wrong format, unsupported version, missing checksum, checksum mismatch,
        missing or unexpected fields.
    """
    if not isinstance(data, dict):
        raise ValueError(f"{what} document must be a JSON object")
    found_format = data.get("format")
    if found_format != format_name:
        raise ValueError(f"not a {what} document: format is {found_format!r}, expected {format_name!r}")
    found_version = data.get("version")
    if isinstance(found_version, bool) or found_version != version:
        versions = readable or (version,)
        named = f"version {versions[0]}" if len(versions) == 1 else "versions " + ", ".join(map(str, versions))
        raise ValueError(f"unsupported {what} document version {found_version!r}: this library reads {named}")
    claimed = data.get("checksum")
    if not isinstance(claimed, str):
        raise ValueError(f"{what} document has no checksum")
    content = {key: value for key, value in data.items() if key != "checksum"}
    actual = content_checksum(content)
    if actual != claimed:
        raise ValueError(
            f"{what} document checksum mismatch: its content hashes to {actual}, the document says {claimed}"
        )
    expected = fields | {"format", "version"}
    missing = sorted(expected - set(content))
    unexpected = sorted(set(content) - expected)
    if missing or unexpected:
        raise ValueError(f"{what} document fields are wrong: missing {missing}, unexpected {unexpected}")
    return content


def number_array(value: Any, name: str, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """A float64 array of exactly ``shape`` from nested JSON lists of numbers (booleans and strings refused)."""

    def depth_first(item: Any, dims: tuple[int, ...]) -> bool:
        if not dims:
            return isinstance(item, int | float) and not isinstance(item, bool)
        return isinstance(item, list) and len(item) == dims[0] and all(depth_first(x, dims[1:]) for x in item)

    if not depth_first(value, shape):
        found = f"a list of length {len(value)}" if isinstance(value, list) else type(value).__name__
        raise ValueError(f"{name} must be a nested list of numbers of shape {shape}, got {found}")
    array = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")
    return array


def integer(value: Any, name: str) -> int:
    """A JSON integer (booleans refused)."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    return value


def number(value: Any, name: str) -> float:
    """A finite JSON number (booleans refused): :func:`courtside.validation.finite`."""
    return validation.finite(value, name)
