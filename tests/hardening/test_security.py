"""Who gets in where: every route's role boundary for every principal, credentials at rest, sessions and CSRF,
sign-in rate limiting, the audit trail, and the simulator's ground truth kept from evaluators.

The role-boundary test is generated from the app's own routes and :data:`tests.hardening.roles.ACCESS`: a route
added without an entry there, or an entry whose route is gone, fails it. The CSRF test is generated from the same
table: every state-changing route, called with a valid session cookie but without the session's token, is refused
and changes nothing.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from courtside.bags import TOPIC_GROUND_TRUTH
from courtside.schemas import RefineRequest
from server import accounts
from server.audit import CLI
from server.auth import token_digest
from server.cli import main as cli_main
from server.jobs import Worker
from server.models import ApiToken
from server.refine import request_refinement
from server.replay.service import REPLAY
from server.web.limits import MAX_FAILURES
from tests.factories import PASSWORD
from tests.hardening.conftest import PRINCIPALS, SECRET, Prepared
from tests.hardening.integrity import census
from tests.hardening.roles import ACCESS, SAFE_METHODS, served_routes
from tests.hardening.seed import Seeded, seed
from tests.hardening.site import Browser, Site, serve
from tests.webui.recordings import GROUND_TRUTH_SENTINEL
from tests.webui.viser_file import ViserRecording, read_viser

USERS = ("evaluator", "operator", "admin")


@dataclass
class Callers:
    """Every principal's credentials: bearer clients for all, signed-in browsers for the people."""

    site: Site
    seeded: Seeded
    browsers: dict[str, Browser]

    def values(self) -> dict[str, str]:
        """Values for the path parameters of every route: real rows, so admitted callers reach the route's work."""
        seeded, crew = self.seeded, self.site.prepared.crew
        return {
            "user_id": str(seeded.victim_user_id),
            "token_id": str(seeded.victim_token_id),
            "robot_id": str(crew.robot_id),
            "recording_id": str(seeded.recording_ids[0]),
            "stroke_id": str(seeded.stroke_ids[0]),
            "version_id": str(seeded.candidate_id),
            "job_id": str(seeded.job_id),
            "first_id": str(seeded.stroke_ids[0]),
            "second_id": str(seeded.stroke_ids[1]),
            "name": "0" * 64 + ".viser",
            "action": "approve",
            "path": "courtside.css",
        }

    def path(self, template: str) -> str:
        return re.sub(r"\{(\w+)\}", lambda match: self.values()[match.group(1)], template)


@pytest.fixture(scope="module")
def callers(prepared_module: Prepared) -> Iterator[Callers]:
    seeded = seed(prepared_module, prepared_module.data_dir.parent / "bags", np.random.default_rng(21), n_strokes=3)
    with serve(prepared_module) as site:
        browsers = {user: site.browser(prepared_module.crew.usernames[user]) for user in USERS}
        yield Callers(site, seeded, browsers)


# --- the role table ----------------------------------------------------------------------------------------------


def test_the_role_table_names_every_route_the_app_serves(callers: Callers) -> None:
    served = served_routes(callers.site.app)
    assert served - set(ACCESS) == set(), "routes without an entry in tests/hardening/roles.py"
    assert set(ACCESS) - served == set(), "entries of tests/hardening/roles.py for routes that are gone"


def _fresh_credentials(site: Site, principal: str) -> tuple[str | None, Browser | None]:
    """A new bearer token (and for people a new browser session), for routes that revoke the caller's own."""
    prepared = site.prepared
    if principal == "anonymous":
        return None, None
    with prepared.database.transaction() as session:
        if principal in USERS:
            user = accounts.get_user(session, _user_id(prepared, principal))
            token = accounts.issue_user_token(session, SECRET, user, name="fresh", actor=CLI).secret
        else:
            robot_id = prepared.crew.robot_id if principal == "robot" else prepared.crew.other_robot_id
            robot = accounts.get_robot(session, robot_id)
            token = accounts.issue_robot_token(session, SECRET, robot, name="fresh", actor=CLI).secret
    browser = site.session_browser(_user_id(prepared, principal)) if principal in USERS else None
    return token, browser


def _user_id(prepared: Prepared, principal: str) -> int:
    team = prepared.crew.team
    return {"evaluator": team.evaluator_ids[0], "operator": team.operator_id, "admin": team.admin_id}[principal]


