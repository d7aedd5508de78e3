"""Who may do what: no credentials get nothing but the login, and every role stops at its boundary."""

from __future__ import annotations

import re
from collections.abc import Iterator
from datetime import timedelta

import pytest
import sqlalchemy as sa
import uvicorn
from fastapi.testclient import TestClient

from server import accounts
from server.audit import CLI
from server.auth import token_digest
from server.cli import serve_options
from server.models import ApiToken
from server.web.limits import LoginLimiter
from tests.server.conftest import SECRET, Stack

PUBLIC = {("post", "/api/v1/auth/tokens")}


def _routes(stack: Stack) -> list[tuple[str, str]]:
    schema = stack.anonymous.get("/openapi.json").json()
    return sorted(
        (method, re.sub(r"\{[^}]+\}", "1", path))
        for path, operations in schema["paths"].items()
        if path.startswith("/api/v1")
        for method in operations
    )


def test_without_credentials_every_api_route_but_the_login_answers_401(api: Stack) -> None:
    routes = _routes(api)
    assert len(routes) > 30
    for method, path in routes:
        if (method, path) in PUBLIC:
            continue
        response = api.anonymous.request(method, path)
        assert response.status_code == 401, (method, path, response.text)
        assert response.headers["content-type"] == "application/problem+json"
        assert response.headers["www-authenticate"].startswith("Bearer")


def test_a_garbled_or_unknown_token_is_401_with_a_reason(api: Stack) -> None:
    bad_scheme = api.anonymous.get("/api/v1/me", headers={"Authorization": "Basic abc"})
    assert bad_scheme.status_code == 401
    assert bad_scheme.json()["detail"] == "the Authorization header must be 'Bearer <token>'"
    unknown = api.anonymous.get("/api/v1/me", headers={"Authorization": "Bearer cs_not-a-token"})
    assert unknown.status_code == 401
    assert unknown.json()["detail"] == "the token is unknown, revoked or expired, or its owner is deactivated"


# (method, path, body, roles that may pass the role check)
BOUNDARIES = [
    ("post", "/api/v1/recordings", None, {"robot"}),
    ("get", "/api/v1/robots/me/primitive", None, {"robot"}),
    ("get", "/api/v1/queue/next", None, {"evaluator", "operator", "admin"}),
    ("put", "/api/v1/strokes/999999/score", {"score": 1}, {"evaluator", "operator", "admin"}),
    ("get", "/api/v1/strokes/999999", None, {"evaluator", "operator", "admin"}),
    ("get", "/api/v1/me/progress", None, {"evaluator", "operator", "admin"}),
    ("get", "/api/v1/strokes", None, {"operator", "admin"}),
    ("get", "/api/v1/strokes/999999/ground-truth", None, {"operator", "admin"}),
    ("post", "/api/v1/jobs/refine", {"base_version_id": 999999}, {"operator", "admin"}),
    ("get", "/api/v1/jobs", None, {"operator", "admin"}),
    ("post", "/api/v1/primitives/999999/publish", None, {"operator", "admin"}),
    ("post", "/api/v1/primitives/999999/rollback", None, {"operator", "admin"}),
    ("get", "/api/v1/recordings/999999/bag", None, {"operator", "admin"}),
    ("post", "/api/v1/users", {"username": "x", "password": "password123"}, {"admin"}),
    ("get", "/api/v1/users", None, {"admin"}),
    ("post", "/api/v1/robots", {"name": "x"}, {"admin"}),
    ("post", "/api/v1/robots/999999/tokens", {"name": "x"}, {"admin"}),
    ("get", "/api/v1/audit", None, {"admin"}),
]


