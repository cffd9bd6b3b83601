"""The model registry: verified uploads, immutable versions, aliases that move with history."""

from __future__ import annotations

import json
import os
import sqlite3
from pathlib import Path
from typing import Any, get_args

import numpy as np

from app.db import PRIVATE_DIR_MODE, now_utc, write_private
from app.schemas.models import Alias, AliasMoved
from cropfollow.modelpack import (
    PACKAGE_SUFFIX,
    Package,
    PackageError,
    check_network,
    load_public_key,
    open_package,
    sha256_hex,
)

ALIASES: tuple[Alias, ...] = get_args(Alias)


class RegistryError(ValueError):
    """An upload or alias move that is refused; ``status`` is the HTTP status to answer."""

    def __init__(self, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.status = status


def verify(data: bytes, trusted_keys: list[Path]) -> Package:
    """Signature, checksums, manifest, and the network loads and runs with its declared input."""
    if not trusted_keys:
        raise RegistryError(
            "the server trusts no model-signing key, so no package can be verified; set "
            "CROPFOLLOW_TRUSTED_KEYS='[\"path/to/key.pub\"]' and restart",
            status=503,
        )
    try:
        package = open_package(data, [load_public_key(p) for p in trusted_keys])
    except PackageError as exc:
        raise RegistryError(f"package refused: {exc}") from exc
    for label, network in (
        ("ONNX network", package.network_bytes()),
        ("one-row network", package.one_row_network_bytes()),
    ):
        if network is not None:
            _check_runs(package, network, label)
    return package


def store(
    conn: sqlite3.Connection, models_dir: Path, data: bytes, package: Package, who: str
) -> tuple[dict[str, Any], bool]:
    """Keep a verified package; returns (row, created). Same version, same bytes: not created."""
    m = package.manifest
    digest = sha256_hex(data)
    old = conn.execute("SELECT * FROM models WHERE version = ?", (m.version,)).fetchone()
    if old is not None:
        if old["sha256"] == digest:
            return public(old), False
        raise RegistryError(
            f"version {m.version} already exists with other contents; versions are immutable, "
            "so pack this model with a new --version",
            status=409,
        )
    models_dir.mkdir(mode=PRIVATE_DIR_MODE, parents=True, exist_ok=True)
    path = models_dir / f"{digest}{PACKAGE_SUFFIX}"
    tmp = path.with_suffix(".part")
    write_private(tmp, data)
    os.replace(tmp, path)  # atomic: a reader never sees half a package
    conn.execute(
        "INSERT INTO models (version, name, sha256, bytes, file, manifest, uploaded_by, "
        "uploaded_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        (m.version, m.name, digest, len(data), path.name, m.model_dump_json(), who, now_utc()),
    )
    return public(
        conn.execute("SELECT * FROM models WHERE version = ?", (m.version,)).fetchone()
    ), True


def robot_may_download(conn: sqlite3.Connection, robot_id: int, version: str) -> bool:
    """A robot downloads only what it was told to deploy: a ``deploy_model`` command for it
    naming this version that was not cancelled (by hand, or by a rollout or its rollback).
    (Robots follow no alias themselves: an alias reaches a robot as such a command.)"""
    return (
        conn.execute(
            "SELECT 1 FROM commands WHERE robot_id = ? AND name = 'deploy_model' "
            "AND state != 'cancelled' AND json_extract(args, '$.version') = ? LIMIT 1",
            (robot_id, version),
        ).fetchone()
        is not None
    )


def public(row: sqlite3.Row) -> dict[str, Any]:
    d = dict(row)
    d.pop("file", None)
    manifest = json.loads(d.pop("manifest"))
    d["manifest"] = {k: manifest[k] for k in manifest if k != "files"}
    d["metrics"] = manifest.get("metrics", {})
    return d


def move_alias(conn: sqlite3.Connection, alias: Alias, version: str, who: str) -> AliasMoved:
    if alias not in ALIASES:
        raise RegistryError(f"unknown alias {alias!r}; the aliases are {', '.join(ALIASES)}", 404)
    if conn.execute("SELECT 1 FROM models WHERE version = ?", (version,)).fetchone() is None:
        raise RegistryError(f"model version {version!r} is not in the registry", 404)
    now = now_utc()
    old = conn.execute("SELECT version FROM aliases WHERE alias = ?", (alias,)).fetchone()
    conn.execute(
        "INSERT INTO aliases (alias, version, moved_utc) VALUES (?, ?, ?) ON CONFLICT(alias) "
        "DO UPDATE SET version = excluded.version, moved_utc = excluded.moved_utc",
        (alias, version, now),
    )
    conn.execute(
        "INSERT INTO alias_history (alias, version, previous, moved_by, moved_utc) "
        "VALUES (?, ?, ?, ?, ?)",
        (alias, version, old["version"] if old else None, who, now),
    )
    return AliasMoved(
        alias=alias, version=version, previous=old["version"] if old else None, moved_utc=now
    )


def _check_runs(package: Package, network: bytes, label: str) -> None:
    """The network loads, takes the manifest's input and gives finite outputs on a blank frame."""
    import onnxruntime as ort

    try:
        session = ort.InferenceSession(network, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise RegistryError(f"package refused: the {label} does not load: {exc}") from exc
    try:
        spec = check_network(package, session)
        blank = np.zeros((1, 3, spec.height, spec.width), np.float32)
        outputs = session.run(None, {package.manifest.input_name: blank})
    except PackageError as exc:
        raise RegistryError(f"package refused: {exc}") from exc
    except Exception as exc:
        raise RegistryError(
            f"package refused: the {label} fails on its declared input: {exc}"
        ) from exc
    if not all(np.all(np.isfinite(o)) for o in outputs):
        raise RegistryError(
            f"package refused: the {label} gives non-finite outputs on a blank frame"
        )
