"""The HTTP API fuzzed from its own OpenAPI document with schemathesis, against a real server process.

``courtside-server serve`` runs on a prepared database (SQLite; under ``make fuzz`` SQLite, then PostgreSQL) holding
real strokes, scores, a candidate version and a job, so generated ids reach real rows. Every operation of
``/openapi.json`` is called with the token of every principal (anonymous, both robots, evaluator, operator, admin).
In the normal run the first principal the route admits (anonymous for a public route) gets schemathesis' positive
cases (valid by the schema) and negative ones (violating it), and every other principal, admitted or refused, one
positive case; the large run (``make fuzz``) gives every principal the route admits positive and negative cases, and
the ones it refuses a few positive cases each. Each answer must be no 5xx, a status the operation documents, the
documented content type and schema, and for every error a problem detail (``application/problem+json``) whose
``status`` is the answer's and whose ``detail`` says something. Failures are collected over the whole run, so one
run reports every defect.

Tokens are issued afresh for each operation and the crew's roles restored after it: the fuzzer may revoke its own
token (``DELETE /me/token``) or demote the admin, and the next operation still starts from the same crew.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import hypothesis
import numpy as np
import pytest
import requests
import schemathesis
import sqlalchemy as sa
from hypothesis import HealthCheck, Phase
from schemathesis import GenerationMode
from schemathesis.checks import (
    content_type_conformance,
    not_a_server_error,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.core.failures import FailureGroup

from server import accounts
from server.audit import CLI
from server.models import User
from tests.hardening.conftest import (
    LARGE_BUDGET,
    PRINCIPALS,
    SECRET,
    Prepared,
    Templates,
    copied_postgres,
    copied_sqlite,
    large_budget,
)
from tests.hardening.processes import ServerProcess
from tests.hardening.roles import ACCESS, Access
from tests.hardening.seed import seed

ALLOWED_EXAMPLES = 4
"""Normal run: positive and (as many) negative cases per operation for the first principal the route admits."""
REFUSED_EXAMPLES = 1
"""Normal run: positive cases per operation for every other principal, admitted or refused."""
LARGE_ALLOWED_EXAMPLES = 200
"""Large run: positive and (as many) negative cases per operation for every principal the route admits."""
LARGE_REFUSED_EXAMPLES = 20
"""Large run: positive cases per operation for every principal the route refuses."""
MAX_WAIT = 0.5
"""Longest ``?wait=`` sent to the robot's long poll, s."""


def problem_details(ctx: Any, response: Any, case: Any) -> bool | None:
    """An error answer is a problem detail with the answer's status and a message for people."""
    if response.status_code < 400:
        return None
    headers = {name.lower(): values for name, values in response.headers.items()}
    content_type = (headers.get("content-type") or [""])[0]
    assert content_type == "application/problem+json", f"error {response.status_code} served as {content_type!r}"
    problem = json.loads(response.content)
    assert problem.get("status") == response.status_code, f"problem status {problem.get('status')!r}"
    detail = problem.get("detail")
    assert isinstance(detail, str) and detail.strip(), f"problem without a detail: {problem}"
    return True


CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_schema_conformance,
    problem_details,
]


@dataclass
class Findings:
    """What the run tried and what failed."""

    requests: int = 0
    failures: dict[str, str] = field(default_factory=dict)

    def add(self, key: str, message: str) -> None:
        self.failures.setdefault(key, message)


class Credentials:
    """Fresh bearer tokens for the crew, and the crew's roles put back after an operation ran."""

    def __init__(self, prepared: Prepared) -> None:
        self.prepared = prepared
        team = prepared.crew.team
        self.user_ids = {"evaluator": team.evaluator_ids[0], "operator": team.operator_id, "admin": team.admin_id}
        with prepared.database.reading() as session:
            self.roles = dict(session.execute(sa.select(User.id, User.role)).all())

    def issue(self) -> dict[str, str | None]:
        tokens: dict[str, str | None] = {"anonymous": None}
        with self.prepared.database.transaction() as session:
            for principal, user_id in self.user_ids.items():
                user = accounts.get_user(session, user_id)
                tokens[principal] = accounts.issue_user_token(session, SECRET, user, name="fuzz", actor=CLI).secret
            for principal, robot_id in (
                ("robot", self.prepared.crew.robot_id),
                ("other_robot", self.prepared.crew.other_robot_id),
            ):
                robot = accounts.get_robot(session, robot_id)
                tokens[principal] = accounts.issue_robot_token(session, SECRET, robot, name="fuzz", actor=CLI).secret
        return tokens

    def restore(self) -> None:
        with self.prepared.database.transaction() as session:
            for user_id, role in self.roles.items():
                session.execute(sa.update(User).where(User.id == user_id).values(role=role, active=True))


