"""Cost and constraint terms written as text (problem files), parsed safely.

The four functions of :class:`~.robust_ocp.RobustOCP` -- the Mayer term J(x(t0), x(tf),
tf) and the Lagrange term l(x, u, p) of cost (1), path constraints g(x, u, p) (5) and
boundary conditions psi(x(t0), x(tf), p) = 0 (4) -- can be given in a problem file as
expressions over the model's names::

    ocp:
      mayer: "-final.h"                          # J over initial.<state>, final.<state>, tf
      lagrange: "0.01 * mu**2"                   # l over states, controls, parameters
      path_constraints:                          # lower <= g <= upper at every node
        load_factor: {expr: "0.5*rho*V**2*S*C_L / (m*g)", lower: 0, upper: 2.5}
      boundary_conditions:                       # psi = 0
        same_heading: "final.chi - initial.chi"

A text is parsed with :mod:`ast` and only this grammar is accepted (never ``eval``):
numbers, the names (states, controls and uncertain parameters as CasADi symbols, the
model's other constants as numbers, ``pi`` and ``deg`` = pi/180; in J and psi the states
as ``initial.<name>`` and ``final.<name>``, in J also ``tf``), unary ``+ -``, binary
``+ - * / **``, parentheses and the functions of :data:`FUNCTIONS`. Values are in the
model's units: SI and radians, whatever unit a bound of the file is written in (so
``sin(mu)`` is right, and a 20 degree limit is ``20 * deg``). Every number and every
constant part of an expression (``1/0``, ``log(0)``, ``sqrt(-1)``, ``1/(V - V)``) must be
finite; a bound of infinity is the number ``.inf`` (or no bound), not an expression.
"""

from __future__ import annotations

import ast
import math
from dataclasses import dataclass
from typing import Mapping, Optional

import casadi as ca

from robust_traj_ros.core.checks import ConfigError

#: the functions an expression may call, with their number of arguments
FUNCTIONS = {
    "sin": (ca.sin, 1), "cos": (ca.cos, 1), "tan": (ca.tan, 1), "asin": (ca.asin, 1),
    "acos": (ca.acos, 1), "atan": (ca.atan, 1), "atan2": (ca.atan2, 2),
    "sinh": (ca.sinh, 1), "cosh": (ca.cosh, 1), "tanh": (ca.tanh, 1), "exp": (ca.exp, 1),
    "log": (ca.log, 1), "sqrt": (ca.sqrt, 1), "abs": (ca.fabs, 1), "min": (ca.fmin, 2),
    "max": (ca.fmax, 2),
}
#: named numbers every expression knows
CONSTANTS = {"pi": math.pi, "deg": math.pi / 180.0}
#: names with a meaning of their own in expressions; no model variable may use them
RESERVED = ("initial", "final", "tf", *CONSTANTS, *FUNCTIONS)
#: the longest accepted text
MAX_LENGTH = 2000

_BINARY = {ast.Add: lambda a, b: a + b, ast.Sub: lambda a, b: a - b,
           ast.Mult: lambda a, b: a * b, ast.Div: lambda a, b: a / b,
           ast.Pow: lambda a, b: a ** b}
_UNARY = {ast.UAdd: lambda a: a, ast.USub: lambda a: -a}


def _grammar() -> str:
    return (f"numbers, the names listed, + - * / **, parentheses and the functions "
            f"{sorted(FUNCTIONS)}")


