"""The files of a secured deployment that are not policy: credential files written with the
right modes, the deployment's own certificate authority and the certificates it issues, and
the check that names what is wrong with a certificate before Zenoh sees it.

The roles and the access control they make are :mod:`bridge.security`'s.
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
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    from omniwheel.bridge.security import SecurityError, endpoint_host

    tls_dir = root / "tls"
    tls_dir.mkdir(exist_ok=True)
    written = []
    now = datetime.datetime.now(datetime.timezone.utc)

    def pem_key(key) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM,
                                 serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    def name(cn: str):
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "omniwheel"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key_path, ca_path = tls_dir / "ca.key", tls_dir / "ca.pem"
    new_ca = force or not ca_path.exists() or not ca_key_path.exists()
    if new_ca:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        ca_name = name(f"omniwheel CA {root.name}")
        ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
              .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
              .not_valid_before(now - datetime.timedelta(minutes=5))
              .not_valid_after(now + datetime.timedelta(days=days))
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False,
                                           False), critical=True)
              .sign(ca_key, hashes.SHA256()))
        write_secret(ca_key_path, pem_key(ca_key), True)
        write_public(ca_path, ca.public_bytes(serialization.Encoding.PEM).decode())
        written += ["tls/ca.pem", "tls/ca.key"]
    else:
        loaded = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
        if not isinstance(loaded, ec.EllipticCurvePrivateKey):
            raise SecurityError(f"{ca_key_path}: not the EC key `secure init` writes")
        ca_key = loaded
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())

    def issue(cn: str, server: bool, stem: str, replace: bool) -> None:
        cert_path, key_path = tls_dir / f"{stem}.pem", tls_dir / f"{stem}.key"
        if not (replace or new_ca) and cert_path.exists() and key_path.exists():
            return
        key = ec.generate_private_key(ec.SECP256R1())
        b = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(ca.subject)
             .public_key(key.public_key()).serial_number(x509.random_serial_number())
             .not_valid_before(now - datetime.timedelta(minutes=5))
             .not_valid_after(now + datetime.timedelta(days=days))
             .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
             .add_extension(x509.KeyUsage(True, False, False, False, False, False, False, False,
                                          False), critical=True)
             .add_extension(x509.ExtendedKeyUsage(
                 [ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH]),
                 critical=False))
        if server:
            names = ["localhost", *hosts]
            _, ep_host, _ = endpoint_host(endpoint)
            names.append(ep_host)
            alt: list[x509.GeneralName] = []
            for h in dict.fromkeys(names):
                try:
                    alt.append(x509.IPAddress(ipaddress.ip_address(h)))
                except ValueError:
                    alt.append(x509.DNSName(h))
            alt += [x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                    x509.IPAddress(ipaddress.ip_address("::1"))]
            b = b.add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(alt))),
                                critical=False)
        cert = b.sign(ca_key, hashes.SHA256())
        write_secret(key_path, pem_key(key), True)
        write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM).decode())
        written.extend([f"tls/{stem}.pem", f"tls/{stem}.key"])

    issue("omniwheel router", True, "router", force or "router" in rotate)
    for ident in identities:
        issue(ident.name, False, ident.name, force or ident.name in rotate)
    return written


def check_certificate(cert_path: Path, ca_path: Path, name: str | None) -> None:
    """One line naming what is wrong with a certificate before Zenoh sees it: missing,
    expired or not yet valid, issued by another CA, or for another identity."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature
    from cryptography.x509.oid import NameOID

    from omniwheel.bridge.security import SecurityError  # the policy's module raises it too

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
