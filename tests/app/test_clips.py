"""Clips on the server: the resumable upload (docs/flywheel.md), its refusals, storage on disk,
the list and its filters, frames for an <img>, the intervention a clip shows, requests,
reasons and the capture command."""

from __future__ import annotations

import hashlib
import io
import json
import sqlite3
import zipfile
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest

from app.services.clips import ClipStore, jpeg_size
from cropfollow.camera import Camera
from cropfollow.messages import PROTOCOL
from tests.fleet import Fleet

WIDTH, HEIGHT = 320, 240
OCTET = {"Content-Type": "application/octet-stream"}


def frame_jpeg(i: int, width: int = WIDTH, height: int = HEIGHT) -> bytes:
    """A small real JPEG, different for each ``i``."""
    image = np.zeros((height, width, 3), np.uint8)
    image[:, :, 1] = 60 + 10 * (i % 10)
    cv2.rectangle(image, (10 + 5 * i, 20), (60 + 5 * i, 200), (30, 180, 40), -1)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 85])
    assert ok
    return data.tobytes()


def clip_meta(robot_id: int, **overrides: Any) -> dict[str, Any]:
    """clip.json without its frames, as docs/flywheel.md writes it."""
    tags = {
        "field_id": 1,
        "row": "12",
        "growth_stage": "late",
        "distance_m": 12.0,
        "model_version": "sim-0.1",
        **overrides.pop("tags", {}),
    }
    return {
        "format_version": 1,
        "robot_id": robot_id,
        "run_id": None,
        "trigger": "intervention",
        "trigger_stamp_s": 1000.0,
        "intervention_cause": "stalk_contact",
        "tags": tags,
        "camera": Camera.default().to_dict(),
        **overrides,
    }


def frame_record(i: int, width: int = WIDTH, height: int = HEIGHT) -> dict[str, Any]:
    return {
        "index": i,
        "stamp_s": 990.0 + 0.05 * i,
        "image": f"frames/{i:06d}.jpg",
        "width": width,
        "height": height,
        "perception": {
            "heading_deg": 1.5 + i,
            "distance_ratio": 0.45,
            "sigma_heading_deg": 2.0,
            "sigma_ratio": 0.03,
        },
        "estimate": {
            "heading_deg": 1.2,
            "distance_ratio": 0.46,
            "sigma_heading_deg": 1.0,
            "sigma_ratio": 0.02,
            "initialised": True,
        },
        "command": {"speed_mps": 0.5, "yaw_rate_radps": -0.02},
        "odometry": {"distance_m": 11.5 + 0.025 * i, "speed_mps": 0.5},
        "safety": "nominal",
        "model_version": "sim-0.1",
    }


def make_clip(
    robot_id: int,
    frames: int = 3,
    *,
    edit: Callable[[dict[str, Any]], None] | None = None,
    images: dict[str, bytes] | None = None,
    **meta: Any,
) -> bytes:
    """A .cfclip (docs/flywheel.md): a stored ZIP of clip.json and frames/NNNNNN.jpg.
    ``edit`` changes clip.json before it is written; ``images`` replaces (or, with None
    values, drops) entries by name."""
    doc = clip_meta(robot_id, **meta) | {"frames": [frame_record(i) for i in range(frames)]}
    if edit is not None:
        edit(doc)
    entries: dict[str, bytes | None] = {"clip.json": json.dumps(doc).encode()}
    entries |= {f"frames/{i:06d}.jpg": frame_jpeg(i) for i in range(frames)}
    entries |= images or {}
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as zf:
        for name, data in entries.items():
            if data is not None:
                zf.writestr(name, data)
    return buf.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def begin(fleet: Fleet, data: bytes, digest: str | None = None, **meta: Any) -> Any:
    return fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/clips",
        json={
            "sha256": digest or sha(data),
            "bytes": len(data),
            "meta": clip_meta(fleet.robot_id, **meta),
        },
        headers=fleet.auth("robot"),
    )


def patch(fleet: Fleet, digest: str, offset: int, chunk: bytes, key: str = "robot") -> Any:
    return fleet.client.patch(
        f"/api/v1/clips/{digest}",
        content=chunk,
        headers={**fleet.auth(key), **OCTET, "Upload-Offset": str(offset)},
    )


