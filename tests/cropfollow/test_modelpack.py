"""Model packages: signing, verification, and refusal of every kind of bad package."""

from __future__ import annotations

import io
import json
import zipfile

import pytest

from cropfollow.modelpack import (
    PackageError,
    PackageLimits,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    open_package,
    pack,
    write_keypair,
)

NETWORK = b"\x08\x07fake-onnx-bytes" * 100


def _fields(**over) -> dict:
    base = {
        "name": "test",
        "version": "1.0.0",
        "created_utc": "2026-12-13T00:00:00Z",
        "architecture": "resnet18",
        "variant": "combined",
        "precision": "int8",
        "network": "model.int8.onnx",
        "input": {
            "width": 32,
            "height": 24,
            "channel_order": "RGB",
            "layout": "NCHW",
            "scale": "x / 255",
            "mean_rgb": [0.485, 0.456, 0.406],
            "std_rgb": [0.229, 0.224, 0.225],
        },
        "input_name": "image",
        "outputs": [
            {"name": "heading_deg", "unit": "deg"},
            {"name": "distance_ratio", "unit": "1"},
        ],
        "training": {"data": "sim"},
        "metrics": {},
    }
    base.update(over)
    return base


@pytest.fixture()
def keys(tmp_path):
    private, public = write_keypair(tmp_path)
    return load_private_key(private), load_public_key(public)


def _rezip(data: bytes, change) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as z:
        for name in src.namelist():
            body = change(name, src.read(name))
            if body is not None:
                z.writestr(name, body)
    return out.getvalue()


def test_pack_and_open_round_trip(keys) -> None:
    private, public = keys
    data = pack(_fields(), {"model.int8.onnx": NETWORK}, private)
    package = open_package(data, [public])
    assert package.network_bytes() == NETWORK
    assert package.manifest.signer == key_id(public)
    assert package.manifest.files["model.int8.onnx"].bytes == len(NETWORK)


def test_tampered_network_is_refused_by_checksum(keys) -> None:
    private, public = keys
    data = pack(_fields(), {"model.int8.onnx": NETWORK}, private)
    bad = _rezip(data, lambda n, b: b[:-1] + b"X" if n == "model.int8.onnx" else b)
    with pytest.raises(PackageError, match=r"checksum of model.int8.onnx is wrong"):
        open_package(bad, [public])


def test_tampered_manifest_is_refused_by_signature(keys) -> None:
    private, public = keys
    data = pack(_fields(), {"model.int8.onnx": NETWORK}, private)

    def edit(name, body):
        if name == "manifest.json":
            m = json.loads(body)
            m["version"] = "9.9.9"
            return json.dumps(m).encode()
        return body

    with pytest.raises(PackageError, match="signature does not verify"):
        open_package(_rezip(data, edit), [public])


