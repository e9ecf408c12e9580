"""Assembly of the NLP from a :class:`~.description.RobustProblem` and a transcription.

Decision variables (:func:`declare_variables`, in this order): tf, the node states X_k
and controls U_k, the transcription's interior states, and by case the sensitivities
S_k = dx/dp (nx x np) with their interior points and the gains K_k = du/dx (nu x nx).

Constraint rows (:class:`NLPBuilder`, in this order):

1. per interval k: the transcription's defects of the dynamics (2), then of the
   sensitivity ODE (3) or (9); then the rate limits (Table 2) of the nominal controls,
   h r_lb <= U_{k+1} - U_k <= h r_ub (initial controls free);
2. the gain-rate limits |K_{k+1} - K_k| <= h kdot_max (``gain_rate_limit``);
3. per worst-case offset d (:meth:`RobustProblem.worst_case_deltas`): the updated
   controls (13) u_k + K_k S_k d within the control bounds at every node, then within
   the rate limits between nodes: (14), (15);
4. the problem's own constraints, when given: the path constraints (5)
   g_lb <= g(X_k, U_k, p0) <= g_ub at every node; per worst-case offset d, the rows of g
   that involve u or p on the updated controls, g(X_k, U_k + K_k S_k d, p0 + d), at every
   node (with (14), (15)); the boundary conditions (4) psi(X_0, X_N, p0) = 0.
5. ``terminal_trim`` (:attr:`RobustProblem.has_terminal_trim`): f_i(X_N, U_N; p0) = 0 for
   the states the controls act on directly
   (:func:`~robust_traj_ros.core.model.trim.trim_states`): the plan ends on a trim.

The zero-order NLP (``frozen``, :meth:`~.robust_ocp.RobustOCP.solve_zero_order`) takes S
and K as NLP parameters (:func:`declare_frozen`): it has no rows of the sensitivity ODE and
no gain-rate rows (with K held, their limit is a bound on tf), and (14), (15) become
numbers: the control bounds tightened by K S d (variable bounds) and the nominal rate rows
tightened by the worst-case change of K S d over each interval (NLP parameters).

Cost: the Mayer term (27) (or the given one) + the transcription's quadrature of the
Lagrange term l(x, u, p0) (when given) and of sum_ij w_ij S_ij^2 (1), (29) + the
terminal sensitivity penalty + rho int ||K||^2 dt (``gain_regularization``,
trapezoidal rule over the nodes in both transcriptions).

Bounds (5), (4), S(t0) = 0 and the gain bounds (11)/(30) are variable bounds. Every
row is divided by a scale (an entry of the row-scale table: the state, control, S or K
scale, or 1), and the variables are scaled; p0, the worst-case offsets, the variable
scales and the row scales are NLP parameters, so one built NLP serves every problem of
the same structure (:mod:`.cache`). All symbols are SX.

Controls and gains are piecewise linear in both transcriptions, so the bounds and rate
limits at the nodes hold at every instant of the interpolated *nominal* controls. The
updated controls of (13) are constrained at the nodes (as in the article); with the
update gain G = K S interpolated linearly (:meth:`Plan.update_gain`) they hold between
the nodes too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core.model.trim import trim_states
from robust_traj_ros.core.ocp.description import RobustProblem, Scales
from robust_traj_ros.core.ocp.transcription import Point, Transcription
from robust_traj_ros.core.ocp.variables import Variables, reshape_rows


def declare_variables(problem: RobustProblem, transcription: Transcription,
                      frozen: bool = False) -> Variables:
    """The decision variables with their bounds and scales (numbers only); ``frozen``:
    without S and K, which the zero-order NLP takes as parameters (:func:`declare_frozen`)."""
    m, N, case = problem.model, problem.N, problem.case
    nx, nu, npar = m.nx, m.nu, m.np
    sc = problem.scales()
    V = Variables()
    V.add("tf", (1,), *problem.final_time_bounds(), sc.tf)
    V.add("x", (N + 1, nx), *problem.state_bounds(), sc.x)
    V.add("u", (N + 1, nu), *problem.control_bounds(), sc.u)
    if transcription.has_midpoints:
        V.add("x_mid", (N, nx), np.tile(m.x_lb, (N, 1)), np.tile(m.x_ub, (N, 1)), sc.x)
    if case.has_sensitivity and not frozen:
        V.add("S", (N + 1, nx, npar), *problem.sensitivity_bounds(), sc.S)
        if transcription.has_midpoints:
            V.add("S_mid", (N, nx, npar), -np.inf, np.inf, sc.S)
    if case.has_gains and not frozen:
        V.add("K", (problem.gain_blocks(), nu, nx), *problem.gain_bounds(), sc.K)
    return V


def declare_frozen(problem: RobustProblem, transcription: Transcription) -> Variables:
    """The blocks that the zero-order NLP takes as NLP parameters instead of variables
    (physical values, unscaled): S (with ``S_mid``) and K, laid out as in
    :func:`declare_variables`, and with (14), (15) the back-offs of the rate limits per
    interval, max(0, max_d (G_{k+1} - G_k) d) above and max(0, -min_d ...) below for the
    update gain G = K S (the rate rows of the updated controls folded into the nominal
    ones; the control bounds of the updated controls are variable bounds,
    :meth:`~.robust_ocp.RobustOCP.solve_zero_order`)."""
    m, N, case = problem.model, problem.N, problem.case
    F = Variables()
    if case.has_sensitivity:
        F.add("S", (N + 1, m.nx, m.np), -np.inf, np.inf, 1.0)
        if transcription.has_midpoints:
            F.add("S_mid", (N, m.nx, m.np), -np.inf, np.inf, 1.0)
    if case.has_gains:
        F.add("K", (problem.gain_blocks(), m.nu, m.nx), -np.inf, np.inf, 1.0)
    if problem.has_update_constraints:
        nr = problem.rate_limited().size
        F.add("rate_backoff_hi", (N, nr), 0.0, np.inf, 1.0)
        F.add("rate_backoff_lo", (N, nr), 0.0, np.inf, 1.0)
    return F


class RowScales:
    """Indices into the row-scale table [x scales, u scales, S scales (row-major),
    K scale, 1]: each constraint row is divided by one entry."""

    def __init__(self, nx: int, nu: int, npar: int):
        self.x = np.arange(nx)
        self.u = nx + np.arange(nu)
        self.S = nx + nu + np.arange(nx * npar).reshape(nx, npar)
        self.K = nx + nu + nx * npar
        self.one = self.K + 1

    @staticmethod
    def table(sc: Scales) -> np.ndarray:
        return np.concatenate([sc.x, sc.u, np.ravel(sc.S), [sc.K], [1.0]])


class Rows:
    """Constraint rows lo <= g <= hi with the row-scale index of each row."""

    def __init__(self):
        self.g, self.lo, self.hi, self.scale = [], [], [], []

    def add(self, expr: ca.SX, lo, hi, scale) -> None:
        """lo <= vec(expr) <= hi; ``lo``, ``hi`` and the scale index broadcast to the
        shape of ``expr`` (a vector broadcasts along the rows)."""
        shape = expr.shape

        def col(a, dtype=float):
            a = np.asarray(a, dtype)
            return np.broadcast_to(a.reshape(np.shape(a) if np.ndim(a) != 1 else (-1, 1)),
                                   shape).ravel(order="F")
        self.g.append(ca.vec(expr))
        self.scale.append(col(scale, int))
        self.lo.append(col(lo))
        self.hi.append(col(hi))


@dataclass
class NLPGraph:
    """The NLP's expressions, its constraint bounds before row scaling, the row-scale
    index of each row, and the cost terms as a function (z, p) -> (Mayer, sensitivity,
    gain regularization[, Lagrange term when the problem has one]). Parameters p: [p0,
    worst-case offsets (row-major), variable scales, row scales, the zero-order NLP's
    frozen blocks (:func:`declare_frozen`; none otherwise)]."""

    nlp: dict
    lbg: np.ndarray
    ubg: np.ndarray
    gidx: np.ndarray
    terms: ca.Function


class NLPBuilder:
    """Builds the :class:`NLPGraph` of a problem, transcription and variable layout."""

    def __init__(self, problem: RobustProblem, transcription: Transcription,
                 variables: Variables, n_deltas: int, frozen: Optional[Variables] = None):
        self.problem, self.tr, self.V = problem, transcription, variables
        #: the zero-order NLP's parameter blocks S, K (:func:`declare_frozen`), or None
        self.F = frozen
        self.Pf = ca.SX.sym("frozen", frozen.size) if frozen is not None else ca.SX(0, 1)
        m = problem.model
        self.nx, self.nu, self.npar = m.nx, m.nu, m.np
        self.R = RowScales(m.nx, m.nu, m.np)
        self.rows = Rows()
        self.z = ca.vertcat(*variables.syms)
        self.Pz = ca.SX.sym("zscale", variables.size)
        self.zp = self.z * self.Pz                           # physical values
        self.Pp = ca.SX.sym("params", m.np * (1 + n_deltas))   # [p0, worst-case offsets]
        self.p0 = self.Pp[:m.np]
        self.deltas = [self.Pp[m.np * (1 + i):m.np * (2 + i)] for i in range(n_deltas)]
        self.tf = variables.block(self.zp, "tf")[0]
        self.h = self.tf / problem.N
        self.derivs = m.derivatives()
        self.ridx = problem.rate_limited()

    def build(self) -> NLPGraph:
        nodes = self.nodes()
        interior = self.interior_points(nodes)
        self.collocation(nodes, interior)
        self.gain_rate_limits(nodes)
        self.worst_case_updates(nodes)
        self.path_constraints(nodes)
        self.boundary_conditions(nodes)
        self.terminal_trim(nodes[-1])
        J, mayer, sens, reg, lag = self.cost(nodes, interior)
        gidx = np.concatenate(self.rows.scale)
        Pg = ca.SX.sym("gscale", len(gidx))
        P = ca.vertcat(self.Pp, self.Pz, Pg, self.Pf)
        nlp = {"x": self.z, "p": P, "f": J, "g": ca.vertcat(*self.rows.g) / Pg}
        outs = [mayer, sens, reg] + ([lag] if self.problem.lagrange is not None else [])
        terms = ca.Function("terms", [self.z, P], outs)
        return NLPGraph(nlp, np.concatenate(self.rows.lo), np.concatenate(self.rows.hi),
                        gidx, terms)

    # ------------------------------------------------------------------ points
    def _row(self, name: str, k: int, width: int) -> ca.SX:
        frozen = self.F is not None and name in self.F.slices
        block = self.F.block(self.Pf, name) if frozen else self.V.block(self.zp, name)
        return block[k * width:(k + 1) * width]

    def _S(self, name: str, k: int) -> ca.SX:
        return reshape_rows(self._row(name, k, self.nx * self.npar), self.nx, self.npar)

    def rhs(self, x, u, S=None, K=None, G=None):
        """(f, Sdot) at the nominal parameter p0: (2) and (3) or (9); ``G`` (an interior
        point's update gain) counts for case 3 only (:attr:`RobustProblem.flies_update_gain`)."""
        G = G if self.problem.flies_update_gain else None
        return self.problem.rhs(self.derivs, x, u, self.p0, S, K, G)

    def nodes(self) -> list[Point]:
        """The N + 1 grid nodes; node k uses gain block k // gain_hold."""
        pb, case = self.problem, self.problem.case
        out = []
        for k in range(pb.N + 1):
            x, u = self._row("x", k, self.nx), self._row("u", k, self.nu)
            S = self._S("S", k) if case.has_sensitivity else None
            K = reshape_rows(self._row("K", pb.gain_block(k), self.nu * self.nx), self.nu,
                             self.nx) if case.has_gains else None
            out.append(Point(x, u, S, K, *self.rhs(x, u, S, K)))
        return out

    def interior_points(self, nodes: list[Point]) -> list[list[Point]]:
        """The transcription's interior points of each interval."""
        mid, sens = self.tr.has_midpoints, self.problem.case.has_sensitivity
        return [self.tr.interior(
            nodes[k], nodes[k + 1], self._row("x_mid", k, self.nx) if mid else None,
            self._S("S_mid", k) if (mid and sens) else None, self.rhs)
            for k in range(self.problem.N)]

    # ------------------------------------------------------------- constraints
    def collocation(self, nodes: list[Point], interior: list[list[Point]]) -> None:
        """Per interval: the defects of (2), of (3)/(9), and the nominal rate limits."""
        R, rows, h = self.R, self.rows, self.h
        for k in range(self.problem.N):
            a, b, mids = nodes[k], nodes[k + 1], interior[k]
            for e in self.tr.defects(h, a.x, b.x, a.f, b.f, [(p.x, p.f) for p in mids]):
                rows.add(e, 0, 0, R.x)
            if a.S is not None and self.F is None:    # (frozen S: a parameter)
                for e in self.tr.defects(h, a.S, b.S, a.Sdot, b.Sdot,
                                         [(p.S, p.Sdot) for p in mids]):
                    rows.add(e, 0, 0, R.S)
            self.rate_limit(b.u - a.u, k)

    def rate_limit(self, du: ca.SX, k: Optional[int] = None) -> None:
        """h r_lb <= du <= h r_ub for the rate-limited controls (two one-sided rows,
        linear for a fixed tf); in the zero-order NLP the nominal rows of interval ``k``
        carry the worst-case back-offs (:func:`declare_frozen`)."""
        if not self.ridx.size:
            return
        m, ridx = self.problem.model, self.ridx
        dv = du[ridx.tolist()]
        hi = lo = 0
        if k is not None and self.F is not None and "rate_backoff_hi" in self.F.slices:
            hi = self._row("rate_backoff_hi", k, ridx.size)
            lo = self._row("rate_backoff_lo", k, ridx.size)
        # a one-sided limit (the other side infinite): that side's row stays, unbounded
        # (h * inf in a row would be an Inf that stops IPOPT at its first evaluation)
        r_ub, r_lb = m.rate_ub[ridx], m.rate_lb[ridx]
        up, down = np.isfinite(r_ub), np.isfinite(r_lb)
        self.rows.add(dv - self.h * ca.DM(np.where(up, r_ub, 0.0)) + hi, -np.inf,
                      0 if up.all() else np.where(up, 0.0, np.inf), self.R.u[ridx])
        self.rows.add(dv - self.h * ca.DM(np.where(down, r_lb, 0.0)) - lo,
                      0 if down.all() else np.where(down, 0.0, -np.inf), np.inf, self.R.u[ridx])

    def gain_rate_limits(self, nodes: list[Point]) -> None:
        """|K_{k+1} - K_k| <= kdot_max h element-wise (real actuators cannot follow gains
        that switch between their bounds from node to node); none inside a gain block."""
        pb = self.problem
        kr = pb.settings.gain_rate_limit
        if not pb.case.has_gains or kr is None or self.F is not None:
            return
        for k in range(pb.N):
            if (k + 1) % pb.settings.gain_hold:   # same block: dK = 0
                continue
            dK = nodes[k + 1].K - nodes[k].K
            self.rows.add(dK - self.h * kr, -np.inf, 0, self.R.K)
            self.rows.add(dK + self.h * kr, 0, np.inf, self.R.K)

    def worst_case_updates(self, nodes: list[Point]) -> None:
        """(14), (15): the updated controls (13) at each worst-case offset within the
        control bounds at every node and within the rate limits between nodes."""
        pb = self.problem
        if not pb.has_update_constraints or self.F is not None:   # zero order: folded in
            return
        m = pb.model
        for d in self.deltas:
            up = [pb.updated_control(n.u, n.K, n.S, d) for n in nodes]
            for k in range(pb.N + 1):
                self.rows.add(up[k], m.u_lb, m.u_ub, self.R.u)
            for k in range(pb.N):
                self.rate_limit(up[k + 1] - up[k])

    def path_constraints(self, nodes: list[Point]) -> None:
        """(5): g_lb <= g(x, u, p0) <= g_ub at every node; with (14), (15), the rows of
        g that involve u or p also on the updated controls (13) at each worst-case offset,
        g(x, u + K S d, p0 + d) (the nominal state, the updated control, the worst-case
        parameter)."""
        pb, path = self.problem, self.problem.path
        if path is None:
            return
        one = self.R.one
        for n in nodes:
            self.rows.add(path.fn(n.x, n.u, self.p0), path.lower, path.upper, one)
        if not (pb.has_update_constraints and path.worst_rows.size):
            return
        rows = path.worst_rows.tolist()
        lo, hi = path.lower[path.worst_rows], path.upper[path.worst_rows]
        for d in self.deltas:
            for n in nodes:
                up = pb.updated_control(n.u, n.K, n.S, d)
                self.rows.add(path.fn(n.x, up, self.p0 + d)[rows], lo, hi, one)

    def boundary_conditions(self, nodes: list[Point]) -> None:
        """(4): psi(x(t0), x(tf), p0) = 0 (on the nominal trajectory; S(t0) = 0)."""
        bc = self.problem.boundary
        if bc is not None:
            self.rows.add(bc(nodes[0].x, nodes[-1].x, self.p0), 0, 0, self.R.one)

    def terminal_trim(self, final: Point) -> None:
        """The final node on a trim: the rates of the states the controls act on directly
        are zero at p0 (``terminal_trim``; one row per such state, in its scale)."""
        if not self.problem.has_terminal_trim:
            return
        acted = trim_states(self.problem.model)
        if acted:
            self.rows.add(final.f[acted], 0, 0, self.R.x[acted])

    # -------------------------------------------------------------------- cost
    def cost(self, nodes: list[Point], interior: list[list[Point]]):
        """(J, Mayer, sensitivity cost, gain regularization, Lagrange term) of cost (1)
        (the Lagrange term 0 without one)."""
        pb, N, h = self.problem, self.problem.N, self.h
        mayer = pb.mayer_term(nodes[0].x, nodes[N].x, self.tf)
        lag = 0
        if pb.lagrange is not None:   # int l(x, u, p0) dt, the transcription's quadrature
            def ell(pt):
                return pb.lagrange(pt.x, pt.u, self.p0)
            for k in range(N):
                lag += self.tr.quadrature(h, ell(nodes[k]), ell(nodes[k + 1]),
                                          [ell(p) for p in interior[k]])
        sens = 0
        if pb.case.has_sensitivity:
            pen = pb.sensitivity_integrand()
            for k in range(N):        # the integrand anew at each use: the article's sum
                sens += self.tr.quadrature(h, pen(nodes[k].S), pen(nodes[k + 1].S),
                                           [pen(p.S) for p in interior[k]])
            terminal = pb.terminal_penalty(nodes[N].S)
            if terminal is not None:
                sens = sens + terminal
        J = (mayer + lag if pb.lagrange is not None else mayer) + (
            sens if pb.case.has_sensitivity else 0)
        reg = 0
        rho = pb.settings.gain_regularization
        if pb.case.has_gains and rho > 0:
            # rho int ||K||_F^2 dt: makes the part of K that (9), (13)-(15) do not see
            # zero (see OCPSettings.gain_regularization)
            kn = [ca.sumsqr(n.K) for n in nodes]
            reg = rho * h * (sum(kn) - 0.5 * (kn[0] + kn[N]))
            J = J + reg
        return J, mayer, sens, reg, lag
