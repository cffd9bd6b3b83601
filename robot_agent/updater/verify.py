"""Verify a downloaded package as the server does before it may be staged: size and sha256
against the deploy, then ``cropfollow.modelpack.open_package`` (signature against the
robot's trusted keys, complete manifest, every file's checksum) and ``check_network`` on an
onnxruntime session (the network loads and takes the declared input, gives the outputs),
for the one-row network too where the package has one."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from cropfollow.modelpack import Package, PackageError, open_package, sha256_hex
from robot_agent.perception import load_networks
from robot_agent.updater.journal import Deploy, Record
from robot_agent.updater.store import ModelRef

VERIFY_THREADS = 1  # verification runs beside the live perception; it may be slow, not greedy


@dataclass(frozen=True)
class Verified:
    package: Package
    session: Any  # onnxruntime.InferenceSession of the package's network
    manifest_json: bytes
    one_row_session: Any = None  # and of its one-row network, where it has one


def verify_package(path: Path, deploy: Deploy, trusted: list[Ed25519PublicKey]) -> Verified:
    """The package at ``path`` opened and checked; PackageError saying what is wrong."""
    data = path.read_bytes()
    if len(data) != deploy.bytes:
        raise PackageError(f"the package is {len(data)} bytes; the deploy says {deploy.bytes}")
    if sha256_hex(data) != deploy.sha256:
        raise PackageError(
            f"the package's sha256 {sha256_hex(data)[:12]}… is not the deploy's {deploy.sha256[:12]}…"
        )
    package = open_package(data, trusted)
    if package.manifest.version != deploy.version:
        raise PackageError(
            f"the package is version {package.manifest.version!r}; the deploy says {deploy.version!r}"
        )
    session, one_row_session = load_networks(package, VERIFY_THREADS)
    return Verified(
        package, session, package.manifest.model_dump_json(indent=2).encode(), one_row_session
    )


def order_refusal(deploy: Deploy, active: ModelRef | None, record: Record) -> str | None:
    """Why ``deploy`` may not go ahead on a robot running ``active``, or None.

    Version names have no total order (``sim-0.2``, ``2026.12.13-1``), so "older" is what
    this robot can know: a version it replaced with a newer one, or rolled back. Either is
    re-activated only by an explicit rollback deploy. The generation orders deploys
    (``Updater.offer``)."""
    if deploy.rollback:
        return None
    if deploy.version in record.rolled_back:
        return (
            f"version {deploy.version} was rolled back on this robot; it is re-activated only "
            "by an explicit rollback deploy"
        )
    if deploy.version in record.replaced and (active is None or active.version != deploy.version):
        return (
            f"version {deploy.version} is older than the active "
            f"{active.version if active else 'model'} (this robot replaced it); it is "
            "re-activated only by an explicit rollback deploy"
        )
    return None
