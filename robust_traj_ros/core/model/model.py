"""Generic symbolic models for the robust OCP.

A :class:`Model` is a symbolic CasADi function ``xdot = f(x, u; p)`` (spec eq. (2))
together with named, unit-annotated states, controls and uncertain parameters,
their bounds and boundary conditions. Nothing here is UAV-specific: any model
built with :meth:`Model.from_expressions` goes through every OCP case.

All values inside a model are in SI units and radians; conversion from the
units of a configuration file happens in :mod:`robust_traj_ros.core.problem`.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import casadi as ca
import numpy as np

from robust_traj_ros.core.checks import (
    _is_number,
    bounds_problem,
    name_problem,
    rate_limits_problem,
)

#: functions derived from a model's dynamics, by (serialized f, key), least recently used
#: first (:meth:`Model.cached_function`)
_FUNCTIONS: "OrderedDict[tuple, ca.Function]" = OrderedDict()
_FUNCTIONS_SIZE = 64
_FUNCTIONS_LOCK = threading.Lock()


class ModelError(ValueError):
    """A model definition is inconsistent (names, bounds, dimensions)."""


#: how to write a term whose graph holds a non-finite constant (the errors of
#: :func:`nonfinite_constant`'s callers)
NONFINITE_HINT = ("a term such as 1/0 or log(0), or a math or numpy function applied to a "
                  "symbol, which gives nan: use ca.sqrt, ca.exp, ...")


def nonfinite_constant(e) -> Optional[float]:
    """The first constant of the expression graph of the SX expression ``e`` that is NaN
    or inf, else None. CasADi folds the operations on numbers as it builds a graph: ``1/0``
    is the constant inf in it, ``log(0)`` -inf, ``math.sqrt`` of a symbol nan, whatever
    the rest of the expression (``x + 1/0``). An MX expression is not searched."""
    if not isinstance(e, ca.SX) or e.numel() == 0:
        return None
    f = ca.Function("constants", ca.symvar(e), [e])
    for k in range(f.n_instructions()):
        if f.instruction_id(k) == ca.OP_CONST:
            v = f.instruction_constant(k)
            if not math.isfinite(v):
                return v
    return None


@dataclass(frozen=True)
class State:
    """One state component. ``initial``/``final`` of ``None`` mean free."""

    name: str
    unit: str = "-"
    lower: float = -math.inf
    upper: float = math.inf
    initial: Optional[float] = None
    final: Optional[float] = None
    scale: float = 1.0


@dataclass(frozen=True)
class Control:
    """One control component with its bounds and rate limits (per second)."""

    name: str
    unit: str = "-"
    lower: float = -math.inf
    upper: float = math.inf
    rate_lower: float = -math.inf
    rate_upper: float = math.inf
    scale: float = 1.0
    #: If set, the *nominal* control is held at this value for the whole flight
    #: (the feedback or predicted update may still move the applied control).
    fixed: Optional[float] = None


@dataclass(frozen=True)
class Parameter:
    """An uncertain parameter p_j with nominal value and interval [lower, upper]."""

    name: str
    nominal: float
    lower: float
    upper: float
    unit: str = "-"

    @property
    def half_width(self) -> float:
        return 0.5 * (self.upper - self.lower)


def _check_interval(what: str, lower: float, upper: float) -> None:
    if not (_is_number(lower) and _is_number(upper)):
        raise ModelError(f"{what}: bounds must be numbers (-inf / inf for none), got "
                         f"[{lower!r}, {upper!r}]")
    problem = bounds_problem(lower, upper)
    if problem is not None:
        raise ModelError(f"{what}: {problem}")


def _check_value(what: str, val, lower: float, upper: float) -> None:
    """A fixed value (initial, final state, fixed control): finite, within its bounds."""
    if val is None:
        return
    if not _is_number(val) or not math.isfinite(val):
        raise ModelError(f"{what} = {val!r}: expected a finite number (or None: free)")
    if not lower <= val <= upper:
        raise ModelError(f"{what} = {val} outside [{lower}, {upper}]")


def _check_scale(what: str, scale) -> None:
    """A variable's scale divides it in the NLP: a finite number > 0 (the problem file's
    range, [1e-12, 1e12])."""
    try:
        ok = 1e-12 <= float(scale) <= 1e12
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ModelError(f"{what}.scale = {scale!r} outside [1e-12, 1e12] (a typical "
                         "magnitude: the NLP divides the variable by it)")


@dataclass(eq=False)  # identity semantics: a model is hashable (caches key on it)
class Model:
    """``xdot = f(x, u; p)`` with metadata. Build with :meth:`from_expressions`."""

    name: str
    states: tuple[State, ...]
    controls: tuple[Control, ...]
    parameters: tuple[Parameter, ...]
    f: ca.Function  # (x, u, p) -> xdot
    description: str = ""
    constants: dict = field(default_factory=dict)

    # ------------------------------------------------------------------ build
    @classmethod
    def from_expressions(
        cls,
        name: str,
        x: ca.SX,
        u: ca.SX,
        p: ca.SX,
        xdot: ca.SX,
        states: Sequence[State],
        controls: Sequence[Control],
        parameters: Sequence[Parameter],
        description: str = "",
        constants: Optional[dict] = None,
    ) -> "Model":
        """Create a model from symbolic column vectors x, u, p and ``xdot``."""
        states, controls, parameters = tuple(states), tuple(controls), tuple(parameters)
        for sym, meta, what in ((x, states, "states"), (u, controls, "controls"),
                                (p, parameters, "parameters")):
            if not isinstance(sym, (ca.SX, ca.MX)) or not sym.is_valid_input():
                raise ModelError(f"{what}: expected a column vector of CasADi symbols "
                                 f"(ca.SX.sym), got {type(sym).__name__}")
            if sym.shape[1] != 1 or sym.shape[0] != len(meta):
                raise ModelError(f"{what}: symbol has shape {sym.shape}, metadata lists "
                                 f"{len(meta)}")
        if len(parameters) < 1:
            raise ModelError("parameters: at least one uncertain parameter is required (np >= 1)")
        if not isinstance(xdot, type(x)):
            raise ModelError(f"xdot: expected a CasADi {type(x).__name__} expression of x, u "
                             f"and p, got {type(xdot).__name__}")
        if xdot.shape != x.shape:
            raise ModelError(f"xdot has shape {xdot.shape}, expected {x.shape}")
        free = [str(v) for v in ca.symvar(xdot)
                if not ca.depends_on(v, ca.vertcat(x, u, p))]
        if free:
            raise ModelError(f"xdot depends on symbols {free} that are not in x, u or p")
        for what, meta in (("states", states), ("controls", controls),
                           ("parameters", parameters)):
            for i, v in enumerate(meta):
                problem = name_problem(v.name)
                if problem is not None:
                    raise ModelError(f"{what}[{i}].name: {problem}")
        for key in dict(constants or {}):
            problem = name_problem(key)
            if problem is not None:
                raise ModelError(f"constants: {problem}")
        names = [v.name for v in (*states, *controls, *parameters)]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ModelError(f"duplicate variable names: {sorted(dup)}")
        for s in states:
            _check_interval(f"states.{s.name}", s.lower, s.upper)
            _check_scale(f"states.{s.name}", s.scale)
            for key in ("initial", "final"):
                _check_value(f"states.{s.name}.{key}", getattr(s, key), s.lower, s.upper)
        for c in controls:
            _check_interval(f"controls.{c.name}", c.lower, c.upper)
            _check_interval(f"controls.{c.name}.rate", c.rate_lower, c.rate_upper)
            problem = rate_limits_problem(c.rate_lower, c.rate_upper)
            if problem is not None:
                raise ModelError(f"controls.{c.name}.rate: {problem}")
            _check_scale(f"controls.{c.name}", c.scale)
            _check_value(f"controls.{c.name}.fixed", c.fixed, c.lower, c.upper)
        for q in parameters:
            _check_interval(f"parameters.{q.name}", q.lower, q.upper)
            if not (math.isfinite(q.lower) and math.isfinite(q.upper)):
                raise ModelError(f"parameters.{q.name}: interval [{q.lower}, {q.upper}] must "
                                 "be finite (P is a box: its corners are flown and its half "
                                 "width scales S)")
            if not _is_number(q.nominal):
                raise ModelError(f"parameters.{q.name}.nominal = {q.nominal!r}: expected a "
                                 f"number")
            if not (q.lower <= q.nominal <= q.upper):
                raise ModelError(
                    f"parameters.{q.name}.nominal = {q.nominal} outside [{q.lower}, {q.upper}]")
            if q.lower == q.upper:
                raise ModelError(f"parameters.{q.name}: interval [{q.lower}, {q.upper}] is empty")
        for key, val in dict(constants or {}).items():
            if not _is_number(val) or not math.isfinite(val):
                raise ModelError(f"constants.{key}: expected a finite number, got {val!r}")
        if nonfinite_constant(xdot) is not None:       # (then name the entry)
            i, bad = next((i, v) for i in range(xdot.numel())
                          if (v := nonfinite_constant(xdot[i])) is not None)
            raise ModelError(
                f"xdot[{i}] (d{states[i].name}/dt): has the constant {bad} in it; every "
                f"constant of the dynamics must be finite ({NONFINITE_HINT})")
        f = ca.Function("f", [x, u, p], [xdot], ["x", "u", "p"], ["xdot"])
        return cls(name, states, controls, parameters, f, description, dict(constants or {}))

    # ------------------------------------------------------------ properties
    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.controls)

    @property
    def np(self) -> int:
        return len(self.parameters)

    @property
    def state_names(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def control_names(self) -> list[str]:
        return [c.name for c in self.controls]

    @property
    def parameter_names(self) -> list[str]:
        return [q.name for q in self.parameters]

    @property
    def p0(self) -> np.ndarray:
        return np.array([q.nominal for q in self.parameters])

    @property
    def p_lb(self) -> np.ndarray:
        return np.array([q.lower for q in self.parameters])

    @property
    def p_ub(self) -> np.ndarray:
        return np.array([q.upper for q in self.parameters])

    @property
    def u_lb(self) -> np.ndarray:
        return np.array([c.lower for c in self.controls])

    @property
    def u_ub(self) -> np.ndarray:
        return np.array([c.upper for c in self.controls])

    @property
    def rate_lb(self) -> np.ndarray:
        return np.array([c.rate_lower for c in self.controls])

    @property
    def rate_ub(self) -> np.ndarray:
        return np.array([c.rate_upper for c in self.controls])

    @property
    def x_lb(self) -> np.ndarray:
        return np.array([s.lower for s in self.states])

    @property
    def x_ub(self) -> np.ndarray:
        return np.array([s.upper for s in self.states])

    def index(self, name: str) -> tuple[str, int]:
        """Return ('state'|'control'|'parameter', index) of a variable name."""
        for kind, names in (("state", self.state_names), ("control", self.control_names),
                            ("parameter", self.parameter_names)):
            if name in names:
                return kind, names.index(name)
        raise KeyError(f"unknown variable {name!r}; states {self.state_names}, "
                       f"controls {self.control_names}, parameters {self.parameter_names}")

    # ------------------------------------------------ derived symbolic functions
    @functools.cached_property
    def _dynamics_key(self) -> str:
        """The serialized f: equal for a model rebuilt with other bounds, initial state
        or parameter interval (:meth:`with_initial_state`, :meth:`with_parameters`)."""
        return self.f.serialize()

    def cached_function(self, key: tuple, make: Callable[[], ca.Function]) -> ca.Function:
        """``make()``, made once per dynamics f and ``key`` and then kept (the
        :data:`_FUNCTIONS_SIZE` most recent): functions derived from f alone, such as
        :meth:`derivatives` or the certificate's integrator, are the same for every model
        with that f, and a re-plan's rebuilt model finds them made."""
        full = (self._dynamics_key, *key)
        with _FUNCTIONS_LOCK:
            fn = _FUNCTIONS.get(full)
            if fn is not None:
                _FUNCTIONS.move_to_end(full)
        if fn is None:
            fn = make()                   # (outside the lock: two threads may both make it)
            with _FUNCTIONS_LOCK:
                _FUNCTIONS[full] = fn
                while len(_FUNCTIONS) > _FUNCTIONS_SIZE:
                    _FUNCTIONS.popitem(last=False)
        return fn

    def derivatives(self) -> ca.Function:
        """(x, u, p) -> (f, f_x, f_u, f_p), Jacobians by CasADi AD (used in eqs. (3), (9))."""
        return self.cached_function(("derivatives",), self._make_derivatives)

    def _make_derivatives(self) -> ca.Function:
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        p = ca.SX.sym("p", self.np)
        fx = self.f(x, u, p)
        return ca.Function(
            "f_derivs", [x, u, p],
            [fx, ca.jacobian(fx, x), ca.jacobian(fx, u), ca.jacobian(fx, p)],
            ["x", "u", "p"], ["f", "f_x", "f_u", "f_p"])

    def derivatives_along(self, X, U, p) -> tuple[np.ndarray, ...]:
        """(f, f_x, f_u, f_p) at the points (X[k], U[k]) at p, stacked: (n, nx), (n, nx,
        nx), (n, nx, nu), (n, nx, np); one mapped call of :meth:`derivatives` (the same
        numbers as one call per point, bit for bit)."""
        X, U = np.atleast_2d(np.asarray(X, float)), np.atleast_2d(np.asarray(U, float))
        n, nx = len(X), self.nx
        mapped = self.cached_function(("derivatives", n), lambda: self.derivatives().map(n))
        out = mapped(X.T, U.T, np.tile(np.ravel(p), (n, 1)).T)
        f, fx, fu, fp = (np.array(v) for v in out)
        return (f.T, fx.reshape(nx, n, nx).transpose(1, 0, 2),
                fu.reshape(nx, n, self.nu).transpose(1, 0, 2),
                fp.reshape(nx, n, self.np).transpose(1, 0, 2))

    def with_initial_state(self, x0: Sequence[float]) -> "Model":
        """Same model with every initial state fixed to ``x0``, e.g. to re-plan the rest of
        a flight from the current state. A perturbed flight may already be outside a state
        bound (say gamma at 31 deg for a 30 deg limit); that bound is then relaxed to the
        current value, since no plan can start inside it."""
        x0 = np.asarray(x0, float).reshape(self.nx)
        states = [State(s.name, s.unit, min(s.lower, float(v)), max(s.upper, float(v)), float(v),
                        s.final, s.scale) for s, v in zip(self.states, x0)]
        return self._rebuild(states=states)

    def _rebuild(self, states=None, parameters=None) -> "Model":
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        p = ca.SX.sym("p", self.np)
        return Model.from_expressions(self.name, x, u, p, self.f(x, u, p),
                                      states or self.states, self.controls,
                                      parameters or self.parameters, self.description,
                                      self.constants)

    def with_parameters(self, parameters: Sequence[Parameter]) -> "Model":
        """Same dynamics with different parameter intervals (names must match)."""
        parameters = tuple(parameters)
        if [q.name for q in parameters] != self.parameter_names:
            raise ModelError("with_parameters: names must match the model's parameters")
        return self._rebuild(parameters=parameters)
