"""No orphans (issue 22, part 2): every child process dies with its parent, however the
parent ends. A deployment started by ``omniwheel up`` is stopped by SIGINT, SIGTERM or
SIGKILL, of ``up`` itself or of its planner, while the planner's Fatrop child is stuck in
the known Fatrop hang (``tests/fatrop_hang_request.json``): no process of it may remain."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from omniwheel.plant.lifetime import die_with_parent

pytestmark = pytest.mark.slow
HANG = json.loads((Path(__file__).parent / "fatrop_hang_request.json").read_text())


def _table() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line) of every running process (zombies, which have
    ended and wait only to be reaped, left out)."""
    out = subprocess.run(["ps", "-ww", "-eo", "pid=,ppid=,stat=,args="], capture_output=True,
                         text=True).stdout
    rows = {}
    for line in out.splitlines():
        pid, ppid, stat, *args = line.split(maxsplit=3)
        if not stat.startswith("Z"):
            rows[int(pid)] = (int(ppid), args[0] if args else "")
    return rows


def _descendants(root: int) -> dict[int, str]:
    table = _table()
    found, frontier = {}, [root]
    while frontier:
        parent = frontier.pop()
        for pid, (ppid, args) in table.items():
            if ppid == parent and pid not in found:
                found[pid] = args
                frontier.append(pid)
    return found


def _alive(pids) -> list[int]:
    table = _table()
    return [p for p in pids if p in table]


def _wait_for(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"{what} within {timeout:g} s")


def test_a_child_is_killed_when_its_parent_is_killed(tmp_path):
    """The kernel's parent-death signal reaches a child whose parent gets SIGKILL."""
    script = (f"import os, sys, time; sys.path.insert(0, {str(Path(__file__).parents[1])!r})\n"
              "from omniwheel.plant.lifetime import die_with_parent\n"
              "pid = os.fork()\n"
              "if pid == 0:\n"
              "    die_with_parent(os.getppid())\n"
              "    while True: time.sleep(1)\n"
              f"open({str(tmp_path / 'child')!r}, 'w').write(str(pid))\n"
              "time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", script])
    child = int(_wait_for(lambda: (tmp_path / "child").exists()
                          and (tmp_path / "child").read_text(), 20, "the child's pid"))
    time.sleep(0.5)  # the child has asked for its parent-death signal
    assert _alive([child])
    parent.kill()
    parent.wait()
    _wait_for(lambda: not _alive([child]), 5, "the child gone")


def test_die_with_parent_of_a_gone_parent_signals_at_once():
    """A parent that ended before the child asked: the signal comes at once."""
    got = []
    old = signal.signal(signal.SIGUSR1, lambda *a: got.append(1))
    try:
        assert die_with_parent(-1, signal.SIGUSR1) in ("prctl", "watcher")
        time.sleep(0.05)
        assert got == [1]
    finally:
        signal.signal(signal.SIGUSR1, old)
        if sys.platform.startswith("linux"):
            import ctypes

            ctypes.CDLL(None).prctl(1, 0, 0, 0, 0)  # this test process keeps no such signal


