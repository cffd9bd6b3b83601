"""`cropfollow dataset export`: the labelled frames of a fleet server's clips as a dataset
folder that `cropfollow train`, `evaluate` and `merge-datasets` read.

Through the server's API as a person (a viewer's account is enough): every stored clip with
a labelled frame (filtered by robot, model version, reason), each frame's current label (φ,
d, roll and pitch the server computed with the robot's camera calibration), and the frame's
JPEG. Writes ``OUT/images/<sha256[:16]>_<frame>.jpg`` and ``OUT/labels.csv`` with the columns
of `cropfollow sim dataset` (image, heading_deg, distance_ratio, run, crop, growth_stage,
roll_deg, pitch_deg) plus where each came from (clip, frame, robot, model_version, trigger,
reason, labelled_by). ``run`` is the clip's run, so training's split by run keeps each field
run on one side; a clip without a run is a run of its own.
"""

from __future__ import annotations

import csv
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx

EXPORT_COLUMNS = (
    "image", "heading_deg", "distance_ratio", "run", "crop", "growth_stage", "roll_deg",
    "pitch_deg", "clip", "frame", "robot_id", "model_version", "trigger", "reason",
    "labelled_by", "labelled_utc",
)  # fmt: skip
PAGE_LIMIT = 100  # the API's page size (app.pagination: at most 100 a page)
TIMEOUT_S = 30.0


class ExportError(RuntimeError):
    """An export that cannot go on; the message says what and how to fix it."""


@dataclass(frozen=True)
class ExportFilter:
    robot_ids: tuple[int, ...] = ()
    model_version: str | None = None
    reason: str | None = None


@dataclass(frozen=True)
class ExportResult:
    frames: int
    clips: int
    runs: int
    skipped: int  # labelled frames whose image could not be fetched (listed on stderr)


def _client(server: str, token: str | None, user: str | None, password: str | None) -> httpx.Client:
    if token is None and not (user and password):
        raise ExportError(
            "sign in: give --user NAME with the password in CROPFOLLOW_PASSWORD, or a token "
            "in CROPFOLLOW_TOKEN"
        )
    client = httpx.Client(base_url=server.rstrip("/") + "/api/v1", timeout=TIMEOUT_S)
    try:
        if token is None:
            r = client.post("/auth/token", data={"username": user, "password": password})
            if r.status_code != 200:
                raise ExportError(
                    f"{server} refused the sign-in of {user!r}: {r.status_code} {r.text[:300]}"
                )
            token = r.json()["access_token"]
    except httpx.HTTPError as exc:
        client.close()
        raise ExportError(f"cannot reach {server}: {exc}") from exc
    except ExportError:
        client.close()
        raise
    client.headers["Authorization"] = f"Bearer {token}"
    return client


def _get(client: httpx.Client, path: str, **params: Any) -> Any:
    try:
        r = client.get(path, params={k: v for k, v in params.items() if v is not None})
    except httpx.HTTPError as exc:
        raise ExportError(f"cannot reach the server for {path}: {exc}") from exc
    if r.status_code != 200:
        raise ExportError(f"GET {path}: {r.status_code} {r.text[:300]}")
    return r.json()


def _labelled_clips(client: httpx.Client, f: ExportFilter) -> Iterator[dict[str, Any]]:
    for robot_id in f.robot_ids or (None,):
        offset = 0
        while True:
            page = _get(
                client,
                "/clips",
                labelled="true",
                state="stored",
                robot_id=robot_id,
                model_version=f.model_version,
                reason=f.reason,
                limit=PAGE_LIMIT,
                offset=offset,
            )
            yield from page["items"]
            offset += len(page["items"])
            if not page["items"] or offset >= page["total"]:
                break


def export_dataset(
    server: str,
    out: Path,
    *,
    token: str | None = None,
    user: str | None = None,
    password: str | None = None,
    only: ExportFilter | None = None,
    log=print,  # type: ignore[no-untyped-def]
) -> ExportResult:
    """Write OUT as a dataset folder of SERVER's labelled clip frames (see the module)."""
    if (out / "labels.csv").exists():
        raise ExportError(f"{out} already holds a dataset (labels.csv); give a new --out folder")
    (out / "images").mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    crops: dict[int, str] = {}
    clips = skipped = 0
    client = _client(server, token, user, password)
    try:
        for clip in _labelled_clips(client, only or ExportFilter()):
            detail = _get(client, f"/clips/{clip['sha256']}")
            field_id = detail["field_id"]
            if field_id is not None and field_id not in crops:
                crops[field_id] = _get(client, f"/fields/{field_id}").get("crop", "")
            clips += 1
            for label in detail["labels"]:
                if label["superseded_utc"] is not None:
                    continue
                name = f"images/{clip['sha256'][:16]}_{label['frame_index']:06d}.jpg"
                r = client.get(f"/clips/{clip['sha256']}/frames/{label['frame_index']}.jpg")
                if r.status_code != 200:
                    skipped += 1
                    log(f"skipped {clip['sha256']} frame {label['frame_index']}: {r.status_code}")
                    continue
                (out / name).write_bytes(r.content)
                rows.append(
                    {
                        "image": name,
                        "heading_deg": f"{label['heading_deg']:.4f}",
                        "distance_ratio": f"{label['distance_ratio']:.5f}",
                        "run": detail["run_id"] or f"clip-{clip['sha256'][:16]}",
                        "crop": crops.get(field_id, "") if field_id is not None else "",
                        "growth_stage": detail["growth_stage"] or "",
                        "roll_deg": f"{label['roll_deg']:.4f}",
                        "pitch_deg": f"{label['pitch_deg']:.4f}",
                        "clip": clip["sha256"],
                        "frame": label["frame_index"],
                        "robot_id": detail["robot_id"],
                        "model_version": detail["model_version"] or "",
                        "trigger": detail["trigger"],
                        "reason": detail["reason"] or "",
                        "labelled_by": label["labelled_by"],
                        "labelled_utc": label["labelled_utc"],
                    }
                )
    finally:
        client.close()
    if not rows:
        raise ExportError(
            f"{server} has no labelled frames that match; label some in the tablet (Clips) first"
        )
    rows.sort(key=lambda r: (r["run"], r["clip"], r["frame"]))
    # labels.csv last and atomically: a folder with one is a whole dataset
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".labels-", suffix=".csv")
    with os.fdopen(fd, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=EXPORT_COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    Path(tmp).replace(out / "labels.csv")
    return ExportResult(len(rows), clips, len({r["run"] for r in rows}), skipped)
