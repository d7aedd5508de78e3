"""Fixtures of the web UI's tests: a populated database, the app in process, a real server process, a browser.

- ``populated``: a migrated SQLite database in a temporary directory with a team (robot ``wam1``, an admin, an
  operator, two evaluators; :func:`tests.factories.make_team`), a published base version
  (:func:`tests.factories.publish_base`) and strokes ingested from real bags (:mod:`tests.webui.recordings`),
  for the in-process tests (``client``).
- ``site``: the same, served by ``courtside-server serve`` in its own process (uvicorn on a free port, embedded
  worker) — one per test module.
- ``browser``: Debian's chromium driven by Playwright, one per session; ``page`` opens a 1280×720 tab on it and
  fails the test if the page asks for anything outside the server or gets an error response.
"""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from courtside.primitive import StrokePrimitive
from server.blobs import BlobStore
from server.db import Database, upgrade
from server.ingest import ingest_upload
from server.settings import Settings
from tests.factories import PASSWORD, Team, make_team, publish_base, shared_primitive, team_usernames
from tests.webui.recordings import write_stroke_bag

SECRET = "web-ui-test-secret-key-0123456789abcdef"
PRIMITIVE_SEED = 2718
USERNAMES = team_usernames(n_evaluators=2)
ADMIN, OPERATOR = USERNAMES["admin"], USERNAMES["operator"]
EVALUATOR, SECOND_EVALUATOR = USERNAMES["evaluator0"], USERNAMES["evaluator1"]
"""The users :func:`tests.factories.make_team` creates (all with :data:`tests.factories.PASSWORD`)."""
SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
CHROMIUM_ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
]

SCREENSHOT_TIMEOUT_MS = 120_000
EXPECT_TIMEOUT_MS = 60_000
"""Software WebGL on a busy two-core machine is slow; waits are generous (tests never assert timings)."""
PAUSE_REPLAYS = """() => document.querySelectorAll("iframe.replay-frame").forEach((frame) => {
  const view = frame.contentWindow;
  if (!view || !view.document.body || view.courtsidePaused) return;
  const event = new view.KeyboardEvent("keydown", { key: " ", code: "Space", bubbles: true });
  event.courtsideSynthetic = true;
  view.document.body.dispatchEvent(event);
  view.courtsidePaused = true;
})"""
"""What the scoring page's ``p`` key does, for every replay of a page (viser's player toggles on Space)."""


def primitive() -> StrokePrimitive:
    """The web UI's base primitive, fitted once for the session (:func:`tests.factories.shared_primitive`)."""
    return shared_primitive(PRIMITIVE_SEED)


@dataclass
class Populated:
    """A database with a team, a published base version and strokes executed with it."""

    tmp: Path
    database_url: str
    database: Database
    team: Team
    base_version_id: int
    base_checksum: str
    bags: list[Path] = field(default_factory=list)

    @property
    def data_dir(self) -> Path:
        return self.tmp / "var"

    def settings(self, **overrides: Any) -> Settings:
        values: dict[str, Any] = {
            "data_dir": self.data_dir,
            "database_url": self.database_url,
            "secret_key": SECRET,
            "embedded_worker": False,
            "evaluators_per_stroke": 2,
            "stats_bootstrap_samples": 200,
            "log_format": "text",
        }
        values.update(overrides)
        return Settings(**values)

    def scalar(self, sql: str, **params: Any) -> Any:
        with self.database.reading() as session:
            return session.scalar(sa.text(sql), params)

    def rows(self, sql: str, **params: Any) -> list[Any]:
        with self.database.reading() as session:
            return list(session.execute(sa.text(sql), params).all())

    def ingest(self, rng: np.random.Generator, **kwargs: Any) -> int:
        """Ingest one more stroke executed with the base version; returns its id."""
        settings = self.settings()
        blobs = BlobStore(settings.blob_dir, settings.staging_dir)
        bag = write_stroke_bag(
            self.tmp / "bags", rng, version_id=self.base_version_id, checksum=self.base_checksum, **kwargs
        )
        self.bags.append(bag)
        staged = blobs.stage_file(bag, settings.max_upload_bytes)
        return ingest_upload(self.database, blobs, staged, robot_id=self.team.robot_id).stroke_id


def populate(tmp: Path, *, n_strokes: int, seed: int, database_url: str | None = None) -> Populated:
    """Migrate a database (SQLite under ``tmp`` unless ``database_url``), add the team and base version, and ingest
    ``n_strokes`` bags."""
    url = database_url or f"sqlite:///{tmp / 'courtside.sqlite3'}"
    upgrade(url)
    database = Database(url)
    team = make_team(database, SECRET, n_evaluators=2)
    version_id, checksum = publish_base(database, team.robot_id, primitive(), source="fit")
    populated = Populated(tmp, url, database, team, version_id, checksum)
    rng = np.random.default_rng(seed)
    for _ in range(n_strokes):
        populated.ingest(rng)
    return populated


@pytest.fixture(scope="module")
def populated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Populated]:
    result = populate(tmp_path_factory.mktemp("webui"), n_strokes=3, seed=31)
    try:
        yield result
    finally:
        result.database.dispose()


