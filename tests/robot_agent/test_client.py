"""The robot's HTTP client against a real server app: the spool's order and bounds, exactly-once delivery when
replies are lost, an unreachable server, refused recordings, the pull's ETag / 304 / long poll, and checksum
refusal of a reply altered on its way."""

from __future__ import annotations

import json
import re
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import sqlalchemy as sa
from hypothesis import given, settings
from hypothesis import strategies as st

from robot_agent.client import ChecksumMismatchError, RobotClient, ServerUnavailableError
from robot_agent.spool import Spool, SpoolFullError
from robot_agent.uploader import Backoff, Uploader
from server.db import Database
from server.models import Recording as RecordingRow
from server.models import Stroke
from tests.e2e.harness import LiveApp, faster, free_port, lab_primitive, migrated, publish, settings_for
from tests.factories import Team, make_team
from tests.server.factories import synthetic_stroke


@dataclass
class Live:
    database: Database
    url: str
    team: Team

    def robot(self, transport: httpx.BaseTransport | None = None) -> RobotClient:
        return RobotClient(self.url, self.team.robot_token, transport=transport)

    def ball_ids(self) -> list[str | None]:
        with self.database.reading() as session:
            return list(session.scalars(sa.select(RecordingRow.ball_id).order_by(RecordingRow.id)))

    def counts(self) -> tuple[int, int]:
        with self.database.reading() as session:
            recordings = session.scalar(sa.select(sa.func.count()).select_from(RecordingRow))
            strokes = session.scalar(sa.select(sa.func.count()).select_from(Stroke))
        return int(recordings or 0), int(strokes or 0)

    def clear(self) -> None:
        with self.database.transaction() as session:
            for table in ("stroke_data", "ground_truths", "strokes", "recordings", "primitive_versions"):
                session.execute(sa.text(f"DELETE FROM {table}"))


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    settings = settings_for(tmp_path_factory.mktemp("server"), embedded_worker=False)
    database = migrated(settings)
    team = make_team(database, settings.secret_key.get_secret_value(), n_evaluators=1)
    app = LiveApp(settings, database)
    url = app.start()
    try:
        yield Live(database, url, team)
    finally:
        app.stop()
        database.dispose()


@pytest.fixture
def server(live: Live) -> Live:
    live.clear()
    return live


def spool_strokes(spool: Spool, n: int, rng: np.random.Generator, *, robot: str = "wam1") -> list[str]:
    names = []
    for i in range(n):
        name = f"ball-{i:03d}-{int(rng.integers(1 << 40)):x}"
        spool.put(synthetic_stroke(rng, robot=robot, ball_id=name).recording, name=name)
        names.append(name)
    return names


class LosingReplies(httpx.BaseTransport):
    """Forwards every request to the server, then loses the reply of the first ``lose`` uploads, as a connection
    dropped after the server acted would: the server has stored the recording, the robot sees an error."""

    def __init__(self, lose: int) -> None:
        self._inner = httpx.HTTPTransport()
        self.lose = lose

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self._inner.handle_request(request)
        if request.method == "POST" and self.lose > 0:
            response.read()
            response.close()
            self.lose -= 1
            raise httpx.ReadError("the connection was lost before the reply", request=request)
        return response


class Altering(httpx.BaseTransport):
    """Forwards to the server and alters the primitive pull's reply: its document or its ETag."""

    def __init__(self, *, document: bool = False, etag: bool = False) -> None:
        self._inner = httpx.HTTPTransport()
        self.document, self.etag = document, etag

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self._inner.handle_request(request)
        if not request.url.path.endswith("/robots/me/primitive") or response.status_code != 200:
            return response
        body = json.loads(response.read())
        headers = {"ETag": response.headers["ETag"]}
        if self.document:
            body["parameters"]["duration"] = body["parameters"]["duration"] * 1.01
        if self.etag:
            headers["ETag"] = '"' + "0" * 64 + '"'
        return httpx.Response(200, json=body, headers=headers)


# --- the spool ---------------------------------------------------------------------------------------------------


