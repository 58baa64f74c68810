"""The files of a secured deployment that are not policy: credential files written with the
right modes, the deployment's own certificate authority and the certificates it issues, and
the check that names what is wrong with a certificate before Zenoh sees it.

The roles and the access control they make are :mod:`bridge.deployment.access`'s.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

__all__ = ["CERT_DAYS", "check_certificate", "issue_certificates", "write_public",
           "write_secret"]

#: days a certificate issued by ``omniwheel secure init --tls`` is valid
CERT_DAYS = 365


def write_secret(path: Path, data: bytes, force: bool) -> bool:
    """Write ``data`` to ``path`` with mode 0600, never over an existing file unless
    ``force``; returns whether it was written."""
    if path.exists() and not force:
        return False
    path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)
    return True


def write_public(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0644 (a file others may read), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def issue_certificates(root: Path, identities, hosts, days: int, force: bool, rotate: set,
                       endpoint: str) -> list[str]:
    """The deployment's CA (kept unless ``force``) and a certificate for the router (for
    localhost, 127.0.0.1, ``hosts`` and the endpoint's host) and for each identity (CN = its
    name), valid ``days``; ``rotate``: names issued anew. Returns the files written."""
    from omniwheel.bridge.deployment.access import endpoint_host

    ca = _Authority(root, days, force)
    _, ep_host, _ = endpoint_host(endpoint)
    ca.issue("omniwheel router", "router", force or "router" in rotate,
             server_names=["localhost", *hosts, ep_host])
    for ident in identities:
        ca.issue(ident.name, ident.name, force or ident.name in rotate)
    return ca.written


class _Authority:
    """A deployment's certificate authority in ``root/tls``: loaded, or made anew (``force``,
    or none yet); it issues the certificates (``written``: the files it wrote)."""

    def __init__(self, root: Path, days: int, force: bool):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec

        from omniwheel.bridge.deployment.access import SecurityError

        self.tls = root / "tls"
        self.tls.mkdir(exist_ok=True)
        self.days = days
        self.now = datetime.datetime.now(datetime.timezone.utc)
        self.written: list[str] = []
        key_path, path = self.tls / "ca.key", self.tls / "ca.pem"
        self.new = force or not path.exists() or not key_path.exists()
        if not self.new:
            loaded = serialization.load_pem_private_key(key_path.read_bytes(), None)
            if not isinstance(loaded, ec.EllipticCurvePrivateKey):
                raise SecurityError(f"{key_path}: not the EC key `secure init` writes")
            self.key = loaded
            self.cert = x509.load_pem_x509_certificate(path.read_bytes())
            return
        self.key = ec.generate_private_key(ec.SECP256R1())
        subject = _name(f"omniwheel CA {root.name}")
        self.cert = (self._builder(subject, self.key.public_key()).issuer_name(subject)
                     .add_extension(x509.BasicConstraints(ca=True, path_length=0),
                                    critical=True)
                     .add_extension(x509.KeyUsage(False, False, False, False, False, True, True,
                                                  False, False), critical=True)
                     .sign(self.key, hashes.SHA256()))
        write_secret(key_path, _pem_key(self.key), True)
        write_public(path, self.cert.public_bytes(serialization.Encoding.PEM).decode())
        self.written += ["tls/ca.pem", "tls/ca.key"]

    def _builder(self, subject, public_key):
        from cryptography import x509

        return (x509.CertificateBuilder().subject_name(subject).public_key(public_key)
                .serial_number(x509.random_serial_number())
                .not_valid_before(self.now - datetime.timedelta(minutes=5))
                .not_valid_after(self.now + datetime.timedelta(days=self.days)))

    def issue(self, cn: str, stem: str, replace: bool, server_names=None) -> None:
        """``tls/<stem>.pem`` and ``.key`` for CN ``cn``, unless both exist and neither
        ``replace`` nor a new CA asks for them; with ``server_names``, a server certificate
        for those hosts (and loopback), else a client one."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID

        cert_path, key_path = self.tls / f"{stem}.pem", self.tls / f"{stem}.key"
        if not (replace or self.new) and cert_path.exists() and key_path.exists():
            return
        server = server_names is not None
        key = ec.generate_private_key(ec.SECP256R1())
        b = (self._builder(_name(cn), key.public_key()).issuer_name(self.cert.subject)
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False,
                                          False), critical=True)
             .add_extension(x509.ExtendedKeyUsage(
                 [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]),
                 critical=False))
        if server:
            b = b.add_extension(x509.SubjectAlternativeName(_alt_names(server_names)),
                                critical=False)
        cert = b.sign(self.key, hashes.SHA256())
        write_secret(key_path, _pem_key(key), True)
        write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM).decode())
        self.written.extend([f"tls/{stem}.pem", f"tls/{stem}.key"])


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "omniwheel"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _alt_names(hosts) -> list:
    """Each host as an IP address or a DNS name, then 127.0.0.1 and ::1, once each."""
    from cryptography import x509

    alt: list[x509.GeneralName] = []
    for h in dict.fromkeys(hosts):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            alt.append(x509.DNSName(h))
    alt += [x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
            x509.IPAddress(ipaddress.ip_address("::1"))]
    return list(dict.fromkeys(alt))


def check_certificate(cert_path: Path, ca_path: Path, name: str | None) -> None:
    """One line naming what is wrong with a certificate before Zenoh sees it: missing,
    expired or not yet valid, issued by another CA, or for another identity."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.x509.oid import NameOID

    from omniwheel.bridge.deployment.access import SecurityError  # the policy's module raises it too

    for path in (cert_path, ca_path):
        if not path.is_file():
            raise SecurityError(f"certificate {path} is missing")
    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    except ValueError as exc:
        raise SecurityError(f"certificate {cert_path}: unreadable ({exc})") from None
    now = datetime.datetime.now(datetime.timezone.utc)
    for c, path in ((cert, cert_path), (ca, ca_path)):
        if c.not_valid_after_utc < now:
            raise SecurityError(f"certificate {path} expired on "
                                f"{c.not_valid_after_utc:%Y-%m-%d %H:%M} UTC: rotate it with "
                                "`omniwheel secure init DIR --rotate NAME` (or --force)")
        if c.not_valid_before_utc > now:
            raise SecurityError(f"certificate {path} is not valid before "
                                f"{c.not_valid_before_utc:%Y-%m-%d %H:%M} UTC (check the clock)")
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature):
        raise SecurityError(f"certificate {cert_path} was not issued by this deployment's CA "
                            f"({ca_path})") from None
    if name is not None:
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
        if not cn or cn[0].value != name:
            raise SecurityError(f"certificate {cert_path} is for "
                                f"{cn[0].value if cn else 'nobody'!r}, not {name}")
