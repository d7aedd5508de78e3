"""The robot's side under faults, through the real agent client against a real server process.

- The network cut: the server unreachable at first (the agent spools), then, once it is up, SIGKILLed in the middle
  of an upload it is receiving (the body sent in part, no answer), down for a while as more recordings arrive, and
  back: every recording the robot spooled is stored exactly once, in spool order, and the spool is empty. (A reply
  lost after the server stored the recording is tested in ``tests/robot_agent/test_client.py``.)
- A lying server: versions published behind the server's back (rows written straight into its database) whose
  document fails the robot's own safety gate while the server's record says it passed, whose document does not match
  its checksum, or whose checksum does not match its document. The robot refuses each, keeps the version it had,
  and still adopts an honest new version.
"""

from __future__ import annotations

import hashlib
import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from courtside.primitive import StrokePrimitive
from robot_agent.agent import AgentConfig, local_gate_problem
from robot_agent.cli import simulated_agent
from robot_agent.client import RobotClient
from robot_agent.spool import Spool
from robot_agent.uploader import Delivery, Uploader
from server.db import utcnow
from server.models import PrimitiveVersion, Robot
from tests.e2e.harness import faster
from tests.factories import publish_base, shared_primitive
from tests.hardening.conftest import Prepared
from tests.hardening.integrity import integrity_problems
from tests.hardening.processes import ServerProcess, wait_for
from tests.server.factories import model, synthetic_stroke


@pytest.fixture
def server(prepared_sqlite: Prepared, tmp_path: Path) -> Iterator[ServerProcess]:
    process = ServerProcess(prepared_sqlite.environment(log_level="WARNING"), tmp_path / "server.log", worker=False)
    try:
        yield process
    finally:
        process.stop()


@dataclass
class Cut:
    """What the cut upload went through.

    Attributes
    ----------
    sha256
        The recording whose upload was cut.
    body_bytes, sent_bytes
        Its size, and how much of it had been handed to the socket when the server was killed (always less).
    staged
        Whether the live server had begun staging that very upload (a new ``tmp/*.part``) before it was killed.
    returncode
        The killed server's exit status.
    error
        What the client got instead of a response.
    answered
        The status of a response, had one come.
    """

    sha256: str
    body_bytes: int
    sent_bytes: int = 0
    staged: bool = False
    returncode: int | None = None
    error: Exception | None = None
    answered: int | None = None


class _CutBody(httpx.SyncByteStream):
    """An upload's body that stops after ``sent`` bytes, SIGKILLs the server once it is seen staging the upload,
    and then offers the rest (to a connection whose far end is gone)."""

    def __init__(self, data: bytes, sent: int, transport: CuttingTransport) -> None:
        self._data = data
        self._sent = sent
        self._transport = transport

    def __iter__(self) -> Iterator[bytes]:
        # The request's head is written before the body is iterated; each chunk is written before the next is asked
        # for, so when this resumes the first ``sent`` bytes have been handed to the socket.
        if self._sent > 0:
            yield self._data[: self._sent]
        self._transport.kill_mid_body(self._sent)
        yield self._data[self._sent :]


class CuttingTransport(httpx.BaseTransport):
    """httpx's transport, cutting one upload in the middle: once :meth:`arm` has been called and the live server
    has acknowledged ``cut_after`` more uploads, the next upload sends a random part of its body (at least one byte
    short), waits until the server is staging it and SIGKILLs the server."""

    def __init__(self, server: ServerProcess, staging: Path, rng: np.random.Generator, *, cut_after: int) -> None:
        self._inner = httpx.HTTPTransport()
        self._server = server
        self._staging = staging
        self._rng = rng
        self._cut_after = cut_after
        self._armed = False
        self._staged_before: set[str] = set()
        self.acknowledged = 0
        """Uploads answered 2xx since :meth:`arm`."""
        self.cut: Cut | None = None
        self.done = threading.Event()

    def arm(self) -> None:
        """Count acknowledged uploads from now on (call it when the server is known to be up)."""
        self._armed = True

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if not (self._armed and request.method == "POST" and request.url.path.endswith("/recordings")):
            return self._inner.handle_request(request)
        cutting = self.acknowledged == self._cut_after and not self.done.is_set()
        if cutting:
            data = request.read()
            self.cut = Cut(hashlib.sha256(data).hexdigest(), len(data))
            self._staged_before = self._staged_names()
            request.stream = _CutBody(data, int(self._rng.integers(0, len(data))), self)
        try:
            response = self._inner.handle_request(request)
        except httpx.TransportError as exc:
            if cutting and self.cut is not None:
                self.cut.error = exc
            raise
        if cutting and self.cut is not None:
            self.cut.answered = response.status_code
        elif response.status_code < 300:
            self.acknowledged += 1
        return response

    def _staged_names(self) -> set[str]:
        return {path.name for path in self._staging.glob("*.part")}

    def kill_mid_body(self, sent: int) -> None:
        assert self.cut is not None
        self.cut.sent_bytes = sent
        self.cut.staged = _poll(lambda: self._staged_names() - self._staged_before, timeout=30.0)
        self._server.kill()
        self.cut.returncode = self._server.process.returncode if self._server.process else None
        self.done.set()

    def close(self) -> None:
        self._inner.close()


