"""``omniwheel planner``: the PlanRequest queryable.

Declares ``<prefix>/<id>/plan`` (one robot, or ``*`` for all). The Zenoh callback only queues
the query; a pool of worker threads, each with its own :class:`planner.Planner`, solves and
replies, so requests never block the transport or each other's queueing. Errors are
the protocol's error objects (docs/protocol.md: ``invalid_request``, ``infeasible``,
``solver_failed``, ``busy`` when the queue is full); no request, however bad, takes the service down or changes
its later answers (each worker's only memory is its cache of problem structures).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
import traceback
from typing import Any

import zenoh
from omniwheel.bridge.transport.net import Keys, payload_bytes, reply_error, reply_json
from omniwheel.planner import PlanError, Planner, PlannerOptions, parse_request
from omniwheel.plant.robot import Robot

__all__ = ["PlannerNode"]

log = logging.getLogger(__name__)

MAX_REQUEST_BYTES = 4 << 20  # a request larger than 4 MiB is refused unread
FATROP_DEADLINE = 5.0  # s a Fatrop solve may take in the service before IPOPT takes over
#: s of wall time one plan may take in the service, every solve together
#: (``PlannerOptions.budget``): then it is answered ``timeout``
PLAN_BUDGET = 20.0
#: s a request may wait in the queue: one that waited longer is answered ``timeout``
#: unsolved (its sender, whose own wait is 30 s, has given up or soon will)
QUEUE_WAIT = 20.0
MPC_QUEUE = 32  # the MPCs' plan requests waiting, at most
MPC_GRACE = 0.1  # s an MPC's plan request waits for a worker before the MPCs' own takes it


class PlannerNode:
    """The PlanRequest queryable of one robot (or all), its requests planned by a pool of
    workers."""

    def __init__(self, session: zenoh.Session, robot: Robot, robot_id: str = "*",
                 workers: int = 2, queue_size: int = 256, prefix: str = "omniwheel"):
        self.session = session
        self.robot = robot
        self.keys = Keys(robot_id, prefix)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_size)
        #: the MPCs' plan requests (``keys.plan_mpc``): every worker takes them first, and a
        #: worker of their own when the others are all busy
        self._urgent: queue.Queue = queue.Queue(maxsize=MPC_QUEUE)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.stats: dict[str, Any] = {"received": 0, "answered": 0, "errors": {}, "busy": 0,
                                      "abandoned": 0}
        self._workers = [threading.Thread(target=self._work, args=(self._next,),
                                          name=f"planner-{i}", daemon=True)
                         for i in range(workers)]
        self._workers.append(threading.Thread(target=self._work, args=(self._next_urgent,),
                                              name="planner-mpc", daemon=True))
        for w in self._workers:
            w.start()
        self._queryable = session.declare_queryable(self.keys.plan, self._on_query)
        self._mpc_queryable = session.declare_queryable(self.keys.plan_mpc, self._on_mpc_query)
        self._stats_q = session.declare_queryable(self.keys.stats("planner"), self._on_stats)
        self._token = session.liveliness().declare_token(self.keys.alive("planner"))

    def _count(self, key, sub=None):
        with self._lock:
            if sub is None:
                self.stats[key] += 1
            else:
                self.stats[key][sub] = self.stats[key].get(sub, 0) + 1

    def _on_query(self, query, lane: queue.Queue | None = None) -> None:
        self._count("received")
        try:
            (lane or self._queue).put_nowait((query, time.monotonic()))
        except queue.Full:
            self._count("busy")
            reply_error(query, "busy", "the planner's queue is full; try again")
            query.drop()

    def _on_mpc_query(self, query) -> None:
        self._on_query(query, self._urgent)

    def _on_stats(self, query) -> None:
        with self._lock:
            doc = {"role": "planner", "queued": self._queue.qsize(),
                   "queued_mpc": self._urgent.qsize(), **json.loads(
                json.dumps(self.stats))}
        reply_json(query, self.keys.stats("planner"), doc)

    def _next(self):
        """A worker's next request: the MPCs' lane first, then the one-off requests."""
        try:
            return self._urgent.get_nowait()
        except queue.Empty:
            pass
        try:
            return self._queue.get(timeout=0.05)
        except queue.Empty:
            return None

    def _next_urgent(self):
        """The MPCs' worker's next request: one of the lane's that no other worker took
        within ``MPC_GRACE`` (all busy). The others have planned the shapes before (their
        problems built, warm); this one steps in when they cannot."""
        with self._urgent.mutex:
            waiting = self._urgent.queue[0][1] if self._urgent.queue else None
        if waiting is None or time.monotonic() - waiting < MPC_GRACE:
            time.sleep(0.02)
            return None
        try:
            return self._urgent.get_nowait()
        except queue.Empty:
            return None

    def _work(self, take) -> None:
        # Fatrop in a child process with a deadline: a service must answer (planner.fatrop_process)
        planner = Planner(self.robot, PlannerOptions(fatrop_deadline=FATROP_DEADLINE,
                                                     budget=PLAN_BUDGET))
        while not self._stop.is_set():
            item = take()
            if item is None:
                continue
            query, queued_at = item
            try:
                waited = time.monotonic() - queued_at
                if waited > QUEUE_WAIT:
                    self._count("abandoned")
                    reply_error(query, "timeout", f"waited {waited:.0f} s in the planner's "
                                                  "queue (it was busy): not planned")
                    continue
                self._serve(planner, query)
            finally:
                try:
                    query.drop()
                except Exception:
                    pass

    def _serve(self, planner: Planner, query) -> None:
        key = str(query.key_expr)
        data = payload_bytes(query)
        try:
            if len(data) > MAX_REQUEST_BYTES:
                raise PlanError("invalid_request", f"request of {len(data)} bytes exceeds "
                                                   f"{MAX_REQUEST_BYTES}")
            request = parse_request(data)
            traj = planner.plan(request)
            reply_json(query, key, traj.to_json())
            self._count("answered")
        except PlanError as err:
            self._count("errors", err.code)
            reply_error(query, err.code, err.message, err.field)
        except Exception as exc:  # a bug must not take the service down
            log.error("planner failed on a request: %s", traceback.format_exc())
            self._count("errors", "solver_failed")
            reply_error(query, "solver_failed", f"internal error: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        """Stop taking requests and undeclare everything."""
        self._stop.set()
        for entity in (self._token, self._queryable, self._mpc_queryable, self._stats_q):
            try:
                entity.undeclare()
            except Exception:
                pass
        for w in self._workers:
            w.join(timeout=1.0)
