"""The whole app (API, pages, replays) served by uvicorn in a thread on a prepared database, and its callers.

Callers are real HTTP clients: bearer tokens for the API, and browser sessions signed in through the real sign-in
form (``GET /login`` for the form's double-submit token, ``POST /login``), whose cookie and CSRF token the tests
then use as a browser would.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import httpx

from server import accounts
from server.app import create_app
from server.audit import Actor
from server.web.session import SESSION_COOKIE, SESSION_TOKEN_NAME, csrf_token_for
from tests.factories import PASSWORD
from tests.hardening.conftest import SECRET, Prepared
from tests.server.conftest import LiveServer

LOGIN_TOKEN = re.compile(r'name="login_token" value="([^"]+)"')
CSRF_META = re.compile(r'<meta name="csrf-token" content="([^"]*)">')


@dataclass
class Browser:
    """A signed-in browser: its cookie jar (in ``client``) and its session's CSRF token."""

    client: httpx.Client
    csrf_token: str
    sign_in_response: httpx.Response


@dataclass
class Site:
    prepared: Prepared
    app: Any
    base_url: str
    _clients: list[httpx.Client] = field(default_factory=list)
    _bearers: dict[str | None, httpx.Client] = field(default_factory=dict)

    def client(self, token: str | None = None, **kwargs: Any) -> httpx.Client:
        """A new client (its own cookie jar) sending ``token`` as its bearer token, if one is given."""
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        client = httpx.Client(base_url=self.base_url, headers=headers, timeout=60, follow_redirects=False, **kwargs)
        self._clients.append(client)
        return client

    def bearer_client(self, token: str | None) -> httpx.Client:
        """The client of ``token`` (one per token, kept open: creating a client costs milliseconds)."""
        if token not in self._bearers:
            self._bearers[token] = self.client(token)
        return self._bearers[token]

    def bearer(self, principal: str) -> httpx.Client:
        """A client sending ``principal``'s bearer token (none for ``anonymous``)."""
        return self.bearer_client(self.prepared.crew.token(principal))

    def sign_in(self, username: str, password: str = PASSWORD, *, next_url: str = "") -> httpx.Response:
        """Post the sign-in form from a fresh browser; returns the answer (303 on success)."""
        client = self.client()
        return self._post_login(client, username, password, next_url)

    @staticmethod
    def _post_login(client: httpx.Client, username: str, password: str, next_url: str) -> httpx.Response:
        form = client.get("/login")
        match = LOGIN_TOKEN.search(form.text)
        assert match is not None, form.text[:500]
        return client.post(
            "/login", data={"username": username, "password": password, "login_token": match.group(1), "next": next_url}
        )

    def browser(self, username: str, password: str = PASSWORD) -> Browser:
        """A browser signed in as ``username``, with its session's CSRF token (from a page's meta tag)."""
        client = self.client()
        response = self._post_login(client, username, password, "")
        assert response.status_code == 303, response.text[:500]
        page = client.get("/", follow_redirects=True)
        match = CSRF_META.search(page.text)
        assert match is not None and match.group(1), page.text[:500]
        return Browser(client, match.group(1), response)

    def session_browser(self, user_id: int) -> Browser:
        """A browser with a new session of ``user_id``, made the way the sign-in makes one but without the password
        check (argon2 costs a fifth of a second a time)."""
        with self.prepared.database.transaction() as session:
            user = accounts.get_user(session, user_id)
            issued = accounts.issue_user_token(
                session, SECRET, user, name=SESSION_TOKEN_NAME, actor=Actor(user.username, user_id=user.id)
            )
        client = self.client(cookies={SESSION_COOKIE: issued.secret})
        return Browser(client, csrf_token_for(SECRET, issued.secret), httpx.Response(200))

    def close(self) -> None:
        for client in self._clients:
            client.close()


@contextmanager
def serve(prepared: Prepared, **settings: Any) -> Iterator[Site]:
    """Serve the full app (the web UI installed) on ``prepared`` for the block."""
    app = create_app(prepared.settings(**settings), database=prepared.database)
    server = LiveServer(app)
    site = Site(prepared, app, server.start())
    try:
        yield site
    finally:
        site.close()
        server.stop()
