"""Zenoh plumbing shared by every process: configuration, key space, shutdown.

Every process takes ``--connect ENDPOINT`` and ``--listen ENDPOINT`` (repeatable) and
``--zenoh-config FILE.json5``. Without them it connects to the router at
``tcp/127.0.0.1:7447`` (``omniwheel router``), with multicast scouting off. A config file is
taken as it is, with ``--connect``/``--listen`` added on top.

The services (plant, planner, MPC, robot bridge) run in **peer** mode: the router introduces
them and they then talk directly, one hop. Short-lived tools (``omniwheel track``, the demo's
client, the supervisor's readiness check) run in **client** mode, every message through the
router. The reason: a router does not forward between two peers, it expects them to connect to
each other, and a peer session that asks right after it opened has not met the other peers yet:
measured, half of such queries (104 of 200) reached no queryable and ended without a reply. A
client has no such window (0 of 200). :func:`first_reply` retries a query that no queryable
matched, so that a service's own requests (the MPC's plan requests) survive that window too.

A peer listens on ``tcp/127.0.0.1:0`` unless given ``--listen`` (Zenoh's own default is every
interface), and a listener beyond loopback is refused without ``--secure`` (``--insecure``
allows it). With ``--secure DIR`` every process, services included, is a client of the router
and authenticates with its role's credentials (bridge/deployment/access.py, docs/security.md): direct
peer links would pass around the router's access control.
"""

from __future__ import annotations

import faulthandler
import json
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import zenoh

from omniwheel.bridge.transport.config import SessionConfig
from omniwheel.bridge.wire.keys import DEFAULT_ENDPOINT, ENDPOINT_VARIABLE, Keys, default_endpoint

if TYPE_CHECKING:
    from omniwheel.bridge.deployment.access import Deployment, Identity

__all__ = ["DEFAULT_ENDPOINT", "Keys", "first_reply", "install_shutdown",
           "open_client", "open_secure", "open_session", "publisher", "zenoh_config"]



def check_endpoint(endpoint) -> None:
    """A Zenoh endpoint ``proto/address`` whose port, where it has one, is 0..65535: a
    ValueError naming it otherwise (before Zenoh reports it as a failure to listen)."""
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"not a zenoh endpoint: {endpoint!r} (expected e.g. "
                         f"tcp/127.0.0.1:7447)")
    proto, _, address = endpoint.partition("/")
    if proto in ("tcp", "udp", "tls", "quic", "ws"):
        port = address.split("#")[0].split("?")[0].rpartition(":")[2]
        if not (port.isdigit() and int(port) <= 65535):
            raise ValueError(f"zenoh endpoint {endpoint!r}: the port must be 0..65535, got "
                             f"{port!r}")


def zenoh_config(connect=(), listen=(), config_file: str | None = None,
                 mode: str = "peer") -> zenoh.Config:
    """The session configuration (see the module doc)."""
    for endpoint in (*connect, *listen):
        check_endpoint(endpoint)
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise ValueError(f"zenoh config file not found: {path}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:  # zenoh raises its own error types for bad files
            raise ValueError(f"cannot read zenoh config {path}: {exc}") from None
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode == "client":
            conf.insert_json5("transport/link/tx/lease", str(CLIENT_LEASE_MS))
        if mode != "router":  # a lost router is tried again soon, and then every second
            conf.insert_json5("connect/retry", json.dumps(RECONNECT))
        if not connect and mode != "router":
            connect = [default_endpoint()]
            try:
                check_endpoint(connect[0])
            except ValueError as exc:
                raise ValueError(f"${ENDPOINT_VARIABLE}: {exc}") from None
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif mode == "peer" and not config_file:
        # a peer listens for the other peers; Zenoh's default is every interface
        conf.insert_json5("listen/endpoints", json.dumps([PEER_LISTEN]))
    return conf


SERVICE_WAIT = 30.0  # s a secured service retries its router at start
#: how a session retries a router it lost (Zenoh's default backs off to 4 s): the first try
#: after 0.25 s, then every second at most, so that a restarted router has its clients back
#: within about a second
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}
#: the lease a client session announces [ms] (Zenoh's default: 10 s): the router drops a
#: client whose network is lost this long after its last message, and with it the client's
#: liveliness token, so that the MPC ends the run it owned (docs/protocol.md)
CLIENT_LEASE_MS = 2000
PEER_LISTEN = "tcp/127.0.0.1:0"  # a peer's own listener, unless told otherwise: loopback


