"""Clips from robots (docs/flywheel.md): resumable uploads, verification, storage by hash.

A clip's bytes arrive in chunks (``PATCH /clips/{sha256}`` with ``Upload-Offset``) into
``<clips>/partial/<sha256>.part``; the partial file's size is the upload's offset, so a
chunk half written when the server died is a shorter prefix the robot resumes after, never a
gap. When the last byte arrives the file is checked (``verify``: its sha256, then the ZIP:
``clip.json`` valid, every frame present, a JPEG of the size its record says, as many frame
entries as records) and moved, atomically, to ``<clips>/stored/<sha256>.cfclip`` before the
row says ``stored``: a half clip never looks stored. A clip that fails is discarded (its
partial deleted, the row back at offset 0, ``refused`` saying why, an event for the robot).
"""

from __future__ import annotations

import hashlib
import json
import os
import sqlite3
import threading
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from app.db import PRIVATE_DIR_MODE, PRIVATE_FILE_MODE, now_utc
from app.schemas.clips import ClipFile, ClipMeta

CLIP_SUFFIX = ".cfclip"
PARTIAL_SUFFIX = ".part"
MAX_CHUNK_BYTES = 1024 * 1024  # one PATCH's body (docs/flywheel.md); app.limits refuses more
CLIP_JSON = "clip.json"
FRAMES_PREFIX = "frames/"
# What one clip's parts may take in memory while it is read: generous bounds, not targets.
MAX_CLIP_JSON_BYTES = 8 * 1024 * 1024
MAX_FRAME_BYTES = 4 * 1024 * 1024  # one JPEG
MAX_FRAMES = 5000  # 15 s at 330 Hz: far more than any camera a robot keeps a clip of
JPEG_MAGIC = b"\xff\xd8\xff"  # SOI and the next marker's 0xFF (ITU T.81 B.1.1.2)
# The intervention-matching rule (migrations/m0008_clips.py says why; docs/server.md).
MATCH_TRIGGERS = ("intervention", "help_request")
MATCH_DISTANCE_M = 1.0
HASH_BLOCK_BYTES = 1024 * 1024
LOCK_STRIPES = 64  # uploads of different clips rarely share a lock; the same clip always does


