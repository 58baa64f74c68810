"""Secured deployments: who may drive a robot, enforced by Zenoh itself.

Nothing here authenticates or authorises a message: Zenoh does both. The router checks every
session's credentials on connection (``transport/auth/usrpwd``, or mutual TLS with
certificates of the deployment's own CA) and filters every message of every session by its
``access_control`` policy. This module writes that configuration, once, from the roles below,
and opens each process' session with its own credentials.

A secured deployment is a directory written by ``omniwheel secure init DIR``::

    DIR/deployment.json          ids, key prefix, endpoint, transport ("usrpwd" or "tls")
    DIR/router.json5             the router's Zenoh config: listen endpoint, auth, the ACL
    DIR/secrets/passwords.txt    the router's user:password dictionary          (0600)
    DIR/credentials/<name>.json  one per identity: role, robot, its user/password (0600)
    DIR/tls/ca.pem, ca.key       with --tls: the deployment's CA                 (key 0600)
    DIR/tls/router.pem, .key     the router's certificate (localhost, 127.0.0.1, --host)
    DIR/tls/<name>.pem, .key     one client certificate per identity, CN = name  (key 0600)

Every secured session is a Zenoh *client* of the router: all traffic passes the one place that
enforces the policy, and no secured process listens on a port of its own. (Peers would talk
to each other directly, past the router's ACL.)

Roles (docs/security.md has the full table): ``robot``, ``controller``, ``operator`` and
``localizer`` are bound to one robot id (identity ``<role>-<id>``); ``planner`` and
``observer`` serve or read every robot. No role may put on a key with a wildcard.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from omniwheel.plant.errors import OmniwheelError

__all__ = ["ROLES", "Deployment", "Identity", "SecurityError", "acl_config", "grants",
           "init_deployment", "is_loopback", "load_deployment"]

DEPLOYMENT_VERSION = 1
DEFAULT_SECURE_ENDPOINT = {"usrpwd": "tcp/127.0.0.1:7447", "tls": "tls/localhost:7447"}


def default_secure_endpoint(transport: str) -> str:
    """A new deployment's router endpoint: on the port of ``$OMNIWHEEL_ENDPOINT`` when set
    (``bridge.keys.default_endpoint``), else 7447; ``tls/localhost`` for TLS."""
    import os

    from omniwheel.bridge.keys import ENDPOINT_VARIABLE

    moved = os.environ.get(ENDPOINT_VARIABLE)
    if not moved:
        return DEFAULT_SECURE_ENDPOINT[transport]
    port = endpoint_host(moved)[2]
    return f"tls/localhost:{port}" if transport == "tls" else f"tcp/127.0.0.1:{port}"
CERT_DAYS = 365
_ID = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")
ROUTER_STATS = "@router/stats"  # the router's counters (denied messages), under the prefix


class SecurityError(OmniwheelError, ValueError):
    """A secured deployment cannot be used as asked; the message names the file or flag."""


# ----------------------------------------------------------------------------- roles

# Every role as what its session may send to the router (router ingress) and what the
# router may deliver to it (router egress), message kind -> key templates under the prefix
# ({r}: the robot id the identity is bound to; "*" for the unbound roles). Replies are
# listed where a role answers (send) or asks (receive); a role that publishes may learn of
# the subscribers (declare_subscriber, receive), one that asks, of the queryables.
ROLES: dict[str, dict] = {
    "robot": {
        "bound": True,
        "doc": "the plant or the robot bridge: publishes its state, takes its own setpoints",
        "send": {
            "put": ["{r}/state"],
            "declare_subscriber": ["{r}/setpoint", "{r}/pose"],
            "declare_queryable": ["{r}/stats/plant", "{r}/stats/robot"],
            "reply": ["{r}/stats/plant", "{r}/stats/robot"],
            "liveliness_token": ["{r}/alive/plant", "{r}/alive/robot"],
        },
        "receive": {
            "put": ["{r}/setpoint", "{r}/pose"],
            "query": ["{r}/stats/plant", "{r}/stats/robot"],
            "declare_subscriber": ["{r}/state"],
        },
    },
    "controller": {
        "bound": True,
        "doc": "an MPC: setpoints and status for its own robot, its track service, plans",
        "send": {
            "put": ["{r}/setpoint", "{r}/status"],
            "declare_subscriber": ["{r}/state"],
            "declare_queryable": ["{r}/track", "{r}/stats/mpc"],
            "reply": ["{r}/track", "{r}/stats/mpc"],
            "query": ["{r}/plan"],
            "liveliness_token": ["{r}/alive/mpc"],
            "declare_liveliness_subscriber": ["{r}/alive/**"],
            "liveliness_query": ["{r}/alive/**"],
        },
        "receive": {
            "put": ["{r}/state"],
            "query": ["{r}/track", "{r}/stats/mpc"],
            "reply": ["{r}/plan"],
            "declare_subscriber": ["{r}/setpoint", "{r}/status"],
            "declare_queryable": ["{r}/plan"],
            "liveliness_token": ["{r}/alive/**"],
        },
    },
    "planner": {
        "bound": False,
        "doc": "answers plan queries (for every robot: planning moves no wheel)",
        "send": {
            "declare_queryable": ["*/plan", "*/stats/planner"],
            "reply": ["*/plan", "*/stats/planner"],
            "liveliness_token": ["*/alive/planner"],
        },
        "receive": {
            "query": ["*/plan", "*/stats/planner"],
        },
    },
    "operator": {
        "bound": True,
        "doc": "requests plans and tracks of its robot, cancels them, reads its state",
        "send": {
            "query": ["{r}/plan", "{r}/track", "{r}/stats/*", ROUTER_STATS],
            # setpoints to read (a recording holds them), never to put
            "declare_subscriber": ["{r}/status", "{r}/state", "{r}/setpoint"],
            "declare_liveliness_subscriber": ["{r}/alive/**", "*/alive/planner"],
            "liveliness_query": ["{r}/alive/**", "*/alive/planner"],
            # the token a run's owner holds: the MPC ends the run when it goes
            "liveliness_token": ["{r}/alive/client/*"],
        },
        "receive": {
            "put": ["{r}/status", "{r}/state", "{r}/setpoint"],
            "reply": ["{r}/plan", "{r}/track", "{r}/stats/*", ROUTER_STATS],
            "declare_queryable": ["{r}/plan", "{r}/track", "{r}/stats/*", ROUTER_STATS],
            "liveliness_token": ["{r}/alive/**", "*/alive/planner"],
        },
    },
    "observer": {
        "bound": False,
        "doc": "reads state, status, plans and counters of every robot; acts on none",
        "send": {
            "declare_subscriber": ["*/state", "*/status", "*/setpoint"],
            "query": ["*/plan", "*/stats/*", ROUTER_STATS],
            "declare_liveliness_subscriber": ["*/alive/**"],
            "liveliness_query": ["*/alive/**"],
        },
        "receive": {
            "put": ["*/state", "*/status", "*/setpoint"],
            "reply": ["*/plan", "*/stats/*", ROUTER_STATS],
            "declare_queryable": ["*/plan", "*/stats/*", ROUTER_STATS],
            "liveliness_token": ["*/alive/**"],
        },
    },
    "localizer": {
        "bound": True,
        "doc": "an external pose source (motion capture) for one robot: its pose only",
        "send": {"put": ["{r}/pose"]},
        "receive": {"declare_subscriber": ["{r}/pose"]},
    },
}


@dataclass(frozen=True)
class Identity:
    """A role, bound to a robot id where the role acts on one."""

    role: str
    robot: str | None = None

    def __post_init__(self):
        if self.role not in ROLES:
            raise SecurityError(f"unknown role {self.role!r} (one of {', '.join(ROLES)})")
        if ROLES[self.role]["bound"] and not self.robot:
            raise SecurityError(f"role {self.role} is bound to a robot id: give one")
        if not ROLES[self.role]["bound"]:
            object.__setattr__(self, "robot", None)
        elif not _ID.match(self.robot or ""):
            raise SecurityError(f"robot id {self.robot!r}: letters, digits, '_', '.', '-' only")

    @property
    def name(self) -> str:
        """User name and certificate common name."""
        return f"{self.role}-{self.robot}" if self.robot else self.role


def grants(identity: Identity, prefix: str = "omniwheel") -> dict[str, dict[str, list[str]]]:
    """``{"send": {message: [key, ..]}, "receive": {..}}`` of ``identity``: its role's
    templates with its robot id and the prefix filled in."""
    robot = identity.robot or "*"
    return {way: {msg: [f"{prefix}/" + k.format(r=robot) for k in keys]
                  for msg, keys in ROLES[identity.role][way].items()}
            for way in ("send", "receive")}


def may(identity: Identity, message: str, key: str, prefix: str = "omniwheel") -> bool:
    """Whether ``identity`` may send ``message`` on ``key`` (a concrete key or one with
    wildcards), judged as the router judges it: some granted key expression includes it."""
    import zenoh

    target = zenoh.KeyExpr(key)
    return any(zenoh.KeyExpr(k).includes(target)
               for k in grants(identity, prefix)["send"].get(message, []))


def acl_config(identities, prefix: str = "omniwheel", tls: bool = False) -> dict:
    """The router's ``access_control`` section: deny by default; one subject per identity
    (its user name, or with TLS its certificate's common name), one policy with its rules."""
    rules, subjects, policies = [], [], []
    for ident in identities:
        g = grants(ident, prefix)
        ids = []
        for way, flow in (("send", "ingress"), ("receive", "egress")):
            for msg, keys in g[way].items():
                rid = f"{ident.name}:{way}:{msg}"
                rules.append({"id": rid, "messages": [msg], "flows": [flow],
                              "permission": "allow", "key_exprs": keys})
                ids.append(rid)
        subject = {"id": ident.name}
        subject["cert_common_names" if tls else "usernames"] = [ident.name]
        subjects.append(subject)
        policies.append({"id": ident.name, "rules": ids, "subjects": [ident.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def identities_for(ids) -> list[Identity]:
    """Every identity of a deployment of robots ``ids``."""
    out = [Identity("planner"), Identity("observer")]
    for rid in ids:
        out += [Identity(role, rid) for role, spec in ROLES.items() if spec["bound"]]
    return out


# ----------------------------------------------------------------------------- endpoints


def endpoint_host(endpoint: str) -> tuple[str, str, int | None]:
    """(protocol, host, port) of a Zenoh endpoint such as ``tcp/127.0.0.1:7447``,
    ``tls/localhost:7447`` or ``tcp/[::1]:7447`` (port None where it has none)."""
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#")[0].split("?")[0]
    if proto in ("unixsock-stream", "unixpipe", "vsock", "serial"):
        return proto, rest, None
    if rest.startswith("["):
        host, _, port = rest[1:].partition("]:")
    else:
        host, _, port = rest.rpartition(":")
    try:
        return proto, host, int(port)
    except ValueError:
        raise SecurityError(f"not a zenoh endpoint: {endpoint!r} (expected e.g. "
                            "tcp/127.0.0.1:7447)") from None


def is_loopback(endpoint: str) -> bool:
    """Whether a listener on ``endpoint`` is reachable from this machine only."""
    proto, host, _ = endpoint_host(endpoint)
    if proto in ("unixsock-stream", "unixpipe"):
        return True
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


# ----------------------------------------------------------------------------- files


@dataclass(frozen=True)
class Deployment:
    """A secured deployment directory, read."""

    root: Path
    prefix: str
    ids: tuple[str, ...]
    transport: str  # "usrpwd" | "tls"
    endpoint: str

    @property
    def tls(self) -> bool:
        return self.transport == "tls"

    def credentials(self, identity: Identity) -> dict:
        path = self.root / "credentials" / f"{identity.name}.json"
        if not path.is_file():
            hint = (f"`omniwheel secure init {self.root} --id {identity.robot}`"
                    if identity.robot else f"`omniwheel secure init {self.root} --force`")
            raise SecurityError(f"--secure {self.root}: no credentials for {identity.name} "
                                f"({path} is missing): add them with {hint}")
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"--secure {self.root}: cannot read {path}: {exc}") from None
        if doc.get("name") != identity.name:
            raise SecurityError(f"{path}: holds the credentials of {doc.get('name')!r}, not "
                                f"{identity.name}")
        return doc

    def session_config(self, identity: Identity, connect=()) -> dict:
        """The Zenoh client config of ``identity`` (a dict of json5 paths to values)."""
        creds = self.credentials(identity)
        endpoints = list(connect) or [self.endpoint]
        for ep in endpoints:
            self._check_scheme(ep, "--connect")
        conf = {"mode": "client", "connect/endpoints": endpoints,
                "scouting/multicast/enabled": False}
        if self.tls:
            cert, key = self.root / creds["certificate"], self.root / creds["key"]
            check_certificate(cert, self.root / "tls" / "ca.pem", identity.name)
            conf["transport/link/tls/root_ca_certificate"] = str(self.root / "tls" / "ca.pem")
            conf["transport/link/tls/connect_certificate"] = str(cert)
            conf["transport/link/tls/connect_private_key"] = str(key)
            conf["transport/link/tls/enable_mtls"] = True
        else:
            conf["transport/auth/usrpwd/user"] = creds["user"]
            conf["transport/auth/usrpwd/password"] = creds["password"]
        return conf

    def router_config(self, listen=()) -> dict:
        """The router's Zenoh config: ``DIR/router.json5`` with ``listen`` instead of the
        deployment's endpoint when given."""
        path = self.root / "router.json5"
        try:
            conf = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"--secure {self.root}: cannot read {path}: {exc}") from None
        if listen:
            for ep in listen:
                self._check_scheme(ep, "--listen")
            conf["listen"]["endpoints"] = list(listen)
        if self.tls:
            check_certificate(self.root / "tls" / "router.pem", self.root / "tls" / "ca.pem",
                              None)
        return conf

    def _check_scheme(self, endpoint: str, flag: str) -> None:
        proto = endpoint.partition("/")[0]
        if self.tls and proto not in ("tls", "quic"):
            raise SecurityError(f"{flag} {endpoint}: this deployment ({self.root}) uses TLS: "
                                "give a tls/ endpoint, e.g. tls/localhost:7447")
        if not self.tls and proto in ("tls", "quic"):
            raise SecurityError(f"{flag} {endpoint}: this deployment ({self.root}) has no TLS "
                                "certificates: give a tcp/ endpoint or re-init with --tls")


def load_deployment(root) -> Deployment:
    root = Path(root).resolve()
    path = root / "deployment.json"
    if not path.is_file():
        raise SecurityError(f"--secure {root}: not a secured deployment ({path} is missing): "
                            f"create it with `omniwheel secure init {root}`")
    try:
        doc = json.loads(path.read_text())
        if doc.get("version") != DEPLOYMENT_VERSION:
            raise ValueError(f"unsupported version {doc.get('version')!r}")
        return Deployment(root, str(doc["prefix"]), tuple(doc["ids"]), str(doc["transport"]),
                          str(doc["endpoint"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SecurityError(f"--secure {root}: cannot read {path}: {exc}") from None


def _write_secret(path: Path, data: bytes, force: bool) -> bool:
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


def _write_public(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def init_deployment(root, ids=("r1",), tls: bool = False, prefix: str = "omniwheel",
                    endpoint: str | None = None, hosts=(), days: int = CERT_DAYS,
                    force: bool = False, rotate=()) -> dict:
    """Write (or extend) the deployment in ``root``; returns what was written.

    Existing secrets are kept unless ``force`` (all) or named in ``rotate`` (identity
    names); robot ids already in the deployment stay in it. The router config and its
    password dictionary are rewritten from the credentials every time."""
    root = Path(root).resolve()
    ids = list(dict.fromkeys(ids))
    for rid in ids:
        Identity("robot", rid)  # validates the id
    transport = "tls" if tls else "usrpwd"
    old = None
    if (root / "deployment.json").exists():
        old = load_deployment(root)
        if old.transport != transport and not force:
            raise SecurityError(f"{root} is a {old.transport} deployment; re-initialise it as "
                                f"{transport} with --force (every secret is replaced)")
        if old.prefix != prefix and not force:
            raise SecurityError(f"{root} uses the key prefix {old.prefix!r}; change it with "
                                "--force")
        if not force:
            ids = list(dict.fromkeys([*old.ids, *ids]))
    endpoint = endpoint or (old.endpoint if old and not force else
                            default_secure_endpoint(transport))
    if not force and old is None and any((root / d).exists() for d in ("credentials", "tls",
                                                                           "secrets")):
        raise SecurityError(f"{root} holds secrets but no deployment.json: use --force to "
                            "replace them")
    proto = endpoint.partition("/")[0]
    if tls != (proto in ("tls", "quic")):
        raise SecurityError(f"--listen {endpoint}: a {transport} deployment needs a "
                            f"{'tls/' if tls else 'tcp/'} endpoint")
    identities = identities_for(ids)
    unknown = set(rotate) - {i.name for i in identities} - ({"router"} if tls else set())
    if unknown:
        raise SecurityError(f"--rotate {sorted(unknown)[0]}: no such identity (one of "
                            f"{', '.join(i.name for i in identities)})")
    root.mkdir(parents=True, exist_ok=True)
    written = []
    creds_dir = root / "credentials"
    creds_dir.mkdir(exist_ok=True, mode=0o700)
    if tls:
        written += _init_tls(root, identities, hosts, days, force, set(rotate), endpoint)
    for ident in identities:
        path = creds_dir / f"{ident.name}.json"
        doc = {"name": ident.name, "role": ident.role, "robot": ident.robot}
        if tls:
            doc.update(certificate=f"tls/{ident.name}.pem", key=f"tls/{ident.name}.key")
        else:
            doc.update(user=ident.name, password=secrets.token_urlsafe(24))
        if _write_secret(path, (json.dumps(doc, indent=1) + "\n").encode(),
                         force or ident.name in rotate):
            written.append(str(path.relative_to(root)))
    # the router's dictionary, from the credentials as they now are
    lines = []
    if not tls:
        for ident in identities:
            doc = json.loads((creds_dir / f"{ident.name}.json").read_text())
            lines.append(f"{doc['user']}:{doc['password']}\n")
    _write_secret(root / "secrets" / "passwords.txt", "".join(lines).encode(), True)
    os.chmod(root / "secrets", 0o700)
    os.chmod(creds_dir, 0o700)
    router = _router_config(root, identities, prefix, tls, endpoint)
    _write_public(root / "router.json5", json.dumps(router, indent=1) + "\n")
    _write_public(root / "deployment.json", json.dumps({
        "version": DEPLOYMENT_VERSION, "prefix": prefix, "ids": ids, "transport": transport,
        "endpoint": endpoint}, indent=1) + "\n")
    return {"root": str(root), "ids": ids, "transport": transport, "endpoint": endpoint,
            "identities": [i.name for i in identities], "written": written}


def _router_config(root: Path, identities, prefix: str, tls: bool, endpoint: str) -> dict:
    conf = {"mode": "router", "listen": {"endpoints": [endpoint]},
            "scouting": {"multicast": {"enabled": False}},
            "access_control": acl_config(identities, prefix, tls)}
    if tls:
        conf["transport"] = {"link": {"tls": {
            "root_ca_certificate": str(root / "tls" / "ca.pem"),
            "listen_certificate": str(root / "tls" / "router.pem"),
            "listen_private_key": str(root / "tls" / "router.key"),
            "enable_mtls": True, "close_link_on_expiration": True}}}
    else:
        conf["transport"] = {"auth": {"usrpwd": {
            "dictionary_file": str(root / "secrets" / "passwords.txt")}}}
    return conf


# ----------------------------------------------------------------------------- TLS


def _init_tls(root: Path, identities, hosts, days: int, force: bool, rotate: set,
              endpoint: str) -> list[str]:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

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
        _write_secret(ca_key_path, pem_key(ca_key), True)
        _write_public(ca_path, ca.public_bytes(serialization.Encoding.PEM).decode())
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
        _write_secret(key_path, pem_key(key), True)
        _write_public(cert_path, cert.public_bytes(serialization.Encoding.PEM).decode())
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


# ----------------------------------------------------------------------------- sessions


def explain_refusal(endpoint: str, identity: Identity, deployment: Deployment) -> str:
    """Why a secured session could not open: nothing listens there, something that is not a
    Zenoh router answers, or the router refused the credentials (Zenoh says only "unable to
    connect" in every case; :func:`bridge.net.probe_endpoint` tells them apart)."""
    from omniwheel.bridge.net import probe_endpoint

    probe = probe_endpoint(endpoint)
    if probe.kind in ("nothing", "silent"):
        return (f"no zenoh router at {endpoint}"
                + (f" ({probe.detail})" if probe.detail else "")
                + f": is `omniwheel up --secure {deployment.root}` (or `omniwheel router "
                  "--secure ...`) running?")
    if probe.kind == "other":
        return f"{endpoint} is not a zenoh router: {probe.detail}"
    if probe.kind == "refused" and probe.detail:
        return f"the zenoh router at {endpoint} refused the session: {probe.detail}"
    what = "certificate" if deployment.tls else "password"
    return (f"the router at {endpoint} refused {identity.name}: wrong {what}, or credentials "
            f"of another deployment than this router's (re-issue them with `omniwheel secure "
            f"init {deployment.root} --rotate {identity.name}` and restart the router)")


# ----------------------------------------------------------------------------- denials

_ANSI = re.compile(r"\x1b\[[0-9;]*m")
_THREAD = re.compile(r"ThreadId\((?P<tid>\d+)\)")
_FILL = re.compile(r"ACL \((?:ingress|egress)\): caching permissions for `(?P<key>[^`]*)`")
_DECISION = re.compile(r"(?P<cached>Using cached result: )?(?P<zid>[0-9a-f]+)(?: on "
                       r"(?P<subject>\S+))? is (?P<un>un)?authorized to (?P<what>.+?) "
                       r"\((?P<flow>ingress|egress)\) on (?P<key>\S+)")
_NAME = re.compile(r"(?:Username|CertCommonName)\((?P<name>[^)]*)\)")


class DenialLog:
    """The router's count of the messages its access control denied, read from Zenoh's own
    record of each decision (its ``access_control`` trace events, which Zenoh writes to the
    process' standard output): no decision is taken or repeated here. ``denied`` counts what
    sessions sent and the policy refused (ingress); ``withheld``, what the router did not pass
    on to a session (egress: mostly declarations a role has no use for).

    ``install()`` (before the router's session opens) routes standard output through a pipe
    read by a thread: decision lines are counted, every other line is passed on. The first
    denial of each (identity, message, key) is printed as one line, the rest counted."""

    FILTER = "error,zenoh::net::routing::interceptor::access_control=trace"

    def __init__(self):
        import threading

        self.denied = 0  # messages a session sent that the policy refused
        self.withheld = 0  # messages and declarations the router did not pass to a session
        self.allowed = 0
        self.by: dict[str, int] = {}
        self._lock = threading.Lock()
        self._out = None
        self._filling: dict[str, str] = {}  # thread -> key whose cache it fills
        self._names: dict[str, str] = {}  # zid -> user name or certificate common name

    def install(self) -> None:
        import sys
        import threading

        import zenoh

        sys.stdout.flush()
        self._out = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        sys.stdout = os.fdopen(os.dup(self._out), "w", buffering=1)
        threading.Thread(target=self._read, args=(r,), name="acl-denials", daemon=True).start()
        zenoh.init_log_from_env_or(self.FILTER)

    def _read(self, fd: int) -> None:
        with os.fdopen(fd, "r", errors="replace") as f:
            for line in f:
                self.feed(line)

    def feed(self, line: str) -> None:
        """One line of the process' output. Zenoh logs a decision twice over: while it fills
        its per-key cache (every message kind for a key just seen: not messages) and then
        for each message ("Using cached result", or uncached). Only the latter count."""
        line = _ANSI.sub("", line)
        if "access_control" not in line:
            if self._out is not None:
                os.write(self._out, line.encode())
            return
        t = _THREAD.search(line)
        tid = t["tid"] if t else ""
        fill = _FILL.search(line)
        if fill is not None:
            self._filling[tid] = fill["key"]
            return
        m = _DECISION.search(line)
        if m is None:
            return
        if m["subject"]:
            name = _NAME.search(m["subject"])
            if name is not None:
                self._names[m["zid"]] = name["name"]
        if not m["cached"] and self._filling.get(tid) == m["key"]:
            return  # a cache fill
        self._filling.pop(tid, None)
        if not m["un"]:
            self.allowed += 1
            return
        if m["flow"] == "egress":  # what the router kept from a session: routing, not attacks
            self.withheld += 1
            return
        who = self._names.get(m["zid"], m["zid"])
        what = f"{who} {m['what'].lower()} on {m['key']}"
        with self._lock:
            self.denied += 1
            first = what not in self.by
            self.by[what] = self.by.get(what, 0) + 1
        if first and self._out is not None:
            os.write(self._out, f"omniwheel router: denied: {what}\n".encode())

    def snapshot(self) -> dict:
        with self._lock:
            return {"denied": self.denied, "withheld": self.withheld, "allowed": self.allowed,
                    "by": dict(self.by)}