def exposed_endpoints(conf: zenoh.Config, mode: str | None = None) -> list[str]:
    """The endpoints ``conf`` listens on that other machines can reach (none for a
    client)."""
    from omniwheel.bridge.deployment.access import is_loopback

    try:
        mode = mode or json.loads(conf.get_json("mode")) or "peer"
        endpoints = conf.get_json("listen/endpoints")
        endpoints = json.loads(endpoints) if isinstance(endpoints, str) else endpoints
    except Exception:
        return []
    if mode == "client":
        return []
    if isinstance(endpoints, dict):  # Zenoh's per-mode defaults
        endpoints = endpoints.get(mode) or []
    return [str(e) for e in endpoints or [] if not is_loopback(str(e))]


def check_exposure(conf: zenoh.Config, insecure: bool) -> None:
    """Refuse a listener that other machines can reach when the session is not secured
    (``insecure`` allows it, with a warning line). A client listens on nothing."""
    import sys

    from omniwheel.bridge.deployment.access import SecurityError

    exposed = exposed_endpoints(conf)
    if not exposed:
        return
    if not insecure:
        raise SecurityError(f"listening on {exposed[0]} would let anyone who reaches it drive "
                            "the robots: secure the deployment (docs/security.md), or allow "
                            "it unprotected explicitly")
    print(f"omniwheel: warning: listening on {', '.join(exposed)} without "
          "authentication: anyone who reaches it can drive the robots",
          file=sys.stderr, flush=True)


def secure_config(cfg: SessionConfig) -> tuple[zenoh.Config, Deployment, Identity]:
    """(config, deployment, identity) of a secured session (``cfg.secure``)."""
    from omniwheel.bridge.deployment.access import SecurityError, load_deployment

    if cfg.listen:
        raise SecurityError("a secured session connects to the deployment's router as a "
                            "client: it listens on nothing (only the router does)")
    dep = load_deployment(cfg.secure)
    identity = cfg.identity
    wrong = dep.mismatch(cfg.prefix, identity.robot)
    if wrong is not None:
        which, value, why = wrong
        raise SecurityError(f"{which} {value}: {why}")
    conf = zenoh.Config()
    for path, value in dep.session_config(identity, list(cfg.connect)).items():
        conf.insert_json5(path, json.dumps(value))
    return conf, dep, identity


def session_conf(cfg: SessionConfig, mode: str = "peer", check: bool = True) -> zenoh.Config:
    """The ``zenoh.Config`` of an unsecured session of ``mode`` (``check``: listening beyond
    loopback only when ``cfg.insecure``, :func:`check_exposure`)."""
    conf = zenoh_config(cfg.connect, cfg.listen, cfg.zenoh_file, mode)
    if check:
        check_exposure(conf, cfg.insecure)
    return conf


def open_session(cfg: SessionConfig, mode: str = "peer", wait: float = 0.0,
                 stop: threading.Event | None = None, on_wait=None) -> zenoh.Session:
    """The session of a process: secured (a client of the router, with its identity's
    credentials) when ``cfg.secure``, else ``mode`` as the module doc says. A client waits up
    to ``wait`` s for its router (or until ``stop`` is set)."""
    if cfg.secure:  # a service waits for its router, as a peer would
        if mode == "client":
            return open_secure(cfg, wait, stop, lease_ms=CLIENT_LEASE_MS)
        return open_secure(cfg, SERVICE_WAIT, stop)
    conf = session_conf(cfg, mode)
    return open_client(conf, wait, stop, on_wait) if mode == "client" else zenoh.open(conf)


