"""Passwords people may choose (API and `cropfollow server add-user`), 422s that never echo a
secret, and the migration that makes user names case-insensitive."""

from __future__ import annotations

import argparse
import sqlite3
from pathlib import Path

import pytest

from app.db import migrate, pending_migrations
from app.services.passwords import WeakPasswordError, check_password, common_passwords
from tests.fleet import PASSWORD, Fleet

WEAK = {
    "1234567890": "all digits",
    "password12": "commonly used",
    "qwertyuiop": "commonly used",
    "aaaaaaaaaaaa": "different characters",
    "short pw": "fewer than 10",
    "annabelle-1": "mostly the user name",
    "annabel-xy": "too similar to the user name",
}


@pytest.mark.parametrize(("password", "why"), WEAK.items())
def test_weak_passwords_are_refused_with_the_reason(password: str, why: str) -> None:
    with pytest.raises(WeakPasswordError, match=why) as exc:
        check_password(password, "annabelle")
    assert "choose at least 10 characters" in str(exc.value)


def test_good_passwords_are_accepted() -> None:
    assert len(common_passwords()) == 19_640  # Django 5.2's list, read from app/data
    for password in (PASSWORD, "barn tractor lemon seven", "bench-password-1"):
        check_password(password, "annabelle")


def test_the_api_refuses_weak_passwords_on_create_and_change(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    for password, why in (("1234567890", "all digits"), ("password12", "commonly used")):
        r = c.post(
            "/api/v1/users",
            json={"name": "newbie", "role": "viewer", "password": password},
            headers=admin,
        )
        assert r.status_code == 422 and why in r.json()["detail"], r.text
        assert password not in r.text
    users = c.get("/api/v1/users", headers=admin).json()["items"]
    vid = next(u["id"] for u in users if u["name"] == "viewer")
    r = c.patch(f"/api/v1/users/{vid}", json={"password": "password12"}, headers=admin)
    assert r.status_code == 422 and "commonly used" in r.text
    assert c.get("/api/v1/me", headers=fleet.auth("viewer")).status_code == 200  # unchanged
    r = c.post(
        "/api/v1/users",
        json={"name": "newbie", "role": "viewer", "password": "barn tractor lemon seven"},
        headers=admin,
    )
    assert r.status_code == 201, r.text


def test_add_user_refuses_a_weak_password(tmp_path: Path, monkeypatch) -> None:
    from app.cli import cmd_add_user

    monkeypatch.setenv("CROPFOLLOW_DEV_MODE", "1")
    monkeypatch.setenv("CROPFOLLOW_NEW_PASSWORD", "1234567890")
    args = argparse.Namespace(name="ann", role="admin", db=tmp_path / "cli.db")
    with pytest.raises(WeakPasswordError, match="all digits"):
        cmd_add_user(args)
    monkeypatch.setenv("CROPFOLLOW_NEW_PASSWORD", "barn tractor lemon seven")
    assert cmd_add_user(args) == 0
    args.name = "ANN"
    with pytest.raises(ValueError, match="already exists"):
        cmd_add_user(args)


def test_a_422_never_echoes_a_password(fleet: Fleet) -> None:
    c, admin = fleet.client, fleet.auth("admin")
    secret = "my-secret-pw"  # short of nothing, but the body misses its role
    cases = [
        c.post("/api/v1/users", json={"name": "x", "password": secret}, headers=admin),
        c.post(
            "/api/v1/users",
            json={"name": "x", "role": "viewer", "password": "s3cret"},
            headers=admin,
        ),
        c.post(
            "/api/v1/users", json={"name": "x", "role": "boss", "password": secret}, headers=admin
        ),
        c.patch("/api/v1/users/1", json={"password": "s3cret"}, headers=admin),
        c.post("/api/v1/auth/token", data={"password": secret}),  # no user name
    ]
    for r in cases:
        assert r.status_code == 422, r.text
        assert secret not in r.text and "s3cret" not in r.text, r.text
        assert r.json()["detail"][0]["msg"]  # still says what was wrong
    r = c.post(
        "/api/v1/users", json={"name": "x", "role": "boss", "password": secret}, headers=admin
    )
    role = next(e for e in r.json()["detail"] if e["loc"][-1] == "role")
    assert role["input"] == "boss"  # a field that is not a secret is still echoed


def _two_anns(tmp_path: Path) -> Path:
    db = tmp_path / "clash.db"
    migrate(db, stop_before="m0004_people")
    conn = sqlite3.connect(db)
    with conn:
        for name in ("Ann", "ann", "bob"):
            conn.execute(
                "INSERT INTO users (name, role, password_hash, created_utc) "
                "VALUES (?, 'viewer', 'x', '2026-12-01T00:00:00.000+00:00')",
                (name,),
            )
    conn.close()
    return db


def test_names_that_differ_only_in_case_stop_the_migration_until_renamed(tmp_path: Path) -> None:
    from migrations.m0004_people import CaseClashError

    db = _two_anns(tmp_path)
    with pytest.raises(CaseClashError, match=r"1 'Ann', 2 'ann'.*Rename all but one"):
        migrate(db)
    assert pending_migrations(db)[0] == "m0004_people"
    conn = sqlite3.connect(db)
    assert [r[0] for r in conn.execute("SELECT name FROM users ORDER BY id")] == [
        "Ann",
        "ann",
        "bob",
    ]  # nothing changed
    with conn:
        conn.execute("UPDATE users SET name = 'ann2' WHERE id = 2")
    conn.close()
    assert "m0004_people" in migrate(db)
    conn = sqlite3.connect(db)
    with pytest.raises(sqlite3.IntegrityError):
        conn.execute(
            "INSERT INTO users (name, role, password_hash, created_utc) "
            "VALUES ('BOB', 'viewer', 'x', '2026-12-01T00:00:00.000+00:00')"
        )
    conn.close()
