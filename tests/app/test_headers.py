"""Security headers on every answer (a CSP that /docs still works under), no-store on the
API's answers, and files the server writes readable by its own user only."""

from __future__ import annotations

import base64
import hashlib
import re
import stat
from pathlib import Path

from fastapi.testclient import TestClient

from app.main import create_app
from tests.fleet import Fleet, make_settings, package_bytes

COMMON = {
    "x-content-type-options": "nosniff",
    "referrer-policy": "no-referrer",
    "x-frame-options": "DENY",
}


def test_every_answer_has_the_security_headers(fleet: Fleet) -> None:
    c = fleet.client
    answers = [
        c.get("/api/v1/health"),
        c.get("/api/v1/me"),  # a 401
        c.get("/api/v1/robots", headers=fleet.auth("viewer")),
        c.post("/api/v1/robots", json={"name": "r9"}, headers=fleet.auth("admin")),  # a key
        c.get("/openapi.json"),
        c.get("/docs"),
        c.get("/static/swagger/swagger-ui.css"),
    ]
    for r in answers:
        for name, value in COMMON.items():
            assert r.headers.get(name) == value, (r.url, name, r.headers)
        assert "default-src 'self'" in r.headers["content-security-policy"]
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
    for r in answers[:4]:
        assert r.headers["cache-control"] == "no-store", r.url
    assert "no-store" not in answers[-1].headers.get("cache-control", "")  # static: cacheable


def test_token_and_key_answers_are_not_stored(fleet: Fleet) -> None:
    from tests.fleet import PASSWORD

    c = fleet.client
    r = c.post("/api/v1/auth/token", data={"username": "viewer", "password": PASSWORD})
    assert r.status_code == 200 and r.headers["cache-control"] == "no-store"
    r = c.post(f"/api/v1/robots/{fleet.robot_id}/key", headers=fleet.auth("admin"))
    assert r.status_code == 200 and r.headers["cache-control"] == "no-store"


def test_the_docs_csp_allows_exactly_its_inline_scripts(fleet: Fleet) -> None:
    for path in ("/docs", "/docs/oauth2-redirect"):
        page = fleet.client.get(path)
        csp = page.headers["content-security-policy"]
        script_src = re.search(r"script-src ([^;]*)", csp)
        assert script_src, csp
        inline = re.findall(r"<script>(.*?)</script>", page.text, re.DOTALL)
        assert inline, path
        for script in inline:
            digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
            assert f"'sha256-{digest}'" in script_src.group(1)
        assert "'unsafe-inline'" not in script_src.group(1)
        assert "'unsafe-eval'" not in csp
        for src in re.findall(r'<script src="([^"]+)"', page.text):
            assert src.startswith("/"), src  # 'self' covers it
    api = fleet.client.get("/api/v1/health").headers["content-security-policy"]
    assert "sha256" not in api and "unsafe" not in api


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_the_database_and_model_files_are_private(tmp_path: Path) -> None:
    settings = make_settings(tmp_path).model_copy(update={"db": tmp_path / "farm" / "fleet.db"})
    app = create_app(settings)
    with TestClient(app) as client:
        from app.services.people import create_user

        with app.state.db.write() as conn:
            create_user(conn, "admin", "admin", "barn tractor lemon seven")
        token = client.post(
            "/api/v1/auth/token", data={"username": "admin", "password": "barn tractor lemon seven"}
        ).json()["access_token"]
        data = package_bytes(tmp_path / "keys" / "signing.key", "1.0.0")
        r = client.post(
            "/api/v1/models",
            content=data,
            headers={
                "Authorization": f"Bearer {token}",
                "Content-Type": "application/octet-stream",
            },
        )
        assert r.status_code == 201, r.text
        db = settings.db
        assert _mode(db.parent) == 0o700
        for f in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
            assert f.exists() and _mode(f) == 0o600, (f, oct(_mode(f)))
        models = settings.models_dir
        assert _mode(models) == 0o700
        files = list(models.iterdir())
        assert files and all(_mode(f) == 0o600 for f in files), [oct(_mode(f)) for f in files]


def test_an_existing_database_readable_by_others_is_tightened(tmp_path: Path) -> None:
    settings = make_settings(tmp_path)
    settings.db.touch(mode=0o644)
    settings.db.chmod(0o644)
    create_app(settings)
    assert _mode(settings.db) == 0o600
