"""Model packages: one signed file with the ONNX network(s) and a manifest.

A package is a zip archive holding ``manifest.json``, ``manifest.sig`` (an Ed25519 signature
over the manifest's exact bytes) and the files the manifest lists with their sha256. It is
refused, with a message that says which, when it is truncated or not a package, when the
signature is missing, wrong, or from a key that is not trusted, when the manifest is
incomplete, or when a file is missing, extra, or fails its checksum. Whether the network
takes the declared input is checked where onnxruntime lives (``robot_agent.perception``).

Keys are Ed25519, stored as PEM; a key's id is the first 16 hex digits of the sha256 of its
raw public bytes. Signing uses the maintained ``cryptography`` library rather than our own
curve arithmetic.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal
from zlib import error as zlib_error

import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cropfollow.keypoints import KEYPOINT_OUTPUTS, KEYPOINT_SIGMA_OUTPUTS
from cropfollow.messages import check_version
from cropfollow.preprocess import InputSpec

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
SIGNATURE = "manifest.sig"
PACKAGE_SUFFIX = ".cfpkg"


@dataclass(frozen=True)
class PackageLimits:
    """The most a package's entries may inflate to, checked against each entry's declared
    size before it is read and again while reading (a declared size can lie): a zip of a
    run of zeros inflates ~1,000-fold, so a 1 MB upload could otherwise be a 1 GiB manifest."""

    manifest_bytes: int = 1024 * 1024  # a manifest is ~1-2 KB (docs/models.md); metrics dicts grow
    signature_bytes: int = 1024  # 64 bytes of Ed25519 signature as 128 hex digits and a newline
    # One network: an fp32 ResNet-50 is ~100 MB of ONNX; the server takes 200 MiB packages
    # (CROPFOLLOW_MAX_UPLOAD_BYTES) and ONNX weights barely compress.
    file_bytes: int = 512 * 1024 * 1024
    total_bytes: int = 1024 * 1024 * 1024  # every entry together
    entries: int = 64  # manifest, signature and the networks (fp32, int8, a few spares)


LIMITS = PackageLimits()


class PackageError(ValueError):
    """A package that must not be used; the message says why."""


class OutputSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    unit: str
    description: str = ""


class FileEntry(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    bytes: int = Field(ge=0)


class SelfTestVector(BaseModel):
    """One input frame and the outputs the packer's onnxruntime computed for it."""

    model_config = ConfigDict(extra="forbid")
    # RGB uint8 (height, width, 3) at the manifest's input size, before normalisation, so the
    # robot's own ``cropfollow.preprocess.normalise`` is part of what the vector checks
    frame_rgb_zlib_b64: str
    frame_sha256: str = Field(pattern=r"^[0-9a-f]{64}$")  # of the raw RGB bytes
    outputs: dict[str, float]


class SelfTestVectors(BaseModel):
    """The package's own test vectors (DESIGN.md, "Model packages and OTA"): the robot's
    self-test runs the network on each frame and compares every output within ``tolerance``."""

    model_config = ConfigDict(extra="forbid")
    tolerance: dict[str, float]  # absolute, per output name, in the output's unit
    vectors: list[SelfTestVector] = Field(min_length=1, max_length=16)


class Manifest(BaseModel):
    """What a package holds and how to feed its network (DESIGN.md, "Model packages")."""

    model_config = ConfigDict(extra="forbid")
    format_version: int
    name: str = Field(min_length=1, max_length=200)
    version: str = Field(min_length=1)
    created_utc: str
    architecture: str
    variant: Literal["separate", "combined"]
    # the model family (docs/perception.md): regression networks output φ and d; keypoint
    # networks output the rows' keypoints in input pixels, decoded with the robot's camera
    # calibration and attitude (cropfollow.keypoints). Written only for keypoints, so that a
    # regression package's manifest stays what robots before families accept.
    family: Literal["regression", "keypoints"] = "regression"
    precision: Literal["fp32", "int8"]
    network: str  # the ONNX file to run
    input: dict[str, Any]  # cropfollow.preprocess.InputSpec.to_dict()
    input_name: str
    outputs: list[OutputSpec]
    training: dict[str, Any]
    metrics: dict[str, Any]
    files: dict[str, FileEntry]
    signer: str  # key id
    # optional: packages made before test vectors existed still open (the robot's self-test
    # then refuses them, docs/ota.md "Self-test")
    test_vectors: SelfTestVectors | None = None
    # optional: a second network for the frames where ``network``'s result sees only one row
    # with the canopy open, trained on such frames (robot_agent.perception; docs/perception.md,
    # "Following one row"). Same input and outputs as ``network``; its own test vectors.
    # Written only when present, so that a package without it keeps the manifest it had.
    one_row_network: str | None = None
    one_row_test_vectors: SelfTestVectors | None = None

    @field_validator("version")
    @classmethod
    def _safe_version(cls, v: str) -> str:
        # a version names the stored file and the download URL: cropfollow.messages' pattern
        return check_version(v)

    def networks(self) -> tuple[str, ...]:
        """The ONNX files the package runs: the main network, then the one-row network."""
        return (self.network,) + (() if self.one_row_network is None else (self.one_row_network,))


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


