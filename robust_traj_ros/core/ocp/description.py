"""The robust OCP of one case as mathematics, apart from any transcription.

:class:`RobustProblem` says *what* is optimized, in continuous time (spec sections 1-3, 5):

    min   J(x(t0), x(tf), tf) + int_t0^tf l(x, u; p0) dt
              + int_t0^tf sum_ij w_ij S_ij(t)^2 dt                                     (1)
    s.t.  xdot = f(x, u; p0)                                                          (2)
          Sdot = f_x S + f_p                    (case 1, open loop)                   (3)
          Sdot = (f_x + f_u K) S + f_p          (cases 2, 3, closed loop)         (9), (10)
          S(t0) = 0, fixed initial and final states, psi(x(t0), x(tf); p0) = 0        (4)
          x_lb <= x <= x_ub,  u_lb <= u <= u_ub,  r_lb <= du/dt <= r_ub,
          g_lb <= g(x, u; p0) <= g_ub                                                 (5)
          K_lb <= K <= K_ub, K_ij = 0 for the states j without feedback         (11), (30)
          u_p = u + K S (p - p0) within the control bounds and rate limits, and
                g_lb <= g(x, u_p; p) <= g_ub for the rows of g that involve u or p,
                at the worst-case p (case 3; case 2 with ``bounded_updates``)  (13)-(15)
          f_i(x(tf), u(tf); p0) = 0 for the states the controls act on directly
                (``terminal_trim``, cases 0, 1, 3: the plan ends on a trim)

with J = tf by default (27), no Lagrange term l, path constraints g or boundary
conditions psi unless given, the controls and gains piecewise linear between the nodes
of a uniform grid of N intervals. It gives the numbers (bounds, boundary conditions,
scales, worst-case offsets) and the symbolic pieces (right-hand sides, integrands,
updated controls) as functions of CasADi symbols; a transcription
(:mod:`.transcription`) turns them into collocation defects and quadratures, and
:mod:`.nlp` assembles the NLP.

The problem's own functions (``mayer``, ``lagrange``, ``path_constraints``,
``boundary_conditions``; docs/api.md) are checked here once, on fresh symbols: shape,
type and that they depend on their arguments only; every misuse raises
:class:`~robust_traj_ros.core.checks.ConfigError` naming the function and what was
expected.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Callable, Optional, Sequence, Union

import casadi as ca
import numpy as np

from robust_traj_ros.core.checks import ConfigError, bounds_problem
from robust_traj_ros.core.model.model import NONFINITE_HINT, Model, nonfinite_constant
from robust_traj_ros.core.ocp.case import Case, case_of
from robust_traj_ros.core.ocp.settings import OCPSettings

#: Mayer term J(x(t0), x(tf), tf) of cost (1): a scalar expression of CasADi symbols
MayerFn = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]
#: Lagrange term l(x, u, p) of cost (1), integrated over [t0, tf] at p = p0: a scalar
LagrangeFn = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]
#: path constraints g(x, u, p) of (5): a column vector expression
PathFn = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]
#: boundary conditions psi(x(t0), x(tf), p) = 0 of (4): a column vector expression
BoundaryFn = Callable[[ca.SX, ca.SX, ca.SX], ca.SX]


def minimum_time(x0: ca.SX, xf: ca.SX, tf: ca.SX) -> ca.SX:
    """The article's Mayer term (27): J = tf."""
    return tf


@dataclass(frozen=True)
class PathConstraints:
    """lower <= g(x, u, p) <= upper, imposed at every node (5) with p = p0, and for the
    rows of g that involve u or p also at the worst-case p, on the updated controls
    (14), (15).

    ``g``: a function of CasADi SX symbols x (nx x 1), u (nu x 1), p (np x 1) returning
    a column vector of n rows; ``lower``, ``upper``: n numbers or one for every row,
    -inf / inf for a one-sided row (lower == upper: an equality)."""

    g: PathFn
    lower: Union[float, Sequence[float], np.ndarray]
    upper: Union[float, Sequence[float], np.ndarray]


