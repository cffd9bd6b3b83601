"""The updater's journal: what it is doing, kept on disk so a restart resumes it.

One JSON file, replaced whole (temp file, fsync, rename, fsync the folder) at every change
of state and, during a download, every few hundred kilobytes, so a process killed at any
point finds the last state it wrote and nothing half-written.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from cropfollow.messages import check_version
from robot_agent.ota_types import UPDATE_STATES
from robot_agent.updater.store import ModelRef, atomic_write

JOURNAL_FILE = "journal.json"
JOURNAL_VERSION = 1


def utc_now() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


@dataclass(frozen=True)
class Deploy:
    """One deploy command: which package, from where, and the rollout's generation (a newer
    rollout's deploys carry a higher one). ``rollback`` marks a deploy that may re-activate
    a version this robot replaced or rolled back (docs/ota.md, "Which versions")."""

    version: str
    sha256: str
    bytes: int
    url: str  # relative to the server's base URL: /api/v1/models/<version>/download
    rollout_id: int | None = None
    # None: a server from before generations; such deploys are ordered by arrival
    generation: int | None = None
    rollback: bool = False
    command_id: str | None = None  # the deploy_model command it came by, echoed in reports

    def __post_init__(self) -> None:
        check_version(self.version)
        if len(self.sha256) != 64 or any(c not in "0123456789abcdef" for c in self.sha256):
            raise ValueError(f"deploy sha256 {self.sha256[:80]!r} is not 64 lower-case hex digits")
        if self.bytes < 1:
            raise ValueError(f"deploy bytes must be at least 1, got {self.bytes}")
        if not self.url.startswith("/"):
            raise ValueError(f"deploy url {self.url[:80]!r} must be a path on the server (/api/…)")

    @property
    def ref(self) -> ModelRef:
        return ModelRef(self.version, self.sha256)

    def same_deploy(self, other: Deploy) -> bool:
        """The same command delivered again (the link may repeat one)."""
        return self.same_package(other) and self.generation == other.generation

    def same_package(self, other: Deploy) -> bool:
        return self.version == other.version and self.sha256 == other.sha256

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Deploy:
        return cls(**d)


@dataclass(frozen=True)
class Record:
    """The journal's content. ``previous`` is the model that was active when activation
    began (restored by a rollback or a reboot before commit); ``replaced`` and
    ``rolled_back`` are the versions this robot moved away from (docs/ota.md)."""

    deploy: Deploy | None = None
    state: str | None = None
    detail: str = ""
    bytes_done: int = 0
    etag: str | None = None
    previous: ModelRef | None = None
    max_generation: int = -1
    replaced: tuple[str, ...] = ()
    rolled_back: tuple[str, ...] = ()
    started_utc: str = ""
    updated_utc: str = ""

    def with_(self, **changes: Any) -> Record:
        return replace(self, updated_utc=utc_now(), **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["replaced"], d["rolled_back"] = list(self.replaced), list(self.rolled_back)
        d["journal_version"] = JOURNAL_VERSION
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Record:
        if d.get("journal_version") != JOURNAL_VERSION:
            raise ValueError(
                f"journal_version {d.get('journal_version')!r}, expected {JOURNAL_VERSION}"
            )
        state = d.get("state")
        if state is not None and state not in UPDATE_STATES:
            raise ValueError(f"unknown state {state!r}")
        return cls(
            deploy=None if d.get("deploy") is None else Deploy.from_dict(d["deploy"]),
            state=state,
            detail=str(d.get("detail", "")),
            bytes_done=int(d.get("bytes_done", 0)),
            etag=d.get("etag"),
            previous=ModelRef.from_dict(d.get("previous")),
            max_generation=int(d.get("max_generation", -1)),
            replaced=tuple(d.get("replaced", ())),
            rolled_back=tuple(d.get("rolled_back", ())),
            started_utc=str(d.get("started_utc", "")),
            updated_utc=str(d.get("updated_utc", "")),
        )


@dataclass
class Journal:
    """Reads and writes ``<root>/journal.json``."""

    root: Path
    recovered_from: str = field(default="", init=False)  # why an unreadable journal was set aside

    @property
    def path(self) -> Path:
        return self.root / JOURNAL_FILE

    def load(self) -> Record:
        if not self.path.exists():
            return Record()
        try:
            return Record.from_dict(json.loads(self.path.read_text()))
        except (ValueError, TypeError, KeyError) as exc:
            # Only ever written whole, so this is damage from outside; the robot must still
            # boot on its active model, and the journal is kept for people to read.
            aside = self.path.with_name(JOURNAL_FILE + ".unreadable")
            self.path.replace(aside)
            self.recovered_from = f"the journal was unreadable ({exc}); set aside as {aside.name}"
            return Record()

    def save(self, record: Record) -> None:
        atomic_write(self.path, (json.dumps(record.to_dict(), indent=2) + "\n").encode())