def test_the_spool_keeps_its_order_across_a_reopen_and_removes_unfinished_writes(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    spool = Spool(tmp_path / "spool")
    names = spool_strokes(spool, 3, rng)
    (tmp_path / "spool" / ".incoming" / "000000000009-torn.mcap").write_bytes(b"half a bag")

    reopened = Spool(tmp_path / "spool")
    assert [entry.name for entry in reopened.entries()] == names
    assert [entry.sequence for entry in reopened.entries()] == [1, 2, 3]
    assert list((tmp_path / "spool" / ".incoming").iterdir()) == []
    fourth = reopened.put(synthetic_stroke(rng, ball_id="later").recording, name="later")
    assert fourth.sequence == 4
    assert fourth.path.name == "000000000004-later.mcap"


def test_a_full_spool_refuses_a_recording_and_keeps_what_it_holds(tmp_path: Path) -> None:
    rng = np.random.default_rng(2)
    spool = Spool(tmp_path / "spool", max_bytes=1000)
    spool_strokes(spool, 1, rng)
    held = spool.entries()
    with pytest.raises(SpoolFullError) as refused:
        spool.put(synthetic_stroke(rng).recording, name="one too many")
    assert str(refused.value) == (
        f"the spool {tmp_path / 'spool'} is full: 1 recordings take {held[0].size} bytes (limit 1000); "
        "nothing more is recorded until the server takes some"
    )
    assert spool.entries() == held
    assert list((tmp_path / "spool" / ".incoming").iterdir()) == []


def test_spool_names_are_file_safe(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    entry = spool.put(synthetic_stroke(np.random.default_rng(3)).recording, name="../ball 7/é")
    assert entry.path.parent == tmp_path / "spool"
    assert entry.path.name == "000000000001-.._ball_7__.mcap"


def test_a_bad_spool_bound_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"^the spool's max_bytes must be a positive integer, got 0$"):
        Spool(tmp_path, max_bytes=0)


# --- uploads -----------------------------------------------------------------------------------------------------


def test_recordings_are_uploaded_in_spool_order_and_removed_once_acknowledged(server: Live, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    names = spool_strokes(spool, 4, np.random.default_rng(4))
    delivered = []
    uploader = Uploader(spool, server.robot(), rng=np.random.default_rng(0), on_delivered=delivered.append)

    assert uploader.drain_once() is True
    assert server.ball_ids() == names
    assert spool.entries() == []
    assert [d.entry.name for d in delivered] == names
    assert all(d.reply.created for d in delivered)
    assert uploader.reachable is True


def test_lost_replies_deliver_every_recording_exactly_once(server: Live, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    names = spool_strokes(spool, 3, np.random.default_rng(5))
    transport = LosingReplies(lose=2)
    uploader = Uploader(spool, server.robot(transport), rng=np.random.default_rng(0), backoff_base=0.01)

    assert uploader.drain_once() is False  # stored, but the robot never heard so
    assert server.counts() == (1, 1)
    assert len(spool) == 3
    assert uploader.reachable is False
    assert uploader.drain_once() is False  # sent again: the same recording (200), and that reply is lost too
    assert server.counts() == (1, 1)
    assert len(spool) == 3
    assert uploader.drain_once() is True
    assert spool.entries() == []
    assert server.ball_ids() == names
    assert server.counts() == (3, 3)
    assert uploader.delivered == 3


def test_an_unreachable_server_keeps_the_recordings_until_it_is_back(server: Live, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    names = spool_strokes(spool, 2, np.random.default_rng(6))
    nobody = RobotClient(f"http://127.0.0.1:{free_port()}", "cs_unused")
    uploader = Uploader(spool, nobody, rng=np.random.default_rng(0))
    with pytest.raises(ServerUnavailableError, match=r"^POST /api/v1/recordings: ConnectError"):
        nobody.upload(spool.entries()[0].path)
    assert uploader.drain_once() is False
    assert [entry.name for entry in spool.entries()] == names
    assert uploader.reachable is False

    back = Uploader(spool, server.robot(), rng=np.random.default_rng(0))
    assert back.drain_once() is True
    assert server.ball_ids() == names


def test_the_uploader_thread_drains_new_recordings_and_stops_cleanly(server: Live, tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool")
    uploader = Uploader(spool, server.robot(), rng=np.random.default_rng(0))
    uploader.start()
    try:
        names = spool_strokes(spool, 2, np.random.default_rng(7))
        uploader.wake()
        assert uploader.wait_until_empty(30.0) is True
    finally:
        uploader.stop()
    assert server.ball_ids() == names


def test_a_refused_recording_is_set_aside_with_its_reason_and_the_rest_is_delivered(
    server: Live, tmp_path: Path
) -> None:
    rng = np.random.default_rng(8)
    spool = Spool(tmp_path / "spool")
    spool.put(synthetic_stroke(rng, robot="another-robot", ball_id="theirs").recording, name="theirs")
    names = spool_strokes(spool, 1, rng)
    uploader = Uploader(spool, server.robot(), rng=np.random.default_rng(0))

    assert uploader.drain_once() is True
    assert server.ball_ids() == names
    rejected = sorted(path.name for path in spool.rejected_dir.iterdir())
    assert rejected == ["000000000001-theirs.mcap", "000000000001-theirs.mcap.reason.txt"]
    reason = (spool.rejected_dir / rejected[1]).read_text()
    assert reason == (
        "POST /api/v1/recordings: 422 the recording was made by robot 'another-robot' but uploaded with the "
        "token of 'wam1'\n"
    )
    assert uploader.rejected == 1
    assert Spool(tmp_path / "spool").put(synthetic_stroke(rng).recording, name="next").sequence == 3


def test_an_acknowledgement_of_other_bytes_keeps_the_recording(server: Live, tmp_path: Path) -> None:
    class OtherDigest(httpx.BaseTransport):
        def __init__(self) -> None:
            self._inner = httpx.HTTPTransport()

        def handle_request(self, request: httpx.Request) -> httpx.Response:
            response = self._inner.handle_request(request)
            body = json.loads(response.read())
            body["sha256"] = "f" * 64
            return httpx.Response(response.status_code, json=body)

    spool = Spool(tmp_path / "spool")
    spool_strokes(spool, 1, np.random.default_rng(9))
    client = server.robot(OtherDigest())
    with pytest.raises(ChecksumMismatchError, match=r"the server acknowledged sha256 ffffffffffff… for a file of"):
        client.upload(spool.entries()[0].path)
    assert Uploader(spool, client, rng=np.random.default_rng(0)).drain_once() is False
    assert len(spool) == 1


@settings(max_examples=50, deadline=None)
@given(
    base=st.floats(0.01, 5.0),
    cap=st.floats(0.01, 60.0),
    failures=st.integers(1, 40),
    seed=st.integers(0, 2**32 - 1),
)
def test_back_off_delays_are_jittered_below_a_doubling_ceiling(
    base: float, cap: float, failures: int, seed: int
) -> None:
    if base > cap:
        base, cap = cap, base
    backoff = Backoff(np.random.default_rng(seed), base=base, cap=cap)
    delays = [backoff.next_delay() for _ in range(failures)]
    assert all(0.0 <= d <= min(cap, base * 2.0**k) for k, d in enumerate(delays))
    backoff.reset()
    assert backoff.next_delay() <= base


# --- the pull ----------------------------------------------------------------------------------------------------


def test_the_pull_says_when_nothing_is_published_then_verifies_the_version_and_answers_304(server: Live) -> None:
    client = server.robot()
    assert client.pull().status == "none"
    primitive = lab_primitive()
    version_id = publish(server.database, server.team.robot_id, primitive)

    pulled = client.pull()
    assert pulled.status == "new"
    assert pulled.version is not None
    assert pulled.version.version_id == version_id
    assert pulled.version.checksum == primitive.checksum
    assert pulled.version.primitive.to_json() == primitive.to_json()
    assert client.pull(known=[primitive.checksum]).status == "unchanged"
    assert client.pull(known=["0" * 64, primitive.checksum]).status == "unchanged"


def test_a_long_poll_returns_the_version_published_while_it_waits(server: Live) -> None:
    client = server.robot()
    first = lab_primitive()
    publish(server.database, server.team.robot_id, first)
    second = faster(first, 1.05)
    publisher = threading.Timer(0.5, publish, args=(server.database, server.team.robot_id, second))
    publisher.start()
    try:
        pulled = client.pull(known=[first.checksum], wait=20.0)
    finally:
        publisher.join()
    assert pulled.status == "new"
    assert pulled.version is not None and pulled.version.checksum == second.checksum


@pytest.mark.parametrize(
    ("altered", "message"),
    [
        ({"document": True}, r"the document does not verify: .*checksum"),
        ({"etag": True}, r"the ETag 000000000000… does not match the checksum"),
    ],
)
def test_a_reply_that_does_not_verify_is_refused(server: Live, altered: dict[str, bool], message: str) -> None:
    primitive = lab_primitive()
    version_id = publish(server.database, server.team.robot_id, primitive)
    pulled = server.robot(Altering(**altered)).pull()
    assert pulled.status == "invalid"
    assert pulled.version is None
    assert pulled.refused_checksum == primitive.checksum
    assert pulled.error is not None
    assert pulled.error.startswith(f"version {version_id}: ")
    assert re.search(message, pulled.error)


def test_bad_client_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match=r"^the server URL must start with http:// or https://, got 'ftp://x'$"):
        RobotClient("ftp://x", "cs_token")
    with pytest.raises(ValueError, match=r"^a bearer token is required$"):
        RobotClient("http://127.0.0.1:1", " ")
    with pytest.raises(ValueError, match=r"^wait must be a non-negative number of seconds, got -1.0$"):
        RobotClient("http://127.0.0.1:1", "cs_token").pull(wait=-1.0)
