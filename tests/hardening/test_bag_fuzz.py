"""Corrupt bags through the server's real ingestion: never a crash, never a partial stroke, memory bounded.

Hypothesis generates two kinds of bad recordings from a valid one, on each storage (MCAP, ROS 2 sqlite3, ROS 1):

- byte-level: the valid file truncated, overwritten, with bytes inserted or a range repeated;
- content-level: its messages taken apart (:mod:`tests.hardening.bagcraft`) and corrupted — NaN and infinite
  values, arrays of the wrong length, duplicate or unknown joints, negative, overflowing and backward stamps, a
  topic of the wrong type, too few samples, events that are not JSON objects or carry absurd claims (another
  robot, a version id no row can have, a ball id longer than its column, NUL characters), two ground truths.

Each is staged and ingested exactly as an upload is (:func:`server.ingest.ingest_upload`, the route's own call).
The outcome must be one of two: refused with :class:`server.ingest.RecordingRejectedError` (a 422 that says why)
and nothing stored — the tables, the blob files and the staging directory as they were — or accepted whole: one
recording, its stroke, its arrays and its blob, every invariant of :func:`tests.hardening.integrity` holding.
"""

from __future__ import annotations

import copy
import json
import struct
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
import pytest
from hypothesis import HealthCheck, Phase
from hypothesis import strategies as st

from courtside.bags import (
    JOINT_STATE_TYPE,
    ODOMETRY_TYPE,
    POINT_STAMPED_TYPE,
    STRING_TYPE,
    TOPIC_BALL_ESTIMATE,
    TOPIC_BALL_MEASUREMENTS,
    TOPIC_EVENTS,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    BagError,
    read_bag,
    write_bag,
)
from server.blobs import BlobStore
from server.ingest import INGEST_LIMITS, RecordingRejectedError, ingest_upload
from tests.hardening.bagcraft import RawTopic, fields_of, write_raw_bag
from tests.hardening.conftest import LARGE_BUDGET, Prepared, budget, large_budget
from tests.hardening.integrity import census, integrity_problems
from tests.server.factories import synthetic_stroke

SUFFIXES = {"mcap": ".mcap", "sqlite3": ".db3", "ros1": ".bag"}
MCAP_MAGIC = b"\x89MCAP0\r\n"
MEMORY_PER_UPLOAD = 1 << 30
"""The most memory ingesting one upload may take, bytes (the server's ingestion limits must keep within it)."""
BYTE_EXAMPLES = budget(60, 1500)
CONTENT_EXAMPLES = budget(40, 2500)


@dataclass
class Outcomes:
    accepted: int = 0
    refused: int = 0
    reasons: set[str] = field(default_factory=set)


@dataclass
class Ingestion:
    """Stages and ingests files into a prepared database, checking that each is refused cleanly or stored whole."""

    prepared: Prepared
    directory: Path
    outcomes: Outcomes = field(default_factory=Outcomes)
    _count: int = 0

    def path(self, storage: str) -> Path:
        self._count += 1
        return self.directory / f"fuzzed-{self._count}{SUFFIXES[storage]}"

    def check(self, bag: Path) -> None:
        prepared = self.prepared
        settings = prepared.settings()
        blobs = BlobStore(settings.blob_dir, settings.staging_dir)
        before = census(prepared.database, prepared.data_dir)
        staged = blobs.stage_file(bag, settings.max_upload_bytes)
        try:
            ingest_upload(prepared.database, blobs, staged, robot_id=prepared.crew.robot_id)
        except RecordingRejectedError as exc:
            assert str(exc).strip(), "a refusal must say why"
            after = census(prepared.database, prepared.data_dir)
            assert after == before, f"a refused upload left something behind: {before} -> {after}"
            self.outcomes.refused += 1
            self.outcomes.reasons.add(str(exc).split(":")[0][:60])
            return
        after = census(prepared.database, prepared.data_dir)
        grown = {table: after.rows[table] - before.rows[table] for table in ("recordings", "strokes", "stroke_data")}
        assert grown in (
            {"recordings": 1, "strokes": 1, "stroke_data": 1},
            {"recordings": 0, "strokes": 0, "stroke_data": 0},
        ), grown
        assert after.staged == before.staged, "the staged upload was left behind"
        assert integrity_problems(prepared.database, prepared.data_dir) == []
        self.outcomes.accepted += 1
        bag.unlink()


