"""``telepick certs DIR``: a development certificate authority and one certificate per service.

The closed bus (:mod:`telepick.secure`) is mutual TLS: the router and every service present a
certificate signed by one CA, and the router's access control keys on each client certificate's
common name, which is the service's name. This module writes, into one directory::

    ca.pem                      the CA certificate (public: every process trusts it)
    ca.key                      the CA's private key (keep it off the cell's machines)
    router.pem, router.key      the router's certificate (server and client: routers connect
                                to each other), with the host names clients dial as SANs
    <service>.pem, <service>.key   for capture, fusion, detector, objectdb, planner, robot, ui

Private keys are written mode 0600. This is a *development* CA: for the real cell, issue the
same names from the site's PKI and point ``--certs`` at that directory instead. Nothing here
goes into an image or the repository.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError, InputError

__all__ = [
    "CA_NAME",
    "DEFAULT_ROUTER_HOSTS",
    "ROUTER_NAME",
    "SERVICE_NAMES",
    "CertPaths",
    "cert_paths",
    "common_name",
    "default_certs_dir",
    "ensure_dev_certs",
    "write_certs",
]

# Every process that joins the closed bus, by the common name of its certificate.
SERVICE_NAMES = ("capture", "fusion", "detector", "objectdb", "planner", "robot", "ui")
ROUTER_NAME = "router"
CA_NAME = "telepick development CA"
# What clients dial the router as: loopback (``telepick up --secure``) and compose's service name.
DEFAULT_ROUTER_HOSTS = ("localhost", "127.0.0.1", "::1", "router", "zenoh-router")

CA_VALID_DAYS = 3650
LEAF_VALID_DAYS = 825


@dataclass(frozen=True, slots=True)
class CertPaths:
    """Where one name's certificate, key and the CA certificate lie."""

    ca: Path
    certificate: Path
    private_key: Path

    def missing(self) -> list[Path]:
        return [p for p in (self.ca, self.certificate, self.private_key) if not p.is_file()]


def default_certs_dir() -> Path:
    """``$TELEPICK_CERTS``, else ``$XDG_DATA_HOME/telepick/certs`` (``~/.local/share/...``).

    Outside the repository on purpose: keys must never be committed or copied into an image.
    """
    value = os.environ.get("TELEPICK_CERTS", "").strip()
    if value:
        return Path(value).expanduser()
    data = os.environ.get("XDG_DATA_HOME", "").strip() or str(Path.home() / ".local" / "share")
    return Path(data) / "telepick" / "certs"


def cert_paths(directory: Path | str, name: str) -> CertPaths:
    """``DIR/ca.pem``, ``DIR/<name>.pem`` and ``DIR/<name>.key``."""
    d = Path(directory)
    return CertPaths(d / "ca.pem", d / f"{name}.pem", d / f"{name}.key")


def _x509():  # type: ignore[no-untyped-def]
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ModuleNotFoundError as error:
        raise ConfigError("telepick certs needs cryptography: pip install 'telepick[deploy]'") from error
    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write(path: Path, data: bytes, *, private: bool) -> None:
    # Create a key file 0600 from the start, so it is never readable by others, not even briefly.
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC
    fd = os.open(path, flags, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600 if private else 0o644)


def _san(hosts: Iterable[str]) -> list[object]:
    x509 = _x509()[0]
    names: list[object] = []
    for host in dict.fromkeys(hosts):  # keep order, drop repeats
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return names


