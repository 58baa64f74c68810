"""The planner service's work is bounded and fair (issue 22, part 1), over a real loopback
router: a plan whose client has gone is stopped and its process with it; one identity's
flood does not keep another's request out; a request's own budget is kept; work over a
lane's budget is refused at once. Nothing here asserts how fast: what was answered, how,
and which process still runs."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pytest
import zenoh

from omniwheel.bridge.demo import free_endpoint
from omniwheel.bridge.services.planner_node import PER_IDENTITY, PlannerNode
from omniwheel.bridge.transport.net import zenoh_config
from omniwheel.bridge.wire.keys import Keys

HANG = json.loads((Path(__file__).parent / "fatrop_hang_request.json").read_text())
SMALL = {"task": {"type": "pose", "goal": [0.5, 0.2, 0.0]}}
KEYS = Keys("r1")


@pytest.fixture
def planner(robot):
    """A planner service of two workers on a loopback router, and a client session."""
    endpoint = free_endpoint()
    with zenoh.open(zenoh_config(listen=[endpoint], mode="router")) as hub, \
            zenoh.open(zenoh_config([endpoint], mode="client")) as client:
        node = PlannerNode(hub, robot, "r1", workers=2)
        try:
            yield node, client
        finally:
            node.close()


def _ask(client, key, request, timeout=120.0):
    """The reply's document: a plan (``status``) or an error (``error``); None: none came."""
    for r in client.get(key, payload=json.dumps(request), timeout=timeout):
        return json.loads((r.ok or r.err).payload.to_bytes())
    return None


def _wait_for(predicate, timeout, what):
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.02)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is not running: it only waits for its parent's wait()
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _solving(node) -> list[int]:
    """The pids of the planning processes busy with a plan now."""
    return [p._child.process.pid for p in node._planners
            if p._lock.locked() and p._child.process is not None]


@pytest.mark.slow
def test_a_plan_whose_client_went_is_stopped_and_its_process_with_it(planner):
    """Issue 22: requests whose sender had given up were still solved. A request names the
    liveliness token its client holds while it waits (``client``); the client goes (here:
    it undeclares the token, as a killed client's session would lose it) and the plan,
    held in a hung Fatrop solve, is stopped: the reply says why, the process that was
    solving it is gone, and the service answers the next request."""
    node, client = planner
    token_key = KEYS.client("waiting-client")
    token = client.liveliness().declare_token(token_key)
    reply = {}
    asking = threading.Thread(target=lambda: reply.update(
        doc=_ask(client, KEYS.plan, {**HANG, "client": token_key})))
    asking.start()
    _wait_for(lambda: _solving(node), 60, "the hang taken by a worker")
    time.sleep(1.0)  # well into the solve
    [pid] = _solving(node)
    token.undeclare()
    asking.join(120)
    error = reply["doc"]["error"]
    assert error["code"] == "timeout" and "its client has gone" in error["message"], error
    assert error["message"].startswith("stopped after"), error
    _wait_for(lambda: not _alive(pid), 10, f"the planning process {pid} gone")
    assert node.stats["stopped"] == 1
    assert _ask(client, KEYS.plan, SMALL)["status"] in ("optimal", "limited")


@pytest.mark.slow
def test_one_identitys_flood_does_not_keep_another_identitys_request_out(planner):
    """Issue 22: with 50 expensive requests in flight from one client, no other request was
    answered. 24 hung plans from one identity (its own lane): 16 are queued, the rest are
    answered ``busy`` at once, naming the limit, and they hold one of the two workers at
    most; a request on the robot's lane, sent after all of them, is planned."""
    node, client = planner
    flood = [None] * 24
    hang = {**HANG, "budget": 20.0}

    def ask(i):
        flood[i] = _ask(client, KEYS.plan_as("flooder"), hang)

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(len(flood))]
    for t in threads:
        t.start()
    _wait_for(lambda: node.stats["received"] >= len(flood), 30, "the flood received")
    answer = _ask(client, KEYS.plan, SMALL)
    assert answer is not None and answer.get("status") in ("optimal", "limited"), answer
    busy = [d for d in flood if d is not None and d.get("error", {}).get("code") == "busy"]
    assert len(busy) >= len(flood) - PER_IDENTITY - 1, flood
    assert all("flooder has" in d["error"]["message"] for d in busy)
    node.close()  # the rest of the flood is answered: stopped, or busy ("stopping")
    for t in threads:
        t.join(60)
    assert all(d is not None and "error" in d for d in flood), flood


@pytest.mark.slow
def test_a_requests_own_budget_is_kept_and_work_over_the_lanes_is_refused(planner):
    """A request may ask for less than its lane's budget (``budget``): a hung plan asked with
    1 s is stopped, saying how far it got; a request whose work exceeds the lane's budget
    is refused ``invalid_request`` unsolved, naming the budget; a ``client`` that is no key
    (a wildcard) is named."""
    node, client = planner
    stopped = _ask(client, KEYS.plan, {**HANG, "budget": 1.0})
    assert stopped["error"]["code"] == "timeout", stopped
    assert "budget of 1 s" in stopped["error"]["message"], stopped
    big = {**SMALL, "intervals": 400, "transcription": "collocation",
           "obstacles": [{"type": "circle", "center": [3.0, 3.0], "radius": 0.1}] * 32}
    refused = _ask(client, KEYS.plan, big)
    assert refused["error"]["code"] == "invalid_request", refused
    assert refused["error"]["field"] == "intervals" and "budget of" in refused["error"]["message"]
    wrong = _ask(client, KEYS.plan, {**SMALL, "client": "omniwheel/*/alive/client/x"})
    assert wrong["error"]["field"] == "client", wrong
    assert node.stats["errors"] == {"timeout": 1, "invalid_request": 2}, node.stats