def open_secure(cfg: SessionConfig, wait: float = 0.0, stop: threading.Event | None = None,
                lease_ms: int | None = None) -> zenoh.Session:
    """A secured session (a client of the deployment's router with ``cfg.identity``'s
    credentials), retried for ``wait`` s while no router listens; a router that refuses it
    is a :class:`ConnectionError` naming why (:func:`security.explain_refusal`);
    KeyboardInterrupt once ``stop`` is set. ``lease_ms``: the lease it announces (default
    Zenoh's)."""
    from omniwheel.bridge.deployment.access import explain_refusal

    conf, dep, identity = secure_config(cfg)
    if lease_ms is not None:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    endpoints = list(cfg.connect) or [dep.endpoint]
    deadline = time.monotonic() + wait
    refused_since = None
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError:
            # waiting helps while no router listens; one that answers the handshake and
            # refuses the session for a while (a router still starting gets 2 s) will go on
            # refusing it
            now = time.monotonic()
            if probe_endpoint(endpoints[0]).kind in ("zenoh", "refused"):
                refused_since = now if refused_since is None else refused_since
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt from None
            if now >= deadline or (refused_since is not None and now - refused_since > 2.0):
                raise ConnectionError(explain_refusal(endpoints[0], identity, dep)) from None
            time.sleep(0.1)


def open_client(conf: zenoh.Config, wait: float = 0.0, stop: threading.Event | None = None,
                on_wait=None) -> zenoh.Session:
    """Open a client-mode session. A client needs its router at once (a peer keeps trying in
    the background): retried for ``wait`` seconds, then ConnectionError saying what answers
    at the endpoints (:func:`explain_endpoint`); KeyboardInterrupt once ``stop`` is set.
    ``on_wait(endpoints)`` is called once when the first attempt failed and it waits."""
    deadline = time.monotonic() + wait
    while True:
        try:
            return zenoh.open(conf)
        except zenoh.ZError as exc:
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt from None
            if on_wait is not None and time.monotonic() < deadline:
                on_wait(json.loads(conf.get_json("connect/endpoints")))
                on_wait = None
            if time.monotonic() >= deadline:
                endpoints = json.loads(conf.get_json("connect/endpoints"))
                waited = f" (waited {wait:.0f} s)" if wait >= 1 else ""
                raise ConnectionError(explain_endpoint(endpoints[0], str(exc)) + waited) \
                    from None
            time.sleep(0.1)


# ----------------------------------------------------------------------------- diagnosis


@dataclass(frozen=True)
class Probe:
    """What answers at an endpoint (:func:`probe_endpoint`).

    kind : ``nothing`` (no connection: ``detail`` is the system's reason), ``silent``
        (accepts TCP, says nothing within the timeout), ``zenoh`` (answered the handshake:
        an unsecured router), ``refused`` (a Zenoh router that closed an unauthenticated
        handshake: a secured router, or one that is full; ``detail`` says which), ``tls``
        (a TLS server), ``other`` (something that is not Zenoh), ``unknown`` (a transport
        this probe does not speak)."""

    kind: str
    detail: str = ""


#: Zenoh 1.x's transport ``Close`` reasons (zenoh-protocol, transport/close.rs)
_CLOSE_REASONS = {0: "", 1: "it does not speak this Zenoh protocol version",
                  2: "it found the handshake invalid", 3: "it has reached its session limit",
                  4: "it has reached its link limit", 5: "the handshake expired"}


