"""A lossy link between two key prefixes, for testing what a bad network does.

Clients on prefix ``inner`` (an MPC, say) see the robot on prefix ``outer`` through the relay:
State and liveliness are forwarded inwards, setpoints outwards, with a seeded share of the
setpoints dropped. Planning requests are forwarded as they are.
"""

from __future__ import annotations

import random
import threading
from typing import Any

import zenoh

from omniwheel.bridge.transport.net import Keys, payload_bytes, publisher

__all__ = ["LossyRelay"]


class LossyRelay:
    """Relays one robot's traffic between two prefixes, dropping each message with
    probability ``drop``."""

    def __init__(self, session: zenoh.Session, robot_id: str, outer: str, inner: str,
                 drop: float = 0.2, seed: int = 0):
        if not 0 <= drop < 1:
            raise ValueError(f"drop must be in [0, 1), got {drop}")
        self.session = session
        self.out, self.inn = Keys(robot_id, outer), Keys(robot_id, inner)
        self.drop = drop
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self.forwarded = 0
        self.dropped = 0
        self._state_pub = publisher(session, self.inn.state, realtime=True)
        self._sp_pub = publisher(session, self.out.setpoint, realtime=True)
        self._subs = [
            session.declare_subscriber(self.out.state,
                                       lambda s: self._state_pub.put(payload_bytes(s))),
            session.declare_subscriber(self.inn.setpoint, self._on_setpoint),
        ]
        self._tokens: dict = {}
        self._live = session.liveliness().declare_subscriber(
            f"{outer}/{robot_id}/alive/*", self._on_live, history=True)
        self._plan = session.declare_queryable(self.inn.plan, self._on_plan)

    def _on_setpoint(self, sample) -> None:
        with self._lock:
            lost = self._rng.random() < self.drop
            if lost:
                self.dropped += 1
            else:
                self.forwarded += 1
        if not lost:
            self._sp_pub.put(payload_bytes(sample))

    def _on_live(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        if role not in ("plant", "robot"):
            return
        if sample.kind == zenoh.SampleKind.PUT and role not in self._tokens:
            self._tokens[role] = self.session.liveliness().declare_token(self.inn.alive(role))
        elif sample.kind == zenoh.SampleKind.DELETE and role in self._tokens:
            self._tokens.pop(role).undeclare()

    def _on_plan(self, query) -> None:
        def forward(q=query):
            try:
                for reply in self.session.get(self.out.plan, payload=payload_bytes(q),
                                              timeout=30.0):
                    if reply.ok is not None:
                        q.reply(q.key_expr, reply.ok.payload)
                    elif reply.err is not None:
                        q.reply_err(reply.err.payload)
                    break
            finally:
                q.drop()

        threading.Thread(target=forward, daemon=True).start()

    def close(self) -> None:
        """Undeclare everything."""
        entities: list[Any] = [*self._subs, self._live, self._plan, *self._tokens.values(),
                               self._state_pub, self._sp_pub]
        for e in entities:
            try:
                e.undeclare()
            except Exception:
                pass
