"""The router's count of what its access control denied, read from Zenoh's own trace of
each decision (no decision is taken or repeated here)."""

from __future__ import annotations

import os
import re

__all__ = ["DenialLog"]

#: the protocol's key names below a robot (docs/protocol.md): a denied key counts under its
#: own name when it is one of these, else under ``<prefix>/<id>/**``
_KNOWN = {"state", "setpoint", "status", "plan", "track", "pose", "stats", "alive"}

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
    denial of each (identity, message, key pattern) is printed as one line, the rest
    counted; at most ``LINES`` lines in ``WINDOW`` s, the rest said in one line when the
    window ends.

    Bounded whatever a peer sends: a key counts under its pattern (the protocol's name, or
    ``<prefix>/<id>/**``, :func:`key_pattern`), and beyond ``MAX_ENTRIES`` distinct
    (identity, message, pattern) the rest count under one ``other`` entry."""

    MAX_ENTRIES = 256
    LINES = 20
    WINDOW = 10.0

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
        self._window_start = 0.0
        self._lines = 0  # denial lines printed in this window
        self._unsaid = 0  # denials not printed in this window

    def install(self) -> None:
        """Read Zenoh's trace of access-control decisions from now on (stdout is redirected
        through a pipe)."""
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
        what = f"{who} {m['what'].lower()} on {key_pattern(m['key'])}"
        with self._lock:
            self.denied += 1
            if what not in self.by and len(self.by) >= self.MAX_ENTRIES:
                what = "other"
            first = what not in self.by
            self.by[what] = self.by.get(what, 0) + 1
            say = self._say(what, first)
        if say and self._out is not None:
            os.write(self._out, say.encode())

    def _say(self, what: str, first: bool) -> str:
        """The line(s) to print for a denial ``what`` (``first`` of its kind),
        rate-limited."""
        import time

        now = time.monotonic()
        out = ""
        if now - self._window_start >= self.WINDOW:
            if self._unsaid:
                out = (f"omniwheel router: denied: {self._unsaid} more in the last "
                       f"{self.WINDOW:g} s (counted in @router/stats)\n")
            self._window_start, self._lines, self._unsaid = now, 0, 0
        if first and self._lines < self.LINES:
            self._lines += 1
            return out + f"omniwheel router: denied: {what}\n"
        self._unsaid += 1
        return out

    def snapshot(self) -> dict:
        """The counts so far: denied, withheld, allowed, and the denials by identity and key."""
        with self._lock:
            return {"denied": self.denied, "withheld": self.withheld, "allowed": self.allowed,
                    "by": dict(self.by)}


def key_pattern(key: str) -> str:
    """The pattern a denied key counts under: ``<prefix>/<id>/<name>`` for the protocol's
    names (``stats/<role>`` and ``alive/<role>`` as their first chunk), else
    ``<prefix>/<id>/**``: a peer that tries ever new keys adds one entry, not one per key."""
    chunks = key.split("/")
    if len(chunks) < 3:
        return key if len(key) <= 64 else key[:61] + "..."
    head = "/".join(chunks[:2])[:64]
    if chunks[2] in _KNOWN:
        return f"{head}/{chunks[2]}" + ("/*" if len(chunks) > 3 else "")
    return f"{head}/**"