REVOKES_ITS_CALLER = {("DELETE", "/api/v1/me/token"), ("POST", "/logout")}


@dataclass(frozen=True)
class Answer:
    response: httpx.Response
    credentials_revoked: bool | None = None
    """For the routes that revoke the caller's own credentials: whether they were revoked."""


def _call(callers: Callers, principal: str, method: str, template: str) -> Answer:
    site = callers.site
    access = ACCESS[(method, template)]
    path = callers.path(template)
    token, browser = site.prepared.crew.token(principal), callers.browsers.get(principal)
    revokes = (method, template) in REVOKES_ITS_CALLER and principal != "anonymous"
    if revokes:
        token, browser = _fresh_credentials(site, principal)
    if access.surface == "page" and browser is not None:
        data = {"csrf_token": browser.csrf_token} if method not in SAFE_METHODS else None
        response = browser.client.request(method, path, data=data)
        alive = browser.client.get("/api/v1/me").status_code == 200
    else:
        client = site.bearer_client(token)
        response = client.request(method, path)
        alive = client.get("/api/v1/me").status_code == 200
    return Answer(response, (not alive) if revokes else None)


def _verdict(principal: str, access: Any, answer: Answer) -> str | None:
    """What is wrong with ``answer`` for ``principal`` on a route with ``access`` (None when it is right)."""
    response = answer.response
    status = response.status_code
    if status >= 500:
        return f"{status}: {response.text[:200]}"
    if access.surface == "public":
        return None
    if principal in access.allowed:
        if status in (401, 403):
            return f"admitted, yet {status}: {response.text[:200]}"
        if answer.credentials_revoked is False:
            return "admitted, yet the caller's credentials still work"
        sent_away = status == 303 and response.headers["location"].startswith("/login")
        if access.surface == "page" and sent_away and answer.credentials_revoked is None:
            return "admitted, yet sent to sign in"
        return None
    if answer.credentials_revoked:
        return "refused, yet the caller's credentials were revoked"
    if access.surface == "api":
        if principal == "anonymous":
            if status != 401 or not response.headers.get("www-authenticate", "").startswith("Bearer"):
                return f"anonymous got {status} (expected 401 with a Bearer challenge)"
        elif status != 403 or response.headers["content-type"] != "application/problem+json":
            return f"refused principal got {status} {response.headers.get('content-type')}"
        return None
    if principal in USERS:
        return None if status == 403 and "Not for your role" in response.text else f"other role got {status}"
    redirected = status == 303 and response.headers["location"].startswith("/login")
    return None if redirected else f"a stranger got {status} instead of the sign-in page"


def test_every_principal_stops_at_every_routes_role_boundary(callers: Callers) -> None:
    """Each principal (anonymous, both robots, evaluator, operator, admin) × each route of the app."""
    wrong = []
    for (method, template), access in sorted(ACCESS.items()):
        for principal in PRINCIPALS:
            verdict = _verdict(principal, access, _call(callers, principal, method, template))
            if verdict is not None:
                wrong.append(f"{method} {template} as {principal}: {verdict}")
    assert wrong == [], "\n".join(wrong)
    assert len(ACCESS) * len(PRINCIPALS) > 500


def test_robot_tokens_as_session_cookies_open_no_page(callers: Callers) -> None:
    site = callers.site
    pages = [(m, t) for (m, t), access in ACCESS.items() if access.surface == "page" and m == "GET"]
    for principal in ("robot", "other_robot"):
        client = site.client(cookies={"courtside_session": site.prepared.crew.token(principal) or ""})
        for _, template in pages:
            response = client.get(callers.path(template))
            assert response.status_code == 303 and response.headers["location"].startswith("/login"), template


def test_a_robot_token_sees_and_claims_only_its_own_robot(callers: Callers) -> None:
    site = callers.site
    other = site.bearer("other_robot")
    pulled = other.get("/api/v1/robots/me/primitive")
    assert pulled.status_code == 404
    assert pulled.json()["detail"] == "no primitive version is published for robot 'wam2'"
    published = site.prepared.scalar("SELECT id FROM primitive_versions WHERE robot_id = 1 AND status = 'published'")
    mine = site.bearer("robot").get("/api/v1/robots/me/primitive")
    assert mine.status_code == (200 if published else 404) and (published is None or mine.json()["id"] == published)
    bag = callers.site.prepared.data_dir.parent / "bags"
    wam1_recording = next(bag.glob("*.mcap"))
    refused = other.post("/api/v1/recordings", content=wam1_recording.read_bytes())
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"].endswith("by another robot")