@pytest.mark.parametrize(
    ("method", "path", "body", "allowed"), BOUNDARIES, ids=[f"{m} {p}" for m, p, _, _ in BOUNDARIES]
)
def test_role_boundaries(stack: Stack, method: str, path: str, body: dict | None, allowed: set[str]) -> None:
    api = stack
    callers = {
        "robot": api.robot,
        "evaluator": api.evaluator(),
        "operator": api.operator,
        "admin": api.admin,
    }
    for role, client in callers.items():
        response = client.request(method, path, json=body)
        if role in allowed:
            assert response.status_code not in (401, 403), (role, response.text)
        else:
            assert response.status_code == 403, (role, response.text)
            assert response.headers["content-type"] == "application/problem+json"


def test_messages_of_refusals_say_what_is_needed(api: Stack) -> None:
    robot_scores = api.robot.put("/api/v1/strokes/1/score", json={"score": 1})
    assert robot_scores.json()["detail"] == "robot tokens cannot do this; it needs a user with the evaluator role"
    evaluator_refines = api.evaluator().post("/api/v1/jobs/refine", json={"base_version_id": 1})
    assert evaluator_refines.json()["detail"] == "this needs the operator role; wam1-evaluator0 is evaluator"
    user_uploads = api.operator.post("/api/v1/recordings", content=b"x")
    assert user_uploads.json()["detail"] == "this needs a robot's token"


def test_login_issues_a_working_expiring_token(api: Stack) -> None:
    response = api.anonymous.post("/api/v1/auth/tokens", json={"username": "wam1-operator", "password": "password123"})
    assert response.status_code == 201
    issued = response.json()
    assert issued["token"].startswith("cs_") and issued["expires_at"] is not None
    me = api.anonymous.get("/api/v1/me", headers={"Authorization": f"Bearer {issued['token']}"})
    assert me.json() == {"kind": "user", "id": api.team.operator_id, "name": "wam1-operator", "role": "operator"}


def test_login_with_a_wrong_password_or_unknown_user_is_401(api: Stack) -> None:
    for body in ({"username": "wam1-operator", "password": "wrong-password"}, {"username": "nobody", "password": "x"}):
        response = api.anonymous.post("/api/v1/auth/tokens", json=body)
        assert response.status_code == 401
        assert response.json()["detail"] == "wrong username or password, or the account is deactivated"


def test_tokens_are_stored_only_as_keyed_hashes(api: Stack) -> None:
    with api.database.reading() as session:
        stored = set(session.scalars(sa.select(ApiToken.token_hash)))
    assert token_digest(SECRET, api.team.operator_token) in stored
    assert api.team.operator_token not in stored
    assert all(len(value) == 64 for value in stored)


def test_revoked_expired_and_deactivated_credentials_stop_working(api: Stack) -> None:
    with api.database.transaction() as session:
        user = accounts.create_user(session, username="temp-user", password="password123", role="evaluator", actor=CLI)
        revoked = accounts.issue_user_token(session, SECRET, user, name="a", actor=CLI)
        expired = accounts.issue_user_token(session, SECRET, user, name="b", actor=CLI, expires_in=timedelta(0))
        kept = accounts.issue_user_token(session, SECRET, user, name="c", actor=CLI)
        user_id = user.id
    me = "/api/v1/me"
    assert api.client(revoked.secret).get(me).status_code == 200
    assert api.admin.delete(f"/api/v1/tokens/{revoked.row.id}").status_code == 204
    assert api.client(revoked.secret).get(me).status_code == 401
    assert api.client(expired.secret).get(me).status_code == 401
    assert api.client(kept.secret).get(me).status_code == 200
    assert api.admin.patch(f"/api/v1/users/{user_id}", json={"active": False}).status_code == 200
    assert api.client(kept.secret).get(me).status_code == 401
    logout = api.admin.post(f"/api/v1/users/{user_id}/tokens", json={"name": "d"}).json()["token"]
    assert api.admin.patch(f"/api/v1/users/{user_id}", json={"active": True}).status_code == 200
    assert api.client(logout).delete("/api/v1/me/token").status_code == 204
    assert api.client(logout).get(me).status_code == 401


