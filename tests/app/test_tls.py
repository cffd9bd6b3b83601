"""TLS end to end on loopback: `cropfollow server run --tls-cert --tls-key` serves https and
wss, and a robot that pins the farm's CA connects while one that does not is refused."""

from __future__ import annotations

import asyncio
import datetime as dt
import ipaddress
import threading
from pathlib import Path

import httpx
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from app.cli import tls_files
from cropfollow_tools.local_server import LocalServer, settings_env
from robot_agent.link import LinkClient, Outbox
from robot_agent.robot import ws_url
from robot_agent.robot_config import FleetSection, RobotConfig, RobotConfigError
from tests.fleet import Fleet
from tests.waiting import until


def _pem(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


def make_ca(folder: Path, name: str) -> tuple[Path, ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A throwaway CA: a self-signed certificate allowed to sign others."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True,
                key_cert_sign=True,
                crl_sign=True,
                content_commitment=False,
                key_encipherment=False,
                data_encipherment=False,
                key_agreement=False,
                encipher_only=False,
                decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return _pem(folder / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM)), key, cert


def make_server_cert(
    folder: Path, ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate
) -> tuple[Path, Path]:
    """A server certificate for 127.0.0.1 and localhost signed by the CA, and its key."""
    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "fleet server")]))
        .issuer_name(ca_cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - dt.timedelta(minutes=5))
        .not_valid_after(now + dt.timedelta(days=1))
        .add_extension(
            x509.SubjectAlternativeName(
                [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
            ),
            critical=False,
        )
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    key_pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    return (
        _pem(folder / "server.pem", cert.public_bytes(serialization.Encoding.PEM)),
        _pem(folder / "server.key", key_pem),
    )


class _Running:
    """A LinkClient on its own event loop in a thread."""

    def __init__(self, client: LinkClient) -> None:
        self.client, self.loop, self.stop = client, asyncio.new_event_loop(), asyncio.Event()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        try:
            self.loop.run_until_complete(self.client.run(self.stop))
        except BaseException as exc:  # a refused key: surfaced to the test
            self.error = exc

    def __enter__(self) -> _Running:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(10)


def _config(tmp_path: Path, server: str, ca_file: str | None) -> RobotConfig:
    fleet = FleetSection(server=server, robot_id=1, key_file=Path("robot.key"), ca_file=ca_file)
    return RobotConfig.model_construct(fleet=fleet, path=tmp_path / "robot.toml")


def test_robots_that_pin_the_farm_ca_connect_and_others_are_refused(
    fleet: Fleet, tmp_path: Path
) -> None:
    ca_pem, ca_key, ca_cert = make_ca(tmp_path, "farm-ca")
    other_ca, _, _ = make_ca(tmp_path, "other-ca")
    cert, key = make_server_cert(tmp_path, ca_key, ca_cert)
    server = LocalServer(
        fleet.settings.db, env=settings_env(fleet.settings), tls=(cert, key), tls_ca=ca_pem
    )
    with server:
        assert server.http.startswith("https://") and server.ws.startswith("wss://")
        # people: https with the farm CA answers; plain http on the same port does not
        assert httpx.get(f"{server.http}/api/v1/health", verify=str(ca_pem)).status_code == 200
        with pytest.raises(httpx.HTTPError):
            httpx.get(f"http://127.0.0.1:{server.port}/api/v1/health", timeout=5)
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(f"{server.http}/api/v1/health")  # the system's CAs do not know it
        results = {}
        for name, ca in (("pinned", "farm-ca.pem"), ("system CAs", None), ("other CA", "other-ca.pem")):  # fmt: skip
            cfg = _config(tmp_path, server.http, ca)
            outbox = Outbox(tmp_path / f"{name}.db")
            client = LinkClient(
                ws_url(server.http), fleet.robot_id, fleet.robot_key, outbox, tls=cfg.fleet_tls()
            )
            with _Running(client):
                until(lambda c=client: c.connects or c.failures, what=f"the {name} robot's try")
            results[name] = (client.connects, client.last_error)
            outbox.close()
    assert results["pinned"][0] >= 1, results
    for name in ("system CAs", "other CA"):
        connects, error = results[name]
        assert connects == 0 and "CERTIFICATE_VERIFY_FAILED" in error, (name, error)
    assert other_ca.exists()


def test_tls_flags_and_the_robots_ca_file_are_checked(tmp_path: Path) -> None:
    _ca_pem, ca_key, ca_cert = make_ca(tmp_path, "farm-ca")
    cert, key = make_server_cert(tmp_path, ca_key, ca_cert)
    assert tls_files(cert, key) == {"ssl_certfile": str(cert), "ssl_keyfile": str(key)}
    assert tls_files(None, None) == {}
    with pytest.raises(ValueError, match="go together"):
        tls_files(cert, None)
    with pytest.raises(ValueError, match="no such file"):
        tls_files(cert, tmp_path / "missing.key")
    (tmp_path / "another").mkdir()
    other_key = make_server_cert(tmp_path / "another", ca_key, ca_cert)[1]
    with pytest.raises(ValueError, match="matching private key"):
        tls_files(cert, other_key)
    # the robot's side: a CA file that is not a certificate, or a CA with plain http
    (tmp_path / "junk.pem").write_text("not a certificate")
    with pytest.raises(RobotConfigError, match=r"\[fleet\] ca_file = 'junk.pem'"):
        _config(tmp_path, "https://127.0.0.1:8443", "junk.pem").fleet_tls()
    assert _config(tmp_path, "http://127.0.0.1:8000", None).fleet_tls() is None
    assert ws_url("https://fleet.example:8443") == "wss://fleet.example:8443"


def test_a_robot_config_with_ca_file_is_checked_at_load(tmp_path: Path) -> None:
    from robot_agent.robot_config import load_robot_config
    from tests.robot_agent.robot_files import KEY, PACKAGE

    def config(fleet: str) -> Path:
        path = tmp_path / "robot.toml"
        path.write_text(
            f'[robot]\nname = "r"\n[model]\npackage = "{PACKAGE}"\ntrusted_keys = ["{KEY}"]\n'
            f'[camera]\nadapter = "opencv"\n[drive]\nadapter = "dry-run"\n[fleet]\n{fleet}'
        )
        return path

    ca_pem, _, _ = make_ca(tmp_path, "farm-ca")
    base = 'robot_id = 1\nkey_file = "robot.key"\n'
    cfg = load_robot_config(
        config(f'server = "https://fleet.lan:8443"\n{base}ca_file = "farm-ca.pem"\n')
    )
    assert cfg.fleet is not None and cfg.resolve(cfg.fleet.ca_file) == ca_pem  # type: ignore[arg-type]
    assert cfg.fleet_tls() is not None
    with pytest.raises(RobotConfigError, match=r"ca_file is set but server .* plain http://"):
        load_robot_config(
            config(f'server = "http://fleet.lan:8000"\n{base}ca_file = "farm-ca.pem"\n')
        )
    with pytest.raises(RobotConfigError, match=r"ca_file = 'missing.pem': not a readable PEM"):
        load_robot_config(
            config(f'server = "https://fleet.lan:8443"\n{base}ca_file = "missing.pem"\n')
        )
