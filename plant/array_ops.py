"""Elementwise operations shared by NumPy arrays and CasADi symbols.

The motor, friction and PID laws are written once against this small namespace, so the same
code builds the simulator's CasADi tick function and runs vectorised over NumPy arrays (the
52,111-run PID grid). Arithmetic operators work on both; only these calls differ.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["CASADI", "NUMPY", "Ops", "read_only"]


def read_only(a: np.ndarray) -> np.ndarray:
    """``a``, made read-only (a value a frozen description hands out)."""
    a.setflags(write=False)
    return a


class Ops:
    """A namespace of elementwise functions: ``tanh``, ``floor``, ``minimum``, ``maximum``,
    ``where(cond, a, b)``, ``logical_and``, ``logical_or``, ``abs``."""

    def __init__(self, name, tanh, floor, minimum, maximum, where, logical_and, logical_or, abs):
        self.name = name
        self.tanh = tanh
        self.floor = floor
        self.minimum = minimum
        self.maximum = maximum
        self.where = where
        self.logical_and = logical_and
        self.logical_or = logical_or
        self.abs = abs

    def clip(self, x, lo, hi):
        """``x`` limited to ``[lo, hi]`` elementwise."""
        return self.minimum(self.maximum(x, lo), hi)

    def __repr__(self) -> str:
        return f"Ops({self.name})"


NUMPY = Ops("numpy", np.tanh, np.floor, np.minimum, np.maximum, np.where,
            np.logical_and, np.logical_or, np.abs)
CASADI = Ops("casadi", ca.tanh, ca.floor, ca.fmin, ca.fmax, ca.if_else,
             ca.logic_and, ca.logic_or, ca.fabs)