@dataclass(frozen=True)
class Scales:
    """Typical magnitudes of the decision variables (physical = scale * scaled)."""

    tf: float
    x: np.ndarray        # (nx,) the states' configured scales
    u: np.ndarray        # (nu,) the controls' configured scales
    S: np.ndarray        # (nx, np): S_ij * half-width of p_j ~ 0.1 x scale_i
    K: float             # the larger gain bound


# ------------------------------------------------- checks of the problem's functions
def _as_sx(sig: str, out) -> ca.SX:
    """A function's result as SX (numbers and lists of scalars accepted)."""
    if isinstance(out, ca.SX):
        return out
    if isinstance(out, ca.MX):
        raise ConfigError(f"{sig}: returned an MX expression; it is called with SX "
                          f"symbols and must build its result from them (SX)")
    if isinstance(out, (list, tuple)) or (isinstance(out, np.ndarray) and out.dtype == object
                                          and out.ndim == 1):
        return ca.vertcat(*[_as_sx(sig, o) for o in out]) if len(out) else ca.SX(0, 1)
    if isinstance(out, (bool, np.bool_)):
        raise ConfigError(f"{sig}: returned a bool; expected a CasADi SX expression")
    if isinstance(out, (int, float, np.integer, np.floating, ca.DM, np.ndarray)):
        try:
            return ca.SX(ca.DM(out))
        except (NotImplementedError, RuntimeError, TypeError, ValueError):
            pass
    raise ConfigError(f"{sig}: returned {type(out).__name__}; expected a CasADi SX "
                      f"expression of its arguments")


def _evaluate(sig: str, fn, args: Sequence[ca.SX]) -> ca.SX:
    """``fn(*args)`` on fresh symbols, as SX that depends on ``args`` only."""
    if not callable(fn):
        raise ConfigError(f"{sig}: expected a function of CasADi symbols, got "
                          f"{type(fn).__name__}")
    try:
        out = fn(*args)
    except ConfigError:
        raise
    except Exception as e:  # noqa: BLE001 - any failure of user code is reported as such
        msg = str(e).strip().splitlines()
        raise ConfigError(f"{sig}: calling it with CasADi SX symbols failed "
                          f"({type(e).__name__}: {msg[-1][:300] if msg else ''}); build the "
                          f"result from the arguments with CasADi operations (ca.sin, "
                          f"ca.vertcat, ...)") from e
    out = _as_sx(sig, out)
    for i in range(out.numel()):
        e = out.nz[i]
        if e.is_constant() and not np.isfinite(float(ca.evalf(e))):
            raise ConfigError(f"{sig}: entry {i} is the constant {float(ca.evalf(e))}; use "
                              f"CasADi operations on the symbols (ca.sqrt, ca.fabs), not math "
                              f"or numpy scalars, which turn a symbol into nan")
        bad = nonfinite_constant(e)
        if bad is not None:
            raise ConfigError(f"{sig}: entry {i} has the constant {bad} in it; every "
                              f"constant of it must be finite ({NONFINITE_HINT})")
    allowed = ca.vertcat(*args)
    free = [str(v) for v in ca.symvar(out) if not ca.depends_on(v, allowed)]
    if free:
        raise ConfigError(f"{sig}: depends on symbols {free} that are not its arguments; "
                          f"build the result from the arguments only (not from symbols "
                          f"created elsewhere, such as those the model was built with)")
    return out


def _shape(e: ca.SX) -> str:
    return f"{e.shape[0]} x {e.shape[1]}"


def _scalar(sig: str, e: ca.SX, what: str) -> ca.SX:
    if e.shape != (1, 1):
        raise ConfigError(f"{sig}: expected a scalar (1 x 1) expression, {what}; got "
                          f"{_shape(e)}")
    return e


