"""A small NLP builder: named groups of variables, parameters and constraints.

The structure (which variables, which constraints) is built once per problem shape; every
request then only fills bounds, parameters and the initial guess by group name. That is the
"set up once, update data, solve" pattern with IPOPT through CasADi's nlpsol.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
from omniwheel.plant.compiled import SYMBOLIC_LOCK, compile_code, compiler

__all__ = ["Nlp", "NlpBuilder"]


@dataclass
class _Group:
    start: int
    shape: tuple[int, int]

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.size)


@dataclass
class NlpBuilder:
    """Named groups of variables, parameters and constraints, built into one NLP
    (:meth:`build`)."""

    variables: list = field(default_factory=list)
    constraints: list = field(default_factory=list)
    parameters: list = field(default_factory=list)
    w: dict = field(default_factory=dict)
    g: dict = field(default_factory=dict)
    p: dict = field(default_factory=dict)
    _nw: int = 0
    _ng: int = 0
    _np: int = 0

    sym_type: Any = ca.MX

    def variable(self, name: str, rows: int, cols: int = 1):
        """A block of decision variables, stored column-major (one column per stage)."""
        if name in self.w:
            raise KeyError(f"variable {name!r} exists")
        sym = self.sym_type.sym(name, rows, cols)
        self.w[name] = _Group(self._nw, (rows, cols))
        self._nw += rows * cols
        self.variables.append(ca.vec(sym))
        return sym

    def parameter(self, name: str, rows: int, cols: int = 1):
        """A block of parameters, stored column-major, set per solve by name."""
        sym = self.sym_type.sym(name, rows, cols)
        self.p[name] = _Group(self._np, (rows, cols))
        self._np += rows * cols
        self.parameters.append(ca.vec(sym))
        return sym

    def constrain(self, name: str, expr) -> None:
        """Append ``expr`` to constraint group ``name`` (bounds are set per solve)."""
        expr = ca.vec(expr if isinstance(expr, (ca.MX, ca.SX)) else self.sym_type(expr))
        if name in self.g:
            grp = self.g[name]
            if grp.start + grp.size != self._ng:
                raise ValueError(f"constraint group {name!r} must be contiguous")
            grp.shape = (grp.shape[0] + expr.numel(), 1)
        else:
            self.g[name] = _Group(self._ng, (expr.numel(), 1))
        self._ng += expr.numel()
        self.constraints.append(expr)

    def build(self, objective, solver: str, options: dict,
              compile_missing: bool = True) -> "Nlp":
        """The NLP of ``objective`` over the groups declared, with its ``solver`` and option
        sets."""
        nlp = {
            "x": ca.vertcat(*self.variables),
            "f": objective,
            "g": ca.vertcat(*self.constraints) if self.constraints else self.sym_type(0, 1),
            "p": ca.vertcat(*self.parameters) if self.parameters else self.sym_type(0, 1),
        }
        return Nlp(self, nlp, solver, options, compile_missing=compile_missing)


class Nlp:
    """A built NLP: its solvers (cold and warm options) and named access to every array."""

    def __init__(self, builder: NlpBuilder | None, nlp: dict, solver: str, options: dict,
                 derivatives=None, compile_missing: bool = True):
        """``builder`` None: an NLP laid out by its caller (no named groups). ``derivatives``:
        a callable from the reference solver to functions (by name, e.g. ``nlp_hess_l``) to
        compile in place of the ones CasADi derives, same signature and sparsity.
        ``compile_missing`` False: use the compiled library only if the disk cache has it,
        else CasADi's VM (a solve of about a second instead of a compile of up to 20 s: for
        a fallback that should answer now)."""
        self.builder: NlpBuilder = builder  # type: ignore[assignment]
        self.nlp = nlp
        self.solver_name = solver
        self.options = options
        self._solvers: dict[str, ca.Function] = {}
        self._compiled_path: Path | bool | None = None
        self.compiled = compiler() is not None
        self._derivatives = derivatives
        self.compile_missing = compile_missing
        self.nw, self.ng, self.np = (nlp["x"].numel(), nlp["g"].numel(), nlp["p"].numel())

    def solver(self, variant: str = "cold") -> ca.Function:
        """The nlpsol function for option set ``variant`` (built lazily, then cached).

        The NLP's functions (objective, constraints, their derivatives and the Lagrangian's
        Hessian) are generated as C and compiled once into the disk cache
        (:mod:`plant.compiled`); without a compiler the CasADi VM evaluates them.
        """
        f = self._solvers.get(variant)
        if f is None:
            with SYMBOLIC_LOCK:
                source = self._library() if self.compiled else None
                f = ca.nlpsol(f"planner_{variant}", self.solver_name,
                              str(source) if source is not None else self.nlp,
                              self.options[variant])
            self._solvers[variant] = f
        return f

    def _library(self):
        if self._compiled_path is None:
            reference = ca.nlpsol("planner_codegen", self.solver_name, self.nlp,
                                  self.options["cold"])
            gen = ca.CodeGenerator("nlp.c")
            gen.add(reference.oracle())  # "nlp": what nlpsol looks for in a library
            own = self._derivatives(reference) if self._derivatives is not None else {}
            for name in ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad"):
                gen.add(own.get(name) or reference.get_function(name))
            self._compiled_path = compile_code("nlp", gen.dump(), "-O1",
                                               only_cached=not self.compile_missing) or False
        return self._compiled_path or None

    # ------------------------------------------------------------------ data

    def new_arrays(self) -> dict[str, np.ndarray]:
        """Fresh solve arrays (x0, bounds, parameters): free variables, equality constraints
        at 0."""
        return {
            "x0": np.zeros(self.nw), "lbx": np.full(self.nw, -np.inf),
            "ubx": np.full(self.nw, np.inf), "lbg": np.zeros(self.ng), "ubg": np.zeros(self.ng),
            "p": np.zeros(self.np),
        }

    def set_w(self, arrays: dict, key: str, name: str, value) -> None:
        """Set variable group ``name`` in ``arrays[key]`` (x0, lbx or ubx)."""
        grp = self.builder.w[name]
        arrays[key][grp.slice] = _flat(value, grp.shape)

    def set_g(self, arrays: dict, name: str, lb, ub) -> None:
        """Set the bounds of constraint group ``name``."""
        grp = self.builder.g[name]
        arrays["lbg"][grp.slice] = np.broadcast_to(np.asarray(lb, float), (grp.size,))
        arrays["ubg"][grp.slice] = np.broadcast_to(np.asarray(ub, float), (grp.size,))

    def set_p(self, arrays: dict, name: str, value) -> None:
        """Set parameter group ``name``."""
        grp = self.builder.p[name]
        arrays["p"][grp.slice] = _flat(value, grp.shape)

    def get(self, w: np.ndarray, name: str) -> np.ndarray:
        """Variable group ``name`` of the solution ``w``, in its shape."""
        grp = self.builder.w[name]
        return np.asarray(w[grp.slice]).reshape(grp.shape, order="F")

    def g_slice(self, name: str) -> slice:
        """The rows of constraint group ``name``."""
        return self.builder.g[name].slice


def _flat(value, shape: tuple[int, int]) -> np.ndarray:
    """``value`` as the column-major flat block of ``shape``: a matrix of that shape, a scalar,
    or a vector when the block is a row or a column."""
    v = np.asarray(value, float)
    size = shape[0] * shape[1]
    if v.shape == shape:
        return v.ravel(order="F")
    if v.ndim <= 1 and v.size in (1, size) and (v.size == 1 or 1 in shape):
        return np.broadcast_to(v.ravel(), (size,))
    return np.broadcast_to(v, shape).ravel(order="F")