# --- credentials at rest -----------------------------------------------------------------------------------------


def _every_stored_value(prepared: Prepared) -> str:
    """Every value of every table, as text (what a copy of the database gives away)."""
    with prepared.database.reading() as session:
        tables = [
            row[0]
            for row in session.execute(
                sa.text(
                    "SELECT name FROM sqlite_master WHERE type = 'table'"
                    if prepared.database.is_sqlite
                    else "SELECT tablename FROM pg_tables WHERE schemaname = 'public'"
                )
            )
        ]
        return "\n".join(
            repr(tuple(row)) for table in tables for row in session.execute(sa.text(f'SELECT * FROM "{table}"'))
        )


def test_tokens_and_passwords_are_stored_only_as_hashes(callers: Callers) -> None:
    prepared = callers.site.prepared
    sessions = [browser.client.cookies["courtside_session"] for browser in callers.browsers.values()]
    secrets = [prepared.crew.token(principal) for principal in PRINCIPALS if principal != "anonymous"] + sessions
    stored = _every_stored_value(prepared)
    for secret in secrets:
        assert secret and secret not in stored, "a token's secret is in the database"
    assert PASSWORD not in stored
    with prepared.database.reading() as session:
        hashes = set(session.scalars(sa.select(ApiToken.token_hash)))
        passwords = list(session.scalars(sa.text("SELECT password_hash FROM users")))
    for secret in secrets:
        assert token_digest(SECRET, secret) in hashes
    assert all(re.fullmatch(r"[0-9a-f]{64}", value) for value in hashes)
    assert passwords and all(value.startswith("$argon2id$") for value in passwords)


# --- sessions, CSRF, sign-in -------------------------------------------------------------------------------------


def _cookie(response: httpx.Response, name: str) -> set[str]:
    header = next(
        value for key, value in response.headers.multi_items() if key == "set-cookie" and value.startswith(name)
    )
    return {part.strip().lower() for part in header.split(";")[1:]}


def test_session_cookies_are_http_only_and_same_site(callers: Callers) -> None:
    site = callers.site
    form = site.client().get("/login")
    assert {"httponly", "samesite=strict", "path=/login"} <= _cookie(form, "courtside_login")
    signed_in = callers.browsers["evaluator"].sign_in_response
    assert {"httponly", "samesite=lax", "path=/"} <= _cookie(signed_in, "courtside_session")
    assert signed_in.headers["location"] == "/score"


def _state(prepared: Prepared) -> tuple[Any, ...]:
    """What a state-changing request could change: every table's rows and the fields a form edits."""
    with prepared.database.reading() as session:
        users = tuple(session.execute(sa.text("SELECT id, role, active, password_hash FROM users ORDER BY id")))
        tokens = tuple(session.execute(sa.text("SELECT id, revoked_at FROM api_tokens ORDER BY id")))
        versions = tuple(session.execute(sa.text("SELECT id, status FROM primitive_versions ORDER BY id")))
        feedback = tuple(session.execute(sa.text("SELECT id, score, comment FROM feedback ORDER BY id")))
    return census(prepared.database, prepared.data_dir), users, tokens, versions, feedback


def test_every_state_changing_request_with_the_cookie_needs_the_sessions_csrf_token(callers: Callers) -> None:
    """Generated from the routes: each non-GET route, with the admin's session cookie and no token, a forged one,
    or another session's, is refused with 403 and changes nothing."""
    site = callers.site
    admin, other = callers.browsers["admin"], callers.browsers["operator"]
    changing = sorted(
        (m, t) for (m, t), access in ACCESS.items() if m not in SAFE_METHODS and access.surface != "public"
    )
    assert len(changing) > 30
    before = _state(site.prepared)
    unguarded = []
    for method, template in changing:
        path = callers.path(template)
        for token in (None, "forged-token", other.csrf_token):
            headers = {"X-CSRF-Token": token} if token and ACCESS[(method, template)].surface == "api" else {}
            data = {"csrf_token": token} if token and ACCESS[(method, template)].surface == "page" else None
            response = admin.client.request(method, path, headers=headers, data=data)
            if response.status_code != 403:
                unguarded.append(f"{method} {path} with token {token!r}: {response.status_code}")
    assert unguarded == [], "\n".join(unguarded)
    assert _state(site.prepared) == before
    assert admin.client.get("/admin/users").status_code == 200, "the session still works"


