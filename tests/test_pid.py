"""The paper's PID: the discrete form, saturation, anti-windup, the 170 r/min step."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from omniwheel.plant.array_ops import CASADI, NUMPY
from omniwheel.plant.pid import pid_update
from omniwheel.plant.tuning import PAPER_FIGURE_7
from omniwheel.plant.wheel_air import WheelRig, settling, step_response

gain = st.floats(min_value=0.0, max_value=1e3, allow_nan=False)
signal = st.floats(min_value=-1e5, max_value=1e5, allow_nan=False)


@settings(max_examples=500, deadline=None, derandomize=True)
@given(gain, gain, gain, signal, signal, signal, signal)
def test_duty_never_leaves_its_range(kp, ki, kd, integral, prev, setpoint, measured):
    out = pid_update(kp, ki, kd, 255.0, integral, prev, setpoint, measured)
    assert -1.0 <= out.duty <= 1.0
    assert out.saturated == (abs(kp * out.error + ki * out.integral + kd * (out.error - prev))
                             >= 255.0)


def test_discrete_form_without_saturation():
    out = pid_update(2.0, 0.1, 3.0, 255.0, 10.0, 4.0, 100.0, 95.0)
    # e = 5, S = 10 + 5 = 15, u = 2*5 + 0.1*15 + 3*(5 - 4) = 14.5
    assert out.error == 5.0 and out.integral == 15.0
    assert out.duty == pytest.approx(14.5 / 255.0)
    assert not out.saturated


def test_clamping_anti_windup_holds_the_integral_only_while_pushing_outward():
    # saturated high and the error pushes higher: the sum is held
    held = pid_update(17.1, 0.16, 19.3, 255.0, 50.0, 100.0, 170.0, 0.0)
    assert held.duty == 1.0 and held.integral == 50.0
    # saturated high but the error is negative (it pulls back): the sum moves
    back = pid_update(17.1, 0.16, 0.0, 255.0, 5000.0, 0.0, 0.0, 2.0)
    assert back.integral == 4998.0
    # a long saturated stretch: the integral stays bounded
    S, prev = 0.0, 0.0
    for _ in range(1000):
        out = pid_update(17.1, 0.16, 19.3, 255.0, S, prev, 170.0, 0.0)
        S, prev = out.integral, out.error
    assert S <= 170.0


def test_casadi_and_numpy_run_the_same_law():
    args = [ca.SX.sym(n) for n in ("S", "e", "r", "y")]
    out = pid_update(17.1, 0.16, 19.3, 255.0, *args, ops=CASADI)
    f = ca.Function("pid", args, [out.duty, out.integral, out.error, out.saturated])
    rng = np.random.default_rng(0)
    S, e, r, y = (rng.normal(0, s, 500) for s in (500, 50, 100, 100))
    ref = pid_update(17.1, 0.16, 19.3, 255.0, S, e, r, y, ops=NUMPY)
    got = [np.array(v).ravel() for v in f.map(500)(S, e, r, y)]
    for a, b in zip(got, ref):
        np.testing.assert_allclose(a, np.asarray(b, float), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("preset", ["ideal", "realistic"])
def test_paper_gains_settle_the_170_rpm_step(robot, preset):
    """Criterion (docs/pid.md): every 10 Hz sample from t_set on within 2 % of 170 r/min."""
    rig = WheelRig.from_robot(robot, preset)
    log = step_response(rig, 17.1, 0.160, 19.3, 170.0, 3.0, 10.0, seed=0, keep_trace=True)
    t_set, sigma = settling(log.t, log.speed_rpm, 170.0)
    assert np.isfinite(t_set[0]) and t_set[0] < 3.0
    assert sigma[0] < 0.02 * 170.0
    assert np.all(np.abs(log.duty) <= 1.0)
    assert np.abs(log.speed_rpm[0, -1] - 170.0) < 0.02 * 170.0


@pytest.mark.parametrize("preset", ["ideal", "realistic"])
def test_figure_7_gain_sets_report(robot, preset, record_property, capsys):
    """t_set and sigma for the paper's three plotted gain sets (reported in docs/pid.md).

    The shared-noise batch must give exactly what each run gives alone, and a larger Ki must
    settle faster on this rig (the integral removes the friction-induced droop)."""
    rig = WheelRig.from_robot(robot, preset)
    kp, ki, kd = (np.array(g) for g in zip(*PAPER_FIGURE_7))
    log = step_response(rig, kp, ki, kd, seed=0)
    t_set, sigma = settling(log.t, log.speed_rpm, 170.0)
    for i, gains in enumerate(PAPER_FIGURE_7):
        alone = step_response(rig, *gains, seed=0)
        np.testing.assert_allclose(alone.speed_rpm[0], log.speed_rpm[i], rtol=1e-12)
        record_property(f"{preset} {gains}", {"t_set_s": float(t_set[i]),
                                              "sigma_rpm": float(sigma[i])})
        with capsys.disabled():
            print(f"\n[{preset}] Kp {gains[0]} Ki {gains[1]} Kd {gains[2]}: "
                  f"t_set {t_set[i]:.1f} s, sigma {sigma[i]:.3f} r/min", end="")
    assert np.all(np.isfinite(t_set))
    assert t_set[2] < t_set[1] < t_set[0]