def parse_expression(where: str, text, names: Mapping[str, object]) -> ca.SX:
    """The scalar CasADi expression of ``text`` over ``names`` (name -> SX symbol or
    number; ``"initial.h"`` style keys for the ``initial.``/``final.`` states). Raise
    :class:`ConfigError` naming ``where`` for anything outside the grammar."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"{where}: expected an expression (a non-empty string), got "
                          f"{text!r}")
    if len(text) > MAX_LENGTH:
        raise ConfigError(f"{where}: expression longer than {MAX_LENGTH} characters")
    try:
        tree = ast.parse(text.strip(), mode="eval")
    except SyntaxError as e:
        raise ConfigError(f"{where}: {text!r} is not a valid expression ({e.msg})") from None
    allowed = sorted(set(names) | set(CONSTANTS))

    def unknown(name: str):
        return ConfigError(f"{where}: unknown name {name!r} in {text!r}; allowed names "
                           f"{allowed}")

    def ev(node) -> ca.SX:
        e = term(node)
        if not isinstance(node, ast.Constant) and e.is_constant():
            v = float(ca.evalf(e))
            if not math.isfinite(v):
                part = ast.get_source_segment(text.strip(), node)
                raise ConfigError(f"{where}: {part!r} in {text!r} is {v}; an expression and "
                                  f"every constant part of it must be finite")
        return e

    def term(node) -> ca.SX:
        if isinstance(node, ast.Constant):
            v = node.value
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{where}: constant {v!r} in {text!r} is not a number")
            if not math.isfinite(float(v)):
                raise ConfigError(f"{where}: constant {v!r} in {text!r} is not finite")
            return ca.SX(float(v))
        if isinstance(node, ast.Name):
            if node.id in names:
                return ca.SX(names[node.id])
            if node.id in CONSTANTS:
                return ca.SX(CONSTANTS[node.id])
            raise unknown(node.id)
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name):
            key = f"{node.value.id}.{node.attr}"
            if key in names:
                return ca.SX(names[key])
            raise unknown(key)
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](ev(node.operand))
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            fname = node.func.id
            if fname not in FUNCTIONS:
                raise ConfigError(f"{where}: function {fname!r} in {text!r} is not allowed; "
                                  f"allowed functions {sorted(FUNCTIONS)}")
            fn, arity = FUNCTIONS[fname]
            if node.keywords or len(node.args) != arity:
                raise ConfigError(f"{where}: {fname}() takes {arity} positional "
                                  f"argument(s) in {text!r}")
            return fn(*[ev(a) for a in node.args])
        what = type(node).__name__
        raise ConfigError(f"{where}: {what} ({ast.get_source_segment(text.strip(), node)!r})"
                          f" is not allowed in an expression; allowed: {_grammar()}")

    try:
        return ev(tree.body)
    except RecursionError:
        raise ConfigError(f"{where}: expression nested too deeply") from None


def constant_value(where: str, v, names: Mapping[str, float]) -> float:
    """A bound: a number, or a text over constants only (e.g. ``"20 * deg"``)."""
    if isinstance(v, str):
        e = parse_expression(where, v, names)
        if not e.is_constant():
            raise ConfigError(f"{where}: {v!r} must be a constant")
        return float(ca.evalf(e))
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{where}: expected a number or a constant expression, got {v!r}")
    if math.isnan(v):
        raise ConfigError(f"{where}: NaN is not allowed")
    return float(v)


@dataclass(frozen=True)
class PathConstraintText:
    """One row lower <= expr <= upper of the path constraints (5)."""

    name: str
    expr: str
    lower: float = -math.inf
    upper: float = math.inf


@dataclass(frozen=True)
class Expressions:
    """The cost and constraint terms of a problem file, as text (picklable, so they
    travel with :class:`~.settings.OCPSettings` wherever a problem goes).

    :meth:`functions` turns them into the functions of CasADi symbols that
    :class:`~.robust_ocp.RobustOCP` takes as ``mayer``, ``lagrange``,
    ``path_constraints`` and ``boundary_conditions``.
    """

    mayer: Optional[str] = None
    lagrange: Optional[str] = None
    path_constraints: tuple[PathConstraintText, ...] = ()
    #: (name, expr) pairs, each expr = 0
    boundary_conditions: tuple[tuple[str, str], ...] = ()

    def functions(self, model, where: str = "ocp") -> dict:
        """Keyword arguments of :class:`~.description.RobustProblem` (only the terms
        that are set); raise :class:`ConfigError` naming the field on any error."""
        sym = _Symbols(model, where)
        out = {}
        if self.mayer is not None:
            e = parse_expression(f"{where}.mayer", self.mayer, sym.boundary(mayer=True))
            out["mayer"] = sym.function("mayer", [sym.x0, sym.xf, sym.tf], [e])
        if self.lagrange is not None:
            e = parse_expression(f"{where}.lagrange", self.lagrange, sym.path())
            out["lagrange"] = sym.function("lagrange", [sym.x, sym.u, sym.p], [e])
        if self.path_constraints:
            rows = []
            for c in self.path_constraints:
                path = f"{where}.path_constraints.{c.name}.expr"
                e = parse_expression(path, c.expr, sym.path())
                if not ca.depends_on(e, ca.vertcat(sym.x, sym.u)):
                    raise ConfigError(f"{path}: {c.expr!r} depends on no state or control "
                                      f"(a path constraint bounds x(t), u(t))")
                rows.append(e)
            g = sym.function("g", [sym.x, sym.u, sym.p], [ca.vertcat(*rows)])
            out["path_constraints"] = (g, [c.lower for c in self.path_constraints],
                                       [c.upper for c in self.path_constraints])
        if self.boundary_conditions:
            rows = []
            for name, text in self.boundary_conditions:
                path = f"{where}.boundary_conditions.{name}"
                e = parse_expression(path, text, sym.boundary(mayer=False))
                if not ca.depends_on(e, ca.vertcat(sym.x0, sym.xf)):
                    raise ConfigError(f"{path}: {text!r} depends on no initial.<state> or "
                                      f"final.<state>")
                rows.append(e)
            out["boundary_conditions"] = sym.function(
                "psi", [sym.x0, sym.xf, sym.p], [ca.vertcat(*rows)])
        return out


class _Symbols:
    """The symbols of a model's names, for parsing."""

    def __init__(self, model, where: str):
        for n in (*model.state_names, *model.control_names, *model.parameter_names):
            if n in RESERVED:
                raise ConfigError(f"{where}: the model's variable {n!r} has a reserved name "
                                  f"(reserved in expressions: {list(RESERVED)})")
        self.model = model
        self.x = ca.SX.sym("x", model.nx)
        self.u = ca.SX.sym("u", model.nu)
        self.p = ca.SX.sym("p", model.np)
        self.x0 = ca.SX.sym("x0", model.nx)
        self.xf = ca.SX.sym("xf", model.nx)
        self.tf = ca.SX.sym("tf")

    def _common(self) -> dict:
        m = self.model
        out = {k: float(v) for k, v in m.constants.items() if k not in RESERVED}
        out.update({n: self.p[j] for j, n in enumerate(m.parameter_names)})
        return out

    def path(self) -> dict:
        m = self.model
        out = self._common()
        out.update({n: self.x[i] for i, n in enumerate(m.state_names)})
        out.update({n: self.u[i] for i, n in enumerate(m.control_names)})
        return out

    def boundary(self, mayer: bool) -> dict:
        out = self._common()
        if mayer:     # J(x(t0), x(tf), tf): no parameters
            for n in self.model.parameter_names:
                out.pop(n, None)
            out["tf"] = self.tf
        for i, n in enumerate(self.model.state_names):
            out[f"initial.{n}"] = self.x0[i]
            out[f"final.{n}"] = self.xf[i]
        return out

    @staticmethod
    def function(name, args, outs) -> ca.Function:
        return ca.Function(name, args, outs)


def constant_names(model) -> dict:
    """The numbers a bound may use: the model's constants (not the uncertain ones)."""
    return {k: float(v) for k, v in model.constants.items()
            if k not in model.parameter_names and k not in RESERVED}
