"""The model registry: verified uploads, immutable versions, Range downloads, aliases."""

from __future__ import annotations

import io
import zipfile

from cropfollow.modelpack import write_keypair
from tests.fleet import TINY_IO, Fleet, package_bytes, tiny_network

OCTET = {"Content-Type": "application/octet-stream"}


def _upload(fleet: Fleet, data: bytes, role: str = "admin"):  # type: ignore[no-untyped-def]
    return fleet.client.post("/api/v1/models", content=data, headers={**fleet.auth(role), **OCTET})


def test_upload_list_download_with_range(fleet: Fleet) -> None:
    data = package_bytes(fleet.signing_key, "1.0.0")
    r = _upload(fleet, data)
    assert r.status_code == 201, r.text
    assert r.json()["created"] and r.json()["bytes"] == len(data)
    again = _upload(fleet, data)  # the same bytes again: accepted, nothing new
    assert again.status_code == 201 and not again.json()["created"]
    listed = fleet.client.get("/api/v1/models", headers=fleet.auth("viewer")).json()
    assert [m["version"] for m in listed["items"]] == ["1.0.0"]
    assert listed["items"][0]["metrics"] == {"val_heading_l1_deg": 2.0}
    url = "/api/v1/models/1.0.0/download"
    deploy = fleet.client.post(  # a robot downloads what it is told to deploy
        f"/api/v1/robots/{fleet.robot_id}/commands",
        headers=fleet.auth("admin"),
        json={"name": "deploy_model", "version": "1.0.0"},
    )
    assert deploy.status_code == 201, deploy.text
    whole = fleet.client.get(url, headers=fleet.auth("robot"))
    assert whole.status_code == 200 and whole.content == data
    assert whole.headers["etag"] == f'"{r.json()["sha256"]}"'
    part = fleet.client.get(url, headers={**fleet.auth("robot"), "Range": "bytes=100-"})
    assert part.status_code == 206 and part.content == data[100:]
    assert part.headers["content-range"] == f"bytes 100-{len(data) - 1}/{len(data)}"
    head = fleet.client.get(url, headers={**fleet.auth("robot"), "Range": "bytes=0-99"})
    assert head.content + part.content == data  # a resumed download is the package
    audit = fleet.client.get("/api/v1/audit", headers=fleet.auth("admin")).json()["items"]
    assert [a["action"] for a in audit].count("model.upload") == 1