def _column(sig: str, e: ca.SX) -> ca.SX:
    if e.shape[1] != 1 or e.shape[0] < 1:
        raise ConfigError(f"{sig}: expected a column vector (n x 1, n >= 1, e.g. "
                          f"ca.vertcat(...)), got {_shape(e)}")
    return e


def _row_bounds(what: str, v, n: int) -> np.ndarray:
    try:
        a = np.asarray(v)
        if a.dtype.kind not in "iuf":        # (not a string "1", nor a boolean)
            raise TypeError
        a = a.astype(float)
    except (TypeError, ValueError):
        raise ConfigError(f"{what}: expected one number or {n} numbers (one per row of "
                          f"g), got {v!r}") from None
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ConfigError(f"{what}: expected one number or {n} numbers (one per row of g), "
                          f"got shape {a.shape}")
    if np.isnan(a).any():
        raise ConfigError(f"{what}: NaN is not allowed (use -inf / inf for no bound)")
    return a


def row_bounds_problem(lower: float, upper: float) -> Optional[str]:
    """Why ``lower <= g_i <= upper`` is no row of the path constraints (5), in words naming
    the bound that is wrong; None if it is one. A row's bounds admit a finite value
    (:func:`~robust_traj_ros.core.checks.bounds_problem`) and one of them is finite (a row
    without a bound constrains nothing). Problem files (``ocp.path_constraints.<name>``)
    and :class:`PathConstraints` share this rule."""
    problem = bounds_problem(lower, upper)
    if problem is not None:
        return problem
    if np.isinf(lower) and np.isinf(upper):
        return (f"has no finite bound (lower {lower}, upper {upper}); give a finite lower or "
                f"upper bound, or both")
    return None


def _short(text: str, n: int = 60) -> str:
    return text if len(text) <= n else text[:n - 3] + "..."


@dataclass(frozen=True)
class CheckedPath:
    """Path constraints after their checks: g as a CasADi function (x, u, p) -> g."""

    fn: ca.Function
    lower: np.ndarray
    upper: np.ndarray
    #: rows of g that depend on u or p: imposed at the worst-case p on the updated controls
    #: too (a row in x alone is the same there)
    worst_rows: np.ndarray
    #: what an error calls each row: ``ocp.path_constraints.<name>`` for a row of a
    #: problem file, ``path_constraints: row i (g[i] = <its expression>)`` otherwise
    labels: tuple = ()

    @property
    def n(self) -> int:
        return len(self.lower)