def explore(
    operation: Any,
    mode: GenerationMode,
    *,
    base_url: str,
    token: str | None,
    examples: int,
    http: requests.Session,
    findings: Findings,
    label: str,
) -> None:
    headers = {"Authorization": f"Bearer {token}"} if token else {}

    @hypothesis.given(case=operation.as_strategy(generation_mode=mode))
    @hypothesis.settings(
        max_examples=examples,
        deadline=None,
        database=None,
        derandomize=not LARGE_BUDGET,
        phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck),
    )
    def run(case: Any) -> None:
        findings.requests += 1
        wait = (case.query or {}).get("wait")
        if isinstance(wait, int | float) and not isinstance(wait, bool) and wait > MAX_WAIT:
            case.query["wait"] = MAX_WAIT  # a long poll may hold the request for a minute, by design
        response = case.call(base_url=base_url, session=http, headers=headers, timeout=60)
        try:
            case.validate_response(response, checks=CHECKS, headers=headers)
        except FailureGroup as group:
            findings.add(f"{label} [{mode.value}]", f"{group}\n{case.as_curl_command(headers=headers)}")

    try:
        run()
    except hypothesis.errors.Unsatisfiable:
        # An operation without parameters or body has no invalid input to generate.
        if mode is GenerationMode.POSITIVE:
            raise


def examples_for(access: Access, principal: str, *, allowed: int, refused: int, everyone: bool) -> int:
    """How many cases ``principal`` gets on a route: ``allowed`` for the first principal the route admits (for a
    public route: anonymous), or for every admitted one when ``everyone``; ``refused`` for each of the others.
    :func:`fuzz` adds negative cases for a principal whose count is above ``refused``."""
    admitted = [p for p in PRINCIPALS if p in access.allowed]
    if principal not in admitted:
        return refused
    return allowed if everyone or principal == admitted[0] else refused


def fuzz(prepared: Prepared, server: ServerProcess, *, allowed: int, refused: int, everyone: bool) -> Findings:
    schema = schemathesis.openapi.from_url(server.base_url + "/openapi.json")
    credentials = Credentials(prepared)
    findings = Findings()
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 50, [op.label for op in operations]
    with requests.Session() as http:
        for operation in operations:
            access = ACCESS[(operation.method.upper(), operation.path)]
            tokens = credentials.issue()
            for principal in PRINCIPALS:
                examples = examples_for(access, principal, allowed=allowed, refused=refused, everyone=everyone)
                modes = [GenerationMode.POSITIVE]
                if examples > refused:
                    modes.append(GenerationMode.NEGATIVE)
                for mode in modes:
                    explore(
                        operation,
                        mode,
                        base_url=server.base_url,
                        token=tokens[principal],
                        examples=examples,
                        http=http,
                        findings=findings,
                        label=f"{operation.label} as {principal}",
                    )
            credentials.restore()
    return findings


@dataclass
class FuzzSite:
    prepared: Prepared
    server: ServerProcess


def _site(prepared: Prepared, tmp: Path) -> Iterator[FuzzSite]:
    seed(prepared, tmp / "bags", np.random.default_rng(99), n_strokes=3)
    server = ServerProcess(prepared.environment(embedded_worker="false"), tmp / "server.log", worker=False)
    try:
        server.start_and_wait()
        yield FuzzSite(prepared, server)
    finally:
        server.stop()


@pytest.fixture
def sqlite_fuzz_site(tmp_path: Path, hardening_templates: Templates) -> Iterator[FuzzSite]:
    """A server process on SQLite (the normal run's budget has room for one engine)."""
    with copied_sqlite(hardening_templates, tmp_path) as prepared:
        yield from _site(prepared, tmp_path)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def fuzz_site(request: pytest.FixtureRequest, tmp_path: Path, hardening_templates: Templates) -> Iterator[FuzzSite]:
    """A server process on each engine."""
    if request.param == "sqlite":
        with copied_sqlite(hardening_templates, tmp_path) as prepared:
            yield from _site(prepared, tmp_path)
    else:
        admin_url = request.getfixturevalue("postgres_admin_url")
        with copied_postgres(hardening_templates, admin_url, tmp_path) as prepared:
            yield from _site(prepared, tmp_path)


def _report(findings: Findings, server: ServerProcess) -> str:
    failed = server.events("request.failed")
    lines = [f"{len(findings.failures)} failing operation(s) after {findings.requests} requests:"]
    for key, message in sorted(findings.failures.items()):
        reasons = [line.strip() for line in message.splitlines() if line.strip().startswith("- ")]
        curl = next((line.strip() for line in reversed(message.splitlines()) if "curl " in line), "")
        lines.append(f"--- {key}: {'; '.join(reasons)}\n    {curl[:400]}")
    lines += [f"server: {record.get('method')} {record.get('path')}: {record.get('error')}" for record in failed[:20]]
    return "\n".join(lines)


def test_every_operation_answers_every_caller_with_a_documented_status_and_a_problem_for_errors(
    sqlite_fuzz_site: FuzzSite,
) -> None:
    site = sqlite_fuzz_site
    findings = fuzz(site.prepared, site.server, allowed=ALLOWED_EXAMPLES, refused=REFUSED_EXAMPLES, everyone=False)
    assert not findings.failures, _report(findings, site.server)
    assert site.server.events("request.failed") == []
    assert findings.requests > 300


@pytest.mark.fuzz
@large_budget
def test_a_large_fuzz_run_finds_nothing_either(fuzz_site: FuzzSite) -> None:
    """Every admitted principal with the large budget in both generation modes, every refused one with positive
    cases, on each engine."""
    findings = fuzz(
        fuzz_site.prepared,
        fuzz_site.server,
        allowed=LARGE_ALLOWED_EXAMPLES,
        refused=LARGE_REFUSED_EXAMPLES,
        everyone=True,
    )
    assert not findings.failures, _report(findings, fuzz_site.server)
    assert fuzz_site.server.events("request.failed") == []
