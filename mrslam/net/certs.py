"""A fleet's TLS credentials (``mrslam fleet certs DIR --robots N``): one CA, one certificate per robot.

::

    DIR/ca.pem                 the fleet's CA certificate (give it to every member)
    DIR/ca.key.pem             the CA's key (0600; keep it where certificates are made, not on the robots)
    DIR/robot_<r>.cert.pem     robot r's certificate, common name "mrslam-robot-<r>", signed by the CA
    DIR/robot_<r>.key.pem      robot r's key (0600; only on robot r)
    DIR/observer.cert.pem      the observer's (mrslam fleet status), common name "mrslam-observer": it may
    DIR/observer.key.pem       query the fleet, never publish or answer in it
    DIR/<member>.sign.cert.pem each member's message-signing certificate (an Ed25519 key, the same common
    DIR/<member>.sign.key.pem  name, signed by the CA; the key 0600, only on that member): every message it
                               sends is signed (:class:`SigningKeys`), every member verifies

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
        written += [c, kp, *_signing_cert(out, stem, cert_name(r), ca_name, ca_key, valid)]
    return written


def _stem(member: int | str) -> str:
    return f"robot_{member}" if isinstance(member, int) else str(member)


def make_signing_keys(out, members: list[int | str], hours: float = 72.0) -> list[Path]:
    """Message-signing keys for one run of ``mrslam run``: a fresh CA that certifies an Ed25519 signing key per
    member (robot ids, ``"runner"``, ``"server"``) and is then forgotten (its key is never written: nobody can
    certify a member afterwards). Writes ``ca.pem`` and each member's ``<member>.sign.{cert,key}.pem`` into
    ``out`` (0700); returns the files written."""
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
        from cryptography.x509.oid import NameOID
    except ImportError:
        raise CertError("signing a fleet's messages needs the 'cryptography' package (pip install cryptography)") \
            from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    out.chmod(0o700)
    now = datetime.datetime.now(datetime.UTC)
    valid = (now - datetime.timedelta(hours=1), now + datetime.timedelta(hours=hours))
    ca_key = ed25519.Ed25519PrivateKey.generate()
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "mrslam run CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(valid[0]).not_valid_after(valid[1])
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .sign(ca_key, None))
    written = [out / "ca.pem"]
    write_bytes_atomic(written[0], ca.public_bytes(serialization.Encoding.PEM))
    for m in members:
        written += _signing_cert(out, _stem(m), cert_name(m), ca_name, ca_key, valid)
    return written


def _signing_cert(out: Path, stem: str, cn: str, ca_name, ca_key, valid) -> list[Path]:
    """A member's Ed25519 message-signing key and its certificate (common name ``cn``) by the fleet's CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519
    from cryptography.x509.oid import NameOID

    k = ed25519.Ed25519PrivateKey.generate()
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
            .issuer_name(ca_name).public_key(k.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(valid[0]).not_valid_after(valid[1])
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, None if isinstance(ca_key, ed25519.Ed25519PrivateKey) else hashes.SHA256()))
    c, kp = out / f"{stem}.sign.cert.pem", out / f"{stem}.sign.key.pem"
    write_bytes_atomic(c, cert.public_bytes(serialization.Encoding.PEM))
    _write_private(kp, _key_pem(k))
    return [c, kp]


def member_of_name(cn: str) -> int | None:
    """The member id of a certificate's common name (robot r, the observer's, the runner's or the centralized
    server's id), None for others."""
    from mrslam.net.codec import OBSERVER
    from mrslam.net.messages import RUNNER_ID, SERVER_ID

    tools = {cert_name("observer"): OBSERVER, cert_name("runner"): RUNNER_ID, cert_name("server"): SERVER_ID}
    if cn in tools:
        return tools[cn]
    head = cert_name(0)[:-1]
    return int(cn[len(head):]) if cn.startswith(head) and cn[len(head):].isdigit() else None


class SigningKeys:
    """Message signatures of a fleet: this member's Ed25519 key and every member's public key, each from a
    certificate the fleet's CA issued (its common name is the member's id). ``sign`` and ``verify`` are what
    :func:`mrslam.net.codec.encode` and :func:`~mrslam.net.codec.decode` take."""

    def __init__(self, me: int, key, public: dict[int, object]):
        self.me, self._key, self.public = me, key, public
        # the same public keys for libsodium (PyNaCl), whose Ed25519 verification takes about 0.6x the time of
        # OpenSSL's here (a signature is verified on every message received; RFC 8032 either way)
        import nacl.signing

        self._verify_keys = {m: nacl.signing.VerifyKey(pk.public_bytes_raw()) for m, pk in public.items()}

    @classmethod
    def load(cls, directory, member: int | str) -> SigningKeys:
        """Member ``member``'s key (robot r, or ``"observer"``) and the public keys of every member whose
        signing certificate in ``directory`` the CA (``ca.pem``) issued; CertError when any is missing or bad."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
        from cryptography.x509.oid import NameOID

        d = Path(directory)
        stem = _stem(member)
        try:
            ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
            key = serialization.load_pem_private_key((d / f"{stem}.sign.key.pem").read_bytes(), None)
        except (OSError, ValueError) as e:
            raise CertError(f"{d}: cannot load the fleet CA or {stem}'s signing key ({e})") from None
        if not isinstance(key, ed25519.Ed25519PrivateKey):
            raise CertError(f"{d / (stem + '.sign.key.pem')}: not an Ed25519 key")
        public: dict[int, object] = {}
        for f in sorted(d.glob("*.sign.cert.pem")):
            try:
                cert = x509.load_pem_x509_certificate(f.read_bytes())
                cert.verify_directly_issued_by(ca)
            except Exception as e:  # noqa: BLE001 - a bad PEM, another issuer, a bad signature (InvalidSignature)
                raise CertError(f"{f}: not a certificate of this fleet's CA ({type(e).__name__})") from None
            cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
            who = member_of_name(cn[0].value) if cn else None
            pk = cert.public_key()
            if who is not None and isinstance(pk, ed25519.Ed25519PublicKey):
                public[who] = pk
        me = member_of_name(cert_name(member))
        if public.get(me) is None or public[me].public_bytes_raw() != key.public_key().public_bytes_raw():
            raise CertError(f"{d}: {stem}'s signing key has no certificate of the fleet's CA")
        return cls(me, key, public)

    def sign(self, data: bytes) -> bytes:
        return self._key.sign(data)

    def verify(self, sender: int, data: bytes, signature: bytes) -> None:
        from nacl.exceptions import BadSignatureError

        from mrslam.net.codec import WireError

        vk = self._verify_keys.get(int(sender))
        if vk is None:
            raise WireError("unknown signer", f"no certificate of member {sender}")
        try:
            vk.verify(bytes(data), bytes(signature))
        except (BadSignatureError, ValueError, TypeError):  # (ValueError: a signature of the wrong length)
            raise WireError("bad signature", f"from {sender}") from None


def signing_keys_of(directory, member: int | str) -> SigningKeys | None:
    """The fleet's signing keys for ``member`` from its TLS directory, None when the directory holds no signing
    key of it (certificates made without: the fleet's messages then go unsigned)."""
    if not (Path(directory) / f"{_stem(member)}.sign.key.pem").is_file():
        return None
    return SigningKeys.load(directory, member)
