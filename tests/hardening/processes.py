"""Real processes for the fault tests: ``courtside-server serve`` and ``worker``, and a private PostgreSQL server.

Faults are injected into processes the way they happen in the lab: SIGKILL (no clean-up, no atexit, no flush),
and a PostgreSQL server restarted under the service. The PostgreSQL server restarted is one of its own (``initdb`` in
a temporary directory, on a free loopback port), never the shared cluster the rest of the suite runs on, so a
restart disturbs nothing else and the shared server is up whatever happens to the test.
"""

from __future__ import annotations

import contextlib
import glob
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import httpx

T = TypeVar("T")


def free_port() -> int:
    """A loopback TCP port that was free a moment ago."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def port_is_free(port: int) -> bool:
    """Whether nothing listens on loopback ``port`` (bound as the server binds it, with ``SO_REUSEADDR``, so
    connections of a killed server left in TIME_WAIT do not count)."""
    with socket.socket() as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def wait_for(condition: Callable[[], T], what: str, *, timeout: float = 60.0, poll: float = 0.05) -> T:
    """Call ``condition`` until it returns something truthy; raise with ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


class CourtsideProcess:
    """``python -m server.cli <argv>`` with a ``COURTSIDE_*`` environment, its output appended to a log file.

    Parameters
    ----------
    argv
        The command line after ``server.cli`` (``["serve", "--port", "8123"]``, ``["worker"]``).
    env
        ``COURTSIDE_*`` variables (added to this process's environment).
    log_path
        Where stdout and stderr go; kept across restarts, so one file tells a process's whole story.
    """

    def __init__(self, argv: list[str], env: Mapping[str, str], log_path: Path) -> None:
        self.argv = argv
        self.env = {**os.environ, **env}
        self.log_path = log_path
        self.process: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("ab") as log:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "server.cli", *self.argv], env=self.env, stdout=log, stderr=subprocess.STDOUT
            )

    @property
    def pid(self) -> int:
        if self.process is None:
            raise RuntimeError("the process was never started")
        return self.process.pid

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def kill(self) -> None:
        """SIGKILL: the process gets no chance to clean up."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(30)

    def stop(self, timeout: float = 30.0) -> None:
        """SIGTERM, and SIGKILL if it has not stopped within ``timeout`` seconds."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.terminate()
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            self.kill()

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def events(self, name: str) -> list[dict[str, Any]]:
        """The JSON log records with event ``name`` (the processes log with ``COURTSIDE_LOG_FORMAT=json``)."""
        found = []
        for line in self.log_text().splitlines():
            if line.startswith("{"):
                with contextlib.suppress(json.JSONDecodeError):
                    record = json.loads(line)
                    if record.get("event") == name:
                        found.append(record)
        return found


class ServerProcess(CourtsideProcess):
    """``courtside-server serve`` on a free loopback port (the same port again after a restart)."""

    def __init__(self, env: Mapping[str, str], log_path: Path, *, worker: bool = True) -> None:
        self.port = free_port()
        argv = ["serve", "--host", "127.0.0.1", "--port", str(self.port)]
        super().__init__(argv if worker else [*argv, "--no-worker"], env, log_path)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start_and_wait(self, timeout: float = 120.0) -> str:
        """Start the server and wait until ``/readyz`` answers 200; returns the base URL.

        A restart never races the previous process for the port: starting while this server still runs is an
        error, and the new process starts only once nothing listens on the port (so ``/readyz`` is its answer).
        """
        if self.running():
            raise RuntimeError(f"the server (pid {self.pid}) is still running; kill or stop it before a restart")
        wait_for(lambda: port_is_free(self.port), f"port {self.port} to be free", timeout=timeout)
        self.start()

        def ready() -> bool:
            if not self.running():
                raise AssertionError(
                    f"the server exited with {self.process and self.process.returncode}:\n" + self.log_text()[-3000:]
                )
            try:
                return httpx.get(self.base_url + "/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, "the server to become ready", timeout=timeout, poll=0.1)
        return self.base_url


# --- a private PostgreSQL server ---------------------------------------------------------------------------------


def postgres_bin_dir() -> Path | None:
    """The directory of ``initdb`` and ``pg_ctl`` (Debian keeps them out of PATH), or None when not installed."""
    found = shutil.which("pg_ctl")
    if found:
        return Path(found).parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"), reverse=True)
    return Path(candidates[0]).parent if candidates else None


class PrivatePostgres:
    """A PostgreSQL server of its own: ``initdb`` in a temporary directory, listening on a free loopback port.

    PostgreSQL refuses to run as root, so as root it runs as the ``postgres`` system user (``runuser``), as CI does.
    Trust authentication on loopback only; ``fsync`` stays on (the tests are about what survives a restart).
    """

    def __init__(self, bin_dir: Path) -> None:
        self.bin_dir = bin_dir
        self.port = free_port()
        self.directory = Path(tempfile.mkdtemp(prefix="courtside-pg-"))
        self.data = self.directory / "data"
        self.log_path = self.directory / "server.log"
        self._as_postgres = os.geteuid() == 0
        if self._as_postgres:
            entry = pwd.getpwnam("postgres")
            os.chown(self.directory, entry.pw_uid, entry.pw_gid)

    @property
    def admin_url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def url(self, database: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def _run(self, tool: str, *args: str, timeout: float = 120.0) -> None:
        argv = [str(self.bin_dir / tool), *args]
        if self._as_postgres:
            argv = ["runuser", "-u", "postgres", "--", *argv]
        completed = subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=self.directory)
        if completed.returncode != 0:
            raise RuntimeError(f"{tool} failed ({completed.returncode}): {completed.stderr or completed.stdout}")

    def _ctl(self, action: str, *extra: str) -> None:
        options = f"-c listen_addresses=127.0.0.1 -c port={self.port} -c unix_socket_directories='{self.directory}'"
        self._run(
            "pg_ctl", action, "-D", str(self.data), "-l", str(self.log_path), "-w", "-t", "60", "-o", options, *extra
        )

    def create(self) -> None:
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "--no-sync", "-E", "UTF8")
        self._ctl("start")

    def restart(self, *, down_for: float = 0.0) -> None:
        """Stop the server with ``-m fast`` (every connection is cut, in-flight transactions are rolled back), keep
        it down for ``down_for`` seconds, start it again."""
        self._run("pg_ctl", "stop", "-D", str(self.data), "-m", "fast", "-w", "-t", "60")
        time.sleep(down_for)
        self._ctl("start")

    def stop(self) -> None:
        self._run("pg_ctl", "stop", "-D", str(self.data), "-m", "immediate", "-w", "-t", "60")

    def destroy(self) -> None:
        with contextlib.suppress(RuntimeError, subprocess.TimeoutExpired):
            self.stop()
        shutil.rmtree(self.directory, ignore_errors=True)
