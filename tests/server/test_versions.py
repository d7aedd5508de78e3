"""Primitive versions: the robot's pull (ETag, 304, long poll) and the approve / publish / roll back / retire cycle."""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import pytest

from courtside.primitive import StrokePrimitive
from courtside.promp.document import seal
from server import versions
from server.audit import CLI
from server.errors import InvalidRequestError
from tests.factories import shared_primitive
from tests.server.conftest import Stack
from tests.server.factories import base_primitive, model


def _candidate(api: Stack, primitive: StrokePrimitive, parent_id: int | None = None) -> int:
    with api.database.transaction() as session:
        version = versions.create_version(
            session,
            robot_id=api.team.robot_id,
            primitive=primitive,
            source="import",
            safety=versions.safety_report(primitive, model()),
            actor=CLI,
            parent_id=parent_id,
        )
        return version.id


@pytest.fixture(scope="module")
def other_primitive() -> StrokePrimitive:
    return base_primitive(np.random.default_rng(777))


@pytest.fixture(scope="module")
def unsafe_primitive() -> StrokePrimitive:
    primitive = shared_primitive()
    # Three times the duration's speed: the mean velocity passes the WAM's limits.
    return StrokePrimitive(primitive.promp, primitive.duration / 3, primitive.hit_phase, primitive.joint_names)


def test_a_robot_without_a_published_version_gets_404(api: Stack) -> None:
    response = api.robot.get("/api/v1/robots/me/primitive")
    assert response.status_code == 404
    assert response.json()["detail"] == "no primitive version is published for robot 'wam1'"


def test_the_robot_pulls_its_version_with_an_etag_and_gets_304_when_unchanged(api: Stack) -> None:
    version_id, checksum = api.publish_base()
    response = api.robot.get("/api/v1/robots/me/primitive")
    assert response.status_code == 200
    assert response.headers["etag"] == f'"{checksum}"'
    body = response.json()
    assert (body["id"], body["version"], body["checksum"], body["parent_id"]) == (version_id, 1, checksum, None)
    pulled = StrokePrimitive.from_document(body["parameters"])
    assert pulled.checksum == checksum == shared_primitive().checksum
    unchanged = api.robot.get("/api/v1/robots/me/primitive", headers={"If-None-Match": response.headers["etag"]})
    assert unchanged.status_code == 304 and unchanged.content == b""
    assert unchanged.headers["etag"] == response.headers["etag"]
    stale = api.robot.get("/api/v1/robots/me/primitive", headers={"If-None-Match": '"0000", W/"1111"'})
    assert stale.status_code == 200


def test_a_long_poll_returns_as_soon_as_another_version_is_published(
    api: Stack, other_primitive: StrokePrimitive
) -> None:
    _, checksum = api.publish_base()
    newer = _candidate(api, other_primitive)

    def publish_later() -> None:
        time.sleep(0.6)
        with api.database.transaction() as session:
            versions.publish(session, newer, actor=CLI, require_approval=False)

    thread = threading.Thread(target=publish_later)
    started = time.monotonic()
    thread.start()
    response = api.robot.get(
        "/api/v1/robots/me/primitive", params={"wait": 20}, headers={"If-None-Match": f'"{checksum}"'}
    )
    waited = time.monotonic() - started
    thread.join()
    assert response.status_code == 200
    assert response.json()["id"] == newer and response.headers["etag"] == f'"{other_primitive.checksum}"'
    assert 0.5 < waited < 15


def test_a_long_poll_without_a_change_ends_with_304(api: Stack) -> None:
    _, checksum = api.publish_base()
    response = api.robot.get(
        "/api/v1/robots/me/primitive", params={"wait": 0.5}, headers={"If-None-Match": f'"{checksum}"'}
    )
    assert response.status_code == 304


