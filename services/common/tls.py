"""TLS on every gRPC surface, as one setting: ``DEXMODE_TLS_DIR``.

The directory holds ``ca.pem`` (the authority clients trust), ``cert.pem`` and ``key.pem`` (the servers' chain
and key). Set, every server (VLA, copilot, the gateway's Teleop) serves TLS only, and every client (the
gateway's VLA and copilot clients, ``RobotGatewayClient``, the health probes) verifies the server against
``ca.pem``; unset, all of them speak plaintext, as on a loopback-only deployment.

    dexmode tls init certs/ --host vla_server --host copilot_server   # a private CA and one server cert
    DEXMODE_TLS_DIR=certs/ dexmode up
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import grpc

from services.common.errors import ValidationError

TLS_ENV = "DEXMODE_TLS_DIR"
FILES = ("ca.pem", "cert.pem", "key.pem")
DEFAULT_HOSTS = ("localhost", "127.0.0.1", "::1", "vla_server", "copilot_server", "robot_gateway", "teleop_gateway")
"""Names a generated server certificate is valid for: loopback and the compose/Kubernetes service names."""


@dataclass(frozen=True)
class TlsFiles:
    """The PEM bytes of one TLS directory."""

    ca: bytes
    cert: bytes
    key: bytes


def load_tls(directory: str | Path | None = None) -> TlsFiles | None:
    """The TLS files of ``directory`` (default ``$DEXMODE_TLS_DIR``), or None when TLS is off.

    Raises:
        ValidationError: the directory is set but a file is missing (one line naming it).
    """
    raw = str(directory) if directory is not None else os.environ.get(TLS_ENV, "").strip()
    if not raw:
        return None
    base = Path(raw)
    missing = [name for name in FILES if not (base / name).is_file()]
    if missing:
        raise ValidationError(TLS_ENV, f"{base} lacks {', '.join(missing)} (make them with `dexmode tls init {base}`)")
    ca, cert, key = ((base / name).read_bytes() for name in FILES)
    return TlsFiles(ca, cert, key)


def add_port(server: Any, address: str, tls: TlsFiles | None) -> int:
    """Bind ``address`` on a ``grpc`` or ``grpc.aio`` server: TLS when ``tls``, else plaintext."""
    if tls is None:
        return int(server.add_insecure_port(address))
    return int(server.add_secure_port(address, grpc.ssl_server_credentials([(tls.key, tls.cert)])))


def open_channel(
    target: str, options: Sequence[tuple[str, Any]] = (), tls: TlsFiles | None = None, aio: bool = False
) -> Any:
    """A channel to ``target`` that verifies the server against ``tls.ca``, or a plaintext one without ``tls``."""
    module: Any = grpc.aio if aio else grpc
    if tls is None:
        return module.insecure_channel(target, options=list(options))
    return module.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=tls.ca), options=list(options))


def make_pki(directory: str | Path, hosts: Iterable[str] = DEFAULT_HOSTS, days: int = 365) -> Path:
    """Write a private CA and one server certificate for ``hosts`` into ``directory`` (``ca.pem``, ``cert.pem``,
    ``key.pem``); returns the directory."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key, key = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "dexmode private CA")])
    ca = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
        .not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    cert = (
        x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "dexmode")]))
        .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .sign(ca_key, hashes.SHA256())
    )  # fmt: skip
    pem = serialization.Encoding.PEM
    (out / "ca.pem").write_bytes(ca.public_bytes(pem))
    (out / "cert.pem").write_bytes(cert.public_bytes(pem))
    private = key.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    (out / "key.pem").write_bytes(private)
    os.chmod(out / "key.pem", 0o600)
    return out