def probe_endpoint(endpoint: str, timeout: float = 1.0) -> Probe:
    """Ask what answers at ``endpoint``: the first message of a Zenoh session, by hand.

    Zenoh reports every failure to open a session as "unable to connect", whether nothing
    listens, a web server answers, or a secured router refused the session. This sends what
    a Zenoh 1.x client sends first (a length-prefixed ``InitSyn``: header 0x01, protocol
    version 0x09, ``whatami`` client and a 16-byte random id) and reads the first bytes back:
    an ``InitAck`` (header id 1 with the A flag) is a router that would open a session, a
    ``Close`` (id 3) one that refused it before authentication, TLS records or anything else
    are not a Zenoh router on TCP."""
    import socket

    from omniwheel.bridge.deployment.access import endpoint_host

    try:
        proto, host, port = endpoint_host(str(endpoint))
    except ValueError as exc:
        return Probe("nothing", str(exc))
    if port is None or proto not in ("tcp", "tls"):
        return Probe("unknown", proto)
    try:
        sock = socket.create_connection((host.strip("[]"), port), timeout=timeout)
    except socket.timeout:
        return Probe("nothing", f"no answer within {timeout:g} s (host down or filtered)")
    except OSError as exc:
        return Probe("nothing", exc.strerror or str(exc))
    with sock:
        body = bytes([0x01, 0x09, 0xF2]) + os.urandom(16)
        try:
            sock.sendall(len(body).to_bytes(2, "little") + body)
            head = _read_some(sock, 4, timeout)
            if not head:  # a line-based server (HTTP) waits for the end of a line
                sock.sendall(b"\r\n\r\n")
                head = _read_some(sock, 4, timeout)
                if not head:
                    return Probe("silent")
                if not head.startswith(b"HTTP"):
                    return Probe("other", "it answers the end of a line, not the zenoh "
                                          "handshake (a text protocol: HTTP?)")
        except ConnectionError:
            head = b""
        except OSError as exc:
            return Probe("other", exc.strerror or str(exc))
    if head.startswith(b"HTTP"):
        return Probe("other", "an HTTP server answers there")
    if len(head) >= 2 and head[0] in (0x15, 0x16) and head[1] == 0x03:
        return Probe("tls")
    if len(head) >= 3 and int.from_bytes(head[:2], "little") >= 1:
        kind = head[2] & 0x1F
        if kind == 0x01 and head[2] & 0x20:
            return Probe("zenoh")
        if kind == 0x03:
            reason = head[3] if len(head) > 3 else 0
            return Probe("refused", _CLOSE_REASONS.get(reason, f"close reason {reason}"))
    if not head:
        return Probe("other", "it closed the connection without a word")
    return Probe("other", "it answered the zenoh handshake with something else")


def _read_some(sock, n: int, timeout: float) -> bytes:
    """Up to ``n`` bytes, waiting at most ``timeout`` s in all (b"" on silence or EOF)."""
    import socket

    deadline = time.monotonic() + timeout
    out = b""
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        sock.settimeout(left)
        try:
            chunk = sock.recv(n - len(out))
        except socket.timeout:
            break
        if not chunk:
            break
        out += chunk
    return out


def explain_endpoint(endpoint: str, zenoh_error: str = "") -> str:
    """Why an unauthenticated client session to ``endpoint`` did not open, in one sentence
    naming the endpoint and what answers there (:func:`probe_endpoint`)."""
    probe = probe_endpoint(endpoint)
    hint = "is `omniwheel up` (or `omniwheel router`) running?"
    if probe.kind == "nothing":
        return f"no zenoh router at {endpoint}: {probe.detail}; {hint}"
    if probe.kind == "silent":
        return (f"no zenoh router at {endpoint}: something accepts connections there but does "
                "not answer the zenoh handshake")
    if probe.kind == "other":
        return f"{endpoint} is not a zenoh router: {probe.detail}"
    if probe.kind == "tls":
        return (f"{endpoint} speaks TLS: a secured deployment's router; give --secure DIR "
                "with its credentials (docs/security.md)")
    if probe.kind == "refused" and not probe.detail:
        return (f"the router at {endpoint} refused an unauthenticated session: it is "
                "secured; give --secure DIR with this deployment's credentials "
                "(docs/security.md)")
    if probe.kind == "refused":
        return f"the zenoh router at {endpoint} refused the session: {probe.detail}"
    reason = zenoh_error.split("!")[0].strip() or "unknown reason"
    return f"no zenoh session with {endpoint}: {reason}"