def test_publishing_needs_approval_and_retires_the_previous_version(
    api: Stack, other_primitive: StrokePrimitive
) -> None:
    base_id, _ = api.publish_base()
    candidate = _candidate(api, other_primitive, parent_id=base_id)
    refused = api.operator.post(f"/api/v1/primitives/{candidate}/publish")
    assert refused.status_code == 409
    assert refused.json()["detail"] == "version 2 is not approved; approve it before publishing"
    approved = api.operator.post(f"/api/v1/primitives/{candidate}/approve").json()
    assert approved["approved_at"] is not None and approved["status"] == "candidate"
    published = api.operator.post(f"/api/v1/primitives/{candidate}/publish").json()
    assert (published["status"], published["version"], published["parent_id"]) == ("published", 2, base_id)
    assert api.operator.get(f"/api/v1/primitives/{base_id}").json()["status"] == "retired"
    assert api.robot.get("/api/v1/robots/me/primitive").json()["id"] == candidate
    listed = api.operator.get("/api/v1/primitives", params={"robot_id": api.team.robot_id}).json()["items"]
    assert [(v["version"], v["status"], v["safety_ok"]) for v in listed] == [
        (2, "published", True),
        (1, "retired", True),
    ]
    assert "parameters" not in listed[0]


def test_rolling_back_publishes_the_parent_again(api: Stack, other_primitive: StrokePrimitive) -> None:
    base_id, base_checksum = api.publish_base()
    candidate = _candidate(api, other_primitive, parent_id=base_id)
    api.operator.post(f"/api/v1/primitives/{candidate}/approve")
    api.operator.post(f"/api/v1/primitives/{candidate}/publish")
    rolled = api.operator.post(f"/api/v1/primitives/{candidate}/rollback")
    assert rolled.status_code == 200 and rolled.json()["id"] == base_id and rolled.json()["status"] == "published"
    assert api.operator.get(f"/api/v1/primitives/{candidate}").json()["status"] == "retired"
    assert api.robot.get("/api/v1/robots/me/primitive").headers["etag"] == f'"{base_checksum}"'
    again = api.operator.post(f"/api/v1/primitives/{candidate}/rollback")
    assert again.status_code == 409
    assert again.json()["detail"] == "version 2 is retired; only the published version rolls back"
    no_parent = api.operator.post(f"/api/v1/primitives/{base_id}/rollback")
    assert no_parent.json()["detail"] == "version 1 has no parent to roll back to"


def test_every_life_cycle_action_is_audited_with_its_actor(api: Stack, other_primitive: StrokePrimitive) -> None:
    base_id, _ = api.publish_base()
    candidate = _candidate(api, other_primitive, parent_id=base_id)
    for action in ("approve", "publish", "rollback"):
        assert api.operator.post(f"/api/v1/primitives/{candidate}/{action}").status_code == 200
    assert api.operator.post(f"/api/v1/primitives/{base_id}/retire").json()["status"] == "retired"
    events = api.admin.get("/api/v1/audit", params={"target_type": "version"}).json()["items"]
    actions = [(e["action"], e["target_id"], e["actor"]) for e in reversed(events)]
    assert actions == [
        ("version.create", base_id, "system:cli"),
        ("version.publish", base_id, "system:cli"),
        ("version.create", candidate, "system:cli"),
        ("version.approve", candidate, "wam1-operator"),
        ("version.publish", candidate, "wam1-operator"),
        ("version.rollback", base_id, "wam1-operator"),
        ("version.retire", base_id, "wam1-operator"),
    ]
    assert api.robot.get("/api/v1/robots/me/primitive").status_code == 404


def test_a_version_that_fails_the_safety_gate_is_never_approved_or_published(
    api: Stack, unsafe_primitive: StrokePrimitive
) -> None:
    unsafe = _candidate(api, unsafe_primitive)
    detail = api.operator.get(f"/api/v1/primitives/{unsafe}").json()
    assert detail["safety_ok"] is False and detail["safety"]["violations"]
    assert {v["quantity"] for v in detail["safety"]["violations"]} == {"velocity"}
    for action in ("approve", "publish"):
        response = api.operator.post(f"/api/v1/primitives/{unsafe}/{action}")
        assert response.status_code == 409
        assert response.json()["detail"].startswith("version 1 failed the safety gate and cannot be")
    with api.database.transaction() as session, pytest.raises(Exception, match="failed the safety gate"):
        versions.publish(session, unsafe, actor=CLI, require_approval=False)