@pytest.fixture
def ingestion(prepared: Prepared, tmp_path: Path) -> Iterator[Ingestion]:
    """Ingestion into a database of each engine."""
    yield Ingestion(prepared, tmp_path / "fuzzed")


@pytest.fixture
def sqlite_ingestion(prepared_sqlite: Prepared, tmp_path: Path) -> Iterator[Ingestion]:
    """Ingestion into SQLite, for what the engine cannot change (the reader's verdict on the file's bytes)."""
    yield Ingestion(prepared_sqlite, tmp_path / "fuzzed")


def _base_recording(prepared: Prepared) -> Any:
    return synthetic_stroke(
        np.random.default_rng(11),
        version_id=prepared.base_version_id,
        checksum=prepared.base_checksum,
        stroke_duration=0.5,
        hit_fraction=0.5,
    ).recording


def _settings(examples: int) -> Callable[[Any], Any]:
    return hypothesis.settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=not LARGE_BUDGET,
        phases=[Phase.explicit, Phase.generate, Phase.shrink],
        suppress_health_check=list(HealthCheck),
    )


# --- byte-level corruption ---------------------------------------------------------------------------------------

BYTE_MUTATIONS = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 1.0)),
    st.tuples(st.just("overwrite"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("insert"), st.floats(0.0, 1.0), st.binary(min_size=1, max_size=64)),
    st.tuples(st.just("repeat"), st.floats(0.0, 1.0), st.integers(1, 4096)),
    st.tuples(st.just("zero"), st.floats(0.0, 1.0), st.integers(1, 4096)),
)


def mutate_bytes(data: bytes, mutation: tuple[Any, ...]) -> bytes:
    kind, where = mutation[0], int(mutation[1] * (len(data) - 1))
    if kind == "truncate":
        return data[:where]
    if kind == "overwrite":
        return data[:where] + mutation[2] + data[where + len(mutation[2]) :]
    if kind == "insert":
        return data[:where] + mutation[2] + data[where:]
    if kind == "repeat":
        return data[:where] + data[where : where + mutation[2]] * 2 + data[where + mutation[2] :]
    return data[:where] + b"\x00" * mutation[2] + data[where + mutation[2] :]


def _run_byte_fuzz(ingestion: Ingestion, examples: int) -> None:
    recording = _base_recording(ingestion.prepared)
    valid = {}
    for storage, suffix in SUFFIXES.items():
        path = write_bag(ingestion.directory.parent / f"valid{suffix}", recording, storage=storage)  # type: ignore[arg-type]
        valid[storage] = path.read_bytes()

    @hypothesis.given(storage=st.sampled_from(sorted(SUFFIXES)), mutation=BYTE_MUTATIONS)
    @_settings(examples)
    def run(storage: str, mutation: tuple[Any, ...]) -> None:
        path = ingestion.path(storage)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(mutate_bytes(valid[storage], mutation))
        ingestion.check(path)

    run()


def test_corrupted_bytes_are_refused_or_stored_whole(sqlite_ingestion: Ingestion) -> None:
    _run_byte_fuzz(sqlite_ingestion, BYTE_EXAMPLES)
    assert sqlite_ingestion.outcomes.refused > BYTE_EXAMPLES // 2, sqlite_ingestion.outcomes


# --- content-level corruption ------------------------------------------------------------------------------------

Topics = dict[str, RawTopic]


def _messages(topics: Topics, topic: str) -> list[dict[str, Any]]:
    return topics[topic].messages if topic in topics else []


