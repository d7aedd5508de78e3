"""The server's settings: one pydantic-settings class, read from ``COURTSIDE_*`` environment variables.

Every field is documented in docs/server.md. Settings are validated once, at start-up: a bad value stops the
process with a message that names the variable, instead of failing on the first request that needs it.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal, Self

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

INSECURE_SECRET_KEY = "insecure-demo-secret-key-do-not-use-in-production"
"""The default secret key; accepted only with ``demo=True``."""

MIN_SECRET_KEY_LENGTH = 32


class Settings(BaseSettings):
    """Configuration of the Courtside server, its worker and its command line.

    Attributes
    ----------
    data_dir
        Directory of the blobs (``blobs/sha256/…``), upload staging (``tmp/``) and the default SQLite database.
        Relative paths are resolved against the working directory at start-up.
    database_url
        SQLAlchemy URL. Default: ``sqlite:///<data_dir>/courtside.sqlite3``. PostgreSQL:
        ``postgresql+psycopg://user:password@host/dbname``.
    secret_key
        Key of the keyed hash under which API tokens are stored. Refused when left at the default unless ``demo``.
        Changing it invalidates every issued token.
    demo
        Allows the insecure default secret key (``make demo`` only).
    max_upload_bytes
        Largest recording accepted by ``POST /api/v1/recordings``; larger uploads get 413 as soon as the limit is
        passed.
    evaluators_per_stroke
        How many evaluators should score each stroke; above 1 the overlap yields agreement (Krippendorff's α).
    reservation_seconds
        How long a stroke handed out by the queue stays reserved for that evaluator.
    auto_publish
        Publish a refinement's candidate as soon as it passes the safety gate, without an operator's approval.
    worker_lease_seconds
        How long a worker owns a claimed job without a heartbeat; after that another worker may reclaim it.
    worker_heartbeat_seconds
        How often a worker renews the lease of the job it runs (less than half the lease).
    worker_poll_seconds
        How long an idle worker sleeps between looks for a queued job.
    job_max_attempts
        How many times a job is claimed before a job whose worker keeps dying is marked failed.
    embedded_worker
        Whether ``courtside-server serve`` runs a worker thread inside the server process.
    long_poll_max_seconds
        Upper bound of ``?wait=`` on ``GET /api/v1/robots/me/primitive``.
    login_token_hours
        Lifetime of a token issued by ``POST /api/v1/auth/tokens`` (password login).
    stats_bootstrap_samples
        Bootstrap resamples for the intervals of the per-version table.
    stats_confidence
        Confidence level of those intervals.
    trusted_proxies
        Comma-separated IP addresses or networks of the reverse proxies whose ``X-Forwarded-For`` and
        ``X-Forwarded-Proto`` headers ``courtside-server serve`` believes. Empty (the default): no forwarded header
        is believed, and the client address (which the login lockout counts by) is the TCP peer's.
    log_level
        Level of the ``courtside`` loggers.
    log_format
        ``json`` (one object per line) or ``text``.
    """

    model_config = SettingsConfigDict(env_prefix="COURTSIDE_", extra="ignore", validate_default=True)

    data_dir: Path = Path("var")
    database_url: str = ""
    secret_key: SecretStr = SecretStr(INSECURE_SECRET_KEY)
    demo: bool = False
    max_upload_bytes: int = Field(default=64 * 1024 * 1024, gt=0)
    evaluators_per_stroke: int = Field(default=1, ge=1, le=100)
    reservation_seconds: float = Field(default=300.0, gt=0)
    auto_publish: bool = False
    worker_lease_seconds: float = Field(default=60.0, gt=0)
    worker_heartbeat_seconds: float = Field(default=10.0, gt=0)
    worker_poll_seconds: float = Field(default=1.0, gt=0)
    job_max_attempts: int = Field(default=3, ge=1, le=100)
    embedded_worker: bool = True
    long_poll_max_seconds: float = Field(default=60.0, gt=0, le=3600)
    login_token_hours: float = Field(default=12.0, gt=0)
    stats_bootstrap_samples: int = Field(default=2000, ge=100, le=100_000)
    stats_confidence: float = Field(default=0.95, gt=0, lt=1)
    trusted_proxies: str = ""
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    log_format: Literal["json", "text"] = "json"

    @model_validator(mode="after")
    def _check(self) -> Self:
        self.data_dir = self.data_dir.expanduser().resolve()
        if not self.database_url:
            self.database_url = f"sqlite:///{self.data_dir / 'courtside.sqlite3'}"
        if not (self.database_url.startswith("sqlite") or self.database_url.startswith("postgresql")):
            raise ValueError("COURTSIDE_DATABASE_URL must be a sqlite:// or postgresql+psycopg:// URL")
        key = self.secret_key.get_secret_value()
        if not self.demo:
            if key == INSECURE_SECRET_KEY:
                raise ValueError(
                    "COURTSIDE_SECRET_KEY must be set (the default is accepted only with COURTSIDE_DEMO=1)"
                )
            if len(key) < MIN_SECRET_KEY_LENGTH:
                raise ValueError(f"COURTSIDE_SECRET_KEY must be at least {MIN_SECRET_KEY_LENGTH} characters long")
        for proxy in self.trusted_proxy_list:
            try:
                ipaddress.ip_network(proxy, strict=False)
            except ValueError:
                raise ValueError(
                    f"COURTSIDE_TRUSTED_PROXIES must list IP addresses or networks separated by commas, not {proxy!r}"
                ) from None
        if self.worker_heartbeat_seconds * 2 > self.worker_lease_seconds:
            raise ValueError(
                "COURTSIDE_WORKER_HEARTBEAT_SECONDS must be at most half of COURTSIDE_WORKER_LEASE_SECONDS"
            )
        return self

    @property
    def trusted_proxy_list(self) -> list[str]:
        """The entries of ``trusted_proxies``, stripped, empty ones dropped."""
        return [entry.strip() for entry in self.trusted_proxies.split(",") if entry.strip()]

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    @property
    def blob_dir(self) -> Path:
        return self.data_dir / "blobs"

    @property
    def staging_dir(self) -> Path:
        return self.data_dir / "tmp"
