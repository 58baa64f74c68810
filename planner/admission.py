"""What the planner service takes on, and in which order: admission and a fair queue.

* :func:`estimate` is the cold cost of a request, in seconds, from its size alone (intervals,
  obstacles, transcription): what building its problem (symbolic form, C code, the
  compile) and a typical number of iterations take on a 2-core machine
  (``benchmarks/bench_admission.py`` measured the coefficients). A request whose estimate
  exceeds its budget is refused at once, unsolved: a few microseconds, not the minutes the
  solve would take.
* :class:`FairQueue` holds the requests by identity (who asked, as far as the service can
  check it: the key the query arrived on, which a secured router's access control binds to
  one identity) and serves the identities in turn. Each identity may hold a bounded number
  of queued requests (more are answered ``busy`` at once) and, while there are several
  workers, at most all but one of them: one worker is always left for another identity.
  The MPCs' lanes (``urgent``) are served first.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from omniwheel.planner.request import PlanRequest

__all__ = ["COST", "FairQueue", "ITERATIONS", "Ticket", "estimate"]

#: The cost model, fitted to ``benchmarks/bench_admission.py`` (BENCHMARKS.md, issue 22):
#: time-optimal poses past 0 to 32 obstacles, 100 to 400 intervals, each built in a fresh
#: process on an empty compile cache. (build base [s], build per interval [s], obstacle
#: slots that double the build, iteration per interval [s], slots that double an iteration)
COST = {"multiple_shooting": (0.9, 0.021, 64.0, 2.4e-5, 32.0),
        "collocation": (2.8, 0.017, 16.0, 1.3e-4, 2.5)}
ITERATIONS = 30  # the iterations a request is assumed to need (the fewest measured: 21)


def _slots(obstacles: int) -> int:
    """The obstacle slots a problem of ``obstacles`` obstacles is built with (powers of two:
    ``planner.tasks``)."""
    return 0 if obstacles == 0 else 1 << (obstacles - 1).bit_length()


def estimate(request: PlanRequest) -> float:
    """The seconds a cold plan of ``request`` is expected to take at least: its build (the
    C compile of a shape never seen) and :data:`ITERATIONS` iterations."""
    n, slots = request.intervals, _slots(len(request.obstacles))
    base, per, build_slots, iteration, iteration_slots = COST[request.transcription]
    build = base + per * n * (1.0 + slots / build_slots)
    if request.transcription == "collocation":  # the KKT system's fill grows faster than N
        iteration *= (n / 100.0) ** 0.5
    return build + ITERATIONS * iteration * n * (1.0 + slots / iteration_slots)


@dataclass
class Ticket:
    """One request waiting for (or being planned by) a worker."""

    query: Any
    identity: str
    data: bytes
    received: float  # time.monotonic() at its arrival
    budget: float  # s of planning its lane allows, from the start of its plan
    patience: float  # s from ``received`` its sender waits: then it is answered ``timeout``
    asked: bool = False  # ``patience`` is the request's own ``budget``
    client: str | None = None  # the liveliness token its client holds while it waits
    urgent: bool = False
    seen: bool = False  # its client's token has been seen alive

    @property
    def latest(self) -> tuple[float, str]:
        """When its plan must have ended whatever happens (monotonic), and what sets it in
        words: its own budget from its arrival where it asked one, else its wait and its
        lane's budget."""
        if self.asked:
            return (self.received + self.patience,
                    f"the request's budget of {self.patience:g} s from its arrival")
        return (self.received + self.patience + self.budget,
                f"{self.patience + self.budget:g} s since its arrival")


@dataclass
class FairQueue:
    """Requests by identity, served in turn; bounded per identity and in all. Thread-safe."""

    workers: int = 2
    per_identity: int = 16
    total: int = 256  # requests queued in all, the MPCs' apart (``per_identity`` each)
    _lanes: dict = field(default_factory=dict)  # identity -> deque of tickets
    _order: deque = field(default_factory=deque)  # identities with tickets, next first
    _holding: dict = field(default_factory=dict)  # identity -> tickets being planned
    _size: int = 0
    _cond: threading.Condition = field(default_factory=threading.Condition)

    def put(self, ticket: Ticket) -> str | None:
        """Queue ``ticket``; None, or why it is refused (the text of a ``busy`` answer)."""
        with self._cond:
            lane = self._lanes.get(ticket.identity)
            if lane is not None and len(lane) >= self.per_identity:
                return (f"{ticket.identity} has {len(lane)} plan requests queued already, "
                        f"the most one identity may have: try again when one is answered")
            if not ticket.urgent and self._size >= self.total:
                return f"the planner's queue of {self.total} is full; try again"
            if lane is None:
                lane = self._lanes[ticket.identity] = deque()
                self._order.append(ticket.identity)
            lane.append(ticket)
            self._size += not ticket.urgent
            self._cond.notify_all()
            return None

    def take(self, timeout: float = 0.05, urgent_only: bool = False,
             min_wait: float = 0.0) -> Ticket | None:
        """The next ticket for a worker, or None after ``timeout``: the MPCs' first, then
        each identity in turn, skipping one that holds all the workers it may.
        ``urgent_only``: the MPCs' lanes only, a ticket that has waited ``min_wait`` s."""
        end = time.monotonic() + timeout
        with self._cond:
            while True:
                ticket = self._pick(urgent_only, min_wait)
                if ticket is not None:
                    return ticket
                left = end - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.02) if min_wait else left)

    def _pick(self, urgent_only: bool, min_wait: float) -> Ticket | None:
        limit = max(1, self.workers - 1)
        now = time.monotonic()
        for urgent in (True, False) if not urgent_only else (True,):
            for _ in range(len(self._order)):
                identity = self._order[0]
                self._order.rotate(-1)
                lane = self._lanes[identity]
                head = lane[0]
                if head.urgent != urgent or now - head.received < min_wait:
                    continue
                if not urgent and self._holding.get(identity, 0) >= limit:
                    continue
                lane.popleft()
                self._size -= not urgent
                if not lane:
                    del self._lanes[identity]
                    self._order.remove(identity)
                self._holding[identity] = self._holding.get(identity, 0) + 1
                return head
        return None

    def done(self, ticket: Ticket) -> None:
        """``ticket`` is answered: its identity holds one worker less."""
        with self._cond:
            left = self._holding.get(ticket.identity, 1) - 1
            if left:
                self._holding[ticket.identity] = left
            else:
                self._holding.pop(ticket.identity, None)
            self._cond.notify_all()

    def drain(self) -> list[Ticket]:
        """Every queued ticket, removed (the service is stopping)."""
        with self._cond:
            out = [t for lane in self._lanes.values() for t in lane]
            self._lanes.clear()
            self._order.clear()
            self._size = 0
            return out

    def counts(self) -> dict:
        """``{"queued": n, "queued_mpc": n, "by_identity": {identity: n}}``."""
        with self._cond:
            by = {i: len(lane) for i, lane in self._lanes.items()}
            urgent = sum(len(lane) for lane in self._lanes.values() if lane[0].urgent)
            return {"queued": self._size, "queued_mpc": urgent, "by_identity": by}
