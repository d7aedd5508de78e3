"""``courtside-agent run``: the robot plays balls continuously against a server.

The loop (docs/agent.md):

1. Ask the server who the token belongs to (the robot's name goes into every recording).
2. Without an adopted primitive, long-poll the robot's pull until one is published, and say so.
3. Play one ball on the robot's court (``robot_agent.court``), which the caller wires: ``courtside-agent run`` the
   simulated lab (``robot_agent.cli.simulated_agent``), a real robot its drivers through ``HardwareCourt``. The
   ball is played with the adopted version (its conditioned mean, or a sample of the conditioned ProMP with
   ``explore``). A court that saw no ball says so; the agent logs it and tries again.
4. Write the recording to the spool (fsynced) and, when the court knows it (the simulated lab does) and the caller
   gave a :class:`TruthLog`, the ball's ground truth to it; the uploader thread sends the spool to the server in
   order, and keeps it while the server is unreachable.
5. Pull between balls with the ETag it holds. A new version is adopted only if its checksum verifies and the
   robot's own safety gate passes (``courtside.safety.gate_version`` with the limits of the robot's own URDF);
   otherwise it is refused loudly — an error log and a ``primitive_refused`` event in the next recording — and the
   robot keeps the version it had. A version withdrawn by the operator (nothing published) stops play.

The agent's durable state is its spool directory (``robot_agent.lock`` keeps it to one agent): the waiting
recordings, ``rejected/`` and ``agent.json`` (``robot_agent.state``: the robot's name, the next ball index and the
adopted version), so a restart continues where the last run stopped — also when the server is down at that moment.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from courtside import validation
from courtside.bags import EVENT_STRIKE
from courtside.frames import ARM_JOINT_NAMES
from courtside.kinematics import RobotModel
from courtside.primitive import StrokePrimitive
from courtside.safety import gate_version
from robot_agent.client import API, PulledVersion, PullResult, RequestRejectedError, RobotClient, ServerUnavailableError
from robot_agent.controller import PrimitiveStroke
from robot_agent.court import Court, CourtFactory, NoBallError, SimulationTruth
from robot_agent.lock import DirectoryLock
from robot_agent.spool import DEFAULT_MAX_BYTES, Spool, SpoolFullError, sha256_of
from robot_agent.state import STATE_FILE, AgentState
from robot_agent.uploader import Backoff, Delivery, Uploader

logger = logging.getLogger(__name__)

EVENT_PRIMITIVE_ADOPTED = "primitive_adopted"
EVENT_PRIMITIVE_REFUSED = "primitive_refused"
STOP_DRAIN_SECONDS = 5.0
"""When asked to stop (SIGTERM, Ctrl-C), how long the agent still tries to deliver the spool; the rest stays on
disk for the next run."""


# ---------------------------------------------------------------------------------------------------------------
# Configuration and state


@dataclass(frozen=True)
class AgentConfig:
    """What ``courtside-agent run`` was asked to do.

    Attributes
    ----------
    server : str
        Base URL of the server.
    token : str
        The robot's bearer token.
    spool_dir : pathlib.Path
        The agent's durable state: the spool, ``rejected/`` and ``agent.json``.
    balls : int or None
        Balls to play before finishing (None: until stopped).
    explore : bool
        Execute samples of the conditioned ProMP instead of its mean.
    seed : int
        Part of every ball id, and the seed of the simulated lab where the agent plays there (ball ``k`` of seed
        ``s`` is always the same ball).
    urdf : pathlib.Path or None
        The robot's own URDF, whose limits the local safety gate uses (default: the bundled model).
    n_sigma : float
        Width of the local gate's band, mean ± n_sigma σ (the server's default is 2).
    spool_max_bytes : int
        Bound of the spool; play pauses while it is full.
    poll_wait : float
        Long-poll length while waiting for a primitive, s (also bounds how long a stop request waits).
    retry_cap : float
        Longest back-off between attempts to reach the server, s.
    drain_timeout : float
        How long, once play is over, the agent keeps trying to empty the spool before leaving the rest for the
        next run, s.
    interval : float
        Pause between balls, s (a ball launcher's cadence).
    """

    server: str
    token: str
    spool_dir: Path
    balls: int | None = None
    explore: bool = False
    seed: int = 0
    urdf: Path | None = None
    n_sigma: float = 2.0
    spool_max_bytes: int = DEFAULT_MAX_BYTES
    poll_wait: float = 5.0
    retry_cap: float = 30.0
    drain_timeout: float = 60.0
    interval: float = 0.0

    def __post_init__(self) -> None:
        if self.balls is not None and (isinstance(self.balls, bool) or self.balls < 1):
            raise ValueError(f"balls must be a positive integer or None, got {self.balls!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        for name in ("n_sigma", "poll_wait", "retry_cap"):
            validation.positive(getattr(self, name), name)
        for name in ("drain_timeout", "interval"):
            validation.non_negative(getattr(self, name), name)


@dataclass(frozen=True)
class SpooledBall:
    """One ball played by :meth:`RobotAgent.play_one`.

    Attributes
    ----------
    ball_id : str
    primitive_version : int
        The server's id of the version it was played with.
    path : pathlib.Path
        Its recording in the spool (until the uploader delivers it).
    sha256 : str
        The recording's sha256.
    truth : SimulationTruth or None
        What the court knows of the ball's truth; None when it knows none (a real robot).
    """

    ball_id: str
    primitive_version: int
    path: Path
    sha256: str
    truth: SimulationTruth | None


class TruthLog(Protocol):
    """Where the agent keeps the truth of each ball whose court knows it (the simulated lab's
    ``robot_agent.sim.ledger.GroundTruthLedger``)."""

    def record(self, *, robot: str, ball_id: str, sha256: str, primitive_version: int, truth: SimulationTruth) -> None:
        """Keep the truth of one ball, durably, before its recording (of sha256 ``sha256``) is uploaded."""


@dataclass
class AgentReport:
    """What a run did.

    Attributes
    ----------
    robot : str or None
    played : int
        Balls played in this run.
    delivered : int
        Recordings the server acknowledged in this run (earlier runs' spool included).
    rejected : int
        Recordings the server refused for good (kept in ``rejected/``).
    left : int
        Recordings still in the spool at the end.
    adopted : list of int
        Version ids adopted, in order.
    refused : list of str
        Checksums of versions refused.
    """

    robot: str | None = None
    played: int = 0
    delivered: int = 0
    rejected: int = 0
    left: int = 0
    adopted: list[int] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)


# ---------------------------------------------------------------------------------------------------------------
# Adoption


MAX_AIM_TARGETS = 200
"""Recent hit configurations the robot keeps for its local aiming check."""


def local_gate_problem(
    primitive: StrokePrimitive,
    model: RobotModel,
    *,
    n_sigma: float,
    targets: Sequence[Sequence[float]] = (),
    reference: StrokePrimitive | None = None,
) -> str | None:
    """Why the robot must not play ``primitive`` (None when it may), checked at the timing its aim plays it: joint
    names that are not the robot's arm, the safety gate with the robot's own limits (mean ± ``n_sigma`` σ inside
    positions and velocities), or, given the hit configurations of its recent strokes, that it cannot be aimed at
    them (the aiming check of ``courtside.safety.gate_version``, with the robot's acceleration limits): it must
    reach 90 % of them, or as many as ``reference`` (the version it plays now) reaches."""
    arm = tuple(model.joint_names[1:])
    if tuple(primitive.joint_names) != arm or arm != ARM_JOINT_NAMES:
        return f"its joints {list(primitive.joint_names)} are not this robot's arm joints {list(arm)}"
    # at the timing its aim plays it: velocities scale with the swing speed
    report = gate_version(primitive, model.limits(arm), n_sigma=n_sigma, targets=targets, reference=reference)
    if report.violations:
        worst = "; ".join(
            f"{v.joint} {v.quantity} {v.value:.3g} beyond {v.limit:.3g} at phase {v.phase:.2f}"
            for v in report.violations
        )
        return f"the local safety gate (mean ± {n_sigma:g}σ inside this robot's limits) fails: {worst}"
    aimed = report.conditioning
    if aimed is None or aimed.ok:
        return None
    return (
        f"it cannot be aimed: conditioned on this robot's {aimed.n_targets} most recent hit configurations it reaches "
        f"{aimed.n_feasible} inside the limits, {aimed.required} needed (largest miss {aimed.max_reach_error:.3g} rad)"
    )


# ---------------------------------------------------------------------------------------------------------------
# The agent


class RobotAgent:
    """Plays balls on a court against a server (see the module docstring).

    Parameters
    ----------
    config : AgentConfig
    court_for : callable
        ``court_for(robot)`` builds the :class:`robot_agent.court.Court` the robot named ``robot`` plays on, once
        the server has said the name: a real robot's ``HardwareCourt`` on its drivers, or the simulated lab
        (``robot_agent.cli.simulated_agent``).
    client : RobotClient, optional
        Default: one for ``config.server`` and ``config.token``.
    truth_log : TruthLog, optional
        Where the truth of each ball goes when the court knows it (the simulated lab's ledger); without it the truth
        is not kept.
    rng : numpy.random.Generator, optional
        The back-offs' jitter (default: seeded from ``config.seed``).
    lock : DirectoryLock, optional
        The lock of ``config.spool_dir`` when the caller took it (:func:`claim_slot`); otherwise it is taken here.

    Raises
    ------
    SpoolBusyError
        When another agent uses the spool directory.
    """

    def __init__(
        self,
        config: AgentConfig,
        *,
        court_for: CourtFactory,
        client: RobotClient | None = None,
        truth_log: TruthLog | None = None,
        rng: np.random.Generator | None = None,
        lock: DirectoryLock | None = None,
    ) -> None:
        self.config = config
        self._lock = lock if lock is not None else DirectoryLock(config.spool_dir)
        try:
            self._setup(config, client, court_for, truth_log, rng)
        except BaseException:
            self._lock.release()
            raise

    def _setup(
        self,
        config: AgentConfig,
        client: RobotClient | None,
        court_for: CourtFactory,
        truth_log: TruthLog | None,
        rng: np.random.Generator | None,
    ) -> None:
        self.client = client if client is not None else RobotClient(config.server, config.token)
        self.model = RobotModel.from_urdf() if config.urdf is None else RobotModel.from_urdf(config.urdf)
        self.spool = Spool(config.spool_dir, max_bytes=config.spool_max_bytes)
        self.truth_log = truth_log
        self._state_path = config.spool_dir / STATE_FILE
        self.state = AgentState.load(self._state_path)
        self._rng = rng if rng is not None else np.random.default_rng([config.seed, 0x5EED])
        self._court_for = court_for
        self._court: tuple[str, Court] | None = None
        self.report = AgentReport(robot=self.state.robot)
        self.uploader = Uploader(
            self.spool,
            self.client,
            rng=self._rng,
            on_delivered=self._delivered,
            backoff_cap=config.retry_cap,
        )
        self._pull_backoff = Backoff(self._rng, cap=config.retry_cap)
        self._pull_not_before = 0.0
        self.current: PulledVersion | None = None
        self._stroke: PrimitiveStroke | None = None
        self._refused: dict[str, str] = {}
        self._pending_events: list[tuple[str, dict[str, Any]]] = []
        self._full_logged = False
        self._restore_version()

    # -- state ---------------------------------------------------------------------------------------------------

    def _restore_version(self) -> None:
        saved = self.state.version
        if not saved:
            return
        try:
            primitive = StrokePrimitive.from_document(saved["parameters"])
            version = PulledVersion(
                int(saved["id"]), int(saved["version"]), str(saved["checksum"]), primitive, saved.get("parent_id")
            )
        except (KeyError, TypeError, ValueError) as exc:
            logger.warning("primitive.state_unreadable", extra={"reason": str(exc)})
            return
        problem = local_gate_problem(primitive, self.model, n_sigma=self.config.n_sigma)
        if version.checksum != primitive.checksum or problem is not None:
            logger.warning("primitive.state_refused", extra={"reason": problem or "checksum mismatch"})
            return
        self._set_current(version)
        logger.info("primitive.restored", extra={"version_id": version.version_id, "version": version.version})

    def _save_state(self) -> None:
        self.state.version = (
            None
            if self.current is None
            else {
                "id": self.current.version_id,
                "version": self.current.version,
                "checksum": self.current.checksum,
                "parent_id": self.current.parent_id,
                "parameters": self.current.primitive.to_document(),
            }
        )
        self.state.save(self._state_path)

    def _set_current(self, version: PulledVersion | None) -> None:
        self.current = version
        self._stroke = None if version is None else PrimitiveStroke(version.primitive, explore=self.config.explore)

    # -- the server --------------------------------------------------------------------------------------------

    def identify(self, stop: threading.Event) -> bool:
        """Learn the robot's name from the server (or keep the cached one while it is unreachable)."""
        backoff = Backoff(self._rng, cap=self.config.retry_cap)
        while not stop.is_set():
            try:
                me = self.client.me()
            except ServerUnavailableError as exc:
                if self.state.robot is not None:
                    logger.warning("server.unreachable_at_start", extra={"robot": self.state.robot, "reason": str(exc)})
                    return True
                delay = backoff.next_delay()
                logger.warning("server.unreachable", extra={"reason": str(exc), "retry_in": round(delay, 2)})
                stop.wait(delay)
                continue
            if me.kind != "robot":
                raise RequestRejectedError(
                    "GET", f"{API}/me", 403, f"the token belongs to the {me.kind} {me.name!r}, not to a robot"
                )
            if self.state.robot not in (None, me.name):
                logger.warning("agent.robot_changed", extra={"was": self.state.robot, "now": me.name})
                self._set_current(None)  # the saved version is the other robot's
            self.state.robot = me.name
            self.report.robot = me.name
            self._save_state()
            logger.info("agent.identified", extra={"robot": me.name, "robot_id": me.id})
            return True
        return False

    def _consider(self, result: PullResult) -> None:
        """Adopt, refuse or drop what a pull found."""
        if result.status == "unchanged":
            return
        if result.status == "none":
            if self.current is not None:
                logger.warning(
                    "primitive.withdrawn",
                    extra={"version_id": self.current.version_id, "reason": "nothing is published for this robot"},
                )
                self._set_current(None)
                self._save_state()
            return
        if result.status == "invalid":
            checksum = result.refused_checksum or "unverifiable"
            self._refuse(checksum, None, result.error or "the reply does not verify")
            return
        version = result.version
        if version is None:
            return
        problem = local_gate_problem(
            version.primitive,
            self.model,
            n_sigma=self.config.n_sigma,
            targets=self.state.targets,
            reference=None if self.current is None else self.current.primitive,
        )
        if problem is not None:
            self._refuse(version.checksum, version, problem)
            return
        previous = None if self.current is None else self.current.version_id
        self._set_current(version)
        self._save_state()
        self.report.adopted.append(version.version_id)
        self._pending_events.append(
            (
                EVENT_PRIMITIVE_ADOPTED,
                {
                    "version_id": version.version_id,
                    "version": version.version,
                    "checksum": version.checksum,
                    "previous_version_id": previous,
                },
            )
        )
        logger.info(
            "primitive.adopted",
            extra={
                "version_id": version.version_id,
                "version": version.version,
                "checksum": version.checksum,
                "previous_version_id": previous,
            },
        )

    def _refuse(self, checksum: str, version: PulledVersion | None, reason: str) -> None:
        if checksum in self._refused:
            return
        self._refused[checksum] = reason
        self.report.refused.append(checksum)
        data: dict[str, Any] = {
            "checksum": checksum,
            "reason": reason,
            "kept_version_id": None if self.current is None else self.current.version_id,
        }
        if version is not None:
            data.update(version_id=version.version_id, version=version.version)
        self._pending_events.append((EVENT_PRIMITIVE_REFUSED, data))
        logger.error("primitive.refused", extra=data)

    def _known(self) -> list[str]:
        known = list(self._refused)
        if self.current is not None:
            known.append(self.current.checksum)
        return known

    def pull(self, wait: float) -> PullResult | None:
        """One pull (None when the server is unreachable or backing off)."""
        if time.monotonic() < self._pull_not_before:
            return None
        try:
            result = self.client.pull(known=self._known(), wait=wait)
        except ServerUnavailableError as exc:
            delay = self._pull_backoff.next_delay()
            self._pull_not_before = time.monotonic() + delay
            logger.info("pull.unavailable", extra={"reason": str(exc), "retry_in": round(delay, 2)})
            return None
        self._pull_backoff.reset()
        self._consider(result)
        return result

    def _wait_for_primitive(self, stop: threading.Event) -> None:
        last_said = -np.inf
        while self.current is None and not stop.is_set():
            result = self.pull(self.config.poll_wait)
            if self.current is not None:
                return
            now = time.monotonic()
            if now - last_said >= 30.0:
                if result is None:
                    why = "the server is unreachable"
                elif result.status == "none":
                    why = "no primitive version is published for this robot"
                else:
                    why = "the published version was refused by this robot"
                logger.info("agent.waiting_for_primitive", extra={"reason": why})
                last_said = now
            if result is None:
                stop.wait(max(0.0, min(self._pull_not_before - time.monotonic(), self.config.poll_wait)))

    def _delivered(self, delivery: Delivery) -> None:
        self.report.delivered += 1

    # -- one ball ----------------------------------------------------------------------------------------------

    def _court_of(self, robot: str) -> Court:
        if self._court is None or self._court[0] != robot:
            self._court = (robot, self._court_for(robot))
        return self._court[1]

    def _spool_full(self) -> bool:
        full = self.spool.size_bytes >= self.spool.max_bytes
        if full and not self._full_logged:
            logger.error(
                "spool.full",
                extra={
                    "spool": str(self.spool.directory),
                    "recordings": len(self.spool),
                    "bytes": self.spool.size_bytes,
                    "limit": self.spool.max_bytes,
                    "action": "play pauses until the server takes recordings; nothing is dropped",
                },
            )
        elif not full and self._full_logged:
            logger.info("spool.space_again", extra={"recordings": len(self.spool)})
        self._full_logged = full
        return full

    def play_one(self) -> SpooledBall:
        """Play the next ball on the court with the adopted version, spool its recording and, when the court knows
        it, keep its truth in the truth log.

        Raises
        ------
        robot_agent.court.NoBallError
            When the court saw no ball (its index is used all the same; the owed events wait for the next ball).
        """
        if self.current is None or self._stroke is None or self.state.robot is None:
            raise RuntimeError("play_one needs an adopted primitive and the robot's name")
        index = self.state.next_ball
        self.state.next_ball = index + 1
        self._save_state()  # an index is used once, even if this process dies mid-ball
        version = self.current
        court = self._court_of(self.state.robot)
        played = court.play(
            self._stroke,
            index=index,
            ball_id=f"{self.state.agent_id}-{self.config.seed}-{index:06d}",
            primitive_version=version.version_id,
            primitive_checksum=version.checksum,
        )
        start = played.recorder.events[0].stamp
        for kind, data in self._pending_events:
            played.recorder.event(start, kind, data)
        self._pending_events.clear()
        entry = self.spool.put(played.recording(), name=played.ball_id)
        aimed = [
            [float(x) for x in event.data["hit_positions"]]
            for event in played.recorder.events
            if event.kind == EVENT_STRIKE and "hit_positions" in event.data
        ]
        if aimed:
            self.state.targets = (self.state.targets + aimed)[-MAX_AIM_TARGETS:]
            self._save_state()
        sha256 = sha256_of(entry.path)
        if played.truth is not None and self.truth_log is not None:
            self.truth_log.record(
                robot=self.state.robot,
                ball_id=played.ball_id,
                sha256=sha256,
                primitive_version=version.version_id,
                truth=played.truth,
            )
        self.uploader.wake()
        self.report.played += 1
        logger.info(
            "ball.played",
            extra={
                "ball_id": played.ball_id,
                "version_id": version.version_id,
                "true_score": None if played.truth is None else played.truth.true_score,
                "strikes": played.n_strikes,
                "aborts": played.n_aborts,
                "spooled": entry.path.name,
            },
        )
        return SpooledBall(played.ball_id, version.version_id, entry.path, sha256, played.truth)

    # -- the loop ----------------------------------------------------------------------------------------------

    def run(self, stop: threading.Event) -> AgentReport:
        """Play until ``config.balls`` balls are played or ``stop`` is set; then deliver what is spooled (for up to
        ``config.drain_timeout`` s) and return what happened."""
        config = self.config
        logger.info(
            "agent.started",
            extra={"server": self.client.base_url, "spool": str(config.spool_dir), "waiting": len(self.spool)},
        )
        if not self.identify(stop):
            return self._finish()
        self.uploader.start()
        try:
            while not stop.is_set() and (config.balls is None or self.report.played < config.balls):
                if self.current is None:
                    self._wait_for_primitive(stop)
                    continue
                if self._spool_full():
                    stop.wait(1.0)
                    continue
                try:
                    self.play_one()
                except SpoolFullError as exc:
                    logger.error("spool.full", extra={"reason": str(exc)})
                    continue
                except NoBallError as exc:
                    logger.info("ball.none", extra={"reason": str(exc), "action": "waiting for the next ball"})
                self.pull(0.0)
                if config.interval > 0.0:
                    stop.wait(config.interval)
        finally:
            self._drain(min(config.drain_timeout, STOP_DRAIN_SECONDS) if stop.is_set() else config.drain_timeout)
        return self._finish()

    def _drain(self, timeout: float) -> None:
        waiting = len(self.spool)
        if waiting:
            logger.info("spool.draining", extra={"recordings": waiting, "timeout": timeout})
        if not self.uploader.wait_until_empty(timeout):
            logger.warning(
                "spool.left",
                extra={
                    "recordings": len(self.spool),
                    "spool": str(self.spool.directory),
                    "action": "the next run uploads them",
                },
            )
        self.uploader.stop()

    def _finish(self) -> AgentReport:
        self.report.rejected = self.uploader.rejected
        self.report.left = len(self.spool)
        logger.info(
            "agent.stopped",
            extra={
                "played": self.report.played,
                "delivered": self.report.delivered,
                "rejected": self.report.rejected,
                "left": self.report.left,
                "adopted": self.report.adopted,
            },
        )
        self.close()
        return self.report

    def close(self) -> None:
        """Release the spool directory and the connection (``run`` does it when it returns)."""
        self.client.close()
        self._lock.release()
