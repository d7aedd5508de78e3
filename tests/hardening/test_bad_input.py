"""Bad input at the HTTP boundary: numbers no row can have, oversized bodies, JSON bombs, path traversal.

Every refusal must be early and clean: a 4xx problem detail (an HTML error page on the browser's pages), nothing
stored, the server still answering. Oversized bodies are refused from their ``Content-Length`` before a byte of
them is read, and a chunked body as soon as it passes the limit: the tests speak HTTP over a raw socket to see
the answer arrive while the body is still unsent.
"""

from __future__ import annotations

import base64
import json
import re
import select
import socket
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pytest

from server.app import MAX_REQUEST_BYTES
from server.errors import MAX_FIELD_ERRORS
from tests.hardening.conftest import Prepared
from tests.hardening.integrity import census
from tests.hardening.roles import ACCESS
from tests.hardening.seed import Seeded, seed
from tests.hardening.site import Site, serve
from tests.server.factories import write_stroke

OUT_OF_RANGE = (0, -1, 2**31, 2**63, 10**30)
"""Integers no row id can be: ids are positive 32-bit integers (PostgreSQL ``integer`` columns)."""
ID_PARAMETER = re.compile(r"\{(\w+_id)\}")
STREAMED_BYTES = 96 << 20
"""Size of the chunked bodies sent to see where the server stops reading them."""
SOCKET_SLACK = 16 << 20
"""What the loopback socket buffers take of a body before the server reads it (measured: ~4 MB)."""


def _seeded_site(prepared: Prepared) -> Iterator[tuple[Site, Seeded]]:
    seeded = seed(prepared, prepared.data_dir.parent / "bags", np.random.default_rng(7), n_strokes=2)
    with serve(prepared) as site:
        yield site, seeded


@pytest.fixture(scope="module")
def seeded_site(prepared_module: Prepared) -> Iterator[tuple[Site, Seeded]]:
    """The app on a database (each engine) with two strokes and their scores, shared by the module's tests."""
    yield from _seeded_site(prepared_module)


@pytest.fixture(scope="module")
def sqlite_site(prepared_sqlite_module: Prepared) -> Iterator[tuple[Site, Seeded]]:
    """The same on SQLite only, for what does not depend on the engine (file serving, body limits, redirects)."""
    yield from _seeded_site(prepared_sqlite_module)


# --- numbers no row can have -----------------------------------------------------------------------------------


def _fill(template: str, value: int) -> str:
    path = ID_PARAMETER.sub(str(value), template)
    return path.replace("{action}", "approve").replace("{name}", "x.viser")


def test_an_id_no_row_can_have_is_refused_on_every_route_that_takes_one(seeded_site: tuple[Site, Seeded]) -> None:
    """Generated from the routes: every ``{…_id}`` of every route, as the path, with values beyond the range."""
    site, _ = seeded_site
    admin = site.bearer("admin")
    browser = site.browser(site.prepared.crew.usernames["admin"])
    routes = sorted((method, path) for method, path in ACCESS if ID_PARAMETER.search(path))
    assert len(routes) > 35
    refused = []
    for method, template in routes:
        access = ACCESS[(method, template)]
        for value in OUT_OF_RANGE:
            path = _fill(template, value)
            if access.surface == "page":
                data = {"csrf_token": browser.csrf_token} if method == "POST" else None
                response = browser.client.request(method, path, data=data)
                ok = response.status_code == 422 and "That request is not valid" in response.text
            else:
                response = admin.request(method, path)
                ok = (
                    response.status_code == 422
                    and response.headers["content-type"] == "application/problem+json"
                    and response.json()["errors"][0]["loc"][0] == "path"
                )
            if not ok:
                refused.append(f"{method} {path}: {response.status_code} {response.text[:200]}")
    assert refused == []