# -- keys ------------------------------------------------------------------------------------


def generate_keypair() -> tuple[bytes, bytes]:
    """(private PEM, public PEM) of a new Ed25519 key."""
    key = Ed25519PrivateKey.generate()
    private = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    public = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    return private, public


def write_keypair(directory: Path, name: str = "signing") -> tuple[Path, Path]:
    """Write NAME.key (owner-only) and NAME.pub; refuse to overwrite an existing key."""
    directory.mkdir(parents=True, exist_ok=True)
    private_path, public_path = directory / f"{name}.key", directory / f"{name}.pub"
    for p in (private_path, public_path):
        if p.exists():
            raise PackageError(
                f"{p} exists; a signing key is never overwritten (choose another --name or folder)"
            )
    private, public = generate_keypair()
    fd = os.open(private_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private)
    public_path.write_bytes(public)
    return private_path, public_path


def load_private_key(path: Path) -> Ed25519PrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise PackageError(f"cannot read the Ed25519 private key {path}: {exc}") from exc
    if not isinstance(key, Ed25519PrivateKey):
        raise PackageError(f"{path} is not an Ed25519 private key")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    try:
        key = serialization.load_pem_public_key(path.read_bytes())
    except (OSError, ValueError, TypeError) as exc:
        raise PackageError(f"cannot read the Ed25519 public key {path}: {exc}") from exc
    if not isinstance(key, Ed25519PublicKey):
        raise PackageError(f"{path} is not an Ed25519 public key")
    return key


