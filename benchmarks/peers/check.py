"""One checker for every entrant's solution, written from the spec alone (NumPy, no CasADi,
no planner code): what each entrant's answer is worth, on the same terms.

For a solution (node states ``X`` (6, N+1), torques ``U`` (n, N), phase durations ``T``) of
a spec (``problem.py`` defines the problem) from a given start, :func:`check` reports the
largest dynamics gap (each node against one RK4 step from the node before: the transcription
every entrant shares), the start's and the phase ends' errors, each limit's worst excess
relative to its bound (torque box, wheel speed at the nodes, the envelope at both ends of
every interval), the smallest obstacle margin [m], a circle's smallest turn and winding
error, the duration and the objective, evaluated here by its definition.
"""

from __future__ import annotations

import numpy as np

#: what a solution may miss by and still count as the problem's (``ok``)
TOLERANCE = {"gap": 1e-6, "limit": 1e-6, "clearance": -1e-6, "turn": -1e-9}


def _ode(spec: dict, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    m = spec["model"]
    B, Q = np.asarray(m["input_matrix"]), np.asarray(m["quadratic"])
    xi, phi = x[3:6], x[2]
    xi_dot = B @ u + 0.5 * np.einsum("j,ijk,k->i", xi, Q, xi)
    return np.r_[np.cos(phi) * xi[0] - np.sin(phi) * xi[1],
                 np.sin(phi) * xi[0] + np.cos(phi) * xi[1], xi[2], xi_dot]


def rk4(spec: dict, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    k1 = _ode(spec, x, u)
    k2 = _ode(spec, x + h / 2 * k1, u)
    k3 = _ode(spec, x + h / 2 * k2, u)
    k4 = _ode(spec, x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _errors(spec: dict, x: np.ndarray, centre: np.ndarray) -> np.ndarray:
    c = spec["circle"]
    rel = x[0:2] - centre
    dist = np.sqrt(rel @ rel + 1e-12)
    radial = rel / dist
    tangent = c["sense"] * np.array([-radial[1], radial[0]])
    phi = x[2]
    vel = np.array([np.cos(phi) * x[3] - np.sin(phi) * x[4],
                    np.sin(phi) * x[3] + np.cos(phi) * x[4]])
    if c["rotate"]:
        d = c["body_angle"]
        want = np.array([np.cos(d) * radial[0] - np.sin(d) * radial[1],
                         np.sin(d) * radial[0] + np.cos(d) * radial[1]])
        heading = want[0] * np.sin(phi) - want[1] * np.cos(phi)
    else:
        heading = phi - c["heading"]
    return np.array([dist - c["radius"], heading, vel @ tangent - c["speed"]])


def objective(spec: dict, X: np.ndarray, U: np.ndarray, h: np.ndarray,
              centre: np.ndarray | None) -> float:
    """The objective by its definition (``problem.py``)."""
    w, lim = spec["weights"], spec["limits"]
    effort_weight = w["torque"] if spec["objective"] == "track" else w["regularisation"]
    effort = effort_weight * float(np.sum(h * np.sum(U**2, axis=0))) / lim["torque_reference"]**2
    if spec["objective"] == "time":
        return float(np.sum(h)) + effort
    weights = np.array([w["cross"], w["heading"], w["speed"]])
    s = np.array([weights @ _errors(spec, X[:, k], centre)**2 for k in range(X.shape[1])])
    return float(np.sum(h * (s[:-1] + s[1:]) / 2)) + effort


def check(spec: dict, result: dict, start, centre=None) -> dict:
    """The worth of ``result`` (an entrant's answer) for ``spec`` from ``start``."""
    X, U = np.asarray(result["X"], float), np.asarray(result["U"], float)
    T = np.asarray(result["T"], float)
    intervals = np.asarray(spec["intervals"])
    N = int(intervals.sum())
    if X.shape != (6, N + 1) or U.shape[1] != N or T.shape != intervals.shape:
        return {"ok": False, "error": f"shapes X {X.shape}, U {U.shape}, T {T.shape}"}
    h = np.repeat(T / intervals, intervals)
    lim = spec["limits"]
    K = np.asarray(spec["model"]["kinematic_matrix"])
    slope, scale = np.asarray(lim["slope"]), np.asarray(lim["scale"])
    gap = max(float(np.max(np.abs(X[:, k + 1] - rk4(spec, X[:, k], U[:, k], h[k]))))
              for k in range(N))
    ends = np.cumsum(intervals)
    end_error = 0.0
    for node, e in zip(ends, spec["phase_ends"]):
        lb = np.array([np.inf if v is None else v for v in e["lb"]])
        ub = np.array([np.inf if v is None else v for v in e["ub"]])
        held = np.isfinite(lb) & (lb == ub)
        if held.any():
            end_error = max(end_error, float(np.max(np.abs(X[held, node] - lb[held]))))
    speeds = K @ X[3:6]
    envelope = np.abs(scale[:, None] * (np.c_[U, U] + slope[:, None] *
                                        np.c_[speeds[:, :-1], speeds[:, 1:]]))
    out = {
        "gap": gap, "start_error": float(np.max(np.abs(X[:, 0] - np.asarray(start)))),
        "end_error": end_error,
        "torque": float(np.max(np.abs(U)) / lim["torque"] - 1),
        "wheel_speed": float(np.max(np.abs(speeds[:, 1:])) / lim["wheel_speed"] - 1),
        "envelope": float(np.max(envelope) / lim["envelope"] - 1),
        "T": float(T.sum()),
    }
    if spec["obstacles"]:
        P = X[0:2, 1:]
        out["clearance"] = float(min(np.min(np.hypot(P[0] - cx, P[1] - cy)) - r
                                     for cx, cy, r in spec["obstacles"]))
    if spec.get("circle"):
        c = np.asarray(spec["circle"]["centre"] if centre is None else centre, float)
        rel = X[0:2] - c[:, None]
        a, b = rel[:, :-1], rel[:, 1:]
        turns = spec["circle"]["sense"] * np.arctan2(a[0] * b[1] - a[1] * b[0],
                                                     np.sum(a * b, axis=0))
        out["turn"] = float(np.min(turns))
        out["winding_error"] = float(abs(np.sum(turns) - spec["circle"]["winding"]))
        out["objective"] = objective(spec, X, U, h, c)
    else:
        out["objective"] = objective(spec, X, U, h, None)
    out["ok"] = bool(out["gap"] <= TOLERANCE["gap"] and out["start_error"] <= TOLERANCE["gap"]
                     and out["end_error"] <= TOLERANCE["gap"]
                     and max(out["torque"], out["wheel_speed"], out["envelope"])
                     <= TOLERANCE["limit"]
                     and out.get("clearance", 0.0) >= TOLERANCE["clearance"]
                     and out.get("turn", 0.0) >= TOLERANCE["turn"]
                     and out.get("winding_error", 0.0) <= TOLERANCE["gap"])
    return out
