"""Data for the hardening tests: real recordings ingested, scores, a candidate version, a job, a victim account.

Everything goes through the server's own services in process (:func:`server.ingest.ingest_upload`,
:func:`server.feedback.set_score`, :func:`server.refine.request_refinement`, :mod:`server.accounts`), so what the
tests then ask over HTTP is what a real deployment would hold. The recordings are the web UI's strokes with a ball
(:func:`tests.webui.recordings.write_stroke_bag`), whose ground truth carries
:data:`tests.webui.recordings.GROUND_TRUTH_SENTINEL`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from courtside.schemas import RefineRequest
from server import feedback, versions
from server.audit import CLI
from server.blobs import BlobStore
from server.ingest import ingest_upload
from server.refine import request_refinement
from tests.factories import create_user, shared_primitive
from tests.hardening.conftest import SECRET, Prepared
from tests.server.factories import model
from tests.webui.recordings import write_stroke_bag

SCORES = (2.0, 0.5, 1.0, 0.25, 0.0)


@dataclass(frozen=True)
class Seeded:
    """Ids of what :func:`seed` stored."""

    stroke_ids: list[int]
    recording_ids: list[int]
    candidate_id: int
    job_id: int
    victim_user_id: int
    victim_token_id: int


def ingest_bag(prepared: Prepared, bag: Path, *, robot_id: int | None = None) -> tuple[int, int]:
    """Ingest ``bag`` as ``robot_id`` (wam1 by default) the way an upload is; returns (recording id, stroke id)."""
    settings = prepared.settings()
    blobs = BlobStore(settings.blob_dir, settings.staging_dir)
    staged = blobs.stage_file(bag, settings.max_upload_bytes)
    result = ingest_upload(prepared.database, blobs, staged, robot_id=robot_id or prepared.crew.robot_id)
    return result.recording_id, result.stroke_id


def stroke_bags(prepared: Prepared, directory: Path, rng: np.random.Generator, n: int) -> list[Path]:
    """``n`` recordings of strokes executed with the base version (ground truth with the sentinel)."""
    return [
        write_stroke_bag(directory, rng, version_id=prepared.base_version_id, checksum=prepared.base_checksum)
        for _ in range(n)
    ]


def seed(prepared: Prepared, directory: Path, rng: np.random.Generator, *, n_strokes: int = 3) -> Seeded:
    """Ingest ``n_strokes`` recordings, score them (evaluator 0, and evaluator 1 the first), store a candidate
    version, enqueue a refinement job, and add a user and a token that tests may deactivate and revoke."""
    ids = [ingest_bag(prepared, bag) for bag in stroke_bags(prepared, directory, rng, n_strokes)]
    team = prepared.crew.team
    settings = prepared.settings()
    for index, (_, stroke_id) in enumerate(ids):
        with prepared.database.new_session(write=True) as session:
            feedback.set_score(session, stroke_id, team.evaluator_ids[0], score=SCORES[index % len(SCORES)], comment="")
    with prepared.database.new_session(write=True) as session:
        feedback.set_score(session, ids[0][1], team.evaluator_ids[1], score=1.0, comment="second opinion")
    primitive = shared_primitive()
    with prepared.database.transaction() as session:
        candidate = versions.create_version(
            session,
            robot_id=prepared.crew.robot_id,
            primitive=primitive,
            source="import",
            safety=versions.safety_report(primitive, model()),
            actor=CLI,
            parent_id=prepared.base_version_id,
        )
        job = request_refinement(
            session, RefineRequest(base_version_id=prepared.base_version_id), actor=CLI, settings=settings
        )
        victim, token = create_user(session, SECRET, "victim", "evaluator", token_name="victim")
        seeded = Seeded(
            stroke_ids=[stroke for _, stroke in ids],
            recording_ids=[recording for recording, _ in ids],
            candidate_id=candidate.id,
            job_id=job.id,
            victim_user_id=victim.id,
            victim_token_id=token.row.id,
        )
    return seeded