def test_ids_out_of_range_in_queries_and_bodies_are_refused(seeded_site: tuple[Site, Seeded]) -> None:
    site, seeded = seeded_site
    admin = site.bearer("admin")
    browser = site.browser(site.prepared.crew.usernames["admin"])
    base = site.prepared.base_version_id
    for value in (0, 2**31, 10**30):
        for path, params in [
            ("/api/v1/strokes", {"robot_id": value}),
            ("/api/v1/strokes", {"version_id": value}),
            ("/api/v1/primitives", {"robot_id": value}),
            ("/api/v1/audit", {"target_id": value}),
            (f"/api/v1/robots/{site.prepared.crew.robot_id}/agreement", {"version_id": value}),
        ]:
            response = admin.get(path, params=params)
            assert response.status_code == 422, (path, params, response.text)
            assert response.json()["errors"][0]["loc"] == ["query", next(iter(params))]
        for body in (
            {"base_version_id": value},
            {"base_version_id": base, "stroke_ids": [seeded.stroke_ids[0], value]},
        ):
            response = admin.post("/api/v1/jobs/refine", json=body)
            assert response.status_code == 422 and response.json()["type"].endswith("/validation-error"), body
        imported = admin.post("/api/v1/primitives", json={"robot_id": value, "parameters": {}})
        assert imported.status_code == 422 and imported.json()["errors"][0]["loc"] == ["body", "robot_id"]
        compare = browser.client.get("/operator/compare", params={"stroke": [seeded.stroke_ids[0], value]})
        assert compare.status_code == 422 and "That request is not valid" in compare.text
        refine = browser.client.post(
            "/operator/refine", data={"csrf_token": browser.csrf_token, "base_version_id": str(value)}
        )
        assert refine.status_code == 422, refine.text[:300]
    assert site.prepared.scalar("SELECT count(*) FROM jobs") == 1, "only the seeded job"


def test_a_cursor_past_the_id_range_is_refused_as_not_issued_here(sqlite_site: tuple[Site, Seeded]) -> None:
    site, _ = sqlite_site
    for value in (0, 2**31, 10**30):
        cursor = base64.urlsafe_b64encode(json.dumps({"id": value}).encode()).decode().rstrip("=")
        for path in ("/api/v1/users", "/api/v1/strokes", "/api/v1/audit", "/api/v1/jobs", "/api/v1/primitives"):
            response = site.bearer("admin").get(path, params={"cursor": cursor})
            assert response.status_code == 400, (path, value, response.text)
            assert response.json()["detail"] == "the cursor is not one this server issued"


# --- raw HTTP ----------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RawAnswer:
    status: int
    headers: dict[str, str]
    body: bytes
    body_bytes_sent: int
    """How much of the request body had been sent when the answer arrived."""

    def json(self) -> dict:
        return json.loads(self.body)


def raw_request(base_url: str, head: str, body: Iterable[bytes] = (), *, timeout: float = 20.0) -> RawAnswer:
    """Send ``head`` (request line and headers), then the body chunks until the server answers; read the answer.

    The body is sent chunk by chunk, looking for the server's answer before each: an answer before the whole body
    was sent shows that the server refused it without reading it.
    """
    address = urlsplit(base_url)
    with socket.create_connection((address.hostname, address.port), timeout=timeout) as connection:
        connection.sendall(head.encode("latin-1"))
        sent = 0
        for chunk in body:
            if select.select([connection], [], [], 0)[0]:
                break
            try:
                connection.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += len(chunk)
        received = b""
        while b"\r\n\r\n" not in received:
            try:
                data = connection.recv(65536)
            except TimeoutError as exc:
                raise AssertionError(
                    f"no answer {timeout} s after {sent} bytes of the body: the server waits to read the rest"
                ) from exc
            if not data:
                break
            received += data
        head_bytes, _, rest = received.partition(b"\r\n\r\n")
        lines = head_bytes.decode("latin-1").split("\r\n")
        headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(":") for line in lines[1:])}
        length = int(headers.get("content-length", "0"))
        while len(rest) < length:
            data = connection.recv(65536)
            if not data:
                break
            rest += data
    return RawAnswer(int(lines[0].split()[1]), headers, rest[:length], sent)


def _chunked(total: int, chunk: int = 256 * 1024) -> Iterable[bytes]:
    """A chunked transfer-encoded body of ``total`` bytes (and its terminating chunk)."""
    sent = 0
    block = b"\x00" * chunk
    while sent < total:
        part = block[: min(chunk, total - sent)]
        yield f"{len(part):x}\r\n".encode() + part + b"\r\n"
        sent += len(part)
    yield b"0\r\n\r\n"


