"""``omniwheel planner``: the PlanRequest queryables, bounded and fair.

Declares ``<prefix>/<id>/plan`` (one robot, or ``*`` for all), the MPCs' lane
``<prefix>/<id>/plan/mpc`` and the named lanes ``<prefix>/<id>/plan/as/<name>``. The Zenoh
callback reads the request, checks its admission (size, work against the budget: a few
microseconds past the parse) and queues it by identity (``planner.admission.FairQueue``):
the identity is the lane it arrived on, which a secured router's access control binds to
one identity. Worker threads take the requests in turn, each plans in a child process of
its own (``planner.isolated``) that is killed the moment the request's budget is spent or
its client has gone. Errors are the protocol's error objects (docs/protocol.md); no
request, however bad, takes the service down or changes its later answers.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
import traceback
from typing import Any

import zenoh
from omniwheel.bridge.transport.net import Keys, payload_bytes, reply_error, reply_json
from omniwheel.planner import PlanError, PlannerOptions, parse_request
from omniwheel.planner.admission import FairQueue, Ticket, estimate
from omniwheel.planner.isolated import IsolatedPlanner
from omniwheel.plant.robot import Robot

__all__ = ["PlannerNode", "budget_for"]

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 4 << 20  # a request larger than 4 MiB is refused unread
FATROP_DEADLINE = 5.0  # s a Fatrop solve may take in the service before IPOPT takes over
#: s of wall time one plan may take, from the start of its planning, by who asks
#: (docs/protocol.md): an unsecured deployment authenticates no one. Ten to sixty times what
#: an ordinary plan takes on an idle 2-core machine: a plan is cut short by abuse, not load
BUDGET = {"secured": 30.0, "observer": 10.0, "unsecured": 20.0}
#: s a request that sets no ``budget`` may wait in the queue: one that waited longer is
#: answered ``timeout`` unsolved (its sender, whose own wait is 30 s, has given up or soon will)
QUEUE_WAIT = 20.0
PER_IDENTITY = 64  # requests one identity may have queued; more are answered busy
MPC_GRACE = 0.1  # s an MPC's plan request waits for a worker before the MPCs' own takes it
#: a concrete key (no wildcards, no empty chunk) of at most 256 characters
_CLIENT_KEY = re.compile(r"[^/*$?#\s]+(/[^/*$?#\s]+){0,15}")


def budget_for(identity: str, secured: bool) -> float:
    """The budget [s] of a request from ``identity`` (the lane it arrived on)."""
    if not secured:
        return BUDGET["unsecured"]
    return BUDGET["observer"] if identity == "observer" else BUDGET["secured"]


class PlannerNode:
    """The PlanRequest queryables of one robot (or all), planned by a pool of workers.

    secured : the session is of a secured deployment, whose router binds each lane to an
        identity: the budgets of docs/protocol.md by role (else the unsecured budget)
    """

    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "*",
                 workers: int = 2, queue_size: int = 256, prefix: str = "omniwheel",
                 secured: bool = False):
        self.session = session
        self.robot = robot
        self.keys = Keys(robot_id, prefix)
        self.secured = secured
        self._queue = FairQueue(workers=workers, per_identity=PER_IDENTITY, total=queue_size)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._clients: set[str] = set()  # the plan clients' liveliness tokens alive
        self.stats: dict[str, Any] = {"received": 0, "answered": 0, "errors": {}, "busy": 0,
                                      "abandoned": 0, "stopped": 0}
        options = PlannerOptions(fatrop_deadline=FATROP_DEADLINE, budget=max(BUDGET.values()))
        self._planners = [IsolatedPlanner(robot, options) for _ in range(workers + 1)]
        for p in self._planners:
            p.start()
        self._workers = [threading.Thread(target=self._work, args=(p, False),
                                          name=f"planner-{i}", daemon=True)
                         for i, p in enumerate(self._planners[:-1])]
        self._workers.append(threading.Thread(target=self._work, args=(self._planners[-1], True),
                                              name="planner-mpc", daemon=True))
        for w in self._workers:
            w.start()
        self._client_sub = session.liveliness().declare_subscriber(
            self.keys.client("*"), self._on_client, history=True)
        self._queryables = [session.declare_queryable(key, self._on_query)
                            for key in (self.keys.plan, self.keys.plan_mpc,
                                        self.keys.plan_as("*"))]
        self._stats_q = session.declare_queryable(self.keys.stats("planner"), self._on_stats)
        self._token = session.liveliness().declare_token(self.keys.alive("planner"))

    def _count(self, key, sub=None):
        with self._lock:
            if sub is None:
                self.stats[key] += 1
            else:
                self.stats[key][sub] = self.stats[key].get(sub, 0) + 1

    # ------------------------------------------------------------------ arrival

    def _identity(self, key: str) -> tuple[str, str, bool]:
        """(identity, robot id, urgent) of a query on ``key``: its lane."""
        rest = key[len(self.keys.prefix) + 1:].split("/")
        robot, lane = rest[0], rest[2:]
        if lane == ["mpc"]:
            return f"mpc:{robot}", robot, True
        if len(lane) == 2 and lane[0] == "as":
            return lane[1], robot, False
        return f"robot:{robot}", robot, False

    def _on_query(self, query) -> None:
        self._count("received")
        received = time.monotonic()
        key = str(query.key_expr)
        try:
            identity, robot, urgent = self._identity(key)
            ticket = self._admit(query, key, identity, robot, urgent, received)
        except PlanError as err:
            self._count("errors", err.code)
            reply_error(query, err.code, err.message, err.field)
            query.drop()
            return
        refused = self._queue.put(ticket)
        if refused is not None:
            self._count("busy")
            reply_error(query, "busy", refused)
            query.drop()

    def _admit(self, query, key: str, identity: str, robot: str, urgent: bool,
               received: float) -> Ticket:
        """The ticket of a request that may be planned, or PlanError (it may not)."""
        data = payload_bytes(query)
        if len(data) > MAX_REQUEST_BYTES:
            raise PlanError("invalid_request", f"request of {len(data)} bytes exceeds "
                                               f"{MAX_REQUEST_BYTES}")
        request = parse_request(data)
        lane_budget = budget_for(identity, self.secured)
        cost = estimate(request)
        if cost > lane_budget:
            raise PlanError("invalid_request", (
                f"too much work for one plan: {request.intervals} intervals, "
                f"{len(request.obstacles)} obstacles, {request.transcription} need about "
                f"{cost:.0f} s to build and solve cold, over the budget of {lane_budget:g} s "
                f"of requests on {key} (docs/protocol.md): fewer intervals or obstacles, or "
                "multiple shooting"), "intervals")
        client = request.client
        if client is not None and not (len(client) <= 256 and _CLIENT_KEY.fullmatch(client)):
            raise PlanError("invalid_request", "client must be the key of a liveliness token "
                            f"(e.g. {self.keys.prefix}/{robot}/alive/client/<token>; the "
                            f"planner watches that space), got {client[:80]!r}", "client")
        asked = request.budget
        return Ticket(query, identity, data, received, lane_budget,
                      QUEUE_WAIT if asked is None else asked, asked is not None, client, urgent)

    def _on_client(self, sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._clients.add(key)
            else:
                self._clients.discard(key)

    def _gone(self, ticket: Ticket) -> str | None:
        """Why ``ticket``'s client is gone, or None while it waits: its token was seen and
        is no more. (A token never seen, one the router would not let its client declare,
        stops nothing: the budget still bounds the plan.)"""
        if ticket.client is None:
            return None
        with self._lock:
            alive = ticket.client in self._clients
        if alive:
            ticket.seen = True
            return None
        return f"its client has gone (its token {ticket.client} went)" if ticket.seen else None

    def _on_stats(self, query) -> None:
        with self._lock:
            doc = {"role": "planner", **self._queue.counts(), **json.loads(
                json.dumps(self.stats))}
        reply_json(query, self.keys.stats("planner"), doc)

    # ------------------------------------------------------------------ work

    def _work(self, planner: IsolatedPlanner, urgent_only: bool) -> None:
        """A worker: the next ticket (the MPCs' first; the MPCs' own worker takes only
        theirs, those no other worker took within ``MPC_GRACE``), planned and answered."""
        while not self._stop.is_set():
            ticket = self._queue.take(0.05, urgent_only, MPC_GRACE if urgent_only else 0.0)
            if ticket is None:
                continue
            try:
                self._serve(planner, ticket)
            finally:
                self._queue.done(ticket)
                try:
                    ticket.query.drop()
                except Exception:
                    pass

    def _serve(self, planner: IsolatedPlanner, ticket: Ticket) -> None:
        query, key = ticket.query, str(ticket.query.key_expr)
        start = time.monotonic()
        waited = start - ticket.received
        gone = self._gone(ticket)
        if gone or waited >= ticket.patience:
            self._count("abandoned")
            reply_error(query, "timeout", f"not planned: {gone}" if gone else
                        f"waited {waited:.1f} s in the planner's queue (it was busy), past "
                        + (f"the request's budget of {ticket.patience:g} s" if ticket.asked
                           else f"the {ticket.patience:g} s its sender waits")
                        + ": not planned")
            return
        latest, words = ticket.latest
        try:
            doc = planner.plan(ticket.data, ticket.budget, latest, words,
                               lambda: self._gone(ticket) or
                               ("the planner is stopping" if self._stop.is_set() else None))
            reply_json(query, key, doc)
            self._count("answered")
        except PlanError as err:
            if err.message.startswith("stopped after"):
                self._count("stopped")
            self._count("errors", err.code)
            reply_error(query, err.code, err.message, err.field)
        except Exception as exc:  # a bug must not take the service down
            log.error("planner failed on a request: %s", traceback.format_exc())
            self._count("errors", "solver_failed")
            reply_error(query, "solver_failed", f"internal error: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        """Stop taking requests, answer the queued ones ``busy``, undeclare everything and
        stop the planning processes (a plan under way is stopped within ``POLL``)."""
        for p in self._planners:
            p.closing = True
        self._stop.set()
        entities: list[Any] = [self._token, *self._queryables, self._stats_q, self._client_sub]
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:
                pass
        for ticket in self._queue.drain():
            try:
                reply_error(ticket.query, "busy", "the planner is stopping")
                ticket.query.drop()
            except Exception:
                pass
        for w in self._workers:
            w.join(timeout=2.0)
        for p in self._planners:
            p.close(0.3)