def _poll(condition: Callable[[], object], *, timeout: float) -> bool:
    """Whether ``condition`` became truthy within ``timeout`` s (polled every 5 ms)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


def _recording(prepared: Prepared, rng: np.random.Generator) -> Any:
    return synthetic_stroke(rng, version_id=prepared.base_version_id, checksum=prepared.base_checksum).recording


def test_the_agent_spools_through_a_network_cut_and_delivers_each_recording_exactly_once(
    prepared_sqlite: Prepared, server: ServerProcess, tmp_path: Path, rng: np.random.Generator
) -> None:
    prepared = prepared_sqlite
    spool = Spool(tmp_path / "spool")
    transport = CuttingTransport(server, prepared.data_dir / "tmp", rng.spawn(1)[0], cut_after=5)
    client = RobotClient(server.base_url, prepared.crew.token("robot") or "", transport=transport)
    delivered: list[Delivery] = []
    uploader = Uploader(spool, client, rng=rng, on_delivered=delivered.append, backoff_base=0.05, backoff_cap=0.5)
    spooled: list[str] = []

    def put(n: int) -> None:
        for _ in range(n):
            entry = spool.put(_recording(prepared, rng), name=f"ball-{len(spooled)}")
            spooled.append(hashlib.sha256(entry.path.read_bytes()).hexdigest())
            uploader.wake()

    uploader.start()
    try:
        put(4)  # the server is not up yet: the recordings wait in the spool
        assert not uploader.wait_until_empty(1.0) and len(spool) == 4
        server.start_and_wait()
        assert uploader.wait_until_empty(60)
        transport.arm()
        put(8)  # five are acknowledged, the sixth is cut on its way
        wait_for(transport.done.is_set, "the cut")
        cut = transport.cut
        assert cut is not None and cut.sha256 == spooled[9]
        assert cut.staged, "the server was killed before it began receiving the cut upload"
        assert cut.sent_bytes < cut.body_bytes and cut.returncode == -signal.SIGKILL
        assert cut.answered is None and isinstance(cut.error, httpx.TransportError), "the cut upload was answered"
        assert not server.running()
        put(2)  # while the server is down
        assert len(spool) == 5, "the cut recording and every later one wait in the spool"
        stored = [sha for (sha,) in prepared.rows("SELECT sha256 FROM recordings ORDER BY id")]
        assert stored == spooled[:9], "a body cut short is never stored"
        server.start_and_wait()
        assert uploader.wait_until_empty(60)
    finally:
        uploader.stop()
        client.close()
    stored = [sha for (sha,) in prepared.rows("SELECT sha256 FROM recordings ORDER BY id")]
    assert stored == spooled, "each recording once, in the order the robot spooled them"
    assert [d.reply.sha256 for d in delivered] == spooled
    assert len(spool) == 0 and not any(spool.rejected_dir.iterdir())
    assert integrity_problems(prepared.database, prepared.data_dir) == []


def _publish_behind_the_servers_back(prepared: Prepared, document: str, checksum: str) -> int:
    """A published version written straight into the tables, its safety record claiming the gate passed."""
    with prepared.database.transaction() as session:
        number = session.execute(
            sa.update(Robot)
            .where(Robot.id == prepared.crew.robot_id)
            .values(version_counter=Robot.version_counter + 1)
            .returning(Robot.version_counter)
        ).scalar_one()
        session.execute(
            sa.update(PrimitiveVersion)
            .where(PrimitiveVersion.robot_id == prepared.crew.robot_id, PrimitiveVersion.status == "published")
            .values(status="retired", retired_at=utcnow())
        )
        version = PrimitiveVersion(
            robot_id=prepared.crew.robot_id,
            version=number,
            status="published",
            source="import",
            document=document,
            checksum=checksum,
            safety={"ok": True, "violations": []},
            published_at=utcnow(),
        )
        session.add(version)
        session.flush()
        return version.id


def _altered_document(primitive: StrokePrimitive) -> str:
    """The primitive's document with one number changed and its stated checksum kept."""
    document = primitive.to_document()
    document["duration"] = float(document["duration"]) * 1.01
    return json.dumps(document)


def test_the_robot_refuses_parameters_failing_its_gate_or_checksum_whatever_the_server_says(
    prepared_sqlite: Prepared, server: ServerProcess, tmp_path: Path
) -> None:
    prepared = prepared_sqlite
    base = shared_primitive()
    unsafe = faster(base, 3.0)
    assert local_gate_problem(base, model(), n_sigma=2.0) is None
    assert local_gate_problem(unsafe, model(), n_sigma=2.0) is not None
    other = faster(base, 1.01)
    server.start_and_wait()
    agent = simulated_agent(AgentConfig(server.base_url, prepared.crew.token("robot") or "", tmp_path / "agent"))
    try:
        assert agent.identify(threading.Event())
        agent.pull(0.0)
        assert agent.current is not None and agent.current.version_id == prepared.base_version_id
        lies = {
            "fails the robot's gate": (unsafe.to_json(), unsafe.checksum),
            "document altered after its checksum": (_altered_document(other), other.checksum),
            "checksum of another document": (other.to_json(), "0" * 64),
        }
        for lie, (document, checksum) in lies.items():
            version_id = _publish_behind_the_servers_back(prepared, document, checksum)
            result = agent.pull(0.0)
            assert result is not None and result.status in ("new", "invalid"), lie
            assert agent.current.version_id == prepared.base_version_id, f"adopted a version that {lie}"
            assert agent.pull(0.0).status == "unchanged", lie  # type: ignore[union-attr]
            assert version_id not in agent.report.adopted
        assert len(agent.report.refused) == 3
        # A checksum that a reply failed to verify stays refused (in this run of the agent), so the honest version
        # is another primitive than those the server lied about.
        honest_primitive = faster(base, 1.02)
        honest_id, _ = publish_base(prepared.database, prepared.crew.robot_id, honest_primitive)
        agent.pull(0.0)
        assert agent.current.version_id == honest_id
    finally:
        agent.close()