def _head(method: str, path: str, token: str | None, extra: str) -> str:
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    return f"{method} {path} HTTP/1.1\r\nHost: 127.0.0.1\r\n{auth}{extra}\r\n"


# --- oversized bodies ---------------------------------------------------------------------------------------------


def test_an_upload_declared_too_large_is_refused_before_its_body_is_sent(sqlite_site: tuple[Site, Seeded]) -> None:
    site, _ = sqlite_site
    before = census(site.prepared.database, site.prepared.data_dir)
    limit = site.prepared.settings().max_upload_bytes
    extra = f"Content-Type: application/octet-stream\r\nContent-Length: {limit + 1}\r\n"
    answer = raw_request(site.base_url, _head("POST", "/api/v1/recordings", site.prepared.crew.token("robot"), extra))
    assert answer.status == 413 and answer.headers["content-type"] == "application/problem+json"
    assert answer.json()["detail"] == f"the upload exceeds the limit of {limit} bytes"
    assert census(site.prepared.database, site.prepared.data_dir) == before


def test_a_chunked_upload_is_refused_as_soon_as_it_passes_the_limit(sqlite_site: tuple[Site, Seeded]) -> None:
    site, _ = sqlite_site
    before = census(site.prepared.database, site.prepared.data_dir)
    limit = site.prepared.settings().max_upload_bytes
    extra = "Content-Type: application/octet-stream\r\nTransfer-Encoding: chunked\r\n"
    head = _head("POST", "/api/v1/recordings", site.prepared.crew.token("robot"), extra)
    answer = raw_request(site.base_url, head, _chunked(STREAMED_BYTES))
    assert answer.status == 413 and answer.json()["detail"] == f"the upload exceeds the limit of {limit} bytes"
    assert answer.body_bytes_sent < limit + SOCKET_SLACK, "the server kept reading after the limit"
    assert census(site.prepared.database, site.prepared.data_dir) == before, "nothing staged or stored"
    assert site.bearer("robot").get("/api/v1/me").status_code == 200


@pytest.mark.parametrize(
    ("method", "path", "principal"),
    [
        ("POST", "/api/v1/auth/tokens", None),
        ("POST", "/api/v1/primitives", "operator"),
        ("PUT", "/api/v1/strokes/1/score", "evaluator"),
        ("POST", "/login", None),
        ("POST", "/admin/robots", "admin"),
    ],
)
def test_a_json_or_form_body_far_beyond_any_request_is_refused_before_it_is_read(
    sqlite_site: tuple[Site, Seeded], method: str, path: str, principal: str | None
) -> None:
    site, _ = sqlite_site
    token = site.prepared.crew.token(principal) if principal else None
    kind = "application/x-www-form-urlencoded" if not path.startswith("/api/") else "application/json"
    declared = _head(method, path, token, f"Content-Type: {kind}\r\nContent-Length: {1 << 30}\r\n")
    streamed = _head(method, path, token, f"Content-Type: {kind}\r\nTransfer-Encoding: chunked\r\n")
    answers = [raw_request(site.base_url, declared), raw_request(site.base_url, streamed, _chunked(STREAMED_BYTES))]
    for answer in answers:
        assert answer.status == 413 and answer.headers["content-type"] == "application/problem+json", answer.body
        assert answer.json()["detail"] == f"the request body exceeds the limit of {MAX_REQUEST_BYTES} bytes"
        assert answer.body_bytes_sent < MAX_REQUEST_BYTES + SOCKET_SLACK, "the server kept reading past the limit"
    assert site.bearer("admin").get("/api/v1/me").status_code == 200


# --- JSON bombs --------------------------------------------------------------------------------------------------

REFINE = ("POST", "/api/v1/jobs/refine", "operator")
LOGIN = ("POST", "/api/v1/auth/tokens", None)


def _refine(fields: bytes) -> bytes:
    return b'{"base_version_id": {version}, ' + fields + b"}"