def _at(topics: Topics, topic: str, where: float) -> dict[str, Any] | None:
    """The message at fraction ``where`` of ``topic`` (None when it has none, or is of another type now)."""
    raw = topics.get(topic)
    if raw is None or not raw.messages or raw.msgtype not in (JOINT_STATE_TYPE, POINT_STAMPED_TYPE, ODOMETRY_TYPE):
        return None
    return raw.messages[min(int(where * len(raw.messages)), len(raw.messages) - 1)]


def _set(message: dict[str, Any] | None, key: str, index: int, value: float) -> None:
    if message is not None and key in message and len(message[key]) > index:
        message[key][index] = value


def _non_finite(topics: Topics, where: float, value: float) -> None:
    _set(_at(topics, TOPIC_JOINT_STATES, where), "position", 3, value)


def _non_finite_ball(topics: Topics, where: float, value: float) -> None:
    _set(_at(topics, TOPIC_BALL_MEASUREMENTS, where), "point", 1, value)


def _non_finite_covariance(topics: Topics, where: float, value: float) -> None:
    _set(_at(topics, TOPIC_BALL_ESTIMATE, where), "covariance", 7, value)


def _huge(topics: Topics, where: float, value: float) -> None:
    """A finite value no joint can take (beyond float32, where the stored arrays keep positions)."""
    _set(_at(topics, TOPIC_JOINT_STATES, where), "velocity", 2, value)


def _wrong_length(topics: Topics, where: float, field_name: str) -> None:
    message = _at(topics, TOPIC_JOINT_STATES, where)
    if message is not None:
        message[field_name] = message[field_name][:-1] if where < 0.5 else [*message[field_name], 0.0]


def _joint_names(topics: Topics, where: float, kind: str) -> None:
    messages = _messages(topics, TOPIC_JOINT_STATES) if topics[TOPIC_JOINT_STATES].msgtype == JOINT_STATE_TYPE else []
    for message in messages[int(where * len(messages)) :]:
        names = list(message["name"])
        if kind == "duplicate":
            names[2] = names[1]
        elif kind == "unknown":
            names[4] = "wam/elbow_pitch_joint_2"
        elif kind == "empty":
            names[5] = ""
        elif kind == "without chair":
            names, message["position"], message["velocity"] = (
                names[1:],
                message["position"][1:],
                message["velocity"][1:],
            )
        elif kind == "too many":
            extra = [f"extra_{i}" for i in range(80)]
            names += extra
            message["position"] = [*message["position"], *[0.0] * 80]
            message["velocity"] = [*message["velocity"], *[0.0] * 80]
        message["name"] = names


def _stamp(topics: Topics, topic: str, where: float, kind: str) -> None:
    messages = _messages(topics, topic)
    if not messages:
        return
    i = min(int(where * len(messages)), len(messages) - 1)
    if kind == "negative":
        messages[i]["sec"] = -5
    elif kind == "at the end of time":
        messages[i]["sec"] = 2**31 - 1
    elif kind == "nanoseconds overflow":
        messages[i]["nanosec"] = 2**32 - 1
    elif kind == "backwards" and len(messages) > 1:
        j = min(i + 1, len(messages) - 1) if i + 1 < len(messages) else i - 1
        for key in ("sec", "nanosec"):
            messages[i][key], messages[j][key] = messages[j][key], messages[i][key]
    elif kind == "an hour later":
        for message in messages[i:]:
            message["sec"] += 4000
    elif kind == "all at once":
        for message in messages:
            message["sec"], message["nanosec"] = messages[0]["sec"], messages[0]["nanosec"]


def _too_few(topics: Topics, keep: int) -> None:
    del _messages(topics, TOPIC_JOINT_STATES)[keep:]


