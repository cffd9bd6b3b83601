"""Where the robot keeps its models: one folder per version, an atomic ``current`` pointer.

Layout under the updater's root::

    models/<version>/model.cfpkg     the package, byte for byte as downloaded
    models/<version>/manifest.json   its manifest, for people and tools
    models/current                   {"version", "sha256", "previous": {...} | null}
    staging/<version>-<sha12>.part   a download in progress

Every file is written to a temporary name beside it, fsynced, renamed over the old one and
its folder fsynced, so a process killed (or a power cut) at any point leaves either the old
file or the new one, never half of one. ``write_chunk`` is the one place bytes reach a file,
so a test can make the disk full there.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from cropfollow.messages import check_version

PACKAGE_FILE = "model.cfpkg"
MANIFEST_FILE = "manifest.json"
POINTER = "current"
TEMP_PREFIX = ".tmp-"
COPY_CHUNK_BYTES = 1024 * 1024


class StoreError(RuntimeError):
    """The model store cannot do what was asked; the message says why."""


def write_chunk(f: BinaryIO, data: bytes) -> None:
    """Write all of ``data`` to ``f`` (an OSError such as ENOSPC propagates)."""
    f.write(data)


def is_disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data``: temp file, fsync, rename, fsync the folder."""
    fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            for start in range(0, len(data), COPY_CHUNK_BYTES):
                write_chunk(f, data[start : start + COPY_CHUNK_BYTES])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while chunk := f.read(COPY_CHUNK_BYTES):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True)
class ModelRef:
    """One stored model: its version and the sha256 of its package file."""

    version: str
    sha256: str

    def to_dict(self) -> dict[str, str]:
        return {"version": self.version, "sha256": self.sha256}

    @classmethod
    def from_dict(cls, d: dict[str, str] | None) -> ModelRef | None:
        return None if d is None else cls(check_version(d["version"]), d["sha256"])


@dataclass(frozen=True)
class Pointer:
    current: ModelRef
    previous: ModelRef | None


class Store:
    """The models on this robot (module docstring)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.models = root / "models"
        self.staging = root / "staging"
        self.models.mkdir(parents=True, exist_ok=True)
        self.staging.mkdir(parents=True, exist_ok=True)
        self._remove_temps()

    def _remove_temps(self) -> None:
        """Temporary files a killed process left: never read, so removed at start."""
        for folder in (self.models, *[p for p in self.models.iterdir() if p.is_dir()]):
            for p in folder.glob(TEMP_PREFIX + "*"):
                p.unlink(missing_ok=True)

    # -- paths ---------------------------------------------------------------------------

    def folder(self, version: str) -> Path:
        return self.models / check_version(version)

    def package_path(self, version: str) -> Path:
        return self.folder(version) / PACKAGE_FILE

    def staging_path(self, version: str, sha256: str) -> Path:
        return self.staging / f"{check_version(version)}-{sha256[:12]}.part"

    # -- the pointer -----------------------------------------------------------------------

    def pointer(self) -> Pointer | None:
        path = self.models / POINTER
        if not path.exists():
            return None
        try:
            d = json.loads(path.read_text())
            current = ModelRef.from_dict(d["current"])
            assert current is not None
            return Pointer(current, ModelRef.from_dict(d.get("previous")))
        except (ValueError, KeyError, TypeError, AssertionError) as exc:
            raise StoreError(
                f"{path} is not a model pointer ({exc}); it is only ever written whole, so "
                "something outside the updater changed it: restore it or remove the models folder"
            ) from exc

    def current(self) -> ModelRef | None:
        p = self.pointer()
        return None if p is None else p.current

    def set_current(self, ref: ModelRef, previous: ModelRef | None) -> None:
        """Point ``current`` at ``ref`` (stored and checked by sha256 first), atomically."""
        if not self.holds(ref):
            raise StoreError(
                f"model {ref.version} is not stored intact (sha256 {ref.sha256[:12]}…); "
                "the pointer is not moved"
            )
        body = {
            "current": ref.to_dict(),
            "previous": None if previous is None else previous.to_dict(),
        }
        atomic_write(self.models / POINTER, (json.dumps(body, indent=2) + "\n").encode())

    # -- versions ----------------------------------------------------------------------------

    def holds(self, ref: ModelRef) -> bool:
        """Whether ``ref``'s package is stored and its bytes hash to ``ref.sha256``."""
        path = self.package_path(ref.version)
        return path.is_file() and file_sha256(path) == ref.sha256

    def stage(self, ref: ModelRef, source: Path, manifest_json: bytes) -> Path:
        """Copy the verified package ``source`` into ``models/<version>/``; a no-op when it is
        there intact. OSError (ENOSPC among them) propagates with nothing half-written."""
        if self.holds(ref):
            return self.package_path(ref.version)
        folder = self.folder(ref.version)
        folder.mkdir(exist_ok=True)
        fsync_dir(self.models)
        try:
            atomic_write(folder / MANIFEST_FILE, manifest_json)
            fd, tmp = tempfile.mkstemp(prefix=TEMP_PREFIX, dir=folder)
            try:
                with os.fdopen(fd, "wb") as out, source.open("rb") as src:
                    while chunk := src.read(COPY_CHUNK_BYTES):
                        write_chunk(out, chunk)
                    out.flush()
                    os.fsync(out.fileno())
                if file_sha256(Path(tmp)) != ref.sha256:
                    raise StoreError(f"the copy of {ref.version} does not hash to its sha256")
                os.replace(tmp, self.package_path(ref.version))
            finally:
                Path(tmp).unlink(missing_ok=True)
        except BaseException:
            if not self.package_path(ref.version).exists():
                shutil.rmtree(folder, ignore_errors=True)  # no half-stored version is left
            raise
        fsync_dir(folder)
        return self.package_path(ref.version)

    def versions(self) -> list[str]:
        return sorted(p.name for p in self.models.iterdir() if p.is_dir())

    def collect_garbage(self, keep: set[str], keep_extra: int) -> list[str]:
        """Remove version folders beyond the active and previous ones, ``keep`` and the
        ``keep_extra`` most recently staged others; returns the versions removed."""
        pointer = self.pointer()
        if pointer is not None:
            keep = keep | {pointer.current.version}
            if pointer.previous is not None:
                keep.add(pointer.previous.version)
        others = [v for v in self.versions() if v not in keep]
        others.sort(key=lambda v: self.folder(v).stat().st_mtime, reverse=True)
        removed = others[keep_extra:]
        for v in removed:
            shutil.rmtree(self.folder(v))
        return removed

    def remove_version(self, version: str) -> None:
        shutil.rmtree(self.folder(version), ignore_errors=True)

    def remove_staging(self, keep: Path | None = None) -> None:
        for p in self.staging.iterdir():
            if p != keep:
                p.unlink(missing_ok=True)