def _stroke_ids(items: list[bytes]) -> bytes:
    return _refine(b'"stroke_ids": [' + b",".join(items) + b"]")


BOMBS: dict[str, tuple[str, str, str | None, bytes, int]] = {
    "arrays nested 200 000 deep": (*LOGIN, b"[" * 200_000 + b"]" * 200_000, 400),
    "objects nested 100 000 deep": (*LOGIN, b'{"a":' * 100_000 + b"1" + b"}" * 100_000, 400),
    "an integer of 500 000 digits": (*REFINE, b'{"base_version_id": ' + b"9" * 500_000 + b"}", 400),
    "a number that overflows to infinity": (*REFINE, _refine(b'"tol": 1e999'), 422),
    "NaN": (*REFINE, _refine(b'"beta": NaN'), 422),
    "Infinity": (*REFINE, _refine(b'"n_eff": Infinity'), 422),
    "10 001 stroke ids": (*REFINE, _stroke_ids([b"%d" % i for i in range(1, 10_002)]), 422),
    "140 000 list items of the wrong type": (*REFINE, _stroke_ids([b"[1]"] * 140_000), 422),
    "80 000 unknown keys": (*LOGIN, b"{" + b",".join(b'"k%d": 0' % i for i in range(80_000)) + b"}", 422),
    "a 900 kB username": (*LOGIN, b'{"username": "' + b"a" * 900_000 + b'", "password": "x"}', 422),
    "a token lifetime past the calendar": (
        "POST", "/api/v1/users/{user}/tokens", "admin", b'{"name": "x", "expires_in_hours": 1e300}', 422
    ),
    "a 900 kB comment": (
        "PUT", "/api/v1/strokes/{stroke}/score", "evaluator", b'{"score": 1, "comment": "' + b"c" * 900_000 + b'"}', 422
    ),
}  # fmt: skip


