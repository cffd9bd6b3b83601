"""The robot's clip folder: clips by sha256, an index beside them, and a disk quota
(docs/robot.md, "Clips").

``folder/<sha256>.cfclip`` are the clips (``clipfile.write_atomic``); ``folder/index.json``
lists them in the order they were kept, each with its upload state (uploaded, requested by
a person, given up) and its clip.json without the frames (the upload's ``meta``). The index
is rewritten atomically (temp file, fsync, rename) at each change, so a restart finds it as
it was; on opening, the folder is reconciled with it: a half-written clip (``.part-*``) is
removed, a clip the index lacks (a crash between the two renames) is read back and listed,
an entry whose file is gone is dropped (reported if it was not uploaded), and a broken index
is rebuilt from the clips (reported; their upload state is then learnt from the server).

The quota counts the clips' bytes. To make room for a new clip the store evicts, oldest
first within each group: clips already uploaded (the server has them), clips the uploader
gave up on, clips not requested, and last clips a person requested. Evicting a clip the
server does not have is reported as an event (``clip_evicted``, warning) naming the clip
and why. A clip larger than the whole quota is not kept (``clip_dropped``).

Thread-safe: the recorder's writer adds clips while the uploader marks them.
"""

from __future__ import annotations

import json
import os
import threading
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from robot_agent.clips.clipfile import (
    CLIP_SUFFIX,
    PART_PREFIX,
    ClipFileError,
    ClipMeta,
    read_clip,
    sha256_hex,
    write_atomic,
)

INDEX_FILE = "index.json"
INDEX_VERSION = 1
DEFAULT_QUOTA_BYTES = 1 << 30  # [bytes] 1 GiB: hundreds of clips, a small part of a robot's disk

# name, level ("info" | "warning" | "error"), detail: the FleetReporter's event()
EventSink = Callable[[str, str, dict[str, Any]], None]


@dataclass
class StoredClip:
    sha256: str
    bytes: int
    seq: int  # the order clips were kept in: "oldest" is the lowest
    saved_utc: str
    trigger: str
    run_id: str | None
    meta: dict[str, Any]  # clip.json without frames
    uploaded: bool = False
    requested: bool = False  # a person asked for it (the server's answer said so)
    failed: str | None = None  # why the uploader gave it up

    @property
    def group(self) -> int:
        """Eviction order: uploaded, given up, unrequested, requested."""
        if self.uploaded:
            return 0
        if self.failed is not None:
            return 1
        return 3 if self.requested else 2


@dataclass
class _Index:
    clips: dict[str, StoredClip] = field(default_factory=dict)
    next_seq: int = 0


def _no_events(name: str, level: str, detail: dict[str, Any]) -> None:
    return None