def write_certs(
    directory: Path | str,
    *,
    names: Sequence[str] = SERVICE_NAMES,
    router_hosts: Sequence[str] = (),
    overwrite: bool = False,
    group_readable: bool = False,
    now: datetime.datetime | None = None,
) -> list[Path]:
    """Write a new CA, the router's certificate and one certificate per name; returns the paths.

    ``router_hosts`` are extra host names or addresses the router is reached by (the two-host
    layout: each router's host name), added to :data:`DEFAULT_ROUTER_HOSTS`. ``group_readable``
    writes the service and router keys 0640 (the containers read them through ``group_add``;
    ``ca.key`` stays 0600). Refuses to replace
    an existing CA unless ``overwrite``: certificates of an old CA would stop working.
    """
    x509, hashes, serialization, ec, eku, oid = _x509()
    root = Path(directory)
    if (root / "ca.pem").exists() and not overwrite:
        raise InputError(f"{root / 'ca.pem'} exists: pass --force to make a new CA (old certificates stop working)")
    for name in (*names, ROUTER_NAME):
        if not name or "/" in name or name.startswith("."):
            raise InputError(f"invalid certificate name {name!r}")
    root.mkdir(parents=True, exist_ok=True)
    start = (now or datetime.datetime.now(datetime.UTC)) - datetime.timedelta(minutes=5)

    def pem_key(key: object) -> bytes:
        return key.private_bytes(  # type: ignore[attr-defined]
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = x509.Name([x509.NameAttribute(oid.COMMON_NAME, CA_NAME)])
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_subject)
        .issuer_name(ca_subject)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(start + datetime.timedelta(days=CA_VALID_DAYS))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            x509.KeyUsage(
                digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                key_encipherment=False, data_encipherment=False, key_agreement=False,
                encipher_only=False, decipher_only=False,
            ),
            critical=True,
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    written = [root / "ca.pem", root / "ca.key"]
    _write(written[0], ca_cert.public_bytes(serialization.Encoding.PEM), private=False)
    _write(written[1], pem_key(ca_key), private=True)

    def leaf(name: str, hosts: Sequence[str], usages: list[object]) -> None:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(oid.COMMON_NAME, name)]))
            .issuer_name(ca_subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(start + datetime.timedelta(days=LEAF_VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True, key_cert_sign=False, crl_sign=False, content_commitment=False,
                    key_encipherment=False, data_encipherment=False, key_agreement=False,
                    encipher_only=False, decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(x509.SubjectAlternativeName(_san(hosts)), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False
            )
            .sign(ca_key, hashes.SHA256())
        )
        paths = cert_paths(root, name)
        _write(paths.certificate, cert.public_bytes(serialization.Encoding.PEM), private=False)
        _write(paths.private_key, pem_key(key), private=True)
        if group_readable:
            paths.private_key.chmod(0o640)
        written.extend([paths.certificate, paths.private_key])

    # The router serves TLS and, in the two-host layout, connects to the other router as a client.
    leaf(ROUTER_NAME, [*DEFAULT_ROUTER_HOSTS, *router_hosts], [eku.SERVER_AUTH, eku.CLIENT_AUTH])
    for name in names:
        leaf(name, [name], [eku.CLIENT_AUTH])
    return written


def common_name(path: Path | str) -> str:
    """The common name of a PEM certificate (what the router's access control sees)."""
    x509, *_, oid = _x509()
    try:
        cert = x509.load_pem_x509_certificate(Path(path).read_bytes())
    except (OSError, ValueError) as error:
        raise InputError(f"cannot read a PEM certificate from {path}: {error}") from error
    values = cert.subject.get_attributes_for_oid(oid.COMMON_NAME)
    return str(values[0].value) if values else ""


def ensure_dev_certs(
    directory: Path | str, *, names: Sequence[str] = SERVICE_NAMES, group_readable: bool = False
) -> bool:
    """Make development certificates in ``directory`` unless they are all there; True if made.

    A directory with a CA but missing some certificate is left alone (ConfigError), so that a
    site's own certificates are never replaced by development ones.
    """
    root = Path(directory)
    wanted = [cert_paths(root, n) for n in (*names, ROUTER_NAME)]
    missing = [p for w in wanted for p in w.missing()]
    if not missing:
        return False
    if (root / "ca.pem").exists():
        raise ConfigError(f"{root} has a CA but lacks {', '.join(map(str, missing))}: add them, or remove the directory")
    write_certs(root, names=names, group_readable=group_readable)
    return True