def _wrong_type(topics: Topics, topic: str) -> None:
    raw = topics.get(topic)
    count = len(raw.messages) if raw else 1
    first = raw.messages[0] if raw and raw.messages else {"sec": 1_750_000_000, "nanosec": 0}
    topics[topic] = RawTopic(STRING_TYPE, [{"sec": first["sec"], "nanosec": first["nanosec"], "data": "x"}] * count)
    if topic in (TOPIC_EVENTS, TOPIC_GROUND_TRUTH):
        topics[topic] = RawTopic(
            POINT_STAMPED_TYPE,
            [{"sec": first["sec"], "nanosec": first["nanosec"], "frame_id": "cam0", "point": [0.0, 0.0, 0.0]}],
        )


def _claim(topics: Topics, key: str, value: Any) -> None:
    """Change a field of the ``recording`` event (when it is still there and still JSON)."""
    for message in _messages(topics, TOPIC_EVENTS):
        try:
            data = json.loads(message.get("data", ""))
        except (json.JSONDecodeError, RecursionError):
            continue
        if isinstance(data, dict) and data.get("kind") == "recording":
            data[key] = value
            message["data"] = json.dumps(data)
            return


def _claim_of(topics: Topics, claim: tuple[str, Any]) -> None:
    _claim(topics, *claim)


def _event_text(topics: Topics, where: float, text: str) -> None:
    messages = _messages(topics, TOPIC_EVENTS)
    if messages and topics[TOPIC_EVENTS].msgtype == STRING_TYPE:
        messages[min(int(where * len(messages)), len(messages) - 1)]["data"] = text


def _ground_truth(topics: Topics, kind: str) -> None:
    raw = topics.get(TOPIC_GROUND_TRUTH)
    if raw is None or raw.msgtype != STRING_TYPE or not raw.messages:
        return
    if kind == "twice":
        raw.messages.append(dict(raw.messages[0]))
    elif kind == "not JSON":
        raw.messages[0]["data"] = "{outcome: hit"
    elif kind == "NUL":
        raw.messages[0]["data"] = json.dumps({"outcome": "hit\u0000", "score": 1})
    elif kind == "huge":
        raw.messages[0]["data"] = json.dumps({"trajectory": [[0.1, 0.2, 0.3]] * 30_000})


def _camera(topics: Topics, where: float, name: str) -> None:
    message = _at(topics, TOPIC_BALL_MEASUREMENTS, where)
    if message is not None:
        message["frame_id"] = name


