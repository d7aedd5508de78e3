"""Content-addressed storage of the raw recordings under the data directory.

A blob lives at ``blobs/sha256/<first two hex digits>/<the other 62>``. Uploads are staged in ``tmp/`` while
they are hashed, then fsynced and renamed into place atomically, so a blob path either does not exist or holds
exactly the bytes its name says. Nothing is ever overwritten: the same bytes uploaded twice are one blob.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from server.errors import ProblemError

CHUNK_BYTES = 1024 * 1024
STAGED_NAME = re.compile(r"upload-[0-9a-f]{32}\.part")
"""The name of a staging file (see :class:`Stager`); nothing else in the staging directory is touched."""
STALE_STAGED_SECONDS = 600.0
"""A staging file not written to for this long belongs to no live upload: an upload being received is written to
as its chunks arrive and is ingested (then moved or removed) within seconds of its last chunk. Younger files may be
another process's upload in progress (a second server on the same data directory, the CLI's import)."""


class UploadTooLargeError(ProblemError):
    def __init__(self, limit: int) -> None:
        super().__init__(413, f"the upload exceeds the limit of {limit} bytes", kind="upload-too-large")


@dataclass
class StagedUpload:
    """An upload written to the staging directory: its path, size and sha256 (hex)."""

    path: Path
    size: int
    sha256: str

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)


class Stager:
    """Writes an upload chunk by chunk into a staging file, hashing it and enforcing the size limit."""

    def __init__(self, staging_dir: Path, limit: int) -> None:
        staging_dir.mkdir(parents=True, exist_ok=True)
        self.path = staging_dir / f"upload-{uuid.uuid4().hex}.part"  # matches STAGED_NAME
        self.limit = limit
        self.size = 0
        self._hash = hashlib.sha256()
        self._file = self.path.open("xb")

    def write(self, chunk: bytes) -> None:
        """Append ``chunk``. Raises :class:`UploadTooLargeError` (and removes the file) once the limit is passed."""
        self.size += len(chunk)
        if self.size > self.limit:
            self.abort()
            raise UploadTooLargeError(self.limit)
        self._hash.update(chunk)
        self._file.write(chunk)

    def finish(self) -> StagedUpload:
        """Flush and fsync the staged bytes."""
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        return StagedUpload(self.path, self.size, self._hash.hexdigest())

    def abort(self) -> None:
        if not self._file.closed:
            self._file.close()
        self.path.unlink(missing_ok=True)


class BlobStore:
    """The blob directory of one data directory.

    Parameters
    ----------
    root
        ``<data_dir>/blobs``.
    staging_dir
        ``<data_dir>/tmp``; must be on the same file system as ``root`` (the move into place is a rename).
    """

    def __init__(self, root: Path, staging_dir: Path) -> None:
        self.root = root
        self.staging_dir = staging_dir

    def path(self, sha256: str) -> Path:
        if len(sha256) != 64 or any(c not in "0123456789abcdef" for c in sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / "sha256" / sha256[:2] / sha256[2:]

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def stager(self, limit: int) -> Stager:
        return Stager(self.staging_dir, limit)

    def remove_stale_staged(self, older_than: float = STALE_STAGED_SECONDS) -> list[str]:
        """Delete the staging files last written more than ``older_than`` seconds ago; their names.

        They are partial uploads left by a server that crashed or was killed while receiving them (an upload that
        fails while the server runs removes its own file); no reader ever looks at them. Only regular files named
        as :class:`Stager` names them are considered.
        """
        if not self.staging_dir.is_dir():
            return []
        cutoff = time.time() - older_than
        removed = []
        for path in sorted(self.staging_dir.iterdir()):
            if STAGED_NAME.fullmatch(path.name) is None:
                continue
            try:
                info = path.lstat()
                if not stat.S_ISREG(info.st_mode) or info.st_mtime > cutoff:
                    continue
                path.unlink()
            except FileNotFoundError:
                continue
            removed.append(path.name)
        return removed

    def stage_file(self, source: Path, limit: int) -> StagedUpload:
        """Stage a local file the way an upload is staged (the CLI and tests use it)."""
        stager = self.stager(limit)
        try:
            with source.open("rb") as handle:
                while chunk := handle.read(CHUNK_BYTES):
                    stager.write(chunk)
        except BaseException:
            stager.abort()
            raise
        return stager.finish()

    def commit(self, staged: StagedUpload) -> bool:
        """Move a staged upload into its content address; True if it was moved there.

        False when a blob with those bytes is already in place (another upload of the same bytes, or one whose
        rows were never written): the staged copy is then kept until :meth:`settle`, so that the caller still has
        the bytes should that other blob be removed before its own rows are committed.
        """
        target = self.path(staged.sha256)
        if target.is_file():
            return False
        self._place(staged.path, target)
        return True

    def settle(self, staged: StagedUpload) -> None:
        """After the rows are committed: make sure the blob is in place, then drop the staged copy if any is left."""
        if not staged.path.exists():
            return
        target = self.path(staged.sha256)
        if target.is_file():
            staged.discard()
        else:
            self._place(staged.path, target)

    @staticmethod
    def _place(source: Path, target: Path) -> None:
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(source, target)
        _fsync_dir(target.parent)

    def remove(self, sha256: str) -> None:
        """Delete a blob (used only to undo a blob whose rows were never committed)."""
        self.path(sha256).unlink(missing_ok=True)


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
