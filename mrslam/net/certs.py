"""A fleet's TLS credentials (``mrslam fleet certs DIR --robots N``): one CA, one certificate per robot.

::

    DIR/ca.pem                 the fleet's CA certificate (give it to every member)
    DIR/ca.key.pem             the CA's key (0600; keep it where certificates are made, not on the robots)
    DIR/robot_<r>.cert.pem     robot r's certificate, common name "mrslam-robot-<r>", signed by the CA
    DIR/robot_<r>.key.pem      robot r's key (0600; only on robot r)
    DIR/observer.cert.pem      the observer's (mrslam fleet status), common name "mrslam-observer": it may
    DIR/observer.key.pem       query the fleet, never publish or answer in it

The common names are the robots' identities: with TLS, zenoh's access control lets the peer holding robot
r's certificate publish and answer only under robot r's keys (:func:`mrslam.net.transport.identity_acl`).

Keys are EC P-256; certificates carry serverAuth and clientAuth (every zenoh peer both listens and
connects) and the subject alternative names localhost, 127.0.0.1 and the given hosts.
"""

from __future__ import annotations

import datetime
import ipaddress
from pathlib import Path

from mrslam.errors import MrslamError
from mrslam.io.atomic import write_bytes_atomic


class CertError(MrslamError):
    """The fleet's certificates cannot be made."""


def cert_name(member: int | str) -> str:
    """The common name of a member's certificate: ``mrslam-robot-<r>``, or ``mrslam-<name>`` for a tool
    (the ``observer`` of ``mrslam fleet status``)."""
    return f"mrslam-robot-{member}" if isinstance(member, int) else f"mrslam-{member}"


def _key_pem(k) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                           serialization.NoEncryption())


def _write_private(path: Path, data: bytes) -> None:
    write_bytes_atomic(path, data)
    path.chmod(0o600)


def make_fleet_certs(out, robots: int, hosts: list[str] = (), days: int = 365) -> list[Path]:
    """Write a new fleet CA and ``robots`` robot certificates into ``out``; returns the files written."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
    except ImportError:
        raise CertError("making certificates needs the 'cryptography' package (pip install cryptography)") from None
    if robots < 1:
        raise CertError(f"--robots {robots}: a fleet needs at least one robot")
    san = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            san.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            san.append(x509.DNSName(h))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(hours=1), now + datetime.timedelta(days=days))
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "mrslam fleet CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(valid[0]).not_valid_after(valid[1])
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False, data_encipherment=False,
                                       key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    written = [out / "ca.pem", out / "ca.key.pem"]
    write_bytes_atomic(written[0], ca.public_bytes(serialization.Encoding.PEM))
    _write_private(written[1], _key_pem(ca_key))
    for r in [*range(robots), "observer"]:  # the observer: mrslam fleet status (it may only query)
        k = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cert_name(r))]))
                .issuer_name(ca_name).public_key(k.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(valid[0]).not_valid_after(valid[1])
                .add_extension(x509.SubjectAlternativeName(san), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .sign(ca_key, hashes.SHA256()))
        stem = f"robot_{r}" if isinstance(r, int) else str(r)
        c, kp = out / f"{stem}.cert.pem", out / f"{stem}.key.pem"
        write_bytes_atomic(c, cert.public_bytes(serialization.Encoding.PEM))
        _write_private(kp, _key_pem(k))
        written += [c, kp]
    return written
