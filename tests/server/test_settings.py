"""Settings are validated at start-up, and the secret key is refused when left at its default."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from server.settings import INSECURE_SECRET_KEY, Settings

KEY = "k" * 40


def test_defaults_put_sqlite_in_the_data_dir(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path / "var", secret_key=KEY)
    assert settings.database_url == f"sqlite:///{tmp_path / 'var' / 'courtside.sqlite3'}"
    assert settings.blob_dir == tmp_path / "var" / "blobs"
    assert settings.evaluators_per_stroke == 1
    assert settings.auto_publish is False
    assert settings.embedded_worker is True


def test_relative_data_dir_is_resolved(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    assert Settings(secret_key=KEY).data_dir == tmp_path / "var"


def test_the_default_secret_key_is_refused_outside_the_demo() -> None:
    with pytest.raises(ValidationError, match="COURTSIDE_SECRET_KEY must be set"):
        Settings()
    assert Settings(demo=True).secret_key.get_secret_value() == INSECURE_SECRET_KEY


def test_a_short_secret_key_is_refused() -> None:
    with pytest.raises(ValidationError, match="at least 32 characters"):
        Settings(secret_key="short")


def test_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("COURTSIDE_SECRET_KEY", KEY)
    monkeypatch.setenv("COURTSIDE_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("COURTSIDE_EVALUATORS_PER_STROKE", "3")
    monkeypatch.setenv("COURTSIDE_AUTO_PUBLISH", "true")
    settings = Settings()
    assert (settings.evaluators_per_stroke, settings.auto_publish, settings.data_dir) == (3, True, tmp_path)


def test_the_heartbeat_must_fit_twice_in_the_lease() -> None:
    with pytest.raises(ValidationError, match="at most half of COURTSIDE_WORKER_LEASE_SECONDS"):
        Settings(secret_key=KEY, worker_lease_seconds=10, worker_heartbeat_seconds=6)


@pytest.mark.parametrize(
    ("field", "value"),
    [("evaluators_per_stroke", 0), ("max_upload_bytes", 0), ("reservation_seconds", -1), ("stats_confidence", 1.0)],
)
def test_out_of_range_values_are_refused(field: str, value: float) -> None:
    with pytest.raises(ValidationError, match=field):
        Settings(secret_key=KEY, **{field: value})


def test_only_sqlite_and_postgresql_urls_are_accepted() -> None:
    with pytest.raises(ValidationError, match="must be a sqlite:// or postgresql"):
        Settings(secret_key=KEY, database_url="mysql://localhost/x")


def test_trusted_proxies_default_to_none_and_must_be_addresses_or_networks(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Settings(secret_key=KEY).trusted_proxy_list == []
    monkeypatch.setenv("COURTSIDE_TRUSTED_PROXIES", " 10.0.0.7, fd00::/8 ,")
    assert Settings(secret_key=KEY).trusted_proxy_list == ["10.0.0.7", "fd00::/8"]
    with pytest.raises(ValidationError, match="COURTSIDE_TRUSTED_PROXIES must list IP addresses or networks"):
        Settings(secret_key=KEY, trusted_proxies="10.0.0.7,*")