def test_admin_manages_users_and_every_change_is_audited(api: Stack) -> None:
    created = api.admin.post("/api/v1/users", json={"username": "carol", "password": "password123"})
    assert created.status_code == 201 and created.json()["role"] == "evaluator"
    carol = created.json()["id"]
    assert api.admin.post("/api/v1/users", json={"username": "carol", "password": "password123"}).status_code == 409
    assert api.admin.patch(f"/api/v1/users/{carol}", json={"role": "operator"}).json()["role"] == "operator"
    events = api.admin.get("/api/v1/audit", params={"target_type": "user", "target_id": carol}).json()["items"]
    assert [(e["action"], e["actor"]) for e in events] == [
        ("user.set_role", "wam1-admin"),
        ("user.create", "wam1-admin"),
    ]
    assert events[0]["detail"] == {"old": "evaluator", "new": "operator"}


def test_a_robot_token_is_bound_to_its_robot(api: Stack) -> None:
    robot = api.admin.post("/api/v1/robots", json={"name": "wam2"}).json()
    token = api.admin.post(f"/api/v1/robots/{robot['id']}/tokens", json={"name": "main"}).json()
    me = api.client(token["token"]).get("/api/v1/me").json()
    assert me == {"kind": "robot", "id": robot["id"], "name": "wam2", "role": None}
    listed = api.admin.get(f"/api/v1/robots/{robot['id']}/tokens").json()
    assert [t["name"] for t in listed] == ["main"] and "token" not in listed[0]


def test_a_robot_with_an_unusable_urdf_is_refused(api: Stack) -> None:
    response = api.admin.post("/api/v1/robots", json={"name": "broken", "urdf": "<robot name='x'/>"})
    assert response.status_code == 422
    assert response.json()["detail"].startswith("the robot's URDF is not usable:")


@pytest.fixture
def limiter(api: Stack) -> Iterator[LoginLimiter]:
    """A fresh login limiter for the app, the module's own put back afterwards."""
    kept = api.app.state.login_limiter
    api.app.state.login_limiter = fresh = LoginLimiter()
    try:
        yield fresh
    finally:
        api.app.state.login_limiter = kept


def _served_as_by_serve(stack: Stack, trusted_proxies: str = "") -> TestClient:
    """The stack's app wrapped as ``courtside-server serve`` has uvicorn wrap it, called from 127.0.0.1."""
    settings = stack.settings.model_copy(update={"trusted_proxies": trusted_proxies})
    config = uvicorn.Config(stack.app, **serve_options(settings, host="127.0.0.1", port=0))
    config.load()
    return TestClient(config.loaded_app, base_url="http://127.0.0.1", client=("127.0.0.1", 50000))


def test_forwarded_headers_are_trusted_only_from_the_configured_proxies(api: Stack) -> None:
    options = serve_options(api.settings, host="127.0.0.1", port=8000)
    assert options["proxy_headers"] is False and options["forwarded_allow_ips"] == []
    proxied = api.settings.model_copy(update={"trusted_proxies": "10.0.0.7, 10.1.0.0/16"})
    options = serve_options(proxied, host="127.0.0.1", port=8000)
    assert options["proxy_headers"] is True and options["forwarded_allow_ips"] == ["10.0.0.7", "10.1.0.0/16"]


def test_rotating_x_forwarded_for_does_not_reset_the_lockout(api: Stack, limiter: LoginLimiter) -> None:
    client = _served_as_by_serve(api)
    body = {"username": "rotated-xff", "password": "wrong-password"}
    statuses = [
        client.post("/api/v1/auth/tokens", json=body, headers={"X-Forwarded-For": f"203.0.113.{i}"}).status_code
        for i in range(1, 9)
    ]
    assert statuses == [401] * 5 + [429] * 3