WHERE = st.floats(0.0, 1.0)
NAME_CORRUPTIONS = ["duplicate", "unknown", "empty", "without chair", "too many"]
STAMPED_TOPICS = [TOPIC_JOINT_STATES, TOPIC_BALL_MEASUREMENTS, TOPIC_BALL_ESTIMATE, TOPIC_EVENTS]
STAMP_CORRUPTIONS = [
    "negative",
    "at the end of time",
    "nanoseconds overflow",
    "backwards",
    "an hour later",
    "all at once",
]
NON_FINITE = st.sampled_from([float("nan"), float("inf"), float("-inf")])
EVENT_TEXTS = [
    "",
    "not json",
    "[1, 2, 3]",
    '{"kind": ""}',
    '{"kind": 5}',
    '{"state": "STRIKING"}',
    '{"kind": "state", "x": NaN}',
    '{"kind": "state", "x": Infinity}',
    '{"kind": "state", "kind": "strike"}',
    '{"kind": "state", "deep": ' + "[" * 5000 + "]" * 5000 + "}",
    '{"kind": "state", "blob": "' + "z" * 600_000 + '"}',
    '{"kind": "state", "nul": "a\\u0000b"}',
    '{"kind": "state\\u0000"}',
    '{"kind": "recording"}',
]
JSON_TEXTS = st.sampled_from(EVENT_TEXTS)
CLAIM_VALUES = [
    ("robot", "wam2"),
    ("robot", 5),
    ("robot", "w\u0000am1"),
    ("ball_id", "b" * 5000),
    ("ball_id", "ball\u0000"),
    ("ball_id", ""),
    ("ball_id", ["a"]),
    ("primitive_version", 2**70),
    ("primitive_version", 2**40),
    ("primitive_version", -3),
    ("primitive_version", "seven"),
    ("primitive_version", 1.5),
    ("primitive_version", 999_999),
    ("primitive_checksum", 5),
    ("primitive_checksum", "0" * 64),
    ("hit_plane", {"point": [0, 0], "normal": [1, 0, 0]}),
    ("hit_plane", None),
    ("net", {"x": "far"}),
]
CLAIMS = st.sampled_from(CLAIM_VALUES)
CORRUPTIONS = st.one_of(
    st.tuples(st.just(_non_finite), WHERE, NON_FINITE),
    st.tuples(st.just(_non_finite_ball), WHERE, NON_FINITE),
    st.tuples(st.just(_non_finite_covariance), WHERE, NON_FINITE),
    st.tuples(st.just(_huge), WHERE, st.sampled_from([1e39, -1e300, 3.5e38])),
    st.tuples(st.just(_wrong_length), WHERE, st.sampled_from(["position", "velocity", "effort"])),
    st.tuples(st.just(_joint_names), WHERE, st.sampled_from(NAME_CORRUPTIONS)),
    st.tuples(st.just(_stamp), st.sampled_from(STAMPED_TOPICS), WHERE, st.sampled_from(STAMP_CORRUPTIONS)),
    st.tuples(st.just(_too_few), st.integers(0, 1)),
    st.tuples(st.just(_wrong_type), st.sampled_from([*STAMPED_TOPICS[:2], TOPIC_EVENTS, TOPIC_GROUND_TRUTH])),
    st.tuples(st.just(_claim_of), CLAIMS),
    st.tuples(st.just(_event_text), WHERE, JSON_TEXTS),
    st.tuples(st.just(_ground_truth), st.sampled_from(["twice", "not JSON", "NUL", "huge"])),
    st.tuples(st.just(_camera), WHERE, st.sampled_from(["", "cam\u0000", "c" * 300, "../../etc"])),
)  # fmt: skip


def _every_claim_and_event_text(test: Callable[..., None]) -> Callable[..., None]:
    """Each absurd claim and event text once (MCAP), whatever the generated examples draw."""
    for claim in CLAIM_VALUES:
        test = hypothesis.example(storage="mcap", corruptions=[(_claim_of, claim)])(test)
    for text in EVENT_TEXTS:
        test = hypothesis.example(storage="mcap", corruptions=[(_event_text, 0.5, text)])(test)
    return test


def _run_content_fuzz(ingestion: Ingestion, examples: int) -> None:
    base = fields_of(_base_recording(ingestion.prepared))

    @hypothesis.given(
        storage=st.sampled_from(sorted(SUFFIXES)), corruptions=st.lists(CORRUPTIONS, min_size=1, max_size=3)
    )
    @_settings(examples)
    @_every_claim_and_event_text
    def run(storage: str, corruptions: list[tuple[Any, ...]]) -> None:
        topics = copy.deepcopy(base)
        for corruption in corruptions:
            corruption[0](topics, *corruption[1:])
        path = ingestion.path(storage)
        try:
            write_raw_bag(path, topics, storage=storage)
        except (ValueError, OverflowError, TypeError, UnicodeEncodeError) as exc:
            hypothesis.reject()  # the serialiser itself cannot write it (a stamp past uint32, …)
            raise AssertionError("unreachable") from exc
        ingestion.check(path)

    run()


def test_corrupted_content_is_refused_or_stored_whole(ingestion: Ingestion) -> None:
    """Generated corruptions on SQLite; on PostgreSQL, whose storage refuses more (NUL characters, column widths,
    32-bit ids), every listed claim and event text (the explicit examples) with a few generated ones."""
    examples = CONTENT_EXAMPLES if ingestion.prepared.engine == "sqlite" or LARGE_BUDGET else 5
    _run_content_fuzz(ingestion, examples)
    outcomes = ingestion.outcomes
    assert outcomes.refused > (examples + len(CLAIM_VALUES)) // 2, outcomes