class RobustProblem:
    """The sensitivity-augmented OCP of one case: model, settings, case and the
    problem's functions (Mayer and Lagrange terms, path constraints, boundary
    conditions; each given here replaces the one of ``settings.expressions``).

    >>> prob = RobustProblem(model, settings, Case.PREDICTED)
    >>> prob.worst_case_deltas()         # where (14), (15) are imposed
    """

    def __init__(self, model: Model, settings: OCPSettings, case: Case | int,
                 mayer: Optional[MayerFn] = None, lagrange: Optional[LagrangeFn] = None,
                 path_constraints: Optional[PathConstraints | tuple] = None,
                 boundary_conditions: Optional[BoundaryFn] = None):
        self.model = model
        self.settings = settings
        self.case = case_of(case)
        given = settings.expressions.functions(model) if settings.expressions else {}
        #: the terms taken from ``settings.expressions`` (a problem file's text): their
        #: errors name the file's field and text
        self.from_text = frozenset(k for k, v in (
            ("mayer", mayer), ("lagrange", lagrange), ("path_constraints", path_constraints),
            ("boundary_conditions", boundary_conditions)) if v is None and k in given)
        mayer = mayer if mayer is not None else given.get("mayer")
        self.mayer = mayer or minimum_time
        if mayer is not None:
            self._check_mayer(mayer)
        self.N = settings.nodes
        w = settings.weights if settings.weights is not None else np.zeros((model.nx, model.np))
        #: w_ij of cost (1), state i, parameter j (per unit of S_ij^2)
        self.weights = self._weights(w, "ocp.weights")
        #: wf_ij of the terminal penalty, or None
        self.terminal_weights = None if settings.terminal_weights is None else \
            self._weights(settings.terminal_weights, "ocp.terminal_weights")
        #: the states the gains may use (``feedback_states``), a boolean mask
        self.feedback = self._feedback_mask()
        lagrange = lagrange if lagrange is not None else given.get("lagrange")
        #: l(x, u, p) of cost (1) as a CasADi function, or None
        self.lagrange = None if lagrange is None else self._check_lagrange(lagrange)
        path = path_constraints if path_constraints is not None else \
            given.get("path_constraints")
        #: the path constraints (5) after their checks, or None
        self.path = None if path is None else self._check_path(path)
        bc = boundary_conditions if boundary_conditions is not None else \
            given.get("boundary_conditions")
        #: psi(x0, xf, p) of (4) as a CasADi function, or None
        self.boundary = None if bc is None else self._check_boundary(bc)

    # ------------------------------------------------- the problem's functions
    def _syms(self):
        m = self.model
        return ca.SX.sym("x", m.nx), ca.SX.sym("u", m.nu), ca.SX.sym("p", m.np)

    def _check_mayer(self, mayer) -> None:
        m = self.model
        args = [ca.SX.sym("x0", m.nx), ca.SX.sym("xf", m.nx), ca.SX.sym("tf")]
        _scalar("mayer(x0, xf, tf)", _evaluate("mayer(x0, xf, tf)", mayer, args),
                "the Mayer term J of cost (1), e.g. tf or -xf[0]")

    def _check_lagrange(self, lagrange) -> ca.Function:
        sig = "lagrange(x, u, p)"
        args = self._syms()
        e = _scalar(sig, _evaluate(sig, lagrange, args),
                    "the integrand l of cost (1), e.g. u[0]**2")
        return ca.Function("lagrange", list(args), [e], ["x", "u", "p"], ["l"])

    def _check_path(self, path) -> CheckedPath:
        if isinstance(path, PathConstraints):
            g, lower, upper = path.g, path.lower, path.upper
        elif isinstance(path, (tuple, list)) and len(path) == 3:
            g, lower, upper = path
        else:
            raise ConfigError(f"path_constraints: expected (g, lower, upper) or a "
                              f"PathConstraints, got {type(path).__name__}")
        sig = "path_constraints: g(x, u, p)"
        x, u, p = self._syms()
        e = _column(sig, _evaluate(sig, g, [x, u, p]))
        n = e.shape[0]
        lo = _row_bounds("path_constraints: lower", lower, n)
        hi = _row_bounds("path_constraints: upper", upper, n)
        labels = self._path_labels(e, x, u, p)
        for i in range(n):
            problem = row_bounds_problem(lo[i], hi[i])
            if problem is not None:
                raise ConfigError(f"{labels[i]}: {problem}")
            if not ca.depends_on(e[i], ca.vertcat(x, u)):
                raise ConfigError(f"{sig}: row {i} depends on neither x nor u (a path "
                                  f"constraint bounds the trajectory x(t), u(t))")
        up = ca.vertcat(u, p)
        worst_rows = np.array([i for i in range(n) if ca.depends_on(e[i], up)], dtype=int)
        fn = ca.Function("g", [x, u, p], [e], ["x", "u", "p"], ["g"])
        return CheckedPath(fn, lo, hi, worst_rows, tuple(labels))

    def _path_labels(self, e: ca.SX, x, u, p) -> list[str]:
        """What an error calls each row of g (:attr:`CheckedPath.labels`)."""
        ex = self.settings.expressions
        if "path_constraints" in self.from_text and len(ex.path_constraints) == e.shape[0]:
            return [f"ocp.path_constraints.{c.name}" for c in ex.path_constraints]
        m = self.model
        names = ca.vertcat(*[ca.SX.sym(n) for n in (*m.state_names, *m.control_names,
                                                     *m.parameter_names)])
        named = ca.substitute(e, ca.vertcat(x, u, p), names)
        return [f"path_constraints: row {i} (g[{i}] = {_short(str(named[i]))})"
                for i in range(e.shape[0])]

    def _check_boundary(self, bc) -> ca.Function:
        m = self.model
        sig = "boundary_conditions(x0, xf, p)"
        args = [ca.SX.sym("x0", m.nx), ca.SX.sym("xf", m.nx), ca.SX.sym("p", m.np)]
        e = _column(sig, _evaluate(sig, bc, args))
        for i in range(e.shape[0]):
            if not ca.depends_on(e[i], ca.vertcat(args[0], args[1])):
                raise ConfigError(f"{sig}: row {i} depends on neither x0 nor xf")
        return ca.Function("psi", args, [e], ["x0", "xf", "p"], ["psi"])

    def mayer_term(self, x0, xf, tf) -> ca.SX:
        """J(x(t0), x(tf), tf) of cost (1), the given function's value as SX."""
        return _as_sx("mayer(x0, xf, tf)", self.mayer(x0, xf, tf))

    def terms(self) -> dict:
        """The problem's functions as keyword arguments of this class (the same problem
        for another case or model, with settings of the same ``expressions``): those
        given to it; a term of ``settings.expressions`` is None, so that the other
        problem takes it from there too (and its errors name the file's field)."""
        out = {"mayer": self.mayer, "lagrange": self.lagrange,
               "boundary_conditions": self.boundary}
        if self.path is not None:
            out["path_constraints"] = PathConstraints(self.path.fn, self.path.lower,
                                                      self.path.upper)
        for k in self.from_text:
            out[k] = None
        return out

    def start_terms(self) -> list[tuple]:
        """The functions that the start check (:func:`~.guess.checked_default_guess`)
        evaluates, as (labels of their rows, function, where: ``"nodes"`` for f(x, u, p) at
        every node, ``"ends_tf"`` for J(x(t0), x(tf), tf), ``"ends_p"`` for psi(x(t0),
        x(tf), p)): the dynamics, then the problem's terms, each label naming the field (and
        text) of a problem file or the function of this class."""
        m, ex = self.model, self.settings.expressions
        text = self.from_text
        out = [([f"model: the dynamics d{n}/dt" for n in m.state_names], m.f, "nodes")]
        if self.mayer is not minimum_time:
            x0, xf, tf = ca.SX.sym("x0", m.nx), ca.SX.sym("xf", m.nx), ca.SX.sym("tf")
            fn = ca.Function("mayer", [x0, xf, tf], [self.mayer_term(x0, xf, tf)])
            out.append(([f"ocp.mayer: {ex.mayer!r}" if "mayer" in text
                         else "mayer(x0, xf, tf)"], fn, "ends_tf"))
        if self.boundary is not None:
            n = self.boundary.size1_out(0)
            labels = ([f"ocp.boundary_conditions.{name}: {t!r}"
                       for name, t in ex.boundary_conditions]
                      if "boundary_conditions" in text else
                      [f"boundary_conditions(x0, xf, p): row {i}" for i in range(n)])
            out.append((labels, self.boundary, "ends_p"))
        if self.lagrange is not None:
            out.append(([f"ocp.lagrange: {ex.lagrange!r}" if "lagrange" in text
                         else "lagrange(x, u, p)"], self.lagrange, "nodes"))
        if self.path is not None:
            labels = ([f"ocp.path_constraints.{c.name}.expr: {c.expr!r}"
                       for c in ex.path_constraints] if "path_constraints" in text
                      else list(self.path.labels))
            out.append((labels, self.path.fn, "nodes"))
        return out

    def half_widths(self) -> np.ndarray:
        """(np,) the half-widths of the interval P."""
        return np.array([q.half_width for q in self.model.parameters])

    def _weights(self, w, where: str) -> np.ndarray:
        """(nx, np) weights per unit of S_ij^2, from the given ones in ``weight_units``."""
        m = self.model
        shape = (m.nx, m.np)
        try:
            a = np.asarray(w, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{where}: expected numbers, got {w!r}") from None
        if a.shape != shape:
            hint = ("; transposed? (rows are states, columns parameters)"
                    if a.shape == shape[::-1] else "")
            raise ConfigError(f"{where}: expected shape (nx, np) = {shape} (rows: states "
                              f"{m.state_names}, columns: parameters {m.parameter_names}), "
                              f"got {a.shape}{hint}")
        if self.settings.weight_units == "deviation":   # w_ij (S_ij hw_j)^2
            a = a * self.half_widths()[None, :] ** 2
        return a

    def _feedback_mask(self) -> np.ndarray:
        m = self.model
        fs = self.settings.feedback_states
        if fs is None:
            return np.ones(m.nx, dtype=bool)
        mask = np.zeros(m.nx, dtype=bool)
        for s in fs:
            if isinstance(s, str):
                if s not in m.state_names:
                    raise ConfigError(f"ocp.feedback_states: unknown state {s!r}; allowed "
                                      f"{m.state_names}")
                i = m.state_names.index(s)
            elif not 0 <= s < m.nx:
                raise ConfigError(f"ocp.feedback_states: state index {s} is outside "
                                  f"[0, {m.nx - 1}]")
            else:
                i = int(s)
            if mask[i]:          # (a name and an index of the same state, say)
                raise ConfigError(f"ocp.feedback_states: {list(fs)} names the state "
                                  f"{m.state_names[i]!r} twice")
            mask[i] = True
        return mask

    # ------------------------------------------------------------ the case's terms
    @property
    def has_update_constraints(self) -> bool:
        """(14), (15) are imposed: always in case 3; in case 2 with ``bounded_updates``
        (then they bound the feedback (8) for the predicted deviation S (p - p0))."""
        return self.case == Case.PREDICTED or (
            self.case == Case.CLOSED_LOOP and self.settings.bounded_updates)

    @property
    def has_terminal_trim(self) -> bool:
        """The plan ends on a trim (``terminal_trim``), except in case 2: its feedback (8)
        on the measured state needs rate headroom at the end that the trim's final ramp
        (the lift coefficient at its rate limit) takes away; flown with rate-limited
        actuators its x deviation then scatters from 0.1 to 6 m with the grid (N = 40..100,
        against 0.1 to 0.2 m without the trim end)."""
        return self.settings.terminal_trim and self.case != Case.CLOSED_LOOP

    def worst_case_deltas(self) -> np.ndarray:
        """Parameter offsets p - p0 at which (14), (15) are imposed, one per row: the
        bounds of P, or every vertex of the box (``worst_case: vertices``, the default
        for np > 1)."""
        m = self.model
        if (self.settings.worst_case or "vertices") == "vertices" and m.np > 1:
            corners = itertools.product(*[(q.lower, q.upper) for q in m.parameters])
            return np.array([np.array(c) - m.p0 for c in corners])
        return np.array([m.p_lb - m.p0, m.p_ub - m.p0])

    def rate_limited(self) -> np.ndarray:
        """Indices of the controls with a finite rate limit (Table 2)."""
        return np.flatnonzero(np.isfinite(self.model.rate_lb) | np.isfinite(self.model.rate_ub))

    # ------------------------------------------------------------------- gains
    def delay_nodes(self) -> int:
        """Nodes k = 0..d-1 whose gains are zero so that no update acts before
        ``update_delay``; node times are mapped with tf_guess (or tf_upper), which the
        robust cases stay within a fraction of a percent of."""
        if self.settings.update_delay <= 0:
            return 0
        tf_ref = self.settings.tf_guess or self.settings.tf_upper
        return min(self.N + 1, int(np.ceil(self.settings.update_delay / tf_ref * self.N)) + 1)

    def gain_blocks(self) -> int:
        """Number of gain variables K (nu x nx each): node k uses K[k // gain_hold]."""
        return self.N // self.settings.gain_hold + 1

    def gain_block(self, k: int) -> int:
        """The gain variable of node k."""
        return k // self.settings.gain_hold

    def expand_gains(self, K: np.ndarray) -> np.ndarray:
        """Block gains (gain_blocks, nu, nx) -> one per node (N + 1, nu, nx)."""
        return K[np.arange(self.N + 1) // self.settings.gain_hold]

    # ------------------------------------------------- bounds and boundary values
    def scales(self) -> Scales:
        m, st = self.model, self.settings
        xs = np.array([s.scale for s in m.states])
        dp = np.array([q.half_width for q in m.parameters])
        return Scales(tf=max(1.0, st.tf_upper / 2), x=xs,
                      u=np.array([c.scale for c in m.controls]),
                      S=np.outer(xs, 1.0 / dp) * 0.1,
                      K=max(abs(st.gain_lower), abs(st.gain_upper), 1e-3))

    def final_time_bounds(self) -> tuple[float, float]:
        return self.settings.tf_lower, self.settings.tf_upper

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(N + 1, nx) node bounds (5) with the fixed initial and final states (4)."""
        m, N = self.model, self.N
        lb, ub = np.tile(m.x_lb, (N + 1, 1)), np.tile(m.x_ub, (N + 1, 1))
        for i, s in enumerate(m.states):
            if s.initial is not None:
                lb[0, i] = ub[0, i] = s.initial
            if s.final is not None:
                lb[N, i] = ub[N, i] = s.final
        return lb, ub

    def control_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(N + 1, nu) node bounds (5); a ``fixed`` control is held (e.g. wings level)."""
        m, N = self.model, self.N
        lb, ub = np.tile(m.u_lb, (N + 1, 1)), np.tile(m.u_ub, (N + 1, 1))
        for j, c in enumerate(m.controls):
            if c.fixed is not None:
                lb[:, j] = ub[:, j] = c.fixed
        return lb, ub

    def sensitivity_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(N + 1, nx, np): free, except S(t0) = dx(t0)/dp = 0 ((3), (10))."""
        m, N = self.model, self.N
        lb = np.full((N + 1, m.nx, m.np), -np.inf)
        ub = np.full((N + 1, m.nx, m.np), np.inf)
        lb[0] = ub[0] = 0.0
        return lb, ub

    def gain_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(gain_blocks, nu, nx): the gain bounds (11)/(30); zero for the blocks with a
        node before ``update_delay`` (estimator-aware plan) and in the columns of the
        states without feedback (``feedback_states``)."""
        m, st = self.model, self.settings
        nb = self.gain_blocks()
        lb = np.full((nb, m.nu, m.nx), st.gain_lower)
        ub = np.full((nb, m.nu, m.nx), st.gain_upper)
        d = -(-self.delay_nodes() // st.gain_hold)   # blocks with a node < delay
        lb[:d] = ub[:d] = 0.0
        lb[:, :, ~self.feedback] = ub[:, :, ~self.feedback] = 0.0   # feedback_states
        return lb, ub

    # ---------------------------------------------- symbolic pieces (CasADi SX)
    @staticmethod
    def rhs(derivs: ca.Function, x, u, p, S=None, K=None, G=None):
        """(f, Sdot) at one point: the dynamics (2) and the sensitivity ODE, open loop (3)
        without gains, closed loop (9) with them; ``derivs`` is
        :meth:`Model.derivatives` (f_x, f_u, f_p by CasADi AD). Sdot is None without S.
        ``G``: the update gain du/dp of the flown predicted law (13) where it is not K S
        (see :attr:`flies_update_gain`); then Sdot = f_x S + f_u G + f_p."""
        f, fx, fu, fp = derivs(x, u, p)
        if S is None:
            return f, None
        if G is not None:
            return f, fx @ S + fu @ G + fp
        A = fx + fu @ K if K is not None else fx     # (9): f_x + f_u K_x
        return f, A @ S + fp

    @property
    def flies_update_gain(self) -> bool:
        """Case 3 flies (13) as u + G(t) (p - p0) with G(t) the piecewise-linear
        interpolant of the node products K_k S_k (:meth:`Plan.update_gain`): du/dp = G(t).
        At the nodes G = K S; at a transcription's interior points the sensitivity ODE
        then takes G (the mean of the neighbouring node products), not K(t) S(t), so that
        the collocated S is the sensitivity of the flown law."""
        return self.case == Case.PREDICTED

    def sensitivity_integrand(self) -> Callable[[ca.SX], ca.SX]:
        """S -> sum_ij w_ij S_ij^2, the integrand of cost (1)."""
        W = ca.DM(self.weights)
        return lambda S: ca.sum1(ca.sum2(W * S**2))

    def terminal_penalty(self, S_final: ca.SX):
        """sum_ij wf_ij S_ij(tf)^2 (robust terminal conditions; counted as sensitivity
        cost), or None without ``terminal_weights``."""
        if self.terminal_weights is None:
            return None
        Wf = ca.DM(self.terminal_weights)
        return ca.sum1(ca.sum2(Wf * S_final ** 2))

    @staticmethod
    def updated_control(u, K, S, dp):
        """The predicted update (13) at an offset dp = p - p0: u + K S dp."""
        return u + K @ S @ dp

    # ----------------------------------------------------------- numeric pieces
    @staticmethod
    def rates(d: tuple, S=None, K=None, G=None):
        """Numeric (f, Sdot) at one point, as :meth:`rhs` (Sdot None without S), from the
        model's derivatives there, d = (f, f_x, f_u, f_p) (:meth:`Model.derivatives_along`)."""
        f, fx, fu, fp = (np.asarray(v) for v in d)
        if S is None:
            return f.ravel(), None
        if G is not None:
            return f.ravel(), fx @ S + fu @ G + fp
        A = fx + (fu @ K if K is not None else 0)
        return f.ravel(), A @ S + fp

    def structure(self) -> tuple[list, list]:
        """What the NLP's expressions depend on (for the build cache's key), as
        (text parts, arrays): not the bounds, the initial state, p0, P or the scales,
        which enter as variable bounds or NLP parameters."""
        m, st = self.model, self.settings
        x0s, xfs, tfs = ca.SX.sym("x0", m.nx), ca.SX.sym("xf", m.nx), ca.SX.sym("tf")
        mayer = ca.Function("mayer", [x0s, xfs, tfs], [self.mayer_term(x0s, xfs, tfs)])
        text = [m.f.serialize(), mayer.serialize(),
                (self.N, int(self.case), st.gain_lower, st.gain_upper,
                 len(self.worst_case_deltas()), st.bounded_updates, st.gain_rate_limit,
                 st.gain_hold, st.gain_regularization, m.nx, m.nu, m.np, st.terminal_trim)]
        arrays = [self.weights, m.rate_lb, m.rate_ub, m.u_lb, m.u_ub,
                  [] if self.terminal_weights is None else self.terminal_weights]
        # the problem's own functions (only when given: the default key is unchanged)
        if self.lagrange is not None:
            text.append(("lagrange", self.lagrange.serialize()))
        if self.path is not None:       # its bounds are constraint bounds of the NLP
            text.append(("path", self.path.fn.serialize()))
            arrays += [self.path.lower, self.path.upper, self.path.worst_rows]
        if self.boundary is not None:
            text.append(("boundary", self.boundary.serialize()))
        return text, arrays
