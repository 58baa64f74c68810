"""The problem's plans held to those recorded before it was rewritten (issue 21): the stage
functions are shared by both transcriptions now, and each must lay out the same NLP."""

from __future__ import annotations

import json

import numpy as np
import pytest

from plan_cases import CASES, RECORD, SOLVERS, solve_all

pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("plans")]


@pytest.fixture(scope="module")
def plans():
    return solve_all()


@pytest.mark.parametrize("key", [f"{c}/{s}" for c in CASES for s in SOLVERS])
def test_plans_are_those_recorded(plans, key):
    recorded = json.loads(RECORD.read_text())[key]
    got = plans[key]
    if "error" in recorded:
        assert got == recorded
        return
    assert got["solver"] == recorded["solver"]
    assert got["iterations"] == recorded["iterations"]
    assert got["duration"] == pytest.approx(recorded["duration"], rel=1e-6)
    np.testing.assert_allclose(got["final_pose"], recorded["final_pose"], atol=1e-6)