def upload(fleet: Fleet, data: bytes, chunk_bytes: int = 64 * 1024, **meta: Any) -> str:
    """POST and PATCH a whole clip; its sha256."""
    digest = sha(data)
    r = begin(fleet, data, **meta)
    assert r.status_code in (200, 201), r.text
    offset = r.json()["offset"]
    while offset < len(data):
        r = patch(fleet, digest, offset, data[offset : offset + chunk_bytes])
        assert r.status_code == 204, r.text
        offset = int(r.headers["Upload-Offset"])
    return digest


def store_of(fleet: Fleet) -> ClipStore:
    return ClipStore(fleet.settings.clips_root)


def row(fleet: Fleet, digest: str) -> sqlite3.Row:
    with fleet.db.read() as conn:
        return conn.execute("SELECT * FROM clips WHERE sha256 = ?", (digest,)).fetchone()


# -- the upload --------------------------------------------------------------------------


def test_an_upload_in_chunks_resumes_after_a_wrong_offset(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id, frames=6)
    digest, store = sha(data), store_of(fleet)
    r = begin(fleet, data)
    assert r.status_code == 201
    assert r.json() == {
        "sha256": digest,
        "bytes": len(data),
        "offset": 0,
        "complete": False,
        "requested": False,
    }
    first = patch(fleet, digest, 0, data[:1000])
    assert first.status_code == 204 and first.headers["Upload-Offset"] == "1000"
    # a robot that lost the answer and sends from the wrong place is told where to resume
    wrong = patch(fleet, digest, 500, data[500:1500])
    assert wrong.status_code == 409 and wrong.headers["Upload-Offset"] == "1000"
    assert "resume from 1000" in wrong.json()["detail"]
    head = fleet.client.head(f"/api/v1/clips/{digest}", headers=fleet.auth("robot"))
    assert head.status_code == 200 and head.headers["Upload-Offset"] == "1000"
    assert head.headers["Upload-Length"] == str(len(data))
    assert store.held(digest) == 1000 and not store.stored(digest).exists()
    # half a clip is not stored: no file in stored/, the row uploading, no download
    assert row(fleet, digest)["state"] == "uploading"
    assert row(fleet, digest)["bytes_received"] == 1000
    half = fleet.client.get(f"/api/v1/clips/{digest}/download", headers=fleet.auth("viewer"))
    assert half.status_code == 409
    offset = 1000
    while offset < len(data):
        r = patch(fleet, digest, offset, data[offset : offset + 4096])
        assert r.status_code == 204, r.text
        offset = int(r.headers["Upload-Offset"])
    assert offset == len(data)
    assert store.stored(digest).read_bytes() == data and not store.partial(digest).exists()
    stored = row(fleet, digest)
    assert (stored["state"], stored["frame_count"], stored["bytes_received"]) == (
        "stored",
        6,
        len(data),
    )
    assert (stored["frame_width"], stored["frame_height"]) == (WIDTH, HEIGHT)
    assert store.stored(digest).stat().st_mode & 0o077 == 0  # the server's user only
    listed = fleet.client.get("/api/v1/clips", headers=fleet.auth("viewer")).json()
    assert [c["sha256"] for c in listed["items"]] == [digest]
    assert listed["items"][0]["download_url"] == f"/api/v1/clips/{digest}/download"
    download = fleet.client.get(listed["items"][0]["download_url"], headers=fleet.auth("viewer"))
    assert download.status_code == 200 and download.content == data
    assert download.headers["etag"] == f'"{digest}"'
    ranged = fleet.client.get(
        listed["items"][0]["download_url"],
        headers={**fleet.auth("viewer"), "Range": "bytes=10-19"},
    )
    assert ranged.status_code == 206 and ranged.content == data[10:20]


def test_announcing_a_clip_again_is_idempotent(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id)
    digest = sha(data)
    assert begin(fleet, data).status_code == 201
    assert patch(fleet, digest, 0, data[:100]).status_code == 204
    again = begin(fleet, data)
    assert again.status_code == 200 and again.json()["offset"] == 100
    assert not again.json()["complete"]
    assert patch(fleet, digest, 100, data[100:]).status_code == 204
    done = begin(fleet, data)
    assert done.status_code == 200
    assert done.json() == {
        "sha256": digest,
        "bytes": len(data),
        "offset": len(data),
        "complete": True,
        "requested": False,
    }
    # the last chunk sent again (its answer lost): the server says it holds everything
    late = patch(fleet, digest, 100, data[100:])
    assert late.status_code == 409 and late.headers["Upload-Offset"] == str(len(data))
    head = fleet.client.head(f"/api/v1/clips/{digest}", headers=fleet.auth("robot"))
    assert head.headers["Upload-Offset"] == str(len(data))
    with fleet.db.read() as conn:
        assert conn.execute("SELECT COUNT(*) FROM clips").fetchone()[0] == 1
    # the same hash with another size is another file: refused
    other = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/clips",
        json={"sha256": digest, "bytes": len(data) + 1, "meta": clip_meta(fleet.robot_id)},
        headers=fleet.auth("robot"),
    )
    assert other.status_code == 409 and "announced with" in other.json()["detail"]


