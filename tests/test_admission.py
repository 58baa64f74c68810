"""The planner service's admission and fair queue (``planner.admission``), without Zenoh."""

from __future__ import annotations

import threading
import time

import pytest

from omniwheel.bridge.services.planner_node import BUDGET, budget_for
from omniwheel.planner import parse_request
from omniwheel.planner.admission import FairQueue, Ticket, estimate


def _ticket(identity, n=0, urgent=False, received=None):
    return Ticket(query=n, identity=identity, data=b"", urgent=urgent, budget=10.0,
                  patience=20.0, received=time.monotonic() if received is None else received)


def _request(**fields):
    return parse_request({"task": {"type": "pose", "goal": [1.0, 0.5, 0.0]}, **fields})


def test_one_identity_cannot_take_every_worker_while_another_waits():
    """Issue 22: 50 requests in flight from one client kept every other request out. With
    two workers, the first identity's requests hold one of them at most; a request of a
    second identity, queued after 16 of the first's, is the next one taken."""
    q = FairQueue(workers=2, per_identity=16)
    for i in range(16):
        assert q.put(_ticket("abuser", i)) is None
    assert q.put(_ticket("user", "u")) is None
    first = q.take(0)
    assert first.identity == "abuser"
    second = q.take(0)
    assert (second.identity, second.query) == ("user", "u")
    assert q.take(0) is None  # the abuser holds its one worker; the user's is busy
    q.done(first)
    assert q.take(0).identity == "abuser"


def test_identities_are_served_in_turn():
    q = FairQueue(workers=8, per_identity=16)
    for i in range(3):
        for who in ("a", "b", "c"):
            q.put(_ticket(who, i))
    order = [q.take(0).identity for _ in range(9)]
    assert order == ["a", "b", "c"] * 3


def test_full_queues_answer_at_once_naming_the_limit():
    q = FairQueue(workers=2, per_identity=3, total=5)
    for i in range(3):
        assert q.put(_ticket("a", i)) is None
    refused = q.put(_ticket("a", 3))
    assert refused and "a has 3 plan requests queued" in refused
    assert q.put(_ticket("b", 0)) is None and q.put(_ticket("c", 0)) is None
    refused = q.put(_ticket("d", 0))
    assert refused and "queue of 5 is full" in refused
    # the MPCs' lanes have their own room: a full queue does not refuse them
    assert q.put(_ticket("mpc:r1", 0, urgent=True)) is None
    assert q.counts() == {"queued": 5, "queued_mpc": 1,
                          "by_identity": {"a": 3, "b": 1, "c": 1, "mpc:r1": 1}}


def test_the_mpcs_requests_go_first_and_their_worker_takes_only_what_others_left():
    q = FairQueue(workers=2)
    q.put(_ticket("a", 0))
    q.put(_ticket("mpc:r1", "m", urgent=True))
    assert q.take(0).identity == "mpc:r1"
    # the MPCs' own worker: only the MPCs' tickets, and only once they waited MPC_GRACE
    q.put(_ticket("mpc:r2", "n", urgent=True))
    assert q.take(0, urgent_only=True, min_wait=5.0) is None
    assert q.take(0, urgent_only=True).query == "n"
    assert q.take(0, urgent_only=True) is None
    assert q.take(0).identity == "a"


def test_a_waiting_worker_wakes_for_a_new_ticket():
    q = FairQueue(workers=2)
    got = []
    t = threading.Thread(target=lambda: got.append(q.take(30.0)))
    t.start()
    q.put(_ticket("a", 0))
    t.join(30.0)
    assert got and got[0].identity == "a"


def test_drain_empties_the_queue():
    q = FairQueue()
    for i in range(4):
        q.put(_ticket(str(i % 2), i))
    assert sorted(t.query for t in q.drain()) == [0, 1, 2, 3]
    assert q.take(0) is None and q.counts()["queued"] == 0


def test_the_estimate_grows_with_each_dimension_of_the_work():
    base = estimate(_request())
    assert estimate(_request(intervals=400)) > 2 * base
    assert estimate(_request(obstacles=[{"type": "circle", "center": [5.0, 5.0],
                                         "radius": 0.1}] * 32)) > base
    assert estimate(_request(transcription="collocation")) > base
    # the documented example requests fit the lowest budget; the abusive one fits none
    assert base < BUDGET["observer"]
    abusive = _request(intervals=400, transcription="collocation",
                       obstacles=[{"type": "circle", "center": [5.0, 5.0], "radius": 0.1}] * 32)
    assert estimate(abusive) > max(BUDGET.values())


@pytest.mark.parametrize("identity, secured, budget", [
    ("robot:r1", False, BUDGET["unsecured"]), ("observer", False, BUDGET["unsecured"]),
    ("robot:r1", True, BUDGET["secured"]), ("operator-r1", True, BUDGET["secured"]),
    ("mpc:r1", True, BUDGET["secured"]), ("observer", True, BUDGET["observer"])])
def test_budgets_by_who_asks(identity, secured, budget):
    assert budget_for(identity, secured) == budget
    assert BUDGET["observer"] < BUDGET["unsecured"] < BUDGET["secured"]


def test_a_plan_ends_by_its_requests_own_budget_or_its_wait_and_its_lanes():
    """A request's own ``budget`` counts from its arrival (its wait included); without one,
    it may wait its patience and then plan its lane's budget."""
    plain = Ticket(None, "a", b"", received=100.0, budget=10.0, patience=20.0)
    assert plain.latest == (130.0, "30 s since its arrival")
    asked = Ticket(None, "a", b"", received=100.0, budget=10.0, patience=8.0, asked=True)
    assert asked.latest == (108.0, "the request's budget of 8 s from its arrival")
