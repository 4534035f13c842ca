"""The certificates of a secured run: its CA (a new one, or an existing one loaded) and the certificates it signs.

They are made with the `cryptography` package: it is the well-kept standard for X.509 in Python, and openssl's
command line is not on every machine.
"""

from __future__ import annotations

import datetime
import ipaddress
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, rsa
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from dcrl.app.security.access import common_name
from dcrl.core.errors import ConfigError

CA_DAYS = 3650
LEAF_DAYS = 365
_CLOCK_SKEW = datetime.timedelta(minutes=5)  # certificates are valid from a little before now: clocks differ


SigningKey = ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey
"""A CA's key: ECDSA (the CAs dcrl makes) or RSA (an existing CA)."""


@dataclass(frozen=True)
class Credential:
    """A certificate and its private key."""

    certificate: x509.Certificate
    key: SigningKey

    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def key_pem(self) -> bytes:
        return self.key.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )


def _new_key() -> ec.EllipticCurvePrivateKey:
    # ECDSA P-256: small, fast, and accepted by every TLS stack (zenoh's rustls among them).
    return ec.generate_private_key(ec.SECP256R1())


def _name(common: str) -> x509.Name:
    return x509.Name(
        [x509.NameAttribute(NameOID.ORGANIZATION_NAME, "dcrl"), x509.NameAttribute(NameOID.COMMON_NAME, common)]
    )


def make_ca(run: str, days: int = CA_DAYS) -> Credential:
    """A new certificate authority for run `run`: signs the router's and every role's certificate."""
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    name = _name(common_name(run, "ca"))
    certificate = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW)
        .not_valid_after(now + datetime.timedelta(days=check_days(days)))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(certificate_authority=True), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .sign(key, hashes.SHA256())
    )
    return Credential(certificate, key)


def _key_usage(certificate_authority: bool) -> x509.KeyUsage:
    """Signatures only; a CA's key also signs certificates and revocation lists."""
    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=certificate_authority,
        crl_sign=certificate_authority,
        encipher_only=False,
        decipher_only=False,
    )


def check_days(days: int) -> int:
    """`days`, a certificate's validity: an integer >= 1; else ConfigError."""
    if isinstance(days, bool) or not isinstance(days, int) or days < 1:
        raise ConfigError(f"certificate validity of {days!r} days; allowed: an integer >= 1")
    return days


def _san(host: str) -> x509.GeneralName:
    try:
        return x509.IPAddress(ipaddress.ip_address(host))
    except ValueError:
        return x509.DNSName(host)


def issue(ca: Credential, common: str, server_names: Sequence[str] = (), days: int = LEAF_DAYS) -> Credential:
    """A certificate signed by `ca` for `common`; with `server_names` (hosts or IP addresses) also a TLS server's.

    A client certificate is for client authentication only; a server certificate (the router's) names the hosts it
    is reached at, which clients check.
    """
    key = _new_key()
    now = datetime.datetime.now(datetime.UTC)
    not_after = min(now + datetime.timedelta(days=check_days(days)), ca.certificate.not_valid_after_utc)
    usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(common))
        .issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now - _CLOCK_SKEW)
        .not_valid_after(not_after)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(certificate_authority=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
    )
    if server_names:
        usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        builder = builder.add_extension(
            x509.SubjectAlternativeName([_san(host) for host in dict.fromkeys(server_names)]), critical=False
        )
    builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
    return Credential(builder.sign(ca.key, hashes.SHA256()), key)


def load_ca(certificate_path: Path, key_path: Path) -> Credential:
    """An existing CA from its PEM certificate and PEM private key; ConfigError saying what is wrong otherwise."""
    hint = "pass the CA's PEM files with --ca-cert and --ca-key, or leave both out to make a new CA"
    for what, path in (("CA certificate", certificate_path), ("CA private key", key_path)):
        if not Path(path).is_file():
            raise ConfigError(f"{what} file {str(path)!r} does not exist; {hint}")
    try:
        certificate = x509.load_pem_x509_certificate(Path(certificate_path).read_bytes())
    except ValueError as error:
        raise ConfigError(f"{str(certificate_path)!r} is not a PEM certificate ({error}); {hint}") from None
    try:
        key = serialization.load_pem_private_key(Path(key_path).read_bytes(), password=None)
    except (ValueError, TypeError) as error:
        raise ConfigError(
            f"{str(key_path)!r} is not an unencrypted PEM private key ({error}); {hint} "
            "(decrypt an encrypted key first: openssl pkey -in KEY -out PLAIN_KEY)"
        ) from None
    if not isinstance(key, ec.EllipticCurvePrivateKey | rsa.RSAPrivateKey):
        raise ConfigError(f"{str(key_path)!r} is a {type(key).__name__}; allowed: an ECDSA or RSA CA key")
    if _public_der(key.public_key()) != _public_der(certificate.public_key()):
        raise ConfigError(
            f"the private key {str(key_path)!r} does not belong to the certificate {str(certificate_path)!r}; {hint}"
        )
    try:
        is_ca = certificate.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    except x509.ExtensionNotFound:
        is_ca = False
    if not is_ca:
        raise ConfigError(f"{str(certificate_path)!r} is not a CA certificate (no basicConstraints CA:TRUE); {hint}")
    if certificate.not_valid_after_utc <= datetime.datetime.now(datetime.UTC):
        raise ConfigError(f"the CA certificate {str(certificate_path)!r} expired on {certificate.not_valid_after_utc}")
    return Credential(certificate, key)


def _public_der(public_key: Any) -> bytes:
    return bytes(public_key.public_bytes(serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo))