# --- a real server process ---------------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@dataclass
class Site:
    """A populated database served by ``courtside-server serve`` in its own process."""

    data: Populated
    base_url: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=60)

    def log_tail(self, lines: int = 40) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])

    def wait_ready(self, timeout: float = 90.0) -> None:
        """Wait until ``/readyz`` answers; raises with the server's log when it exits or never does."""
        deadline = time.monotonic() + timeout
        while True:
            if self.process.poll() is not None:
                raise RuntimeError(f"the server exited with {self.process.returncode}:\n{self.log_tail()}")
            try:
                if httpx.get(self.base_url + "/readyz", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server did not become ready:\n{self.log_tail()}")
            time.sleep(0.1)


def launch_site(data: Populated, **env: str) -> Site:
    """Start ``courtside-server serve`` on ``data`` (returns at once; see :meth:`Site.wait_ready`)."""
    port = _free_port()
    variables = {
        **os.environ,
        "COURTSIDE_DATA_DIR": str(data.data_dir),
        "COURTSIDE_DATABASE_URL": data.database_url,
        "COURTSIDE_SECRET_KEY": SECRET,
        "COURTSIDE_EVALUATORS_PER_STROKE": "2",
        "COURTSIDE_WORKER_POLL_SECONDS": "0.1",
        "COURTSIDE_STATS_BOOTSTRAP_SAMPLES": "200",
        "COURTSIDE_LOG_FORMAT": "text",
        "COURTSIDE_LOG_LEVEL": "WARNING",
        **env,
    }
    log_path = data.tmp / "server.log"
    executable = Path(sys.executable).with_name("courtside-server")
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [str(executable), "serve", "--host", "127.0.0.1", "--port", str(port)],
            env=variables,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    return Site(data, f"http://127.0.0.1:{port}", process, log_path)


def stop_site(site: Site) -> None:
    site.process.terminate()
    try:
        site.process.wait(15)
    except subprocess.TimeoutExpired:
        site.process.kill()
        site.process.wait(5)


# --- the browser -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def browser(chromium_path: str) -> Iterator[Any]:
    from playwright.sync_api import expect, sync_playwright

    expect.set_options(timeout=EXPECT_TIMEOUT_MS)
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=chromium_path, args=CHROMIUM_ARGS)
        try:
            yield launched
        finally:
            launched.close()


@dataclass
class Watched:
    """A browser tab and what it asked for that it should not have."""

    page: Any
    base_url: str
    outside: list[str] = field(default_factory=list)
    failures: list[str] = field(default_factory=list)

    def goto(self, path: str) -> Any:
        return self.page.goto(self.base_url + path)

    def sign_in(self, username: str, password: str = PASSWORD, *, path: str = "/") -> None:
        self.goto(path)
        self.page.fill("#username", username)
        self.page.fill("#password", password)
        self.page.click("form[action='/login'] button[type=submit]")
        self.page.wait_for_load_state()

    def pause_replays(self) -> None:
        """Pause every viser player on the page (software WebGL renders a paused scene only on demand)."""
        self.page.evaluate(PAUSE_REPLAYS)

    def screenshot(self, name: str) -> Path:
        """Save the page as ``artifacts/screenshots/<name>.png`` (its replays paused first)."""
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        path = SCREENSHOTS / f"{re.sub(r'[^a-z0-9_-]+', '-', name.lower())}.png"
        self.pause_replays()
        self.page.screenshot(path=str(path), timeout=SCREENSHOT_TIMEOUT_MS)
        return path


@pytest.fixture
def watched_page(browser: Any, site: Site) -> Iterator[Watched]:
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    page = context.new_page()
    watched = Watched(page, site.base_url)

    def on_request(request: Any) -> None:
        if not request.url.startswith((site.base_url, "data:", "blob:")):
            watched.outside.append(request.url)

    def on_response(response: Any) -> None:
        if response.status >= 400 and response.request.resource_type != "document":
            watched.failures.append(f"{response.status} {response.url}")

    page.on("request", on_request)
    page.on("response", on_response)
    try:
        yield watched
    finally:
        watched.pause_replays()  # a playing software-rendered player keeps the GPU process busy after the tab
        context.close()
    assert watched.outside == [], f"the page fetched from outside the server: {watched.outside}"
    assert watched.failures == [], f"the page's sub-requests failed: {watched.failures}"


# --- the app in process ------------------------------------------------------------------------------------------


class Browserless:
    """Signs users in to the app in process (one cookie jar per user), as a browser's form posts would."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self._clients: list[Any] = []

    def client(self, *, base_url: str = "http://testserver") -> Any:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Using `httpx` with `starlette.testclient` is deprecated")
            from fastapi.testclient import TestClient

        client = TestClient(self.app, base_url=base_url, follow_redirects=False)
        client.__enter__()
        self._clients.append(client)
        return client

    def signed_in(self, username: str, password: str = PASSWORD, **kwargs: Any) -> Any:
        client = self.client(**kwargs)
        response = sign_in(client, username, password)
        assert response.status_code == 303, response.text
        return client

    def close(self) -> None:
        for client in self._clients:
            client.__exit__(None, None, None)


def login_token(client: Any) -> str:
    page = client.get("/login")
    match = re.search(r'name="login_token" value="([^"]+)"', page.text)
    assert match is not None, page.text
    return match.group(1)


def sign_in(client: Any, username: str, password: str = PASSWORD, next_url: str = "") -> Any:
    return client.post(
        "/login",
        data={"username": username, "password": password, "login_token": login_token(client), "next": next_url},
    )


def csrf_of(client: Any, path: str = "/") -> str:
    page = client.get(path, follow_redirects=True)
    match = re.search(r'<meta name="csrf-token" content="([^"]*)">', page.text)
    assert match is not None and match.group(1), page.text[:500]
    return match.group(1)


@pytest.fixture(scope="module")
def app(populated: Populated) -> Any:
    from server.app import create_app

    return create_app(populated.settings(), database=populated.database)


@pytest.fixture
def users(app: Any) -> Iterator[Browserless]:
    browserless = Browserless(app)
    try:
        yield browserless
    finally:
        browserless.close()