def test_a_sha256_mismatch_is_refused_and_the_partial_discarded(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id)
    claimed = sha(data + b"x")
    assert begin(fleet, data, digest=claimed).status_code == 201
    assert patch(fleet, claimed, 0, data[:200]).status_code == 204
    r = patch(fleet, claimed, 200, data[200:])
    assert r.status_code == 422
    assert f"have sha256 {sha(data)}, not {claimed}" in r.json()["detail"]
    assert "send the clip again from offset 0" in r.json()["detail"]
    store = store_of(fleet)
    assert not store.partial(claimed).exists() and not store.stored(claimed).exists()
    refused = row(fleet, claimed)
    assert refused["state"] == "uploading" and refused["bytes_received"] == 0
    assert "sha256" in refused["refused"]
    head = fleet.client.head(f"/api/v1/clips/{claimed}", headers=fleet.auth("robot"))
    assert head.headers["Upload-Offset"] == "0"
    events = fleet.client.get("/api/v1/events", headers=fleet.auth("viewer")).json()["items"]
    assert events[0]["name"] == "clip_refused" and events[0]["robot_id"] == fleet.robot_id


def _drop_first_record(doc: dict[str, Any]) -> None:
    doc["frames"] = doc["frames"][1:]


BROKEN: dict[str, tuple[Callable[[int], bytes], str]] = {
    "not a zip": (lambda rid: b"PK not really a zip file, just bytes" * 20, "not a readable ZIP"),
    "no clip.json": (
        lambda rid: make_clip(rid, images={"clip.json": None}),
        "has no clip.json",
    ),
    "clip.json not JSON": (
        lambda rid: make_clip(rid, images={"clip.json": b"{not json"}),
        "clip.json is not UTF-8 JSON",
    ),
    "unknown trigger": (
        lambda rid: make_clip(rid, edit=lambda d: d.update(trigger="boredom")),
        "trigger",
    ),
    "a frame missing": (
        lambda rid: make_clip(rid, images={"frames/000001.jpg": None}),
        "frame 1's image frames/000001.jpg is not in the clip",
    ),
    "a record missing": (
        lambda rid: make_clip(rid, edit=_drop_first_record),
        "frame 0 has index 1",
    ),
    "an extra frame entry": (
        lambda rid: make_clip(rid, images={"frames/000099.jpg": frame_jpeg(99)}),
        "holds 4 frame images but clip.json lists 3 frames",
    ),
    "a frame that is not a JPEG": (
        lambda rid: make_clip(rid, images={"frames/000002.jpg": b"GIF89a" + bytes(100)}),
        "frames/000002.jpg is not a JPEG",
    ),
    "a frame of another size": (
        lambda rid: make_clip(rid, images={"frames/000000.jpg": frame_jpeg(0, 160, 120)}),
        "is 160x120, but clip.json says 320x240",
    ),
    "another robot's clip": (
        lambda rid: make_clip(rid + 1000),
        "names robot {rid_plus}, but robot {rid} sent it",
    ),
    "no frames": (lambda rid: make_clip(rid, frames=0), "lists no frames"),
}


@pytest.mark.parametrize("case", list(BROKEN))
def test_a_broken_clip_is_refused_with_its_reason(fleet: Fleet, case: str) -> None:
    build, reason = BROKEN[case]
    data = build(fleet.robot_id)
    reason = reason.format(rid_plus=fleet.robot_id + 1000, rid=fleet.robot_id)
    digest = sha(data)
    assert begin(fleet, data).status_code == 201
    r = patch(fleet, digest, 0, data)
    assert r.status_code == 422, r.text
    assert reason in r.json()["detail"], r.json()["detail"]
    store = store_of(fleet)
    assert not store.partial(digest).exists() and not store.stored(digest).exists()
    assert row(fleet, digest)["state"] == "uploading" and reason in row(fleet, digest)["refused"]
    got = fleet.client.get(f"/api/v1/clips/{digest}", headers=fleet.auth("viewer")).json()
    assert got["state"] == "uploading" and got["frames"] == [] and reason in got["refused"]