def test_the_sign_in_form_needs_its_double_submit_token(callers: Callers) -> None:
    client = callers.site.client()
    username = callers.site.prepared.crew.usernames["admin"]
    for token in ("", "forged"):
        response = client.post("/login", data={"username": username, "password": PASSWORD, "login_token": token})
        assert response.status_code == 403 and "courtside_session" not in response.headers.get("set-cookie", "")


def _new_user(prepared: Prepared, username: str) -> None:
    with prepared.database.transaction() as session:
        accounts.create_user(session, username=username, password=PASSWORD, role="evaluator", actor=CLI)


def test_repeated_wrong_passwords_lock_the_username_on_the_sign_in_page(callers: Callers) -> None:
    site = callers.site
    _new_user(site.prepared, "guessed-on-the-page")
    for _ in range(MAX_FAILURES):
        assert site.sign_in("guessed-on-the-page", "wrong-password").status_code == 401
    locked = site.sign_in("guessed-on-the-page", PASSWORD)
    assert locked.status_code == 429 and int(locked.headers["retry-after"]) > 0
    assert site.sign_in(site.prepared.crew.usernames["operator"]).status_code == 303, "others are not locked out"


def test_repeated_wrong_passwords_lock_the_username_on_the_api_too(callers: Callers) -> None:
    """The API's password login is the same door: its failures count, and a lockout holds there as well."""
    site = callers.site
    _new_user(site.prepared, "guessed-on-the-api")
    api = site.client()
    for _ in range(MAX_FAILURES):
        failed = api.post("/api/v1/auth/tokens", json={"username": "guessed-on-the-api", "password": "wrong-pass"})
        assert failed.status_code == 401
    locked = api.post("/api/v1/auth/tokens", json={"username": "guessed-on-the-api", "password": PASSWORD})
    assert locked.status_code == 429, locked.text
    assert locked.headers["content-type"] == "application/problem+json"
    assert int(locked.headers["retry-after"]) > 0
    assert "Too many failed sign-ins for 'guessed-on-the-api'" in locked.json()["detail"]
    page = site.sign_in("guessed-on-the-api", PASSWORD)
    assert page.status_code == 429, "the lockout holds on the sign-in page too"
    other = api.post(
        "/api/v1/auth/tokens", json={"username": site.prepared.crew.usernames["operator"], "password": PASSWORD}
    )
    assert other.status_code == 201, "others are not locked out"


# --- the simulator's ground truth ----------------------------------------------------------------------------------


def _evaluator_request(callers: Callers, method: str, template: str) -> httpx.Response:
    """The evaluator's request of a route, with a body the route accepts where it takes one."""
    browser = callers.browsers["evaluator"]
    path = callers.path(template)
    access = ACCESS[(method, template)]
    if access.surface == "page":
        data = {"csrf_token": browser.csrf_token, "score": "1"} if method not in SAFE_METHODS else None
        return browser.client.request(method, path, data=data, follow_redirects=True)
    body = {"score": 1.0, "comment": "seen"} if template.endswith("/score") and method == "PUT" else None
    token = callers.site.prepared.crew.token("evaluator")
    if (method, template) in REVOKES_ITS_CALLER:
        token, _ = _fresh_credentials(callers.site, "evaluator")
    return callers.site.bearer_client(token).request(method, path, json=body)