def key_id(public: Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return sha256_hex(raw)[:16]


# -- packing and opening ----------------------------------------------------------------------


def pack(
    manifest_fields: dict[str, Any], files: dict[str, bytes], private_key: Ed25519PrivateKey
) -> bytes:
    """Build a signed package; ``manifest_fields`` is the manifest less ``files`` and ``signer``."""
    for name in files:
        if name in (MANIFEST, SIGNATURE) or "/" in name or name.startswith("."):
            raise PackageError(f"file name {name!r} is not allowed in a package")
    fields = dict(manifest_fields)
    fields["files"] = {
        n: {"sha256": sha256_hex(b), "bytes": len(b)} for n, b in sorted(files.items())
    }
    fields["signer"] = key_id(private_key.public_key())
    fields.setdefault("format_version", FORMAT_VERSION)
    try:
        manifest = Manifest.model_validate(fields)
    except ValidationError as exc:
        raise PackageError(f"manifest is incomplete or wrong: {_describe(exc)}") from exc
    for network in manifest.networks():
        if network not in files:
            raise PackageError(f"the manifest's network {network!r} is not among the packed files")
    if manifest.one_row_network is not None and manifest.one_row_network == manifest.network:
        raise PackageError("the one-row network must be a file of its own, not the main network")
    # a package without vectors keeps the manifest it had before the field existed
    exclude = set()
    for optional in ("test_vectors", "one_row_network", "one_row_test_vectors"):
        if getattr(manifest, optional) is None:
            exclude.add(optional)
    if manifest.family == "regression":
        exclude.add("family")
    dump = manifest.model_dump(exclude=exclude or None)
    manifest_bytes = json.dumps(dump, indent=2, sort_keys=True).encode() + b"\n"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr(MANIFEST, manifest_bytes)
        z.writestr(SIGNATURE, private_key.sign(manifest_bytes).hex() + "\n")
        for name, data in sorted(files.items()):
            z.writestr(name, data)
    return buf.getvalue()


@dataclass(frozen=True)
class Package:
    manifest: Manifest
    files: dict[str, bytes]

    def network_bytes(self) -> bytes:
        return self.files[self.manifest.network]

    def one_row_network_bytes(self) -> bytes | None:
        """The one-row network (``Manifest.one_row_network``), None when the package has none."""
        name = self.manifest.one_row_network
        return None if name is None else self.files[name]


def _describe(exc: ValidationError) -> str:
    parts = []
    for err in exc.errors()[:5]:
        where = ".".join(str(p) for p in err["loc"])
        parts.append(f"{where}: {'missing' if err['type'] == 'missing' else err['msg']}")
    return "; ".join(parts)


def _read_entry(z: zipfile.ZipFile, info: zipfile.ZipInfo, limit: int) -> bytes:
    """An entry's bytes, refused past ``limit`` by its declared size and, since that can lie,
    by reading at most ``limit`` + 1 bytes."""
    if info.file_size > limit:
        raise PackageError(
            f"{info.filename} declares {info.file_size} bytes uncompressed; a package entry of "
            f"its kind may be at most {limit} bytes (a zip bomb, or not a model package)"
        )
    try:
        with z.open(info) as f:
            body = f.read(limit + 1)
    except (zipfile.BadZipFile, OSError, EOFError, zlib_error) as exc:
        raise PackageError(
            f"{info.filename} cannot be read from the package (damaged or truncated): {exc}"
        ) from exc
    if len(body) > limit:
        raise PackageError(
            f"{info.filename} inflates past {limit} bytes though it declares {info.file_size}: "
            "the package is damaged or built to exhaust memory"
        )
    return body


def open_package(
    data: bytes | Path, trusted: list[Ed25519PublicKey], limits: PackageLimits = LIMITS
) -> Package:
    """Verify and read a package; raise PackageError saying what is wrong. No entry is
    inflated past ``limits``, the signature is checked before any network is read."""
    raw = data.read_bytes() if isinstance(data, Path) else data
    try:
        z = zipfile.ZipFile(io.BytesIO(raw))
        infos = {i.filename: i for i in z.infolist()}
    except (zipfile.BadZipFile, OSError) as exc:
        raise PackageError("not a model package, or truncated: the archive cannot be read") from exc
    names = set(infos)
    with z:
        if len(z.infolist()) > limits.entries:
            raise PackageError(
                f"the package has {len(z.infolist())} entries; at most {limits.entries}"
            )
        declared = sum(i.file_size for i in infos.values())
        if declared > limits.total_bytes:
            raise PackageError(
                f"the package's entries declare {declared} bytes uncompressed; at most "
                f"{limits.total_bytes} in all (a zip bomb, or not a model package)"
            )
        if MANIFEST not in names:
            raise PackageError("the package has no manifest.json")
        if SIGNATURE not in names:
            raise PackageError("the package is not signed (no manifest.sig)")
        manifest_bytes = _read_entry(z, infos[MANIFEST], limits.manifest_bytes)
        try:
            signature = bytes.fromhex(
                _read_entry(z, infos[SIGNATURE], limits.signature_bytes).decode().strip()
            )
        except ValueError as exc:
            raise PackageError(f"the package is damaged: {exc}") from exc
        if not trusted:
            raise PackageError(
                "no trusted public key was given, so the signature cannot be checked"
            )
        for key in trusted:
            try:
                key.verify(signature, manifest_bytes)
                signer = key
                break
            except InvalidSignature:
                continue
        else:
            raise PackageError(
                "the signature does not verify with any trusted key: the package was signed by "
                "another key or its manifest was changed after signing"
            )
        try:
            manifest = Manifest.model_validate_json(manifest_bytes)
        except ValidationError as exc:
            raise PackageError(f"manifest is incomplete or wrong: {_describe(exc)}") from exc
        if manifest.signer != key_id(signer):
            raise PackageError(
                f"manifest names signer {manifest.signer} but was signed by {key_id(signer)}"
            )
        listed = set(manifest.files)
        extra = names - listed - {MANIFEST, SIGNATURE}
        if extra:
            raise PackageError(
                f"the package holds files its manifest does not list: {', '.join(sorted(extra))}"
            )
        files = {}
        for name, entry in manifest.files.items():
            if name not in names:
                raise PackageError(f"{name} is listed in the manifest but missing from the package")
            body = _read_entry(z, infos[name], limits.file_bytes)
            if len(body) != entry.bytes or sha256_hex(body) != entry.sha256:
                raise PackageError(f"checksum of {name} is wrong: the file was changed or damaged")
            files[name] = body
        for network in manifest.networks():
            if network not in files:
                raise PackageError(f"the manifest's network {network!r} is not in the package")
    return Package(manifest, files)


REQUIRED_OUTPUTS = ("heading_deg", "distance_ratio")  # what the estimator needs
# a keypoint network's outputs: the keypoints and their σ, from which φ, d and their σ come
REQUIRED_OUTPUTS_BY_FAMILY = {
    "regression": REQUIRED_OUTPUTS,
    "keypoints": KEYPOINT_OUTPUTS + KEYPOINT_SIGMA_OUTPUTS,
}


# -- test vectors --------------------------------------------------------------------------------


def encode_test_vector(frame_rgb: NDArray[np.uint8], outputs: dict[str, float]) -> SelfTestVector:
    """A vector from an RGB uint8 frame at the network's input size and its outputs."""
    if frame_rgb.dtype != np.uint8 or frame_rgb.ndim != 3 or frame_rgb.shape[2] != 3:
        raise PackageError(
            f"a test vector's frame must be RGB uint8 (height, width, 3), got {frame_rgb.dtype} "
            f"{frame_rgb.shape}"
        )
    bad = [n for n, v in outputs.items() if not math.isfinite(v)]
    if bad:
        raise PackageError(
            f"the network gave non-finite {', '.join(bad)} on a test frame; it cannot be packed"
        )
    raw = np.ascontiguousarray(frame_rgb).tobytes()
    return SelfTestVector(
        frame_rgb_zlib_b64=base64.b64encode(zlib.compress(raw, 9)).decode(),
        frame_sha256=sha256_hex(raw),
        outputs={n: float(v) for n, v in outputs.items()},
    )


def decode_test_frame(vector: SelfTestVector, spec: InputSpec) -> NDArray[np.uint8]:
    """The vector's frame as RGB uint8 (spec.height, spec.width, 3); PackageError if it is
    damaged or not of the manifest's input size."""
    try:
        raw = zlib.decompress(base64.b64decode(vector.frame_rgb_zlib_b64, validate=True))
    except (ValueError, zlib.error) as exc:
        raise PackageError(f"a test vector's frame cannot be decoded: {exc}") from exc
    if sha256_hex(raw) != vector.frame_sha256:
        raise PackageError("a test vector's frame fails its checksum")
    want = spec.height * spec.width * 3
    if len(raw) != want:
        raise PackageError(
            f"a test vector's frame holds {len(raw)} bytes; the manifest's input "
            f"{spec.width}x{spec.height} RGB needs {want}"
        )
    return np.frombuffer(raw, np.uint8).reshape(spec.height, spec.width, 3)


def check_network(package: Package, session: Any) -> InputSpec:
    """Refuse a network that does not take the manifest's input or lacks its outputs.

    ``session`` is an onnxruntime InferenceSession (duck-typed: this module does not import
    onnxruntime), so the robot and the server refuse a package for the same reasons.
    """
    m = package.manifest
    try:
        spec = InputSpec.from_dict(m.input)
    except (ValueError, TypeError) as exc:
        raise PackageError(f"the manifest's input is not usable: {exc}") from exc
    inputs = session.get_inputs()
    if len(inputs) != 1 or inputs[0].name != m.input_name:
        raise PackageError(
            f"the network's input is {[i.name for i in inputs]}, the manifest declares {m.input_name!r}"
        )
    shape = inputs[0].shape
    want = [3, spec.height, spec.width]
    if len(shape) != 4 or [int(s) if isinstance(s, int) else s for s in shape[1:]] != want:
        raise PackageError(
            f"the network takes input of shape {shape}, the manifest declares (N, {', '.join(map(str, want))})"
        )
    names = {o.name for o in session.get_outputs()}
    declared = {o.name for o in m.outputs}
    missing = (declared | set(REQUIRED_OUTPUTS_BY_FAMILY[m.family])) - names
    if missing:
        raise PackageError(
            f"the network lacks the output(s) {', '.join(sorted(missing))} that the manifest declares"
        )
    return spec