def test_failures_from_many_addresses_still_lock_the_username(api: Stack, limiter: LoginLimiter) -> None:
    client = _served_as_by_serve(api, trusted_proxies="127.0.0.1")  # each X-Forwarded-For is a new client address
    username = api.team.usernames["evaluator2"]
    body = {"username": username, "password": "wrong-password"}

    def attempt(address: str, json: dict[str, str] = body) -> int:
        return client.post("/api/v1/auth/tokens", json=json, headers={"X-Forwarded-For": address}).status_code

    assert [attempt(f"198.51.100.{i}") for i in range(limiter.max_failures_per_username)] == [401] * (
        limiter.max_failures_per_username
    )
    locked = client.post(
        "/api/v1/auth/tokens",
        json={"username": username, "password": "password123"},
        headers={"X-Forwarded-For": "192.0.2.1"},
    )
    assert locked.status_code == 429 and int(locked.headers["retry-after"]) > 0
    unknown = {"username": "nobody-at-all", "password": "wrong-password"}
    assert [attempt(f"198.51.100.{i}", unknown) for i in range(limiter.max_failures_per_username + 1)][-1] == 429
    hidden = client.post("/api/v1/auth/tokens", json=unknown, headers={"X-Forwarded-For": "192.0.2.2"}).json()
    assert locked.json()["detail"] == hidden["detail"].replace("nobody-at-all", username)
    assert "from your address" not in locked.json()["detail"]
    assert attempt("192.0.2.3", {"username": "wam1-operator", "password": "password123"}) == 201, "others sign in"


def test_the_last_admin_can_be_neither_demoted_nor_deactivated(api: Stack) -> None:
    admin = api.team.admin_id
    for change in ({"role": "operator"}, {"role": "evaluator", "active": True}, {"active": False}):
        response = api.admin.patch(f"/api/v1/users/{admin}", json=change)
        assert response.status_code == 422, (change, response.text)
        assert response.headers["content-type"] == "application/problem+json"
        assert response.json()["detail"] == "wam1-admin is the last active admin; make another user an admin first"
    assert api.admin.get("/api/v1/me").json()["role"] == "admin"
    assert api.admin.get(f"/api/v1/users/{admin}").json()["active"] is True
    events = api.admin.get("/api/v1/audit", params={"target_type": "user", "target_id": admin}).json()["items"]
    assert events == [], "a refused change leaves no audit event"


def test_an_admin_may_step_down_once_another_admin_exists(api: Stack) -> None:
    created = api.admin.post("/api/v1/users", json={"username": "second-admin", "password": "password123"})
    second = created.json()["id"]
    try:
        assert api.admin.patch(f"/api/v1/users/{second}", json={"role": "admin"}).status_code == 200
        assert api.admin.patch(f"/api/v1/users/{second}", json={"active": False}).status_code == 200
        refused = api.admin.patch(f"/api/v1/users/{api.team.admin_id}", json={"role": "operator"})
        assert refused.status_code == 422, "a deactivated admin does not count"
        assert api.admin.patch(f"/api/v1/users/{second}", json={"active": True}).status_code == 200
        token = api.admin.post(f"/api/v1/users/{second}/tokens", json={"name": "t"}).json()["token"]
        demoted = api.client(token).patch(f"/api/v1/users/{api.team.admin_id}", json={"role": "operator"})
        assert demoted.status_code == 200 and demoted.json()["role"] == "operator"
        back = api.client(token).patch(f"/api/v1/users/{api.team.admin_id}", json={"role": "admin"})
        assert back.status_code == 200
        assert api.admin.patch(f"/api/v1/users/{second}", json={"role": "evaluator"}).status_code == 200
    finally:
        with api.database.transaction() as session:
            session.execute(
                sa.text("UPDATE users SET role = 'admin', active = :t WHERE id = :i"),
                {"t": True, "i": api.team.admin_id},
            )
            session.execute(
                sa.text("UPDATE users SET role = 'evaluator', active = :f WHERE id = :i"), {"f": False, "i": second}
            )