def test_wrong_key_truncation_missing_signature_and_extra_files(keys) -> None:
    private, public = keys
    data = pack(_fields(), {"model.int8.onnx": NETWORK}, private)
    _, other_pem = generate_keypair()
    from cryptography.hazmat.primitives import serialization

    other = serialization.load_pem_public_key(other_pem)
    with pytest.raises(PackageError, match="signature does not verify with any trusted key"):
        open_package(data, [other])
    with pytest.raises(PackageError, match="truncated"):
        open_package(data[: len(data) // 2], [public])
    with pytest.raises(PackageError, match="not signed"):
        open_package(_rezip(data, lambda n, b: None if n == "manifest.sig" else b), [public])
    extra = _rezip(data, lambda n, b: b)
    buf = io.BytesIO(extra)
    with zipfile.ZipFile(buf, "a") as z:
        z.writestr("payload.sh", b"rm -rf /")
    with pytest.raises(PackageError, match=r"does not list: payload.sh"):
        open_package(buf.getvalue(), [public])
    with pytest.raises(PackageError, match="no trusted public key"):
        open_package(data, [])


def test_incomplete_manifest_is_refused(keys) -> None:
    private, public = keys
    fields = _fields()
    del fields["input"]
    with pytest.raises(PackageError, match="manifest is incomplete or wrong: input: missing"):
        pack(fields, {"model.int8.onnx": NETWORK}, private)
    with pytest.raises(PackageError, match=r"network 'other.onnx' is not among"):
        pack(_fields(network="other.onnx"), {"model.int8.onnx": NETWORK}, private)
    # A signed manifest that lacks a field (made by hand, signed by the right key).
    manifest = json.dumps({"format_version": 1, "name": "x"}).encode()
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("manifest.json", manifest)
        z.writestr("manifest.sig", private.sign(manifest).hex())
    with pytest.raises(PackageError, match="manifest is incomplete"):
        open_package(buf.getvalue(), [public])


def test_keys_are_never_overwritten(tmp_path) -> None:
    write_keypair(tmp_path)
    before = (tmp_path / "signing.key").read_bytes()
    with pytest.raises(PackageError, match="never overwritten"):
        write_keypair(tmp_path)
    assert (tmp_path / "signing.key").read_bytes() == before
    assert (tmp_path / "signing.key").stat().st_mode & 0o077 == 0


# -- zip bombs: nothing is inflated past its limit, and the manifest not before its size is checked


def _zip(entries: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, body in entries.items():
            z.writestr(name, body)
    return buf.getvalue()


def test_a_manifest_bomb_is_refused_by_its_declared_size(keys) -> None:
    _private, public = keys
    bomb = _zip({"manifest.json": bytes(20 * 1024 * 1024), "manifest.sig": b"00"})
    assert len(bomb) < 100_000  # 20 MB of zeros deflate ~1,000-fold
    with pytest.raises(
        PackageError, match=r"manifest.json declares 20971520 bytes .* at most 1048576"
    ):
        open_package(bomb, [public])


def test_a_size_that_lies_does_not_inflate_past_it(keys) -> None:
    """A zip whose headers declare 100 bytes for a 20 MB manifest: read stops at 100."""
    _private, public = keys
    data = bytearray(_zip({"manifest.json": bytes(20 * 1024 * 1024), "manifest.sig": b"00"}))
    size = (20 * 1024 * 1024).to_bytes(4, "little")
    assert data.count(size) == 2  # the local header's and the central directory's
    data[:] = data.replace(size, (100).to_bytes(4, "little"))
    with pytest.raises(PackageError, match=r"manifest.json cannot be read .*damaged"):
        open_package(bytes(data), [public])


def test_networks_and_totals_are_bounded(keys) -> None:
    private, public = keys
    data = pack(_fields(), {"model.int8.onnx": NETWORK, "spare.onnx": NETWORK}, private)
    open_package(data, [public])  # within the defaults
    with pytest.raises(PackageError, match=r"model.int8.onnx declares 1700 bytes .* at most 1000"):
        open_package(data, [public], PackageLimits(file_bytes=1000))
    with pytest.raises(PackageError, match=r"entries declare \d+ bytes uncompressed; at most 2000"):
        open_package(data, [public], PackageLimits(total_bytes=2000))
    with pytest.raises(PackageError, match=r"4 entries; at most 3"):
        open_package(data, [public], PackageLimits(entries=3))
    with pytest.raises(PackageError, match=r"manifest.sig declares \d+ bytes .* at most 10"):
        open_package(data, [public], PackageLimits(signature_bytes=10))


@pytest.mark.parametrize(
    "version", ["../../etc/passwd", "a/b", "v1\r\nSet-Cookie: x", "..", "a..b", ""]
)
def test_unsafe_versions_are_refused(keys, version: str) -> None:
    private, public = keys
    with pytest.raises(PackageError, match="version"):
        pack(_fields(version=version), {"model.int8.onnx": NETWORK}, private)
    # and from a trusted signer's hand-made manifest too
    good = pack(_fields(), {"model.int8.onnx": NETWORK}, private)
    manifest = json.loads(zipfile.ZipFile(io.BytesIO(good)).read("manifest.json"))
    manifest["version"] = version
    raw = json.dumps(manifest).encode()
    bad = _rezip(
        good,
        lambda n, b: (
            raw
            if n == "manifest.json"
            else private.sign(raw).hex().encode()
            if n == "manifest.sig"
            else b
        ),
    )
    with pytest.raises(PackageError, match="version"):
        open_package(bad, [public])


# -- test vectors: optional in the manifest, checked when decoded --------------------------------


def test_test_vectors_round_trip_and_a_package_without_them_keeps_its_manifest(keys) -> None:
    import numpy as np

    from cropfollow.modelpack import (
        SelfTestVectors,
        decode_test_frame,
        encode_test_vector,
    )
    from cropfollow.preprocess import InputSpec

    private, public = keys
    frame = np.random.default_rng(3).integers(0, 256, (24, 32, 3), dtype=np.uint8)
    vectors = SelfTestVectors(
        tolerance={"heading_deg": 0.1, "distance_ratio": 0.005},
        vectors=[encode_test_vector(frame, {"heading_deg": -3.5, "distance_ratio": 0.4})],
    )
    data = pack(_fields(test_vectors=vectors.model_dump()), {"model.int8.onnx": NETWORK}, private)
    got = open_package(data, [public]).manifest.test_vectors
    assert got == vectors
    np.testing.assert_array_equal(decode_test_frame(got.vectors[0], InputSpec(32, 24)), frame)
    with pytest.raises(PackageError, match="holds 2304 bytes; the manifest's input 16x12"):
        decode_test_frame(got.vectors[0], InputSpec(16, 12))
    damaged = got.vectors[0].model_copy(update={"frame_sha256": "0" * 64})
    with pytest.raises(PackageError, match="fails its checksum"):
        decode_test_frame(damaged, InputSpec(32, 24))
    with pytest.raises(PackageError, match="non-finite heading_deg"):
        encode_test_vector(frame, {"heading_deg": float("nan")})
    # without vectors the manifest is what it was before the field existed: no key at all
    plain = pack(_fields(), {"model.int8.onnx": NETWORK}, private)
    manifest = json.loads(zipfile.ZipFile(io.BytesIO(plain)).read("manifest.json"))
    assert "test_vectors" not in manifest
    assert open_package(plain, [public]).manifest.test_vectors is None


def test_the_shipped_model_opens_with_both_networks_and_their_vectors() -> None:
    """sim-0.4: sim-0.2's network (packed before test vectors; they were added with the
    one-row network) and sim-0.3's as its one-row network, each with its own vectors."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "models"
    package = open_package(
        root / "cropfollow-perception-sim-0.4.cfpkg", [load_public_key(root / "cropfollow-dev.pub")]
    )
    m = package.manifest
    assert m.version == "sim-0.4" and m.training["base_version"] == "sim-0.2"
    assert m.test_vectors is not None and m.one_row_test_vectors is not None
    assert m.networks() == ("model.int8.onnx", "one_row.int8.onnx")
    assert package.one_row_network_bytes() != package.network_bytes()