def test_the_size_limits(fleet: Fleet) -> None:
    limit = fleet.settings.max_clip_bytes
    big = fleet.client.post(
        f"/api/v1/robots/{fleet.robot_id}/clips",
        json={"sha256": "a" * 64, "bytes": limit + 1, "meta": clip_meta(fleet.robot_id)},
        headers=fleet.auth("robot"),
    )
    assert big.status_code == 413 and "CROPFOLLOW_MAX_CLIP_BYTES" in big.json()["detail"]
    data = make_clip(fleet.robot_id)
    digest = sha(data)
    assert begin(fleet, data).status_code == 201
    chunk = patch(fleet, digest, 0, bytes(1024 * 1024 + 1))
    assert chunk.status_code == 413 and "chunks of at most 1 MiB" in chunk.json()["detail"]
    past = patch(fleet, digest, 0, data + b"more")
    assert past.status_code == 413 and "goes past the clip's" in past.json()["detail"]
    assert store_of(fleet).held(digest) == 0  # nothing of either was written


def test_only_the_clips_robot_uploads_it(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id)
    digest = sha(data)
    c = fleet.client
    other_robot = {"Authorization": f"Bearer {fleet.other_robot_key}"}
    body = {"sha256": digest, "bytes": len(data), "meta": clip_meta(fleet.robot_id)}
    as_other = c.post(f"/api/v1/robots/{fleet.robot_id}/clips", json=body, headers=other_robot)
    assert as_other.status_code == 403
    assert begin(fleet, data).status_code == 201
    for headers in (other_robot, fleet.auth("admin")):
        r = c.patch(
            f"/api/v1/clips/{digest}",
            content=data,
            headers={**headers, **OCTET, "Upload-Offset": "0"},
        )
        assert r.status_code == 403
        assert c.head(f"/api/v1/clips/{digest}", headers=headers).status_code == 403
    assert c.patch(f"/api/v1/clips/{digest}", content=data, headers=OCTET).status_code == 401
    meta_other = {**body, "meta": clip_meta(fleet.other_robot_id)}
    named = c.post(
        f"/api/v1/robots/{fleet.robot_id}/clips", json=meta_other, headers=fleet.auth("robot")
    )
    assert named.status_code == 422 and "meta names robot" in named.json()["detail"]
    unknown = patch(fleet, "b" * 64, 0, b"x")
    assert unknown.status_code == 404 and "never announced" in unknown.json()["detail"]
    assert store_of(fleet).held(digest) == 0


def test_a_failed_move_never_leaves_a_clip_looking_stored(
    fleet: Fleet, monkeypatch: pytest.MonkeyPatch
) -> None:
    data = make_clip(fleet.robot_id)
    digest = sha(data)
    assert begin(fleet, data).status_code == 201

    def full_disk(self: ClipStore, sha256: str) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ClipStore, "promote", full_disk)
    with pytest.raises(OSError, match="No space"):
        patch(fleet, digest, 0, data)
    assert row(fleet, digest)["state"] == "uploading"
    assert not store_of(fleet).stored(digest).exists()
    monkeypatch.undo()
    # the whole partial is still there: the robot's POST says so, an empty PATCH finishes it
    again = begin(fleet, data).json()
    assert again["offset"] == len(data) and not again["complete"]
    r = patch(fleet, digest, len(data), b"")
    assert r.status_code == 204 and row(fleet, digest)["state"] == "stored"


# -- people ------------------------------------------------------------------------------


def _run(fleet: Fleet, robot_id: int | None = None) -> str:
    c, agro = fleet.client, fleet.auth("agronomist")
    with fleet.db.read() as conn:
        field = conn.execute("SELECT id FROM fields WHERE name = 'clips'").fetchone()
    if field is None:
        r = c.post(
            "/api/v1/fields",
            json={"name": "clips", "crop": "corn", "row_spacing_m": 0.76},
            headers=agro,
        )
        field_id = r.json()["id"]
    else:
        field_id = field["id"]
    rid = robot_id or fleet.robot_id
    run = c.post(
        f"/api/v1/robots/{rid}/runs",
        json={"field_id": field_id, "row": "12", "speed_mps": 0.5, "growth_stage": "late"},
        headers=agro,
    )
    assert run.status_code == 201, run.text
    with fleet.db.write() as conn:  # ended, so that the robot may start another
        conn.execute("UPDATE runs SET ended_utc = started_utc WHERE id = ?", (run.json()["id"],))
    return run.json()["id"]


