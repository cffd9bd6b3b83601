from __future__ import annotations

from pathlib import Path

import pytest

from app.config import SettingsError, load_settings


def test_placeholder_secret_is_refused_outside_dev_mode(tmp_path: Path) -> None:
    for secret in ("changeme", "dev-insecure-secret", "short"):
        with pytest.raises(SettingsError, match="CROPFOLLOW_SECRET"):
            load_settings(db=tmp_path / "x.db", secret=secret)
    assert load_settings(db=tmp_path / "x.db", dev_mode=True).dev_mode


def test_a_long_but_repetitive_secret_is_refused(tmp_path: Path) -> None:
    for secret in ("a" * 35, "abc" * 20, "correct horse battery staple aaaa"):
        with pytest.raises(SettingsError, match=r"different characters.*token_urlsafe"):
            load_settings(db=tmp_path / "x.db", secret=secret)
    assert load_settings(db=tmp_path / "x.db", secret="a" * 35, dev_mode=True).dev_mode
    import secrets

    for _ in range(200):  # a generated secret is never refused
        load_settings(db=tmp_path / "x.db", secret=secrets.token_urlsafe(32))


def test_settings_come_from_the_environment(tmp_path: Path, monkeypatch) -> None:
    pub = tmp_path / "k.pub"
    pub.write_text("key")
    monkeypatch.setenv("CROPFOLLOW_DB", str(tmp_path / "env.db"))
    monkeypatch.setenv("CROPFOLLOW_SECRET", "env-secret-0123456789abcdefghijklmnopq")
    monkeypatch.setenv("CROPFOLLOW_TRUSTED_KEYS", f'["{pub}"]')
    s = load_settings()
    assert s.db == tmp_path / "env.db" and s.trusted_keys == [pub]
    monkeypatch.setenv("CROPFOLLOW_TRUSTED_KEYS", f'["{tmp_path / "missing.pub"}"]')
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings()