def test_importing_a_document_through_the_api(api: Stack, other_primitive: StrokePrimitive) -> None:
    created = api.operator.post(
        "/api/v1/primitives",
        json={"robot_id": api.team.robot_id, "parameters": other_primitive.to_document(), "note": "from the lab"},
    )
    assert created.status_code == 201
    body = created.json()
    assert (body["version"], body["source"], body["status"], body["note"]) == (1, "import", "candidate", "from the lab")
    assert body["checksum"] == other_primitive.checksum and body["safety_ok"] is True
    tampered = other_primitive.to_document()
    tampered["duration"] = tampered["duration"] + 0.1
    refused = api.operator.post("/api/v1/primitives", json={"robot_id": api.team.robot_id, "parameters": tampered})
    assert refused.status_code == 422
    assert refused.json()["detail"].startswith("not a valid stroke primitive:")
    assert "checksum" in refused.json()["detail"]


def _resealed(primitive: StrokePrimitive, promp_changes: dict[str, Any], **changes: Any) -> dict[str, Any]:
    """The primitive's document with fields changed and both checksums (ProMP and primitive) made right again.

    ``promp_changes`` sets every entry of a ProMP list (``weight_mean``, ``basis.widths``…) to one number."""
    document = primitive.to_document()
    promp = {key: value for key, value in document["promp"].items() if key != "checksum"}
    for key, value in promp_changes.items():
        if key.startswith("basis."):
            name = key.removeprefix("basis.")
            promp["basis"] = {**promp["basis"], name: [value] * len(promp["basis"][name])}
        else:
            promp[key] = [value] * len(promp[key])
    content = {key: value for key, value in document.items() if key != "checksum"}
    content.update(changes, promp=seal(promp))
    return seal(content)


@pytest.mark.parametrize(
    ("promp_changes", "changes", "field"),
    [
        ({}, {"duration": 1e200}, "duration"),
        ({}, {"duration": 1e100}, "duration"),
        ({}, {"duration": 1e-3}, "duration"),
        ({}, {"hit_phase": 1e-300}, "hit_phase"),
        ({}, {"hit_phase": 0.999}, "hit_phase"),
        ({"basis.widths": 1e300}, {}, "widths"),
        ({"basis.widths": 1e-300}, {}, "widths"),
        ({"basis.centers": 1e10}, {}, "centers"),
        ({"weight_mean": 1e10}, {}, "weight_mean"),
    ],
)
def test_a_document_outside_what_a_stroke_can_be_is_refused_naming_the_field(
    api: Stack, other_primitive: StrokePrimitive, promp_changes: dict[str, Any], changes: dict[str, Any], field: str
) -> None:
    document = _resealed(other_primitive, promp_changes, **changes)
    refused = api.operator.post("/api/v1/primitives", json={"robot_id": api.team.robot_id, "parameters": document})
    assert refused.status_code == 422, refused.json().get("detail")
    detail = refused.json()["detail"]
    assert detail.startswith("not a valid stroke primitive:") and field in detail
    assert "checksum" not in detail
    assert api.count("primitive_versions") == 0


def test_a_document_at_the_bounds_still_loads(api: Stack, other_primitive: StrokePrimitive) -> None:
    document = _resealed(other_primitive, {}, duration=10.0, hit_phase=0.95)
    created = api.operator.post("/api/v1/primitives", json={"robot_id": api.team.robot_id, "parameters": document})
    assert created.status_code == 201, created.json().get("detail")


def test_a_primitive_outside_the_document_bounds_is_never_stored(api: Stack, other_primitive: StrokePrimitive) -> None:
    """A version is stored only if its document loads again (a refinement's candidate is built in code)."""
    slow = StrokePrimitive(other_primitive.promp, 20.0, other_primitive.hit_phase, other_primitive.joint_names)
    with pytest.raises(InvalidRequestError, match=r"duration must lie in \[0.05, 10\] s, got 20.0"):
        _candidate(api, slow)
    assert api.count("primitive_versions") == 0


def test_version_numbers_count_per_robot(api: Stack, other_primitive: StrokePrimitive) -> None:
    first = _candidate(api, other_primitive)
    second = _candidate(api, shared_primitive(), parent_id=first)
    numbers = [api.operator.get(f"/api/v1/primitives/{v}").json()["version"] for v in (first, second)]
    assert numbers == [1, 2]