def port_in_use(endpoint: str) -> str | None:
    """None if a router could listen on ``endpoint`` (a tcp/ or tls/ one), else a sentence
    saying that the port is in use and, where /proc tells, by which process."""
    import errno
    import socket

    from omniwheel.bridge.deployment.access import endpoint_host

    try:
        proto, host, port = endpoint_host(str(endpoint))
    except ValueError:
        return None
    if proto not in ("tcp", "tls") or not port:
        return None
    host = host.strip("[]")
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as Zenoh's listener does
        try:
            s.bind((host if host != "localhost" else "127.0.0.1", port))
        except OSError as exc:
            if exc.errno != errno.EADDRINUSE:
                return None  # not ours to judge (an address this machine has not): Zenoh says
            holder = _port_holder(port)
            return (f"port in use: {endpoint} is held by "
                    + (holder or "another process")
                    + " (another `omniwheel up` or router? stop it, or listen elsewhere: "
                      "--listen tcp/127.0.0.1:PORT)")
    return None


def _port_holder(port: int) -> str | None:
    """``pid N (command line)`` of the process listening on TCP ``port``, read from /proc
    (Linux; None where it cannot tell, e.g. another user's process)."""
    inodes = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            with open(table) as f:
                next(f)
                for line in f:
                    cols = line.split()
                    if cols[3] == "0A" and int(cols[1].rsplit(":", 1)[1], 16) == port:
                        inodes.add(cols[9])  # state 0A: LISTEN
        except (OSError, StopIteration, IndexError, ValueError):
            continue
    if not inodes:
        return None
    targets = {f"socket:[{i}]" for i in inodes}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
            if any(os.readlink(f"/proc/{pid}/fd/{fd}") in targets for fd in fds):
                with open(f"/proc/{pid}/cmdline", "rb") as f:
                    cmd = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
                return f"pid {pid} ({cmd[:80]})"
        except OSError:
            continue
    return None


def first_reply(session: zenoh.Session, key: str, payload: bytes | None = None,
                timeout: float = 30.0, retry_after=(0.05, 0.1, 0.2, 0.4)):
    """The first reply to a get on ``key``, or None when none came within ``timeout``.

    A get that no queryable matched ends at once without a reply (a peer that has not met the
    other peers yet, a service still starting): it is asked again after each pause of
    ``retry_after`` while time is left. Only for idempotent queries: a query that reached a
    queryable which did not answer in time is not repeated."""
    deadline = time.monotonic() + timeout
    for pause in (*retry_after, None):
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        for reply in session.get(key, payload=payload, timeout=left):
            return reply
        if pause is None or time.monotonic() + pause >= deadline:
            return None
        time.sleep(pause)
    return None


def publisher(session: zenoh.Session, key: str, realtime: bool = False):
    """A publisher; ``realtime`` for control streams: drop under congestion, express, top
    priority (a late setpoint is worth nothing)."""
    if realtime:
        return session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                         priority=zenoh.Priority.REAL_TIME, express=True)
    return session.declare_publisher(key)


class Shutdown(threading.Event):
    """Set by SIGINT or SIGTERM (:func:`install_shutdown`); ``signum`` is the signal that
    set it (None before)."""

    signum: int | None = None

    @property
    def exit_code(self) -> int:
        """A process' status after an orderly stop: 130 after SIGINT (Ctrl-C, docs/cli.md),
        0 after SIGTERM (what a supervisor sends to stop a service) or none."""
        return 130 if self.signum == signal.SIGINT else 0


