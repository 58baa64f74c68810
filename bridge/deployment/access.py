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

Roles (docs/security.md has the full table): ``robot``, ``controller``, ``operator``,
``ros2``, ``teleop`` and ``localizer`` are bound to one robot id (identity ``<role>-<id>``);
``planner`` and ``observer`` serve or read every robot. No role may put on a key with a
wildcard.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import secrets
from dataclasses import dataclass
from pathlib import Path
from omniwheel.plant.errors import OmniwheelError

from omniwheel.bridge.deployment.certificates import (CERT_DAYS, check_certificate, issue_certificates,
                                           write_public, write_secret)

__all__ = ["ROLES", "Deployment", "Identity", "SecurityError", "acl_config", "grants",
           "init_deployment", "is_loopback", "load_deployment"]

DEPLOYMENT_VERSION = 1
DEFAULT_SECURE_ENDPOINT = {"usrpwd": "tcp/127.0.0.1:7447", "tls": "tls/localhost:7447"}


def default_secure_endpoint(transport: str) -> str:
    """A new deployment's router endpoint: on the port of ``$OMNIWHEEL_ENDPOINT`` when set
    (``bridge.wire.keys.default_endpoint``), else 7447; ``tls/localhost`` for TLS."""
    import os

    from omniwheel.bridge.wire.keys import ENDPOINT_VARIABLE

    moved = os.environ.get(ENDPOINT_VARIABLE)
    if not moved:
        return DEFAULT_SECURE_ENDPOINT[transport]
    port = endpoint_host(moved)[2]
    return f"tls/localhost:{port}" if transport == "tls" else f"tcp/127.0.0.1:{port}"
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
#: a template outside the prefix: rmw_zenoh's keys (``<domain>/<topic>/<type>/<hash>``) and
#: its graph (``@ros2_lv/...``), any ROS 2 domain
_ROS = "ros:"
_ROS_OUT = ("*/{r}/odom/**", "*/tf/**", "*/{r}/joint_states/**", "*/{r}/plan/**",
            "*/{r}/omniwheel/status/**")  # what the ros2 process publishes