def test_refusals_say_why_and_store_nothing(fleet: Fleet, tmp_path) -> None:
    good = package_bytes(fleet.signing_key, "2.0.0")
    stranger, _ = write_keypair(tmp_path / "stranger")
    cases = {
        "untrusted key": (package_bytes(stranger, "2.0.0"), "does not verify with any trusted key"),
        "truncated": (good[: len(good) // 2], "truncated"),
        "network does not load": (
            package_bytes(fleet.signing_key, "2.0.0", network=b"junk" * 10),
            "does not load",
        ),
        "wrong input size": (
            package_bytes(fleet.signing_key, "2.0.0", network=tiny_network(width=64)),
            "shape",
        ),
        "wrong input name": (
            package_bytes(fleet.signing_key, "2.0.0", network=tiny_network(input_name="x")),
            "declares",
        ),
    }
    tampered = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(good)) as src, zipfile.ZipFile(tampered, "w") as dst:
        for item in src.infolist():
            body = src.read(item)
            dst.writestr(item, body + b"!" if item.filename == "model.onnx" else body)
    cases["checksum"] = (tampered.getvalue(), "checksum")
    for name, (data, why) in cases.items():
        r = _upload(fleet, data)
        assert r.status_code == 422 and why in r.json()["detail"], (name, r.text)
    assert fleet.client.get("/api/v1/models", headers=fleet.auth("viewer")).json()["total"] == 0
    assert not list(fleet.settings.models_dir.glob("*.cfpkg"))


def test_a_packages_one_row_network_is_checked_as_its_main_one_is(fleet: Fleet) -> None:
    """A package with a one-row network (``cropfollow model add-one-row``) is stored when
    both networks run; a one-row network that does not load or takes another input is
    refused with the reason, and nothing is stored."""
    from tests.robot_agent.test_one_row_network import two_network_package

    def two(version: str, one_row: bytes) -> bytes:
        return two_network_package(
            fleet.signing_key, version, tiny_network(), one_row, vectors=False, **TINY_IO
        )

    for one_row, why in (
        (b"junk" * 10, "the one-row network does not load"),
        (tiny_network(width=64), "shape"),
    ):
        r = _upload(fleet, two("5.0.0", one_row))
        assert r.status_code == 422 and why in r.json()["detail"], r.text
    assert fleet.client.get("/api/v1/models", headers=fleet.auth("viewer")).json()["total"] == 0
    r = _upload(fleet, two("5.0.1", tiny_network()))
    assert r.status_code == 201, r.text


def test_versions_are_immutable(fleet: Fleet) -> None:
    first = package_bytes(fleet.signing_key, "3.0.0")
    assert _upload(fleet, first).status_code == 201
    other = package_bytes(fleet.signing_key, "3.0.0", metrics={"changed": 1})
    r = _upload(fleet, other)
    assert r.status_code == 409 and "immutable" in r.text
    got = fleet.client.get("/api/v1/models/3.0.0/download", headers=fleet.auth("viewer")).content
    assert got == first  # the first upload is kept


def test_aliases_move_with_history(fleet: Fleet) -> None:
    for v in ("1", "2"):
        assert _upload(fleet, package_bytes(fleet.signing_key, v)).status_code == 201
    admin, c = fleet.auth("admin"), fleet.client
    assert (
        c.put("/api/v1/aliases/stable", json={"version": "1"}, headers=admin).json()["previous"]
        is None
    )
    moved = c.put("/api/v1/aliases/stable", json={"version": "2"}, headers=admin).json()
    assert moved["previous"] == "1"
    r = c.put("/api/v1/aliases/stable", json={"version": "9"}, headers=admin)
    assert r.status_code == 404 and "not in the registry" in r.text
    assert c.get("/api/v1/aliases", headers=fleet.auth("viewer")).json()[0]["version"] == "2"
    history = c.get("/api/v1/aliases/stable/history", headers=fleet.auth("viewer")).json()["items"]
    assert [(h["version"], h["previous"]) for h in history] == [("2", "1"), ("1", None)]


def test_a_robot_downloads_only_what_it_was_told_to_deploy(fleet: Fleet) -> None:
    for v in ("1.0.0", "2.0.0"):
        assert _upload(fleet, package_bytes(fleet.signing_key, v)).status_code == 201
    c, admin = fleet.client, fleet.auth("admin")
    r = c.post(
        f"/api/v1/robots/{fleet.robot_id}/commands",
        headers=admin,
        json={"name": "deploy_model", "version": "1.0.0"},
    )
    assert r.status_code == 201, r.text
    assert c.get("/api/v1/models/1.0.0/download", headers=fleet.auth("robot")).status_code == 200
    other = c.get("/api/v1/models/2.0.0/download", headers=fleet.auth("robot"))
    assert other.status_code == 403 and "not told to deploy 2.0.0" in other.text
    r2 = {"Authorization": f"Bearer {fleet.other_robot_key}"}  # the deploy was r1's, not r2's
    assert c.get("/api/v1/models/1.0.0/download", headers=r2).status_code == 403
    # people keep their access by role: any signed-in person downloads any version
    assert c.get("/api/v1/models/2.0.0/download", headers=fleet.auth("viewer")).status_code == 200
    # a cancelled deploy no longer opens the download (a rollout's abort cancels its deploys)
    with fleet.db.write() as conn:
        conn.execute(
            "UPDATE commands SET state = 'cancelled' WHERE robot_id = ?", (fleet.robot_id,)
        )
    assert c.get("/api/v1/models/1.0.0/download", headers=fleet.auth("robot")).status_code == 403