def _built_stroke_replay(callers: Callers, stroke: int) -> tuple[list[httpx.Response], ViserRecording]:
    """The evaluator asks for the stroke's replay (``POST /replays/strokes/{id}``), the queued job is run by a worker
    in this process (the site has none), and the evaluator asks again and fetches what the player loads: the viser
    client and the replay file. Returns the status answers and the client's, and the decoded file."""
    site, prepared = callers.site, callers.site.prepared
    evaluator = site.bearer("evaluator")
    asked = evaluator.post(f"/replays/strokes/{stroke}")
    assert asked.status_code == 200, asked.text
    status = asked.json()
    if status["state"] != "ready":
        assert status["state"] == "queued", status
        job_id = status["job_id"]
        worker = Worker(prepared.database, prepared.settings(), name="replays", kinds={"replay": REPLAY})
        for _ in range(50):  # other replays asked for by earlier tests may be queued before this one
            if prepared.scalar("SELECT status FROM jobs WHERE id = :job", job=job_id) in ("succeeded", "failed"):
                break
            assert worker.run_once(), f"replay job {job_id} was never claimed"
        job = prepared.rows("SELECT status, error FROM jobs WHERE id = :job", job=job_id)[0]
        assert job.status == "succeeded", job.error
    ready = evaluator.post(f"/replays/strokes/{stroke}")
    assert ready.status_code == 200 and ready.json()["state"] == "ready", ready.text
    browser = site.browser(prepared.crew.usernames["evaluator"]).client  # the test's own may have signed out
    player = browser.get(ready.json()["player"])
    replay_file = browser.get(ready.json()["file"])
    assert player.status_code == 200 and replay_file.status_code == 200, (player.status_code, replay_file.text)
    recording = read_viser(replay_file.content)
    assert recording.duration > 0.0 and len(recording.messages) > 100, "the replay shows the stroke"
    return [asked, ready, player], recording


def test_the_ground_truth_reaches_no_response_an_evaluator_can_get(callers: Callers) -> None:
    """Every route an evaluator may call, as the evaluator, for a stroke whose ground truth (and whose bag) holds
    a sentinel; and that stroke's replay, built and fetched as the evaluator's player fetches it. The operator's
    ground-truth route and the bag show the ground truth: it is there to be found."""
    site = callers.site
    stroke = callers.seeded.stroke_ids[0]
    operator = site.bearer("operator")
    truth = operator.get(f"/api/v1/strokes/{stroke}/ground-truth")
    assert truth.status_code == 200 and truth.json()["outcome"] == GROUND_TRUTH_SENTINEL
    blob = operator.get(f"/api/v1/recordings/{callers.seeded.recording_ids[0]}/bag").content
    assert GROUND_TRUTH_SENTINEL.encode() in blob, "the bag itself carries the ground truth"
    assert TOPIC_GROUND_TRUTH.encode() in blob
    reachable = sorted((m, t) for (m, t), access in ACCESS.items() if "evaluator" in access.allowed)
    leaked = []
    for method, template in reachable:
        response = _evaluator_request(callers, method, template)
        if GROUND_TRUTH_SENTINEL in response.text:
            leaked.append(f"{method} {template}")
    assert leaked == []
    for template in ("/api/v1/recordings/{recording_id}/bag", "/api/v1/strokes/{stroke_id}/ground-truth"):
        assert site.bearer("evaluator").get(callers.path(template)).status_code == 403

    # The replay: the file decompressed (messages and buffers) and the status answers hold no part of the ground
    # truth: not its outcome (the sentinel), not one of its keys, not the topic it was recorded on; the viser client
    # that plays it (static, the same for every replay) does not hold the sentinel either.
    answers, recording = _built_stroke_replay(callers, stroke)
    markers = [GROUND_TRUTH_SENTINEL, TOPIC_GROUND_TRUTH, "ground_truth", *truth.json()]
    found = {marker for marker in markers if marker.encode() in recording.payload}
    for answer in answers:
        searched = markers if answer.headers["content-type"].startswith("application/json") else markers[:1]
        found |= {f"{marker} in {answer.url.path}" for marker in searched if marker in answer.text}
    assert found == set()


# --- the audit trail ---------------------------------------------------------------------------------------------


def _audit(prepared: Prepared, after: int) -> list[tuple[str, str, str, int | None, dict[str, Any]]]:
    with prepared.database.reading() as session:
        rows = session.execute(
            sa.text("SELECT id, actor, action, target_type, target_id, detail FROM audit_events WHERE id > :after"),
            {"after": after},
        ).all()
    return [
        (actor, action, target, target_id, json.loads(detail) if isinstance(detail, str) else dict(detail))
        for _, actor, action, target, target_id, detail in rows
    ]


def _last_audit_id(prepared: Prepared) -> int:
    return int(prepared.scalar("SELECT coalesce(max(id), 0) FROM audit_events"))