_ROS_IN = ("*/{r}/cmd_vel/**", "*/{r}/goal_pose/**")  # what it takes
#: the plan's history (transient local): the advanced publisher's cache and detection token
#: under ``<key>/@adv/`` (a verbatim chunk: ``**`` does not reach it), the publication-cache
#: form ``<zid>/<key>`` of rmw_zenoh's first releases, and their replies on the key itself
_ROS_PLAN = ("*/{r}/plan/*/*/@adv/**", "*/*/{r}/plan/**", "*/{r}/plan/**")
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
            "declare_queryable": ["{r}/track", "{r}/stats/mpc", "{r}/run/plan"],
            "reply": ["{r}/track", "{r}/stats/mpc", "{r}/run/plan"],
            "query": ["{r}/plan", "{r}/plan/mpc"],
            "liveliness_token": ["{r}/alive/mpc"],
            "declare_liveliness_subscriber": ["{r}/alive/**"],
            "liveliness_query": ["{r}/alive/**"],
        },
        "receive": {
            "put": ["{r}/state"],
            "query": ["{r}/track", "{r}/stats/mpc", "{r}/run/plan"],
            "reply": ["{r}/plan", "{r}/plan/mpc"],
            "declare_subscriber": ["{r}/setpoint", "{r}/status"],
            "declare_queryable": ["{r}/plan", "{r}/plan/mpc"],
            "liveliness_token": ["{r}/alive/**"],
        },
    },
    "planner": {
        "bound": False,
        "doc": "answers plan queries (for every robot: planning moves no wheel)",
        "send": {
            "declare_queryable": ["*/plan", "*/plan/mpc", "*/plan/as/*", "*/stats/planner"],
            "reply": ["*/plan", "*/plan/mpc", "*/plan/as/*", "*/stats/planner"],
            "liveliness_token": ["*/alive/planner"],
            # the tokens plan clients hold while they wait: a plan whose client went stops
            "declare_liveliness_subscriber": ["*/alive/client/*"],
            "liveliness_query": ["*/alive/client/*"],
        },
        "receive": {
            "query": ["*/plan", "*/plan/mpc", "*/plan/as/*", "*/stats/planner"],
            "liveliness_token": ["*/alive/client/*"],
        },
    },
    "operator": {
        "bound": True,
        "doc": "requests plans and tracks of its robot, cancels them, reads its state",
        "send": {
            "query": ["{r}/plan", "{r}/plan/as/operator-{r}", "{r}/track", "{r}/stats/*",
                      ROUTER_STATS],
            # setpoints to read (a recording holds them), never to put
            "declare_subscriber": ["{r}/status", "{r}/state", "{r}/setpoint"],
            "declare_liveliness_subscriber": ["{r}/alive/**", "*/alive/planner"],
            "liveliness_query": ["{r}/alive/**", "*/alive/planner"],
            # the token a run's owner holds: the MPC ends the run when it goes
            "liveliness_token": ["{r}/alive/client/*"],
        },
        "receive": {
            "put": ["{r}/status", "{r}/state", "{r}/setpoint"],
            "reply": ["{r}/plan", "{r}/plan/as/operator-{r}", "{r}/track", "{r}/stats/*",
                      ROUTER_STATS],
            "declare_queryable": ["{r}/plan", "{r}/plan/as/operator-{r}", "{r}/track",
                                  "{r}/stats/*", ROUTER_STATS],
            "liveliness_token": ["{r}/alive/**", "*/alive/planner"],
        },
    },
    "observer": {
        "bound": False,
        "doc": "reads state, status, plans and counters of every robot; acts on none",
        "send": {
            "declare_subscriber": ["*/state", "*/status", "*/setpoint"],
            # plans on its own lane only: its budget is the lowest (docs/protocol.md)
            "query": ["*/plan/as/observer", "*/stats/*", ROUTER_STATS],
            "declare_liveliness_subscriber": ["*/alive/**"],
            "liveliness_query": ["*/alive/**"],
        },
        "receive": {
            "put": ["*/state", "*/status", "*/setpoint"],
            "reply": ["*/plan/as/observer", "*/stats/*", ROUTER_STATS],
            "declare_queryable": ["*/plan/as/observer", "*/stats/*", ROUTER_STATS],
            "liveliness_token": ["*/alive/**"],
        },
    },
    "ros2": {
        "bound": True,
        "doc": "omniwheel ros2: the robot as a ROS 2 node; drives it by cmd_vel and goals",
        "send": {
            "put": ["{r}/setpoint", *(_ROS + t for t in _ROS_OUT)],
            "declare_subscriber": ["{r}/state", "{r}/status",
                                   *(_ROS + t for t in _ROS_IN)],
            "query": ["{r}/plan", "{r}/track", "{r}/stats/*", "{r}/run/plan"],
            "declare_queryable": ["{r}/stats/ros2", *(_ROS + t for t in _ROS_PLAN)],
            "reply": ["{r}/stats/ros2", *(_ROS + t for t in _ROS_PLAN)],
            "liveliness_token": ["{r}/alive/ros2", "{r}/alive/client/*",
                                 _ROS + "@ros2_lv/*/*/*/*/*/*/%{r}/**", _ROS + _ROS_PLAN[0]],
            "declare_liveliness_subscriber": ["{r}/alive/**"],
            "liveliness_query": ["{r}/alive/**"],
        },
        "receive": {
            "put": ["{r}/state", "{r}/status", *(_ROS + t for t in _ROS_IN)],
            "reply": ["{r}/plan", "{r}/track", "{r}/stats/*", "{r}/run/plan"],
            "query": ["{r}/stats/ros2", *(_ROS + t for t in _ROS_PLAN)],
            "declare_subscriber": ["{r}/setpoint", *(_ROS + t for t in _ROS_OUT)],
            "declare_queryable": ["{r}/plan", "{r}/track", "{r}/stats/*", "{r}/run/plan"],
            "liveliness_token": ["{r}/alive/**"],
        },
    },
    "teleop": {
        "bound": True,
        "doc": "a ROS 2 machine's nodes (rmw_zenoh): read the robot's ROS 2 topics, send "
               "its cmd_vel and goals; nothing of omniwheel's own keys",
        "send": {
            "put": [_ROS + t for t in _ROS_IN],
            "declare_subscriber": [_ROS + t for t in _ROS_OUT],
            "query": [_ROS + t for t in _ROS_PLAN],
            "liveliness_token": [_ROS + "@ros2_lv/**"],
            "declare_liveliness_subscriber": [_ROS + "@ros2_lv/**", _ROS + _ROS_PLAN[0]],
            "liveliness_query": [_ROS + "@ros2_lv/**", _ROS + _ROS_PLAN[0]],
        },
        "receive": {
            "put": [_ROS + t for t in _ROS_OUT],
            "reply": [_ROS + t for t in _ROS_PLAN],
            "declare_queryable": [_ROS + t for t in _ROS_PLAN],
            "declare_subscriber": [_ROS + t for t in _ROS_IN],
            "liveliness_token": [_ROS + "@ros2_lv/**", _ROS + _ROS_PLAN[0]],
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

    def key(template: str) -> str:
        if template.startswith(_ROS):  # outside the prefix
            return template[len(_ROS):].format(r=robot)
        return f"{prefix}/" + template.format(r=robot)

    return {way: {msg: [key(k) for k in keys]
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

    def mismatch(self, prefix: str, robot: str | None) -> tuple[str, str, str] | None:
        """Why a session of ``prefix`` for ``robot`` does not belong to this deployment:
        (which, its value, the reason), or None when it does."""
        if prefix != self.prefix:
            return "prefix", prefix, f"the deployment {self.root} is for prefix {self.prefix!r}"
        if robot is not None and robot not in self.ids:
            return "robot", robot, (f"the deployment {self.root} has robots "
                                    f"{', '.join(self.ids)}; add it with `omniwheel secure "
                                    f"init {self.root} --id {robot}`")
        return None

    @property
    def tls(self) -> bool:
        """Whether the deployment's transport is TLS (else user and password over TCP)."""
        return self.transport == "tls"

    def credentials(self, identity: Identity) -> dict:
        """The credential file of ``identity``, read; a SecurityError naming how to make it
        when missing."""
        path = self.root / "credentials" / f"{identity.name}.json"
        if not path.is_file():
            hint = (f"`omniwheel secure init {self.root} --id {identity.robot}`"
                    if identity.robot else f"`omniwheel secure init {self.root} --force`")
            raise SecurityError(f"deployment {self.root}: no credentials for {identity.name} "
                                f"({path} is missing): add them with {hint}")
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"deployment {self.root}: cannot read {path}: {exc}") from None
        if doc.get("name") != identity.name:
            raise SecurityError(f"{path}: holds the credentials of {doc.get('name')!r}, not "
                                f"{identity.name}")
        return doc

    def session_config(self, identity: Identity, connect=()) -> dict:
        """The Zenoh client config of ``identity`` (a dict of json5 paths to values)."""
        creds = self.credentials(identity)
        endpoints = list(connect) or [self.endpoint]
        for ep in endpoints:
            self._check_scheme(ep, "connect endpoint")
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
        deployment's endpoint when given, and the access control of this version's roles
        (written again from the deployment's ids, so that a deployment made by an older
        version gets the rules this one's services need)."""
        path = self.root / "router.json5"
        try:
            conf = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SecurityError(f"deployment {self.root}: cannot read {path}: {exc}") from None
        conf["access_control"] = acl_config(identities_for(self.ids), self.prefix, self.tls)
        if listen:
            for ep in listen:
                self._check_scheme(ep, "listen endpoint")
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
                                "certificates: give a tcp/ endpoint or re-init it for TLS "
                                "(`omniwheel secure init DIR --tls`)")


def load_deployment(root) -> Deployment:
    """The deployment written in ``root`` by ``omniwheel secure init``; a SecurityError when
    it is not one."""
    root = Path(root).resolve()
    path = root / "deployment.json"
    if not path.is_file():
        raise SecurityError(f"deployment {root}: not a secured deployment ({path} is missing): "
                            f"create it with `omniwheel secure init {root}`")
    try:
        doc = json.loads(path.read_text())
        if doc.get("version") != DEPLOYMENT_VERSION:
            raise ValueError(f"unsupported version {doc.get('version')!r}")
        return Deployment(root, str(doc["prefix"]), tuple(doc["ids"]), str(doc["transport"]),
                          str(doc["endpoint"]))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SecurityError(f"deployment {root}: cannot read {path}: {exc}") from None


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
                                f"{transport} by force (`secure init --force`: every secret is replaced)")
        if old.prefix != prefix and not force:
            raise SecurityError(f"{root} uses the key prefix {old.prefix!r}; change it by force "
                                "(`secure init --force`)")
        if not force:
            ids = list(dict.fromkeys([*old.ids, *ids]))
    endpoint = endpoint or (old.endpoint if old and not force else
                            default_secure_endpoint(transport))
    if not force and old is None and any((root / d).exists() for d in ("credentials", "tls",
                                                                           "secrets")):
        raise SecurityError(f"{root} holds secrets but no deployment.json: replace them by "
                            "force (`secure init --force`)")
    proto = endpoint.partition("/")[0]
    if tls != (proto in ("tls", "quic")):
        raise SecurityError(f"listen endpoint {endpoint}: a {transport} deployment needs a "
                            f"{'tls/' if tls else 'tcp/'} endpoint")
    identities = identities_for(ids)
    unknown = set(rotate) - {i.name for i in identities} - ({"router"} if tls else set())
    if unknown:
        raise SecurityError(f"rotate {sorted(unknown)[0]}: no such identity (one of "
                            f"{', '.join(i.name for i in identities)})")
    root.mkdir(parents=True, exist_ok=True)
    written = []
    creds_dir = root / "credentials"
    creds_dir.mkdir(exist_ok=True, mode=0o700)
    if tls:
        written += issue_certificates(root, identities, hosts, days, force, set(rotate), endpoint)
    for ident in identities:
        path = creds_dir / f"{ident.name}.json"
        doc = {"name": ident.name, "role": ident.role, "robot": ident.robot}
        if tls:
            doc.update(certificate=f"tls/{ident.name}.pem", key=f"tls/{ident.name}.key")
        else:
            doc.update(user=ident.name, password=secrets.token_urlsafe(24))
        if write_secret(path, (json.dumps(doc, indent=1) + "\n").encode(),
                         force or ident.name in rotate):
            written.append(str(path.relative_to(root)))
    # the router's dictionary, from the credentials as they now are
    lines = []
    if not tls:
        for ident in identities:
            doc = json.loads((creds_dir / f"{ident.name}.json").read_text())
            lines.append(f"{doc['user']}:{doc['password']}\n")
    write_secret(root / "secrets" / "passwords.txt", "".join(lines).encode(), True)
    os.chmod(root / "secrets", 0o700)
    os.chmod(creds_dir, 0o700)
    router = _router_config(root, identities, prefix, tls, endpoint)
    write_public(root / "router.json5", json.dumps(router, indent=1) + "\n")
    write_public(root / "deployment.json", json.dumps({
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


# ----------------------------------------------------------------------------- sessions


def explain_refusal(endpoint: str, identity: Identity, deployment: Deployment) -> str:
    """Why a secured session could not open: nothing listens there, something that is not a
    Zenoh router answers, or the router refused the credentials (Zenoh says only "unable to
    connect" in every case; :func:`bridge.transport.net.probe_endpoint` tells them apart)."""
    from omniwheel.bridge.transport.net import probe_endpoint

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