def _up(free_endpoint):
    proc = subprocess.Popen([sys.executable, "-m", "omniwheel", "up", "--listen", free_endpoint,
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, start_new_session=True)
    line = proc.stdout.readline()  # the ready line, once every service answers
    assert json.loads(line)["ready"], line
    return proc


def _hang_the_planner(endpoint: str) -> threading.Thread:
    """Ask for the plan whose Fatrop solve never returns, in a thread that waits for it."""
    import zenoh

    from omniwheel.bridge.transport.net import zenoh_config
    from omniwheel.bridge.wire.keys import Keys

    def ask():
        try:
            with zenoh.open(zenoh_config([endpoint], mode="client")) as session:
                for _ in session.get(Keys("r1").plan, payload=json.dumps(HANG), timeout=200.0):
                    pass
        except Exception as exc:  # the session ends with the deployment
            print("ask:", exc, file=sys.stderr)

    t = threading.Thread(target=ask, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGKILL"])
@pytest.mark.parametrize("target", ["up", "planner"])
def test_nothing_outlives_a_deployment_during_a_hung_fatrop_solve(target, sig):
    from omniwheel.bridge.demo import free_endpoint

    endpoint = free_endpoint()
    up = _up(endpoint)
    tree: dict[int, str] = {}
    try:
        asking = _hang_the_planner(endpoint)
        fatrop = _wait_for(lambda: [p for p, a in _descendants(up.pid).items()
                                    if "fatrop_process" in a], 150, "a Fatrop child")
        time.sleep(2.0)  # inside the solve (its first: 15 s allowed)
        tree.update(_descendants(up.pid))
        assert _alive(fatrop), "the Fatrop child ended before the signal"
        if target == "up":
            os.kill(up.pid, sig)
        else:
            planner = [p for p, a in tree.items() if " planner" in a and "fatrop" not in a]
            assert len(planner) == 1, tree
            os.kill(planner[0], sig)
            # a dead service: up names it and stops the rest
        code = up.wait(15)
        if target == "planner":  # up names the service that died, and says it failed
            said = up.stdout.read()  # --json: the error object
            assert code == 4 and "planner exited" in json.loads(said)["error"]["message"], said
        try:
            _wait_for(lambda: not _alive(tree), 15, "every process gone")
        except AssertionError:
            raise AssertionError(f"left after {sig.name} of {target}: "
                                 f"{[tree[p] for p in _alive(tree)]}") from None
        asking.join(1.0)
    finally:
        if up.poll() is None:
            os.killpg(up.pid, signal.SIGKILL)
        for pid in _alive([*tree, *_descendants(up.pid)]):  # what a failure left behind
            os.kill(pid, signal.SIGKILL)
        up.wait(10)


def test_a_request_that_waited_past_its_budget_is_not_planned(robot):
    """Issue 22: requests whose sender had given up were still solved, and kept the workers
    from the next ones. A request's budget counts from its arrival: one that waited in the
    queue past it (here behind a hung Fatrop solve, which holds the one worker until its own
    budget stops it) is answered ``timeout`` unsolved, and the hang is stopped."""
    import zenoh

    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.services.planner_node import PlannerNode
    from omniwheel.bridge.transport.net import zenoh_config
    from omniwheel.bridge.wire.keys import Keys

    endpoint = free_endpoint()
    with zenoh.open(zenoh_config(listen=[endpoint], mode="router")) as hub, \
            zenoh.open(zenoh_config([endpoint], mode="client")) as client:
        node = PlannerNode(hub, robot, "r1", workers=1)
        try:
            replies = {}

            def ask(name, request):
                for r in client.get(Keys("r1").plan, payload=json.dumps(request),
                                    timeout=120.0):
                    replies[name] = r.ok is not None or json.loads(r.err.payload.to_string())

            hang = threading.Thread(target=ask, args=("hang", {**HANG, "budget": 4.0}))
            hang.start()
            _wait_for(lambda: node.stats["received"] >= 1
                      and node._queue.counts()["queued"] == 0, 30, "the hang taken")
            ask("late", {"task": {"type": "pose", "goal": [0.5, 0.0, 0.0]}, "budget": 1.0})
            hang.join(120)
        finally:
            node.close()
    assert replies["late"]["error"]["code"] == "timeout", replies
    assert "queue" in replies["late"]["error"]["message"]
    assert replies["hang"]["error"]["code"] == "timeout", replies
    assert replies["hang"]["error"]["message"].startswith("stopped after"), replies
    assert node.stats["abandoned"] == 1 and node.stats["stopped"] == 1, node.stats


def test_the_mpcs_lane_is_served_while_one_off_requests_fill_the_queue(robot):
    """Issue 22: the MPCs' own plan requests (``plan/mpc``) are never queued behind one-off
    work: with the one worker held by a hung Fatrop solve and the queue full (a third
    request answered ``busy``), a plan asked on the MPCs' lane is planned."""
    import zenoh

    from omniwheel.bridge.demo import free_endpoint
    from omniwheel.bridge.services.planner_node import PlannerNode
    from omniwheel.bridge.transport.net import zenoh_config
    from omniwheel.bridge.wire.keys import Keys

    endpoint = free_endpoint()
    keys = Keys("r1")
    small = {"task": {"type": "pose", "goal": [0.5, 0.0, 0.0]}}
    with zenoh.open(zenoh_config(listen=[endpoint], mode="router")) as hub, \
            zenoh.open(zenoh_config([endpoint], mode="client")) as client:
        node = PlannerNode(hub, robot, "r1", workers=1, queue_size=1)
        try:
            def ask(key, request, timeout=120.0):
                for r in client.get(key, payload=json.dumps(request), timeout=timeout):
                    return "ok" if r.ok is not None else \
                        json.loads(r.err.payload.to_string())["error"]["code"]
                return None

            held = [threading.Thread(target=ask, args=(keys.plan, HANG)),
                    threading.Thread(target=ask, args=(keys.plan, small))]
            held[0].start()
            _wait_for(lambda: node.stats["received"] >= 1
                      and node._queue.counts()["queued"] == 0, 30, "the hang taken by the worker")
            held[1].start()
            _wait_for(lambda: node._queue.counts()["queued"] == 1, 30, "the queue full")
            assert ask(keys.plan, small, 30.0) == "busy"
            assert ask(keys.plan_mpc, small) == "ok"
            for t in held:
                t.join(120)
        finally:
            node.close()