class ClipError(ValueError):
    """A clip request refused; ``status`` is the HTTP status to answer, the message says why
    and what to do. ``offset`` (409) is what the server holds."""

    def __init__(self, message: str, status: int = 422, offset: int | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.offset = offset


@dataclass(frozen=True)
class ClipStore:
    """The clips' folder: ``stored/`` verified clips by hash, ``partial/`` uploads."""

    root: Path

    def stored(self, sha256: str) -> Path:
        return self.root / "stored" / f"{sha256}{CLIP_SUFFIX}"

    def partial(self, sha256: str) -> Path:
        return self.root / "partial" / f"{sha256}{PARTIAL_SUFFIX}"

    def held(self, sha256: str) -> int:
        """Bytes of the upload on disk: the offset the next chunk goes at."""
        try:
            return self.partial(sha256).stat().st_size
        except FileNotFoundError:
            return 0

    def append(self, sha256: str, offset: int, chunk: bytes) -> int:
        """Write ``chunk`` at ``offset`` (the partial's size) and return the new size."""
        path = self.partial(sha256)
        path.parent.mkdir(mode=PRIVATE_DIR_MODE, parents=True, exist_ok=True)
        fd = os.open(path, os.O_CREAT | os.O_WRONLY, PRIVATE_FILE_MODE)
        try:
            os.ftruncate(fd, offset)  # a longer partial than the offset is never kept
            os.lseek(fd, offset, os.SEEK_SET)
            view = memoryview(chunk)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        return offset + len(chunk)

    def discard(self, sha256: str) -> None:
        self.partial(sha256).unlink(missing_ok=True)

    def promote(self, sha256: str) -> Path:
        """Move a verified partial to its stored place, durably and atomically."""
        src, dst = self.partial(sha256), self.stored(sha256)
        dst.parent.mkdir(mode=PRIVATE_DIR_MODE, parents=True, exist_ok=True)
        fd = os.open(src, os.O_RDONLY)
        try:
            os.fsync(fd)  # the bytes reach the disk before the name does
        finally:
            os.close(fd)
        os.replace(src, dst)
        dir_fd = os.open(dst.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
        return dst


class UploadLocks:
    """One lock per clip (striped): two chunks of one clip never interleave on disk."""

    def __init__(self, stripes: int = LOCK_STRIPES) -> None:
        self._locks = [threading.Lock() for _ in range(stripes)]

    def of(self, sha256: str) -> threading.Lock:
        return self._locks[int(sha256[:8], 16) % len(self._locks)]


# -- reading a clip file ------------------------------------------------------------------


def _no_constant(name: str) -> None:
    """``NaN``, ``Infinity``: JSON has no such numbers; read as null (unknown)."""
    return None


def _problems(exc: ValidationError) -> str:
    shown = [f"{'.'.join(map(str, e['loc'])) or 'clip.json'}: {e['msg']}" for e in exc.errors()[:5]]
    more = f" (and {exc.error_count() - 5} more)" if exc.error_count() > 5 else ""
    return "; ".join(shown) + more


def parse_clip_json(data: bytes) -> ClipFile:
    """``clip.json``'s bytes as a ``ClipFile``, its frames checked against each other;
    ClipError saying what is wrong."""
    try:
        raw = json.loads(data.decode("utf-8"), parse_constant=_no_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ClipError(f"clip.json is not UTF-8 JSON: {exc}") from None
    try:
        clip = ClipFile.model_validate(raw)
    except ValidationError as exc:
        raise ClipError(f"clip.json is not a valid clip description: {_problems(exc)}") from None
    if not clip.frames:
        raise ClipError("clip.json lists no frames; a clip holds at least one")
    if len(clip.frames) > MAX_FRAMES:
        raise ClipError(f"clip.json lists {len(clip.frames)} frames; at most {MAX_FRAMES}")
    for position, frame in enumerate(clip.frames):
        if frame.index != position:
            raise ClipError(
                f"clip.json's frame {position} has index {frame.index}; frames are numbered "
                "0, 1, 2, … in the order listed"
            )
    stamps = [f.stamp_s for f in clip.frames]
    late = next((i for i in range(1, len(stamps)) if stamps[i] < stamps[i - 1]), None)
    if late is not None:
        raise ClipError(
            f"clip.json's frame {late} (stamp {stamps[late]} s) comes before frame "
            f"{late - 1} ({stamps[late - 1]} s); frames are listed in time order"
        )
    sizes = {(f.width, f.height) for f in clip.frames}
    if len(sizes) > 1:
        raise ClipError(
            f"clip.json's frames have {len(sizes)} sizes ({', '.join(f'{w}x{h}' for w, h in sorted(sizes))}); "
            "a clip's frames are all one size"
        )
    images = [f.image for f in clip.frames]
    if len(set(images)) != len(images):
        raise ClipError("clip.json names one image for two frames; each frame has its own")
    return clip


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header (SOFn, ITU T.81 B.2.2); None when the data
    is not a JPEG or has no frame header before its scan."""
    if not data.startswith(JPEG_MAGIC):
        return None
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD7:  # no length field
            i += 2
            continue
        if marker == 0xDA:  # start of scan: no frame header came first
            return None
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > len(data):
                return None
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
            return width, height
        i += 2 + length
    return None


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(HASH_BLOCK_BYTES):
            digest.update(block)
    return digest.hexdigest()


def _read_entry(zf: zipfile.ZipFile, name: str, max_bytes: int, what: str) -> bytes:
    info = zf.getinfo(name)
    if info.file_size > max_bytes:
        raise ClipError(f"{what} ({name}) is {info.file_size} bytes; at most {max_bytes}")
    with zf.open(info) as f:
        data = f.read(max_bytes + 1)  # the CRC is checked as the entry's end is read
    if len(data) > max_bytes:
        raise ClipError(f"{what} ({name}) inflates past {max_bytes} bytes")
    return data


def verify(path: Path, sha256: str, robot_id: int) -> ClipFile:
    """The clip file at ``path`` if it is the clip it claims to be; ClipError saying what
    is wrong otherwise (the caller discards it)."""
    actual = file_sha256(path)
    if actual != sha256:
        raise ClipError(
            f"the bytes received have sha256 {actual}, not {sha256}: the file changed while "
            "it was sent, or a chunk was sent at the wrong offset; send the clip again from 0"
        )
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            if CLIP_JSON not in names:
                raise ClipError("the clip has no clip.json (docs/flywheel.md, the clip file)")
            clip = parse_clip_json(_read_entry(zf, CLIP_JSON, MAX_CLIP_JSON_BYTES, "clip.json"))
            if clip.robot_id is not None and clip.robot_id != robot_id:
                raise ClipError(
                    f"clip.json names robot {clip.robot_id}, but robot {robot_id} sent it; a "
                    "robot uploads its own clips"
                )
            for frame in clip.frames:
                if frame.image not in names:
                    raise ClipError(f"frame {frame.index}'s image {frame.image} is not in the clip")
                data = _read_entry(zf, frame.image, MAX_FRAME_BYTES, f"frame {frame.index}")
                size = jpeg_size(data)
                if size is None:
                    raise ClipError(f"frame {frame.index}'s image {frame.image} is not a JPEG")
                if size != (frame.width, frame.height):
                    raise ClipError(
                        f"frame {frame.index}'s image {frame.image} is {size[0]}x{size[1]}, "
                        f"but clip.json says {frame.width}x{frame.height}"
                    )
            entries = {n for n in names if n.startswith(FRAMES_PREFIX) and not n.endswith("/")}
            if len(entries) != len(clip.frames):
                raise ClipError(
                    f"the clip holds {len(entries)} frame images but clip.json lists "
                    f"{len(clip.frames)} frames; every image under frames/ is one of its frames"
                )
    except zipfile.BadZipFile as exc:
        raise ClipError(f"the clip is not a readable ZIP file: {exc}") from None
    except (zipfile.LargeZipFile, NotImplementedError, RuntimeError, EOFError, OSError,
            zlib.error) as exc:  # fmt: skip
        # an unsupported compression, an encrypted entry, a truncated or corrupt one
        raise ClipError(f"the clip's ZIP cannot be read: {exc}") from None
    return clip


def read_clip(path: Path) -> ClipFile:
    """A stored clip's ``clip.json`` (verified when it was stored)."""
    with zipfile.ZipFile(path) as zf:
        return parse_clip_json(_read_entry(zf, CLIP_JSON, MAX_CLIP_JSON_BYTES, "clip.json"))


def frame_jpeg(path: Path, index: int) -> bytes | None:
    """A stored clip's frame ``index`` as JPEG bytes; None when it has no such frame."""
    with zipfile.ZipFile(path) as zf:
        clip = parse_clip_json(_read_entry(zf, CLIP_JSON, MAX_CLIP_JSON_BYTES, "clip.json"))
        if not 0 <= index < len(clip.frames):
            return None
        return _read_entry(zf, clip.frames[index].image, MAX_FRAME_BYTES, f"frame {index}")


# -- rows ------------------------------------------------------------------------------------

# ClipPublic's columns: each clip's labelled frames counted in the same query.
COLUMNS = (
    "clips.*, (SELECT COUNT(*) FROM clip_labels l WHERE l.sha256 = clips.sha256 "
    "AND l.superseded_utc IS NULL) AS labelled_frames"
)


def download_url(sha256: str) -> str:
    return f"/api/v1/clips/{sha256}/download"


def frame_url(sha256: str, index: int) -> str:
    return f"/api/v1/clips/{sha256}/frames/{index}.jpg"


def public(row: sqlite3.Row) -> dict[str, Any]:
    """A stored row (with ``labelled_frames``) as ``ClipPublic``'s fields."""
    d = dict(row)
    d["tags"] = json.loads(d["tags"])
    d["requested"] = bool(d["requested"])
    d.pop("camera", None)
    d["download_url"] = download_url(d["sha256"]) if d["state"] == "stored" else None
    return d


def get(conn: sqlite3.Connection, sha256: str) -> sqlite3.Row | None:
    return conn.execute(f"SELECT {COLUMNS} FROM clips WHERE sha256 = ?", (sha256,)).fetchone()


def _meta_columns(meta: ClipMeta) -> dict[str, Any]:
    t = meta.tags
    return {
        "run_id": meta.run_id,
        "trigger": meta.trigger,
        "trigger_stamp_s": meta.trigger_stamp_s,
        "intervention_cause": meta.intervention_cause,
        "tags": t.model_dump_json(),
        "field_id": t.field_id,
        "row": t.row,
        "growth_stage": t.growth_stage,
        "distance_m": t.distance_m,
        "model_version": t.model_version,
    }


def begin(conn: sqlite3.Connection, robot_id: int, sha256: str, size: int, meta: ClipMeta) -> bool:
    """Make the clip's row (``uploading``) if it is new; True when it was made. ClipError
    (409) for a clip of another robot or begun with another size."""
    row = conn.execute("SELECT robot_id, bytes FROM clips WHERE sha256 = ?", (sha256,)).fetchone()
    if row is not None:
        if row["robot_id"] != robot_id:
            raise ClipError(f"clip {sha256} was announced by robot {row['robot_id']}", 409)
        if row["bytes"] != size:
            raise ClipError(
                f"clip {sha256} was announced with {row['bytes']} bytes, not {size}; the same "
                "hash is the same file",
                409,
            )
        return False
    now = now_utc()
    cols = {**_meta_columns(meta), "sha256": sha256, "robot_id": robot_id, "bytes": size}
    cols |= {"created_utc": now, "updated_utc": now}
    conn.execute(
        f"INSERT INTO clips ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
        list(cols.values()),
    )
    match_intervention(conn, sha256)
    return True


def mark_received(conn: sqlite3.Connection, sha256: str, held: int) -> None:
    conn.execute(
        "UPDATE clips SET bytes_received = ?, updated_utc = ? WHERE sha256 = ?",
        (held, now_utc(), sha256),
    )


def mark_stored(conn: sqlite3.Connection, sha256: str, clip: ClipFile) -> None:
    """The clip verified and on disk: its row from ``clip.json`` (authoritative)."""
    now = now_utc()
    first = clip.frames[0]
    cols = _meta_columns(clip) | {
        "camera": clip.camera.model_dump_json(),
        "frame_count": len(clip.frames),
        "frame_width": first.width,
        "frame_height": first.height,
        "state": "stored",
        "refused": None,
        "stored_utc": now,
        "updated_utc": now,
    }
    conn.execute(
        f"UPDATE clips SET {', '.join(f'{k} = ?' for k in cols)}, bytes_received = bytes "
        "WHERE sha256 = ?",
        [*cols.values(), sha256],
    )
    match_intervention(conn, sha256)


def mark_refused(conn: sqlite3.Connection, sha256: str, robot_id: int, reason: str) -> None:
    """A completed upload that failed its checks: back to offset 0, why kept, an event."""
    now = now_utc()
    conn.execute(
        "UPDATE clips SET bytes_received = 0, refused = ?, updated_utc = ? WHERE sha256 = ?",
        (reason, now, sha256),
    )
    conn.execute(
        "INSERT INTO events (robot_id, time_utc, level, name, detail) VALUES (?, ?, ?, ?, ?)",
        (
            robot_id,
            now,
            "warning",
            "clip_refused",
            json.dumps({"sha256": sha256, "reason": reason}),
        ),
    )


def match_intervention(conn: sqlite3.Connection, sha256: str) -> None:
    """Tie the clip to its intervention by the rule (MATCH_TRIGGERS, MATCH_DISTANCE_M; the
    same as m0008's trigger for interventions that come later); none when no intervention
    matches yet (the trigger ties a later one)."""
    row = conn.execute(
        "SELECT i.id FROM clips c JOIN interventions i ON i.run_id = c.run_id "
        "AND i.robot_id = c.robot_id WHERE c.sha256 = ? AND c.distance_m IS NOT NULL "
        f"AND c.trigger IN ({', '.join('?' * len(MATCH_TRIGGERS))}) "
        "AND abs(c.distance_m - i.distance_along_row_m) <= ? "
        "ORDER BY abs(c.distance_m - i.distance_along_row_m), i.id LIMIT 1",
        (sha256, *MATCH_TRIGGERS, MATCH_DISTANCE_M),
    ).fetchone()
    conn.execute(
        "UPDATE clips SET intervention_id = ? WHERE sha256 = ?",
        (row["id"] if row else None, sha256),
    )