@pytest.mark.parametrize(
    ("method", "path", "principal", "body", "status"),
    list(BOMBS.values()),
    ids=list(BOMBS),
)
def test_json_bombs_are_refused_with_a_short_problem_and_nothing_stored(
    seeded_site: tuple[Site, Seeded], method: str, path: str, principal: str | None, body: bytes, status: int
) -> None:
    site, seeded = seeded_site
    prepared = site.prepared
    before = census(prepared.database, prepared.data_dir)
    tokens = prepared.scalar("SELECT count(*) FROM api_tokens")
    body = body.replace(b"{version}", str(prepared.base_version_id).encode())
    path = path.replace("{user}", str(seeded.victim_user_id)).replace("{stroke}", str(seeded.stroke_ids[0]))
    client = site.bearer(principal) if principal else site.bearer("anonymous")
    response = client.request(method, path, content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == status, response.text[:500]
    assert response.headers["content-type"] == "application/problem+json"
    assert len(response.content) < 16 * 1024, f"a {len(body)}-byte request got a {len(response.content)}-byte answer"
    assert len(response.json().get("errors", [])) <= MAX_FIELD_ERRORS
    assert census(prepared.database, prepared.data_dir) == before
    assert prepared.scalar("SELECT count(*) FROM api_tokens") == tokens
    assert site.bearer("admin").get("/api/v1/me").status_code == 200


# --- path traversal ----------------------------------------------------------------------------------------------

SENTINEL = "traversal-sentinel-5c1e"
ESCAPES = [
    "../{target}",
    "../../{target}",
    "%2e%2e/{target}",
    "..%2f{target}",
    "%2e%2e%2f%2e%2e%2f{target}",
    "..%5c{target}",
    "....//{target}",
    "%252e%252e%252f{target}",
    "{target}%00.viser",
    "%2f{target}",
]
"""Ways of climbing out of a served directory: plain, percent-encoded, double-encoded, backslashes, a NUL."""


@pytest.mark.parametrize("prefix", ["/static/", "/replays/files/", "/viser-client/"])
def test_no_name_climbs_out_of_a_served_directory(sqlite_site: tuple[Site, Seeded], prefix: str) -> None:
    """The static files, the replay files and viser's client, asked for files beside and above them: the data
    directory's sentinel file, and the repository's own files (the static directory is ``webui/static``)."""
    site, _ = sqlite_site
    (site.prepared.data_dir / "sentinel.txt").write_text(SENTINEL)
    (site.prepared.data_dir / "replays").mkdir(exist_ok=True)
    clients = [site.bearer("admin"), site.browser(site.prepared.crew.usernames["admin"]).client]
    leaks = []
    for escape in ESCAPES:
        for target in ("sentinel.txt", "var/sentinel.txt", "pyproject.toml", "server/settings.py", "etc/passwd"):
            path = prefix + escape.format(target=target)
            for client in clients:
                response = client.get(path)
                text = response.text
                if response.status_code == 200 or SENTINEL in text or "[build-system]" in text or "root:" in text:
                    leaks.append(f"{path}: {response.status_code} {text[:80]!r}")
    assert leaks == []


@pytest.mark.parametrize(
    "next_url",
    [
        "//evil.example/",
        "/\\evil.example/",
        "\\\\evil.example/",
        "https://evil.example/",
        "http:evil.example",
        "/\t/evil.example/",
        "/%09/evil.example/",
        "/%2F%2Fevil.example/",
        "javascript:alert(1)",
        " //evil.example/",
    ],
)
def test_the_sign_in_never_sends_a_browser_off_the_site(sqlite_site: tuple[Site, Seeded], next_url: str) -> None:
    site, _ = sqlite_site
    response = site.sign_in(site.prepared.crew.usernames["evaluator"], next_url=next_url)
    assert response.status_code == 303
    location = response.headers["location"]
    parts = urlsplit(location)
    assert not parts.scheme and not parts.netloc, location
    # What browsers do with the header: drop tabs and newlines, take backslashes for slashes.
    cleaned = re.sub(r"[\t\n\r]", "", location).replace("\\", "/")
    assert cleaned.startswith("/") and not cleaned.startswith("//"), location


def test_names_are_names_never_paths(seeded_site: tuple[Site, Seeded], rng: np.random.Generator) -> None:
    """Usernames and robot names that try to be paths are refused; free-text names (tokens) and a recording's ball
    id are stored as text and never become file names: nothing appears in the data directory but blobs."""
    site, _ = seeded_site
    prepared = site.prepared
    admin = site.bearer("admin")
    for name in ("../../etc/passwd", "..", "a/b", "a\\b", "%2e%2e", ".hidden", "x\x00y"):
        user = admin.post("/api/v1/users", json={"username": name, "password": "password123"})
        robot = admin.post("/api/v1/robots", json={"name": name})
        assert (user.status_code, robot.status_code) == (422, 422), (name, user.text, robot.text)
    before = {path.relative_to(prepared.data_dir) for path in prepared.data_dir.rglob("*")}
    issued = admin.post(
        f"/api/v1/robots/{prepared.crew.robot_id}/tokens", json={"name": "../../../../tmp/courtside-escape"}
    )
    assert issued.status_code == 201 and issued.json()["name"] == "../../../../tmp/courtside-escape"
    bag = write_stroke(
        prepared.data_dir.parent / "escape",
        rng,
        ball_id="../../../../../tmp/courtside-escape",
        version_id=prepared.base_version_id,
        checksum=prepared.base_checksum,
    )
    uploaded = site.bearer("robot").post("/api/v1/recordings", content=bag.read_bytes())
    assert uploaded.status_code == 201, uploaded.text
    recording = admin.get(f"/api/v1/recordings/{uploaded.json()['recording_id']}").json()
    assert recording["ball_id"] == "../../../../../tmp/courtside-escape"
    download = admin.get(f"/api/v1/recordings/{recording['id']}/bag")
    assert download.headers["content-disposition"] == f'attachment; filename="recording-{recording["id"]}.mcap"'
    after = {path.relative_to(prepared.data_dir) for path in prepared.data_dir.rglob("*")}
    added = {str(path) for path in after - before}
    sha = uploaded.json()["sha256"]
    assert added <= {"blobs/sha256/" + sha[:2], f"blobs/sha256/{sha[:2]}/{sha[2:]}"}, added
    assert not Path("/tmp/courtside-escape").exists()