@pytest.mark.fuzz
@large_budget
def test_a_large_bag_fuzz_run_finds_nothing_either(ingestion: Ingestion) -> None:
    """The byte-level and content-level fuzz with the large budget, on each engine."""
    _run_byte_fuzz(ingestion, BYTE_EXAMPLES)
    _run_content_fuzz(ingestion, CONTENT_EXAMPLES)


# --- memory ------------------------------------------------------------------------------------------------------


def _string(text: bytes) -> bytes:
    return struct.pack("<I", len(text)) + text


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def compression_bomb(declared: int, *, profile: bytes = b"ros2") -> bytes:
    """An MCAP file of a few kilobytes whose one zstd chunk inflates to ``declared`` bytes of zeros (with another
    ``profile`` than ros2 the reader refuses it right after the pre-read check has inflated the chunk)."""
    from backports import zstd

    compressed = zstd.compress(b"\x00" * declared)
    chunk = struct.pack("<QQQI", 0, 0, declared, 0) + _string(b"zstd") + struct.pack("<Q", len(compressed))
    return (
        MCAP_MAGIC
        + _record(0x01, _string(profile) + _string(b""))
        + _record(0x06, chunk + compressed)
        + _record(0x0F, struct.pack("<I", 0))
        + _record(0x02, struct.pack("<QQI", 0, 0, 0))
        + MCAP_MAGIC
    )


def _peak_while(action: Callable[[], None]) -> int:
    """Peak bytes allocated by Python (and the decompressors' output buffers) while ``action`` runs."""
    tracemalloc.start()
    try:
        action()
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    return peak


def test_a_compression_bomb_is_refused_before_it_is_inflated(sqlite_ingestion: Ingestion) -> None:
    """A 40 kB upload declaring a gigabyte of chunk data: refused from the declaration, nothing inflated."""
    ingestion = sqlite_ingestion
    path = ingestion.path("mcap")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(compression_bomb(1 << 30))
    assert path.stat().st_size < 64 * 1024
    peak = _peak_while(lambda: ingestion.check(path))
    assert ingestion.outcomes.refused == 1
    assert peak < 16 << 20, f"{peak / 1e6:.0f} MB allocated for a {path.stat().st_size}-byte upload"


def test_reading_holds_memory_in_proportion_to_the_messages_and_the_limits_bound_it(tmp_path: Path) -> None:
    """Many small JointStates in zstd chunks (the most messages per uploaded byte), read with the ingestion's
    limits: the peak memory per message times the message limit, plus what inflating the largest chunk the limits
    allow takes, stays within what one upload may take."""
    state = fields_of(synthetic_stroke(np.random.default_rng(5)).recording)[TOPIC_JOINT_STATES].messages[0]
    n = 5_000
    path = write_raw_bag(
        tmp_path / "many.mcap", {TOPIC_JOINT_STATES: RawTopic(JOINT_STATE_TYPE, [state] * n)}, compress=True
    )
    per_message = _peak_while(lambda: read_bag(path, limits=INGEST_LIMITS)) / n
    assert per_message < 2048, f"{per_message:.0f} bytes per message"
    inflated = tmp_path / "bomb.mcap"
    inflated.write_bytes(compression_bomb(32 << 20, profile=b"other"))
    per_chunk_byte = _peak_while(lambda: _refused(inflated)) / (32 << 20)
    assert per_chunk_byte < 2.5, f"{per_chunk_byte:.2f} bytes per byte of chunk"
    bound = per_message * INGEST_LIMITS.max_messages + per_chunk_byte * INGEST_LIMITS.max_uncompressed_bytes
    assert bound < MEMORY_PER_UPLOAD, f"one upload may take {bound / 1e6:.0f} MB"


def _refused(path: Path) -> None:
    with pytest.raises(BagError):
        read_bag(path, limits=INGEST_LIMITS)