class ClipStore:
    def __init__(
        self,
        folder: Path,
        quota_bytes: int = DEFAULT_QUOTA_BYTES,
        on_event: EventSink | None = None,
    ) -> None:
        if quota_bytes < 1:
            raise ValueError(f"the clip quota must be at least 1 byte, got {quota_bytes}")
        self.folder = Path(folder)
        self.quota_bytes = quota_bytes
        self.on_event = on_event or _no_events
        self._lock = threading.RLock()
        self.folder.mkdir(parents=True, exist_ok=True)
        self._index = self._load()
        with self._lock:
            self._evict_for(0, "the quota is smaller than the clips kept")
            self._save()

    # ---- reading ------------------------------------------------------------------------
    def path(self, sha256: str) -> Path:
        return self.folder / f"{sha256}{CLIP_SUFFIX}"

    def get(self, sha256: str) -> StoredClip | None:
        with self._lock:
            return self._index.clips.get(sha256)

    def entries(self) -> list[StoredClip]:
        """Every clip kept, oldest first."""
        with self._lock:
            return sorted(self._index.clips.values(), key=lambda c: c.seq)

    def used_bytes(self) -> int:
        with self._lock:
            return sum(c.bytes for c in self._index.clips.values())

    def to_upload(self) -> list[StoredClip]:
        """Clips the server does not have yet: the requested first, then oldest first."""
        waiting = [c for c in self.entries() if not c.uploaded and c.failed is None]
        return sorted(waiting, key=lambda c: (not c.requested, c.seq))

    # ---- writing ------------------------------------------------------------------------
    def add(self, data: bytes, meta: ClipMeta) -> StoredClip | None:
        """Keep one clip's bytes (named by their sha256); None if it cannot fit at all."""
        sha = sha256_hex(data)
        with self._lock:
            known = self._index.clips.get(sha)
            if known is not None and self.path(sha).is_file():
                return known  # the same bytes again: one clip
            if len(data) > self.quota_bytes:
                self.on_event(
                    "clip_dropped",
                    "warning",
                    {
                        "sha256": sha,
                        "trigger": meta.trigger,
                        "run_id": meta.run_id,
                        "bytes": len(data),
                        "reason": f"the clip is larger than the whole quota of "
                        f"{self.quota_bytes} bytes ([clips] quota_mib)",
                    },
                )
                return None
            self._evict_for(len(data), "the disk quota is full: room for a new clip")
            write_atomic(self.folder, data)
            entry = StoredClip(
                sha256=sha,
                bytes=len(data),
                seq=self._index.next_seq,
                saved_utc=datetime.now(UTC).isoformat(),
                trigger=meta.trigger,
                run_id=meta.run_id,
                meta=meta.without_frames(),
            )
            self._index.next_seq += 1
            self._index.clips[sha] = entry
            self._save()
            return entry

    def mark_uploaded(self, sha256: str) -> None:
        self._update(sha256, uploaded=True)

    def mark_requested(self, sha256: str, requested: bool = True) -> None:
        self._update(sha256, requested=requested)

    def mark_failed(self, sha256: str, reason: str) -> None:
        self._update(sha256, failed=reason)

    def remove(self, sha256: str, reason: str) -> None:
        """Drop a clip (its file corrupt or gone): ``clip_lost`` when the server lacks it."""
        with self._lock:
            entry = self._index.clips.get(sha256)
            if entry is None:
                return
            self._drop(entry, reason, "clip_lost")
            self._save()

    def _update(self, sha256: str, **changes: Any) -> None:
        with self._lock:
            entry = self._index.clips.get(sha256)
            if entry is None:
                return
            if all(getattr(entry, k) == v for k, v in changes.items()):
                return
            for k, v in changes.items():
                setattr(entry, k, v)
            self._save()

    def _evict_for(self, incoming: int, reason: str) -> None:
        used = sum(c.bytes for c in self._index.clips.values())
        order = sorted(self._index.clips.values(), key=lambda c: (c.group, c.seq))
        for entry in order:
            if used + incoming <= self.quota_bytes:
                break
            self._drop(entry, reason)
            used -= entry.bytes

    def _drop(self, entry: StoredClip, reason: str, event: str = "clip_evicted") -> None:
        self.path(entry.sha256).unlink(missing_ok=True)
        del self._index.clips[entry.sha256]
        if not entry.uploaded:
            self.on_event(
                event,
                "warning",
                {
                    "sha256": entry.sha256,
                    "trigger": entry.trigger,
                    "run_id": entry.run_id,
                    "bytes": entry.bytes,
                    "requested": entry.requested,
                    "reason": f"{reason}; it was not uploaded",
                },
            )

    # ---- the index on disk --------------------------------------------------------------
    def _save(self) -> None:
        data = {
            "version": INDEX_VERSION,
            "next_seq": self._index.next_seq,
            "clips": [asdict(c) for c in sorted(self._index.clips.values(), key=lambda c: c.seq)],
        }
        part = self.folder / f"{PART_PREFIX}{uuid.uuid4().hex}.json"
        try:
            with part.open("w", encoding="utf-8") as f:
                json.dump(data, f, indent=1)
                f.flush()
                os.fsync(f.fileno())
            os.replace(part, self.folder / INDEX_FILE)
        finally:
            part.unlink(missing_ok=True)

    def _load(self) -> _Index:
        for part in self.folder.glob(f"{PART_PREFIX}*"):
            part.unlink(missing_ok=True)  # a write a crash interrupted
        index = _Index()
        path = self.folder / INDEX_FILE
        if path.exists():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
                if data.get("version") != INDEX_VERSION:
                    raise ValueError(f"index version {data.get('version')!r}, not {INDEX_VERSION}")
                index.next_seq = int(data["next_seq"])
                for item in data["clips"]:
                    c = StoredClip(**item)
                    index.clips[c.sha256] = c
            except (OSError, ValueError, KeyError, TypeError) as exc:
                self.on_event(
                    "clip_index_rebuilt",
                    "warning",
                    {"folder": str(self.folder), "reason": f"{INDEX_FILE} unreadable: {exc}"},
                )
                index = _Index()
        for sha, entry in list(index.clips.items()):
            if not self.path(sha).is_file():
                del index.clips[sha]
                if not entry.uploaded:
                    self.on_event(
                        "clip_missing",
                        "warning",
                        {"sha256": sha, "trigger": entry.trigger, "run_id": entry.run_id,
                         "reason": "listed in the index but its file is gone; not uploaded"},
                    )  # fmt: skip
        files = sorted(self.folder.glob(f"*{CLIP_SUFFIX}"), key=lambda p: p.stat().st_mtime)
        for p in files:
            sha = p.name[: -len(CLIP_SUFFIX)]
            if sha in index.clips:
                continue
            try:
                meta, _ = read_clip(p)
            except ClipFileError as exc:
                p.unlink(missing_ok=True)
                self.on_event("clip_corrupt", "warning", {"file": p.name, "reason": str(exc)})
                continue
            index.clips[sha] = StoredClip(
                sha256=sha,
                bytes=p.stat().st_size,
                seq=index.next_seq,
                saved_utc=datetime.fromtimestamp(p.stat().st_mtime, UTC).isoformat(),
                trigger=meta.trigger,
                run_id=meta.run_id,
                meta=meta.without_frames(),
            )
            index.next_seq += 1
        return index