def test_every_publish_rollback_and_role_change_is_audited(
    prepared_sqlite: Prepared, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Through every door — the API, the web pages, the command line, the worker's auto-publish — each publish,
    roll back and change of role leaves one audit event naming who did it and to what; and every version ever
    published has its event. (The audit rows are written by the same calls on both engines; SQLite here)."""
    prepared = prepared_sqlite
    seeded = seed(prepared, tmp_path / "bags", np.random.default_rng(33), n_strokes=3)
    candidate = seeded.candidate_id
    operator_name, admin_name = prepared.crew.usernames["operator"], prepared.crew.usernames["admin"]
    victim = seeded.victim_user_id
    with serve(prepared) as site:
        operator = site.bearer("operator")
        mark = _last_audit_id(prepared)
        assert operator.post(f"/api/v1/primitives/{candidate}/approve").status_code == 200
        assert operator.post(f"/api/v1/primitives/{candidate}/publish").status_code == 200
        assert operator.post(f"/api/v1/primitives/{candidate}/rollback").status_code == 200
        assert site.bearer("admin").patch(f"/api/v1/users/{victim}", json={"role": "operator"}).status_code == 200
        assert _audit(prepared, mark) == [
            (operator_name, "version.approve", "version", candidate, {"version": 2}),
            (operator_name, "version.publish", "version", candidate, _published(prepared, candidate, 1)),
            (operator_name, "version.rollback", "version", 1, _published(prepared, 1, candidate)),
            (admin_name, "user.set_role", "user", victim, {"old": "evaluator", "new": "operator"}),
        ]
        admin = site.browser(admin_name)
        mark = _last_audit_id(prepared)
        form = {"csrf_token": admin.csrf_token}
        assert admin.client.post(f"/operator/versions/{candidate}/publish", data=form).status_code == 303
        assert admin.client.post(f"/operator/versions/{candidate}/rollback", data=form).status_code == 303
        assert admin.client.post(f"/admin/users/{victim}", data={**form, "role": "admin"}).status_code == 303
        assert [(actor, action, target_id) for actor, action, _, target_id, _ in _audit(prepared, mark)] == [
            (admin_name, "version.publish", candidate),
            (admin_name, "version.rollback", 1),
            (admin_name, "user.set_role", victim),
        ]
    monkeypatch.setenv("COURTSIDE_DATA_DIR", str(prepared.data_dir))
    monkeypatch.setenv("COURTSIDE_DATABASE_URL", prepared.database_url)
    monkeypatch.setenv("COURTSIDE_SECRET_KEY", SECRET)
    mark = _last_audit_id(prepared)
    assert cli_main(["primitives", "publish", str(candidate)]) == 0
    assert cli_main(["users", "set-role", "victim", "evaluator"]) == 0
    assert [(actor, action, target_id) for actor, action, _, target_id, _ in _audit(prepared, mark)] == [
        ("system:cli", "version.publish", candidate),
        ("system:cli", "user.set_role", victim),
    ]
    mark = _last_audit_id(prepared)
    with prepared.database.transaction() as session:
        job = request_refinement(
            session, RefineRequest(base_version_id=1), actor=CLI, settings=prepared.settings(auto_publish=True)
        )
        job_id = job.id
    worker = Worker(prepared.database, prepared.settings(auto_publish=True), name="audited")
    while worker.run_once():
        pass
    made = prepared.scalar("SELECT id FROM primitive_versions WHERE job_id = :job", job=job_id)
    assert made is not None, prepared.rows("SELECT id, status, error FROM jobs")
    assert ("system:worker", "version.publish", made) in [
        (a, action, t) for a, action, _, t, _ in _audit(prepared, mark)
    ]
    with prepared.database.reading() as session:
        ever_published = set(
            session.scalars(sa.text("SELECT id FROM primitive_versions WHERE published_at IS NOT NULL"))
        )
        audited = set(
            session.scalars(
                sa.text("SELECT target_id FROM audit_events WHERE action IN ('version.publish', 'version.rollback')")
            )
        )
    assert ever_published <= audited


def _published(prepared: Prepared, version_id: int, replaced: int) -> dict[str, Any]:
    row = prepared.rows("SELECT robot_id, version, checksum FROM primitive_versions WHERE id = :id", id=version_id)[0]
    return {"robot_id": row.robot_id, "version": row.version, "checksum": row.checksum, "replaced_version_id": replaced}
