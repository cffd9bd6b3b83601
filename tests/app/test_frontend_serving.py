"""The tablet app served at / (app/frontend.py): pages, client routes, 404s for missing
assets and for the server's own paths, cache headers, the CSP; and the robot's run that the
fleet screen's card shows (GET /robots)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from app.frontend import FRONTEND_DIR, mount_frontend
from tests.fleet import Fleet


def _vendor_module() -> str:
    names = sorted(p.name for p in (FRONTEND_DIR / "vendor").glob("preact-htm-*.module.js"))
    assert names, "frontend/vendor/ has no preact-htm module: run make vendor"
    return names[0]


def test_the_app_page_and_its_client_routes(fleet: Fleet) -> None:
    index = (FRONTEND_DIR / "index.html").read_text()
    for path in ("/", "/login", "/robots/3", "/start", "/fields/1", "/help?x=1"):
        r = fleet.client.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-type"].startswith("text/html")
        assert r.text == index, path
        assert r.headers["cache-control"] == "no-cache"


def test_modules_are_javascript_revalidated_by_etag(fleet: Fleet) -> None:
    r = fleet.client.get("/app.js")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/javascript")
    assert r.headers["cache-control"] == "no-cache"
    again = fleet.client.get("/app.js", headers={"If-None-Match": r.headers["etag"]})
    assert again.status_code == 304
    assert again.content == b""
    other = fleet.client.get("/app.js", headers={"If-None-Match": '"something-else"'})
    assert other.status_code == 200 and other.content == r.content


def test_vendor_files_are_kept_a_year(fleet: Fleet) -> None:
    r = fleet.client.get(f"/vendor/{_vendor_module()}")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/javascript")
    assert "immutable" in r.headers["cache-control"]
    assert int(re.search(r"max-age=(\d+)", r.headers["cache-control"])[1]) >= 30 * 86400  # type: ignore[index]


@pytest.mark.parametrize("path", ["/views/nope.js", "/lib/nope.css", "/vendor/x.js", "/a/b.png"])
def test_a_missing_asset_is_a_404_not_the_app(fleet: Fleet, path: str) -> None:
    r = fleet.client.get(path)
    assert r.status_code == 404
    assert "<html" not in r.text.lower()


@pytest.mark.parametrize(
    "path", ["/api/v1/nope", "/api/v2", "/docs/nope", "/static/nope", "/openapi.json/x"]
)
def test_the_servers_own_paths_are_never_the_app(fleet: Fleet, path: str) -> None:
    for method in ("GET", "POST"):
        r = fleet.client.request(method, path)
        assert r.status_code == 404, (method, path)
        assert r.headers["content-type"] == "application/json"


def test_the_api_docs_and_schema_still_answer(fleet: Fleet) -> None:
    assert fleet.client.get("/api/v1/health").json()["status"] == "ok"
    assert fleet.client.get("/openapi.json").json()["info"]["title"]
    assert "swagger" in fleet.client.get("/docs").text.lower()
    paths = fleet.client.get("/openapi.json").json()["paths"]
    assert not any("url_path" in p for p in paths)  # the app's route is not in the contract


@pytest.mark.parametrize(
    "path", ["/../app/main.py", "/%2e%2e/app/main.py", "/vendor/%2e%2e/%2e%2e/pyproject.toml"]
)
def test_nothing_outside_frontend_is_served(fleet: Fleet, path: str) -> None:
    r = fleet.client.get(path)
    assert r.status_code == 404
    assert "create_app" not in r.text and "[project]" not in r.text


def test_the_app_runs_under_a_csp_with_no_inline_script(fleet: Fleet) -> None:
    r = fleet.client.get("/")
    csp = r.headers["content-security-policy"]
    directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
    assert directives["default-src"] == "'self'"
    assert directives["img-src"].split() == ["'self'", "blob:", "data:"]
    assert "unsafe-inline" not in csp and "unsafe-eval" not in csp
    assert r.headers["x-frame-options"] == "DENY"
    # and the page itself has no inline script or style the CSP would refuse
    assert not re.search(r"<script(?![^>]*\bsrc=)[^>]*>", r.text)
    assert "<style" not in r.text and " style=" not in r.text


def test_a_checkout_without_the_app_fails_at_start_saying_so(tmp_path: Path, fleet: Fleet) -> None:
    with pytest.raises(RuntimeError, match="tablet app is missing"):
        mount_frontend(fleet.client.app, tmp_path)  # type: ignore[arg-type]


def test_a_robot_shows_the_run_it_is_on(fleet: Fleet) -> None:
    c, agronomist = fleet.client, fleet.auth("agronomist")
    field = c.post(
        "/api/v1/fields",
        json={"name": "North 40", "crop": "corn", "row_spacing_m": 0.76},
        headers=fleet.auth("admin"),
    ).json()
    assert c.get(f"/api/v1/robots/{fleet.robot_id}", headers=agronomist).json()["run"] is None
    body = {"field_id": field["id"], "row": "7", "speed_mps": 0.8, "growth_stage": "late"}
    started = c.post(f"/api/v1/robots/{fleet.robot_id}/runs", json=body, headers=agronomist)
    assert started.status_code == 201, started.text
    run = c.get(f"/api/v1/robots/{fleet.robot_id}", headers=agronomist).json()["run"]
    assert run["id"] == started.json()["id"]
    assert (run["field_name"], run["row"], run["speed_mps"]) == ("North 40", "7", 0.8)
    fleet_list = c.get("/api/v1/robots", headers=agronomist).json()["items"]
    runs = {r["id"]: r["run"] for r in fleet_list}
    assert runs[fleet.robot_id]["id"] == run["id"]
    assert runs[fleet.other_robot_id] is None
    with fleet.db.write() as conn:  # the robot ends it: it leaves the card
        conn.execute("UPDATE runs SET ended_utc = started_utc WHERE id = ?", (run["id"],))
    assert c.get(f"/api/v1/robots/{fleet.robot_id}", headers=agronomist).json()["run"] is None


def test_a_stop_keeps_the_persons_reason_in_the_audit_log(fleet: Fleet) -> None:
    c = fleet.client
    r = c.post(
        f"/api/v1/robots/{fleet.robot_id}/commands",
        json={"name": "stop", "reason": "a fallen stalk across the row"},
        headers=fleet.auth("agronomist"),
    )
    assert r.status_code == 201, r.text
    with fleet.db.read() as conn:
        row = conn.execute(
            "SELECT detail FROM audit WHERE action = 'command.stop' ORDER BY id DESC LIMIT 1"
        ).fetchone()
    assert json.loads(row["detail"]) == {
        "command_id": r.json()["id"],
        "reason": "a fallen stalk across the row",
    }
    too_long = {"name": "pause", "reason": "x" * 100_000}
    refused = c.post(
        f"/api/v1/robots/{fleet.robot_id}/commands", json=too_long, headers=fleet.auth("agronomist")
    )
    assert refused.status_code in (413, 422)
