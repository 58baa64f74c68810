"""Every example in README.md and docs/ runs as written, so that none can drift from the code.

A fenced block of ``python``, ``sh``, ``json`` or ``toml`` is an example. Each is run (Python
in a fresh interpreter, shell with bash), in a temporary directory, with
``$OMNIWHEEL_ENDPOINT`` on a free loopback port: every command that would use the default
``tcp/127.0.0.1:7447`` uses that port instead, so ``omniwheel up &`` in an example starts a
deployment the test owns (its process group is always killed). A comment on the line before
the fence says what else to do with it:

- ``<!-- not run: REASON -->``: not run (another machine, a serial device, an install), the
  reason shown;
- ``<!-- needs: deployment -->``: run against a deployment of robot r1 started for it;
- ``<!-- synopsis -->``: command lines with placeholders: every command and option must exist;
- ``<!-- message: PlanRequest | PlanReply | TrackRequest | TrackReply | TrackStatus -->``:
  a JSON message, decoded by its model;
- ``<!-- robot file -->``: a robot file (an excerpt: what it omits is the shipped robot's).
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LANGUAGES = ("python", "sh", "bash", "json", "toml")
MARKER = re.compile(r"<!--\s*(not run|needs|synopsis|message|robot file)\s*:?\s*(.*?)\s*-->")
TIMEOUT = 240.0


@dataclass(frozen=True)
class Example:
    path: Path
    line: int
    lang: str
    body: str
    marker: str | None  # "not run", "needs", "synopsis", "message", "robot file"
    detail: str

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def _examples() -> list[Example]:
    out = []
    for path in DOCUMENTS:
        lines = path.read_text().splitlines()
        i = 0
        while i < len(lines):
            fence = re.match(r"^```(\w*)\s*$", lines[i])
            if not fence:
                i += 1
                continue
            end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
            before = next((lines[j] for j in range(i - 1, -1, -1) if lines[j].strip()), "")
            m = MARKER.search(before)
            if fence.group(1) in LANGUAGES:
                out.append(Example(path, i + 1, fence.group(1), "\n".join(lines[i + 1:end]),
                                   m.group(1) if m else None, m.group(2) if m else ""))
            i = end + 1
    return out


EXAMPLES = _examples()


def _select(langs, marker=(None, "needs")):
    chosen = [e for e in EXAMPLES if e.lang in langs and e.marker in marker]
    return pytest.mark.parametrize("example", chosen, ids=[e.id for e in chosen])


def test_every_example_is_run_or_says_why_not():
    """The examples are found, and each one that is not run says why."""
    assert len(EXAMPLES) >= 15
    for e in EXAMPLES:
        if e.marker == "not run":
            assert len(e.detail) > 10, f"{e.id}: say why it is not run"
        if e.marker in ("synopsis", "robot file"):
            assert e.lang in ("sh", "toml"), e.id
    runnable = [e for e in EXAMPLES if e.marker in (None, "needs")]
    assert {e.lang for e in runnable} >= {"python", "sh"}


def _env(endpoint: str) -> dict:
    env = dict(os.environ, OMNIWHEEL_ENDPOINT=endpoint, PYTHONUNBUFFERED="1")
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    return env


@pytest.fixture
def endpoint_for(request):
    """endpoint(example): a deployment started for an example that needs one (``<!-- needs:
    deployment -->``), else a free port of its own."""
    from omniwheel.bridge.demo import free_endpoint

    def endpoint(example):
        if example.marker == "needs":
            return request.getfixturevalue("one_deployment")[1]
        return free_endpoint()

    return endpoint


def _run(cmd, text: str, cwd: Path, env: dict):
    """Run ``cmd`` with ``text`` on its standard input, in its own process group, killed
    whatever happens; (status, output)."""
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    try:
        out, _ = proc.communicate(text, timeout=TIMEOUT)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    return proc.returncode, out


@pytest.mark.slow
@_select(("python",))
def test_python_example_runs(example, tmp_path, endpoint_for):
    endpoint = endpoint_for(example)
    code, out = _run([sys.executable, "-"], example.body, tmp_path, _env(endpoint))
    assert code == 0, f"{example.id} failed:\n{out[-3000:]}"


@pytest.mark.slow
@_select(("sh", "bash"))
def test_shell_example_runs(example, tmp_path, endpoint_for):
    endpoint = endpoint_for(example)
    script, commands = _instrumented(example.body)
    code, out = _run(["bash", "-s"], script, tmp_path, _env(endpoint))
    assert "Traceback" not in out, out[-3000:]
    for n, command in enumerate(commands):
        m = re.search(rf"^__status__ {n} (\d+)$", out, re.M)
        assert m is not None, f"{example.id}: {command!r} did not finish:\n{out[-3000:]}"
        said = out.split(f"__cmd__ {n}\n", 1)[1].split(f"__status__ {n} ", 1)[0]
        status = int(m.group(1))
        # a run outside its tolerances says so and exits 1: an honest outcome, not a
        # broken example (the accuracy itself is measured in BENCHMARKS.md)
        honest = status == 1 and re.search(r": degraded \((RMS|max heading)", said)
        assert status == 0 or honest, (f"{example.id}: {command!r} exited {status}:\n"
                                        f"{said[-3000:]}")


def _strip_comment(line: str) -> str:
    """A shell line without its trailing comment (a # after blank space, outside quotes)."""
    quote = None
    for i, c in enumerate(line):
        if quote:
            quote = None if c == quote else quote
        elif c in "'\"":
            quote = c
        elif c == "#" and (i == 0 or line[i - 1].isspace()):
            return line[:i].rstrip()
    return line.rstrip()


def _instrumented(body: str) -> tuple[str, list[str]]:
    """The example as a script that marks each foreground command's output and status
    (``__cmd__ N`` ... ``__status__ N S``), then waits for its background jobs (so that
    `omniwheel up &` stops its children after `kill %1`)."""
    lines, commands = [], []
    for raw in body.splitlines():
        line = _strip_comment(raw)
        if not line:
            continue
        if line.endswith("&"):
            lines.append(line)
            continue
        n = len(commands)
        commands.append(line)
        lines.append(f"echo __cmd__ {n}; {line}; echo __status__ {n} $?")
    return "\n".join(lines) + "\nwait\n", commands


def _command_parser(words: list[str]):
    """The parser of ``omniwheel WORDS...`` (as far as the words name subcommands), and the
    words left over."""
    import argparse

    from omniwheel.bridge.cli import build_parser

    parser = build_parser()
    while words:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or words[0] not in subs[0].choices:
            break
        parser = subs[0].choices[words.pop(0)]
    return parser, words


@_select(("sh",), marker=("synopsis",))
def test_synopsis_names_real_commands_and_options(example):
    import argparse

    lines = [ln.split("#")[0].strip() for ln in example.body.splitlines()]
    checked = 0
    for line in filter(None, lines):
        assert line.startswith("omniwheel "), f"{example.id}: {line!r}"
        for alternative in _alternatives(line[len("omniwheel "):]):
            words = alternative.split()
            parser, rest = _command_parser(list(words))
            if parser.prog == "omniwheel" and words and not words[0].startswith("-"):
                pytest.fail(f"{example.id}: no command {words[0]!r} in {line!r}")
            known = {s for a in parser._actions for s in a.option_strings}
            subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
            assert not subs or parser.prog == "omniwheel", \
                f"{example.id}: {parser.prog} needs a subcommand in {line!r}"
            for opt in re.findall(r"(?<![\w-])(--?[A-Za-z][\w-]*)", alternative):
                assert opt in known, f"{example.id}: {parser.prog} has no {opt} ({line!r})"
            checked += 1
    assert checked


def _alternatives(rest: str) -> list[str]:
    """``a | b | c --opt`` (commands joined by ``|`` outside brackets) as ``a --opt`` etc.;
    anything else as itself."""
    parts = [p.strip() for p in re.split(r"\s\|\s", rest)]
    if len(parts) == 1 or any("[" in p and "]" not in p for p in parts):
        return [rest]
    tail = parts[-1].split(maxsplit=1)
    options = tail[1] if len(tail) > 1 else ""
    return [f"{p.split()[0]} {options}" if i < len(parts) - 1 else parts[-1]
            for i, p in enumerate(parts)]


@_select(("json",), marker=("message",))
def test_json_example_is_a_valid_message(example):
    import msgspec

    from omniwheel.bridge.wire.messages import (TrackReplyMessage, decode_track_request,
                                           status_problem)
    from omniwheel.planner import Trajectory, parse_request

    doc = json.loads(example.body)
    kind = example.detail
    if kind == "PlanRequest":
        parse_request(doc)
    elif kind == "PlanReply":
        Trajectory.from_json(doc)
    elif kind == "TrackRequest":
        decode_track_request(json.dumps(doc).encode())
    elif kind == "TrackReply":
        msgspec.convert(doc, TrackReplyMessage)
    elif kind == "TrackStatus":
        assert status_problem(doc) is None
    else:
        pytest.fail(f"{example.id}: unknown message {kind!r}")


@_select(("toml",), marker=("robot file",))
def test_robot_file_example_loads(example, robot_table):
    """The excerpt over the shipped robot file (its wheels replace the first ones) is a
    valid robot file: every field it names exists, every value it gives is accepted."""
    import copy

    import numpy as np

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib

    from omniwheel.plant.robot import load_robot, robot_from_dict

    excerpt = tomllib.loads(example.body)
    table = copy.deepcopy(robot_table)
    for key, value in excerpt.items():
        if key == "wheels":
            table["wheels"][:len(value)] = value
        elif isinstance(value, dict):
            table.setdefault(key, {}).update(value)
        else:
            table[key] = value
    robot = robot_from_dict(table)
    np.testing.assert_allclose(robot.kinematic_matrix, load_robot().kinematic_matrix,
                               atol=5e-4)
