"""A swarm's bus credentials: its own certificate authority and one certificate per identity.

Kept in the swarm's secrets directory (``gcs.swarm_dir``), under ``bus/``:

    bus/ca.pem          the swarm's CA certificate (every session trusts exactly this)
    bus/ca.key          its private key: whoever holds it can issue identities
    bus/<identity>.pem  an identity's private key and certificate (CN = the identity)

The CA is made the first time a swarm needs it, an identity the first time a process asks
for it (under the directory's lock, so processes starting together agree). ECDSA P-256
keys, certificates valid for ten years: delete ``bus/`` to start the swarm afresh. A
directory copied to another machine without ``ca.key`` still serves the identities in it.
"""

from __future__ import annotations

import datetime
import logging
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from gcs.links.zenoh.security import BusSecurity, check_identity
from gcs.swarm_dir import SwarmDir, locked, read_secret, swarm_dir, write_secret

__all__ = ["bus_security", "swarm_bus_security", "BUS_SUBDIR", "VALID_DAYS"]

log = logging.getLogger(__name__)

BUS_SUBDIR = "bus"
VALID_DAYS = 3650
_CA_CN = "mavswarm swarm CA"


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _validity(b: x509.CertificateBuilder) -> x509.CertificateBuilder:
    now = datetime.datetime.now(datetime.UTC)
    return b.not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(
        now + datetime.timedelta(days=VALID_DAYS))


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _make_ca(bus: Path) -> None:
    key = ec.generate_private_key(ec.SECP256R1())
    usage = x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                          data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                          encipher_only=False, decipher_only=False)
    cert = (_validity(x509.CertificateBuilder()).subject_name(_name(_CA_CN)).issuer_name(_name(_CA_CN))
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(usage, critical=True)
            .sign(key, hashes.SHA256()))
    write_secret(bus / "ca.key", _key_pem(key))
    write_secret(bus / "ca.pem", cert.public_bytes(serialization.Encoding.PEM))
    log.info("new bus certificate authority in %s", bus)


def _issue(bus: Path, identity: str) -> None:
    ca_key = serialization.load_pem_private_key(read_secret(bus / "ca.key"), password=None)
    if not isinstance(ca_key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{bus / 'ca.key'} is not an EC private key")
    ca = x509.load_pem_x509_certificate(read_secret(bus / "ca.pem"))
    key = ec.generate_private_key(ec.SECP256R1())
    usage = x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH])
    cert = (_validity(x509.CertificateBuilder()).subject_name(_name(identity)).issuer_name(ca.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(identity)]), critical=False)
            .add_extension(usage, critical=False)
            .sign(ca_key, hashes.SHA256()))
    write_secret(bus / f"{identity}.pem", _key_pem(key) + cert.public_bytes(serialization.Encoding.PEM))
    log.info("new bus identity %s in %s", identity, bus)


def bus_security(secrets: SwarmDir, identity: str) -> BusSecurity:
    """The credentials of ``identity`` in the swarm's directory, made if missing (the CA too).
    ValueError with the reason if they cannot be read or made."""
    check_identity(identity)
    bus = secrets.file(BUS_SUBDIR)
    with locked(secrets.path):
        if not bus.exists():
            bus.mkdir(mode=0o700)
        ca_pem, own = bus / "ca.pem", bus / f"{identity}.pem"
        if not ca_pem.exists():
            if own.exists():
                raise ValueError(f"{bus} has {own.name} but no ca.pem")
            _make_ca(bus)
        if not own.exists():
            if not (bus / "ca.key").exists():
                raise ValueError(f"{bus} has no certificate for identity {identity} and no ca.key to issue one "
                                 "(copy it from a machine that has, or run there: mavswarm credentials)")
            _issue(bus, identity)
        read_secret(ca_pem)
        read_secret(own)  # checks the modes
    return BusSecurity(identity, ca_pem, own)


def swarm_bus_security(swarm: str, given: Path | str | None, identity: str) -> tuple[BusSecurity, SwarmDir]:
    """``identity``'s credentials in the swarm's secrets directory (``given``, else the
    default one), both made if missing; and that directory (to tell the user where it is)."""
    secrets = swarm_dir(swarm, given)
    return bus_security(secrets, identity), secrets
