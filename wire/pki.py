"""A certificate authority and the certificates it issues, for the mesh's mutual TLS.

Built on `cryptography` (no hand-rolled crypto): ECDSA P-256 keys, SHA-256 signatures,
PEM files (keys PKCS#8, unencrypted, written 0600). A leaf certificate's common name is
its process's identity (zenoh's access control matches subjects by it,
wire/mesh_keys.py); its subject alternative names are the hosts it may be reached at
(a router's: what clients connect to, checked by them); it may serve and connect.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

__all__ = ["DEFAULT_HOSTS", "CertificateAuthority", "Issued", "verify_issued"]

DEFAULT_HOSTS = ("localhost", "127.0.0.1")
CLOCK_SKEW = datetime.timedelta(hours=1)  # valid from an hour ago: hosts' clocks differ


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _san(hosts: Sequence[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def write_private(path: Path, data: bytes) -> None:
    """`data` into `path`, readable by its owner only (created so, never widened first)."""
    path.unlink(missing_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


@dataclass(frozen=True)
class Issued:
    """One identity's certificate and private key, as PEM."""

    common_name: str
    cert_pem: bytes
    key_pem: bytes

    def write(self, cert_path: Path, key_path: Path) -> None:
        cert_path.write_bytes(self.cert_pem)
        write_private(key_path, self.key_pem)


class CertificateAuthority:
    """A self-signed CA valid for `days`; :meth:`issue` signs one leaf per identity."""

    def __init__(self, common_name: str = "formation-sitl mesh CA", days: float = 30.0,
                 now: datetime.datetime | None = None) -> None:
        if not days > 0:
            raise ValueError(f"days must be > 0 (got {days:g})")
        self._now = now or datetime.datetime.now(datetime.UTC)
        self._until = self._now + datetime.timedelta(days=days)
        self._key = ec.generate_private_key(ec.SECP256R1())
        self.certificate = (
            x509.CertificateBuilder().subject_name(_name(common_name))
            .issuer_name(_name(common_name)).public_key(self._key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - CLOCK_SKEW).not_valid_after(self._until)
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(
                digital_signature=False, content_commitment=False, key_encipherment=False,
                data_encipherment=False, key_agreement=False, key_cert_sign=True,
                crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .sign(self._key, hashes.SHA256()))

    @property
    def cert_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    @property
    def key_pem(self) -> bytes:
        return _key_pem(self._key)

    def issue(self, common_name: str, hosts: Sequence[str] = DEFAULT_HOSTS) -> Issued:
        """A certificate for `common_name`, valid as long as the CA, for `hosts`."""
        if not common_name or "," in common_name:
            raise ValueError(f"common name must be non-empty, without commas "
                             f"(got {common_name!r})")
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder().subject_name(_name(common_name))
            .issuer_name(self.certificate.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(self._now - CLOCK_SKEW).not_valid_after(self._until)
            .add_extension(_san(hosts or DEFAULT_HOSTS), critical=False)
            .add_extension(x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(self._key, hashes.SHA256()))
        return Issued(common_name, cert.public_bytes(serialization.Encoding.PEM), _key_pem(key))


def verify_issued(ca_pem: bytes, cert_pem: bytes) -> str:
    """The common name of `cert_pem` if `ca_pem` signed it (else an exception of
    `cryptography`'s): what a TLS peer checks first."""
    ca = x509.load_pem_x509_certificate(ca_pem)
    cert = x509.load_pem_x509_certificate(cert_pem)
    cert.verify_directly_issued_by(ca)
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)