def _intervention(fleet: Fleet, run_id: str, distance_m: float) -> int:
    r = fleet.client.post(
        f"/api/v1/runs/{run_id}/interventions",
        json={"distance_along_row_m": distance_m, "cause": "stalk_contact"},
        headers=fleet.auth("agronomist"),
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_a_clip_is_tied_to_the_intervention_it_shows(fleet: Fleet) -> None:
    run = _run(fleet)
    before = _intervention(fleet, run, 12.3)
    _intervention(fleet, run, 30.0)
    near = upload(fleet, make_clip(fleet.robot_id, run_id=run), run_id=run)
    assert row(fleet, near)["intervention_id"] == before  # matched when it was announced
    # a help request's clip goes up before the person answers; the answer's intervention
    # finds it (m0008's trigger), and a nearer one later takes it over
    help_meta = {"run_id": run, "trigger": "help_request", "tags": {"distance_m": 50.0}}
    asked = upload(fleet, make_clip(fleet.robot_id, 4, **help_meta), **help_meta)
    assert row(fleet, asked)["intervention_id"] is None
    farther = _intervention(fleet, run, 50.8)
    assert row(fleet, asked)["intervention_id"] == farther
    answered = _intervention(fleet, run, 50.1)
    assert row(fleet, asked)["intervention_id"] == answered
    _intervention(fleet, run, 49.5)  # farther than the tie it has: no change
    assert row(fleet, asked)["intervention_id"] == answered
    # not an intervention's trigger, too far away, or another run: no tie
    capture_meta = {"run_id": run, "trigger": "capture", "tags": {"distance_m": 30.0}}
    captured = upload(fleet, make_clip(fleet.robot_id, 2, **capture_meta), **capture_meta)
    far_meta = {"run_id": run, "tags": {"distance_m": 31.5}}
    far = upload(fleet, make_clip(fleet.robot_id, 5, **far_meta), **far_meta)
    other_run = _run(fleet)
    other_meta = {"run_id": other_run, "tags": {"distance_m": 12.3}}
    other = upload(fleet, make_clip(fleet.robot_id, 6, **other_meta), **other_meta)
    for digest in (captured, far, other):
        assert row(fleet, digest)["intervention_id"] is None
    listed = fleet.client.get(
        f"/api/v1/clips?intervention_id={answered}", headers=fleet.auth("viewer")
    ).json()
    assert [c["sha256"] for c in listed["items"]] == [asked]


def test_the_list_filters(fleet: Fleet) -> None:
    run = _run(fleet)
    a = upload(fleet, make_clip(fleet.robot_id, 2, run_id=run), run_id=run)
    b_meta = {"trigger": "high_sigma", "tags": {"model_version": "sim-0.2"}}
    b = upload(fleet, make_clip(fleet.robot_id, 3, **b_meta), **b_meta)
    pending = make_clip(fleet.robot_id, 4)
    assert begin(fleet, pending).status_code == 201
    c = sha(pending)
    with fleet.db.write() as conn:  # b is labelled (test_labels makes real labels)
        conn.execute(
            "INSERT INTO clip_labels (sha256, frame_index, annotation, heading_deg, "
            "distance_ratio, roll_deg, pitch_deg, camera, labelled_by, labelled_utc) "
            "VALUES (?, 0, '{}', 1, 0.5, 0, 10, '{}', 'user:agronomist', 't')",
            (b,),
        )

    def listed(query: str) -> list[str]:
        r = fleet.client.get(f"/api/v1/clips?{query}", headers=fleet.auth("viewer"))
        assert r.status_code == 200, r.text
        return sorted(item["sha256"] for item in r.json()["items"])

    assert listed("") == sorted([a, b, c])
    assert listed(f"robot_id={fleet.robot_id}") == sorted([a, b, c])
    assert listed(f"robot_id={fleet.other_robot_id}") == []
    assert listed(f"run_id={run}") == [a]
    assert listed("trigger=high_sigma") == [b]
    assert listed("model_version=sim-0.2") == [b]
    assert listed("model_version=sim-0.1") == sorted([a, c])
    assert listed("labelled=true") == [b]
    assert listed("labelled=false") == sorted([a, c])
    assert listed("state=uploading") == [c]
    assert listed("state=stored&labelled=false") == [a]
    page = fleet.client.get("/api/v1/clips?limit=2", headers=fleet.auth("viewer")).json()
    assert page["total"] == 3 and len(page["items"]) == 2 and page["limit"] == 2
    counts = fleet.client.get("/api/v1/clips?state=stored", headers=fleet.auth("viewer")).json()
    assert {i["sha256"]: i["labelled_frames"] for i in counts["items"]} == {a: 0, b: 1}
    r = fleet.client.get("/api/v1/clips?trigger=boredom", headers=fleet.auth("viewer"))
    assert r.status_code == 422


def test_a_clip_and_its_frames(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id, frames=4)
    digest = upload(fleet, data)
    c, viewer = fleet.client, fleet.auth("viewer")
    got = c.get(f"/api/v1/clips/{digest}", headers=viewer).json()
    assert got["state"] == "stored" and got["frame_count"] == 4 and got["labels"] == []
    assert got["camera"] == Camera.default().to_dict()
    assert got["calibration"]["default"] and got["calibration"]["camera"] == got["camera"]
    assert [f["index"] for f in got["frames"]] == [0, 1, 2, 3]
    first = got["frames"][1]
    assert first["perception"]["heading_deg"] == 2.5 and first["safety"] == "nominal"
    assert first["url"] == f"/api/v1/clips/{digest}/frames/1.jpg" and not first["labelled"]
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        expected = zf.read("frames/000001.jpg")
    # with the header
    frame = c.get(first["url"], headers=viewer)
    assert frame.status_code == 200 and frame.content == expected
    assert frame.headers["content-type"] == "image/jpeg"
    assert "immutable" in frame.headers["cache-control"]
    assert jpeg_size(frame.content) == (WIDTH, HEIGHT)
    # with a ticket, as an <img> loads it; never with the access token in the URL
    assert c.get(first["url"]).status_code == 401
    token = fleet.tokens["viewer"]
    assert c.get(f"{first['url']}?access_token={token}").status_code == 401
    ticket = c.post(f"/api/v1/clips/{digest}/frame-ticket", headers=viewer)
    assert ticket.status_code == 201 and ticket.json()["ticket"].startswith("cfl_")
    with_ticket = c.get(f"{first['url']}?ticket={ticket.json()['ticket']}")
    assert with_ticket.status_code == 200 and with_ticket.content == expected
    again = c.get(f"{got['frames'][3]['url']}?ticket={ticket.json()['ticket']}")
    assert again.status_code == 200  # many frames with one ticket
    other = upload(fleet, make_clip(fleet.robot_id, frames=2))
    refused = c.get(f"/api/v1/clips/{other}/frames/0.jpg?ticket={ticket.json()['ticket']}")
    assert refused.status_code == 401 and "not" in refused.json()["detail"]
    assert c.get(f"/api/v1/clips/{digest}/frames/0.jpg?ticket=cfl_forged").status_code == 401
    # a robot key opens no frame
    assert c.get(first["url"], headers=fleet.auth("robot")).status_code == 403
    # the ticket ends with the sign-in it came from
    assert c.post("/api/v1/auth/logout", headers=viewer).status_code == 204
    ended = c.get(f"{first['url']}?ticket={ticket.json()['ticket']}")
    assert ended.status_code == 401 and "sign-in has ended" in ended.json()["detail"]
    admin = fleet.auth("admin")
    assert c.get(f"/api/v1/clips/{digest}/frames/4.jpg", headers=admin).status_code == 404
    assert c.get(f"/api/v1/clips/{'c' * 64}", headers=admin).status_code == 404
    assert c.get("/api/v1/clips/not-a-hash", headers=admin).status_code == 422


def test_a_person_requests_a_clip_and_the_robot_learns_it(fleet: Fleet) -> None:
    data = make_clip(fleet.robot_id)
    digest = sha(data)
    assert begin(fleet, data).json()["requested"] is False
    c = fleet.client
    assert (
        c.post(f"/api/v1/clips/{digest}/request", headers=fleet.auth("viewer")).status_code == 403
    )
    r = c.post(f"/api/v1/clips/{digest}/request", headers=fleet.auth("agronomist"))
    assert r.status_code == 200 and r.json()["requested"]
    assert r.json()["requested_by"] == "user:agronomist"
    assert begin(fleet, data).json()["requested"] is True
    listed = c.get("/api/v1/clips?requested=true", headers=fleet.auth("viewer")).json()
    assert [i["sha256"] for i in listed["items"]] == [digest]
    audit = c.get("/api/v1/audit", headers=fleet.auth("admin")).json()["items"]
    assert audit[0]["action"] == "clip.request" and audit[0]["target"] == f"clip:{digest}"
    unknown = c.post(f"/api/v1/clips/{'d' * 64}/request", headers=fleet.auth("agronomist"))
    assert unknown.status_code == 404


def test_a_clips_reason(fleet: Fleet) -> None:
    digest = upload(fleet, make_clip(fleet.robot_id))
    c, url = fleet.client, f"/api/v1/clips/{digest}/reason"
    assert c.put(url, json={"reason": "gap"}, headers=fleet.auth("viewer")).status_code == 403
    r = c.put(url, json={"reason": "gap"}, headers=fleet.auth("agronomist"))
    assert r.status_code == 200 and r.json()["reason"] == "gap"
    assert r.json()["reason_by"] == "user:agronomist" and r.json()["reason_utc"]
    assert row(fleet, digest)["reason"] == "gap"
    listed = c.get("/api/v1/clips?reason=gap", headers=fleet.auth("viewer")).json()
    assert [i["sha256"] for i in listed["items"]] == [digest]
    bad = c.put(url, json={"reason": "bad luck"}, headers=fleet.auth("agronomist"))
    assert bad.status_code == 422 and row(fleet, digest)["reason"] == "gap"
    cleared = c.put(url, json={"reason": None}, headers=fleet.auth("agronomist"))
    assert cleared.json()["reason"] is None and cleared.json()["reason_by"] is None


def test_the_capture_route_sends_capture_clip_down_the_link(fleet: Fleet) -> None:
    c, url = fleet.client, f"/api/v1/robots/{fleet.robot_id}/capture"
    assert c.post(url, headers=fleet.auth("viewer")).status_code == 403
    offline = c.post(url, headers=fleet.auth("agronomist"))
    assert offline.status_code == 409 and "not connected" in offline.json()["detail"]
    with c.websocket_connect(
        f"/api/v1/robots/{fleet.robot_id}/link", headers=fleet.auth("robot")
    ) as ws:
        ws.send_json({"type": "hello", "protocol": PROTOCOL, "agent_version": "test"})
        assert ws.receive_json()["type"] == "welcome"
        r = c.post(url, headers=fleet.auth("agronomist"))
        assert r.status_code == 201, r.text
        assert r.json()["name"] == "capture_clip" and r.json()["args"] == {}
        command = ws.receive_json()
        assert command["type"] == "command" and command["name"] == "capture_clip"
        assert command["id"] == r.json()["id"] and command["args"] == {}
    with fleet.db.read() as conn:
        stored = conn.execute("SELECT name, issued_by FROM commands").fetchall()
    assert [tuple(s) for s in stored] == [("capture_clip", "user:agronomist")]
    assert c.post("/api/v1/robots/999/capture", headers=fleet.auth("agronomist")).status_code == 404


def test_the_migration_keeps_one_current_label_per_frame(fleet: Fleet) -> None:
    digest = upload(fleet, make_clip(fleet.robot_id))
    insert = (
        "INSERT INTO clip_labels (sha256, frame_index, annotation, heading_deg, distance_ratio, "
        "roll_deg, pitch_deg, camera, labelled_by, labelled_utc, superseded_utc) "
        "VALUES (?, 0, '{}', 1, 0.5, 0, 10, '{}', 'u', 't', ?)"
    )
    with fleet.db.write() as conn:
        conn.execute(insert, (digest, None))
        conn.execute(insert, (digest, "t2"))  # a superseded one beside it: fine
    with pytest.raises(sqlite3.IntegrityError), fleet.db.write() as conn:
        conn.execute(insert, (digest, None))
    with pytest.raises(sqlite3.IntegrityError), fleet.db.write() as conn:
        conn.execute("UPDATE clips SET reason = 'bad luck' WHERE sha256 = ?", (digest,))