def install_shutdown() -> Shutdown:
    """An event set by SIGINT or SIGTERM (the main thread's handlers). SIGUSR1 writes every
    thread's Python stack to stderr (a service's log): what a supervisor sends a process that
    does not stop, before it kills it.

    The handler takes no lock: it runs in the main thread between two bytecodes, and the
    main thread may hold the event's own lock right then (``Event.wait`` takes it back when
    its timeout ends). A handler that set the event itself waited for that lock forever: a
    plant under load never stopped on SIGTERM and was killed (its stacks in the log). It
    writes a byte to a pipe instead, and a thread of its own sets the event."""
    stop = Shutdown()
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    wake_read, wake_write = os.pipe()
    os.set_blocking(wake_write, False)

    def watch():
        while os.read(wake_read, 1):
            stop.set()

    threading.Thread(target=watch, name="omniwheel-shutdown", daemon=True).start()

    def handler(signum, frame):
        if stop.signum is None:
            stop.signum = signum
        try:
            os.write(wake_write, b"\0")
        except BlockingIOError:  # the pipe is full of wakes already
            pass

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return stop


def reply_json(query, key: str, doc: dict) -> None:
    """Answer ``query`` with ``doc`` as JSON."""
    query.reply(key, zenoh.ZBytes(json.dumps(doc, allow_nan=False).encode()))


def reply_error(query, code: str, message: str, field: str | None = None) -> None:
    """Answer ``query`` with the protocol's error object."""
    err = {"code": code, "message": message}
    if field is not None:
        err["field"] = field
    query.reply_err(zenoh.ZBytes(json.dumps({"error": err}).encode()))


def payload_bytes(obj) -> bytes:
    """The payload of a sample or query as bytes (b"" when there is none)."""
    p = getattr(obj, "payload", None)
    return b"" if p is None else p.to_bytes()


class Trace:
    """Wall-clock times of messages, for the transport benchmark: enabled by setting
    ``OMNIWHEEL_TRACE_DIR``; written as ``<dir>/<name>.csv`` (seq, wall time, robot time) when
    the process closes. Off, it costs one attribute test per message."""

    def __init__(self, name: str):
        import os

        self.dir = os.environ.get("OMNIWHEEL_TRACE_DIR")
        self.name = name
        self.rows: list[tuple] = []

    def __call__(self, seq: int, stamp: float) -> None:
        if self.dir is not None:
            import time

            self.rows.append((seq, time.time(), stamp))

    def write(self) -> None:
        """Write the rows to ``<dir>/<name>.csv`` (when tracing)."""
        if self.dir is None or not self.rows:
            return
        import os

        with open(os.path.join(self.dir, f"{self.name}.csv"), "w") as f:
            f.writelines(f"{seq},{wall!r},{stamp!r}\n" for seq, wall, stamp in self.rows)


class GcPauses:
    """The interpreter's garbage-collection pauses in this process (``gc.callbacks``): a
    control loop in Python stops for as long as a collection runs. ``snapshot()``: count,
    longest and total pause [s], by generation."""

    def __init__(self):
        import gc

        self._t0: float | None = None
        self.count = [0, 0, 0]
        self.longest = [0.0, 0.0, 0.0]
        self.total = [0.0, 0.0, 0.0]
        gc.callbacks.append(self._on_gc)

    def _on_gc(self, phase: str, info: dict) -> None:
        import time

        if phase == "start":
            self._t0 = time.perf_counter()
        elif self._t0 is not None:
            g = int(info.get("generation", 0))
            d = time.perf_counter() - self._t0
            self.count[g] += 1
            self.longest[g] = max(self.longest[g], d)
            self.total[g] += d
            self._t0 = None

    def snapshot(self) -> dict:
        """The collector's pauses so far, per generation: count, longest and total [s]."""
        return {"count": list(self.count), "longest": list(self.longest),
                "total": list(self.total)}

    def close(self) -> None:
        """Stop timing the collector."""
        import gc

        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
