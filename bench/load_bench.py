"""Sustained load on loopback: 20 evaluators scoring and 5 robots uploading, against PostgreSQL, bounded in time.

A ``courtside-server serve`` process (embedded worker) on a scratch PostgreSQL database holding a crew of 20
evaluators and 5 robots, each robot with a published primitive, and ``--strokes`` strokes already in the queue,
shared round-robin among the robots (40 each by default). For ``--seconds`` each evaluator, a thread with its own
connection, asks the queue for a stroke, watches it (``GET /strokes/{id}``) and scores it, and when the queue has
nothing for it changes one of its earlier scores; each robot uploads a new recording every ``--cadence`` seconds (a
ball launcher's rhythm). Reported: requests tried, throughput, p50/p99 latency per kind of request, errors (target
zero), and the check that every accepted request is in the database afterwards: every acknowledged recording with
its blob, every evaluator's last acknowledged score as the stored one, the counters adding up
(``tests/hardening/integrity.py``). The exit status is 1 (after the figures are printed) on any error, any
acknowledged recording or score missing, or any integrity problem.

The peer, measured in the same run before the load starts: the same requests made one at a time by a single
client against the same server (its unloaded latency), so the figures say what the load costs.

    .venv/bin/python bench/load_bench.py [--seconds 120] [--evaluators 20] [--robots 5] [--cadence 2.0]
        [--strokes 200]

PostgreSQL: ``COURTSIDE_TEST_POSTGRES_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/test``), where a
scratch database is created and dropped. Progress on stderr; last, one JSON line of figures on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import sqlalchemy as sa

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from courtside.rubric import RUBRIC  # noqa: E402
from server import accounts, versions  # noqa: E402
from server.audit import CLI  # noqa: E402
from server.blobs import BlobStore  # noqa: E402
from server.db import Database, upgrade  # noqa: E402
from server.ingest import ingest_upload  # noqa: E402
from tests.factories import shared_primitive  # noqa: E402
from tests.hardening.integrity import integrity_problems  # noqa: E402
from tests.hardening.processes import ServerProcess  # noqa: E402
from tests.server.factories import model, write_stroke  # noqa: E402

SECRET = "load-benchmark-secret-key-0123456789abcdef"
DEFAULT_POSTGRES = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
SCORES = [level.score for level in RUBRIC]


def log(message: str) -> None:
    sys.stderr.write(f"[load_bench] {message}\n")
    sys.stderr.flush()


@dataclass
class Robot:
    name: str
    id: int
    token: str
    version_id: int
    checksum: str
    bags: list[Path] = field(default_factory=list)


@dataclass
class Fleet:
    evaluators: list[tuple[int, str]]
    robots: list[Robot]


def build_fleet(database: Database, n_evaluators: int, n_robots: int) -> Fleet:
    """The crew: evaluators with tokens, robots with tokens and a published base version each."""
    primitive = shared_primitive()
    safety = versions.safety_report(primitive, model())
    with database.transaction() as session:
        evaluators = []
        for i in range(n_evaluators):
            user = accounts.create_user(
                session, username=f"evaluator{i}", password="password123", role="evaluator", actor=CLI
            )
            evaluators.append(
                (user.id, accounts.issue_user_token(session, SECRET, user, name="load", actor=CLI).secret)
            )
        robots = []
        for i in range(n_robots):
            robot = accounts.create_robot(session, name=f"wam{i + 1}", actor=CLI)
            token = accounts.issue_robot_token(session, SECRET, robot, name="load", actor=CLI).secret
            version = versions.create_version(
                session, robot_id=robot.id, primitive=primitive, source="import", safety=safety, actor=CLI
            )
            versions.publish(session, version.id, actor=CLI, require_approval=False)
            robots.append(Robot(robot.name, robot.id, token, version.id, version.checksum))
    return Fleet(evaluators, robots)


def write_bags(fleet: Fleet, directory: Path, per_robot: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for robot in fleet.robots:
        robot.bags = [
            write_stroke(
                directory / robot.name, rng, robot=robot.name, version_id=robot.version_id, checksum=robot.checksum
            )
            for _ in range(per_robot)
        ]


@dataclass
class Sample:
    kind: str
    seconds: float
    status: int | None


@dataclass
class Recorder:
    samples: list[Sample] = field(default_factory=list)
    scores: dict[tuple[int, int], float] = field(default_factory=dict)
    uploads: dict[str, int] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def call(self, client: httpx.Client, kind: str, method: str, path: str, **kwargs: Any) -> httpx.Response | None:
        start = time.perf_counter()
        try:
            response = client.request(method, path, **kwargs)
        except httpx.TransportError:
            with self.lock:
                self.samples.append(Sample(kind, time.perf_counter() - start, None))
            return None
        with self.lock:
            self.samples.append(Sample(kind, time.perf_counter() - start, response.status_code))
        return response


def _client(base_url: str, token: str) -> httpx.Client:
    return httpx.Client(base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=60)


def evaluator_loop(
    base_url: str, user_id: int, token: str, recorder: Recorder, stop: threading.Event, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    mine: list[int] = []
    with _client(base_url, token) as client:
        while not stop.is_set():
            batch = recorder.call(client, "queue_next", "GET", "/api/v1/queue/next")
            items = batch.json()["items"] if batch is not None and batch.status_code == 200 else []
            if items:
                stroke = items[0]["stroke_id"]
                recorder.call(client, "stroke_detail", "GET", f"/api/v1/strokes/{stroke}")
            elif mine:
                stroke = int(rng.choice(mine))
            else:
                stop.wait(0.2)
                continue
            score = float(rng.choice(SCORES))
            response = recorder.call(client, "score", "PUT", f"/api/v1/strokes/{stroke}/score", json={"score": score})
            if response is not None and response.status_code == 200:
                with recorder.lock:
                    recorder.scores[(stroke, user_id)] = response.json()["score"]
                if stroke not in mine:
                    mine.append(stroke)


def robot_loop(
    base_url: str, robot: Robot, recorder: Recorder, stop: threading.Event, cadence: float, offset: float
) -> None:
    stop.wait(offset)
    with _client(base_url, robot.token) as client:
        for bag in robot.bags:
            if stop.is_set():
                return
            started = time.monotonic()
            response = recorder.call(client, "upload", "POST", "/api/v1/recordings", content=bag.read_bytes())
            if response is not None and response.status_code in (200, 201):
                with recorder.lock:
                    recorder.uploads[response.json()["sha256"]] = response.json()["recording_id"]
            stop.wait(max(0.0, cadence - (time.monotonic() - started)))


def summarize(samples: list[Sample], seconds: float) -> dict[str, Any]:
    by_kind: dict[str, list[Sample]] = defaultdict(list)
    for sample in samples:
        by_kind[sample.kind].append(sample)
    figures: dict[str, Any] = {}
    for kind, group in sorted(by_kind.items()):
        ok = [s.seconds for s in group if s.status is not None and 200 <= s.status < 300]
        latencies = np.asarray(ok) * 1000.0 if ok else np.zeros(1)
        figures[kind] = {
            "requests": len(group),
            "errors": len(group) - len(ok),
            "per_second": round(len(ok) / seconds, 2),
            "p50_ms": round(float(np.percentile(latencies, 50)), 2),
            "p99_ms": round(float(np.percentile(latencies, 99)), 2),
        }
    return figures


def unloaded(base_url: str, fleet: Fleet, recorder: Recorder, n: int) -> dict[str, Any]:
    """The peer: the same kinds of request, one at a time, from one client."""
    peer = Recorder()
    user_id, token = fleet.evaluators[0]
    with _client(base_url, token) as client:
        for _ in range(n):
            batch = peer.call(client, "queue_next", "GET", "/api/v1/queue/next")
            items = batch.json()["items"] if batch is not None and batch.status_code == 200 else []
            if not items:
                break
            stroke = items[0]["stroke_id"]
            peer.call(client, "stroke_detail", "GET", f"/api/v1/strokes/{stroke}")
            response = peer.call(client, "score", "PUT", f"/api/v1/strokes/{stroke}/score", json={"score": 1.0})
            if response is not None and response.status_code == 200:
                recorder.scores[(stroke, user_id)] = 1.0
    robot = fleet.robots[0]
    with _client(base_url, robot.token) as client:
        for bag in robot.bags[-3:]:
            response = peer.call(client, "upload", "POST", "/api/v1/recordings", content=bag.read_bytes())
            if response is not None and response.status_code in (200, 201):
                recorder.uploads[response.json()["sha256"]] = response.json()["recording_id"]
        robot.bags = robot.bags[:-3]
    return {
        kind: {k: v for k, v in figures.items() if k in ("requests", "p50_ms", "p99_ms")}
        for kind, figures in summarize(peer.samples, 1.0).items()
    }


def verify(database: Database, data_dir: Path, recorder: Recorder) -> dict[str, Any]:
    """Every accepted request in the database: acknowledged recordings with their blobs, each evaluator's last
    score, and the integrity census."""
    blobs = BlobStore(data_dir / "blobs", data_dir / "tmp")
    with database.reading() as session:
        recordings: dict[str, int] = dict(session.execute(sa.text("SELECT sha256, id FROM recordings")).all())
        stored = {
            (s, e): score
            for s, e, score in session.execute(sa.text("SELECT stroke_id, evaluator_id, score FROM feedback")).all()
        }
    lost_uploads = [sha for sha, rid in recorder.uploads.items() if recordings.get(sha) != rid or not blobs.exists(sha)]
    lost_scores = [key for key, score in recorder.scores.items() if stored.get(key) != score]
    return {
        "acknowledged_uploads": len(recorder.uploads),
        "acknowledged_scores": len(recorder.scores),
        "lost_uploads": len(lost_uploads),
        "lost_scores": len(lost_scores),
        "integrity_problems": integrity_problems(database, data_dir),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=120.0, help="length of the load, s (default 120)")
    parser.add_argument("--evaluators", type=int, default=20)
    parser.add_argument("--robots", type=int, default=5)
    parser.add_argument("--cadence", type=float, default=2.0, help="s between a robot's uploads (default 2)")
    parser.add_argument(
        "--strokes",
        type=int,
        default=200,
        help="strokes in the queue before the load, all robots together, shared round-robin (default 200)",
    )
    parser.add_argument("--seed", type=int, default=2026)
    args = parser.parse_args()
    if not (args.seconds > 0 and args.evaluators > 0 and args.robots > 0 and args.cadence > 0):
        parser.error("--seconds, --evaluators, --robots and --cadence must be positive")

    admin_url = os.environ.get("COURTSIDE_TEST_POSTGRES_URL", DEFAULT_POSTGRES)
    name = f"courtside_load_{uuid.uuid4().hex[:10]}"
    admin = sa.create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(sa.text(f'CREATE DATABASE "{name}"'))
    url = sa.engine.make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    workdir = Path(tempfile.mkdtemp(prefix="courtside-load-"))
    data_dir = workdir / "var"
    server: ServerProcess | None = None
    database = Database(url)
    try:
        upgrade(url)
        fleet = build_fleet(database, args.evaluators, args.robots)
        per_robot = int(args.seconds / args.cadence) + 4
        log(f"writing {per_robot} recordings for each of {args.robots} robots and {args.strokes} for the queue")
        write_bags(fleet, workdir / "bags", per_robot, args.seed)
        blobs = BlobStore(data_dir / "blobs", data_dir / "tmp")
        rng = np.random.default_rng(args.seed + 1)
        for i in range(args.strokes):
            robot = fleet.robots[i % len(fleet.robots)]
            bag = write_stroke(
                workdir / "queue", rng, robot=robot.name, version_id=robot.version_id, checksum=robot.checksum
            )
            ingest_upload(database, blobs, blobs.stage_file(bag, 64 << 20), robot_id=robot.id)
        env = {
            "COURTSIDE_DATA_DIR": str(data_dir),
            "COURTSIDE_DATABASE_URL": url,
            "COURTSIDE_SECRET_KEY": SECRET,
            "COURTSIDE_EVALUATORS_PER_STROKE": "3",
            "COURTSIDE_LOG_LEVEL": "WARNING",
        }
        server = ServerProcess(env, workdir / "server.log")
        server.start_and_wait()
        recorder = Recorder()
        peer = unloaded(server.base_url, fleet, recorder, 30)
        log(f"unloaded, one client: {peer}")
        stop = threading.Event()
        threads = [
            threading.Thread(target=evaluator_loop, args=(server.base_url, uid, token, recorder, stop, args.seed + i))
            for i, (uid, token) in enumerate(fleet.evaluators)
        ] + [
            threading.Thread(
                target=robot_loop,
                args=(server.base_url, robot, recorder, stop, args.cadence, i * args.cadence / len(fleet.robots)),
            )
            for i, robot in enumerate(fleet.robots)
        ]
        load_before = os.getloadavg()[0]
        log(
            f"load for {args.seconds:.0f} s: {args.evaluators} evaluators, {args.robots} robots "
            f"(load average {load_before:.2f})"
        )
        started = time.perf_counter()
        for thread in threads:
            thread.start()
        time.sleep(args.seconds)
        stop.set()
        for thread in threads:
            thread.join(120)
        elapsed = time.perf_counter() - started
        load_after = os.getloadavg()[0]
        figures = summarize(recorder.samples, elapsed)
        total = sum(f["requests"] for f in figures.values())
        errors = sum(f["errors"] for f in figures.values())
        server.stop()
        server = None
        checked = verify(database, data_dir, recorder)
        result = {
            "benchmark": "load_bench",
            "engine": "postgresql",
            "seconds": round(elapsed, 1),
            "evaluators": args.evaluators,
            "robots": args.robots,
            "cadence_s": args.cadence,
            "requests": total,
            "errors": errors,
            "requests_per_second": round((total - errors) / elapsed, 1),
            "by_kind": figures,
            "unloaded_one_client": peer,
            **{k: v for k, v in checked.items() if k != "integrity_problems"},
            "integrity_problems": len(checked["integrity_problems"]),
            "load_average": [round(load_before, 2), round(load_after, 2)],
            "cpus": os.cpu_count(),
        }
        if checked["integrity_problems"]:
            log("integrity problems: " + "; ".join(checked["integrity_problems"][:10]))
        sys.stdout.write(json.dumps(result) + "\n")
        sound = not (checked["lost_uploads"] or checked["lost_scores"] or checked["integrity_problems"])
        return 0 if errors == 0 and sound else 1
    finally:
        if server is not None:
            server.stop()
        database.dispose()
        with admin.connect() as connection:
            connection.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


if __name__ == "__main__":
    sys.exit(main())
