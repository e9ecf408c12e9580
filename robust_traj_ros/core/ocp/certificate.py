"""The certificate of a plan: are its sensitivities those of the system that flies it?

The NLP's S is the derivative of the *discretized* trajectory: the collocation ties S to
its ODE only at the nodes (and midpoints). Between them the gains are free to zig-zag,
and the discrete S can then be small where the continuous one is not. The certificate
checks the plan independently of its transcription:

1. **Sensitivity.** The continuous-time sensitivity ODE of the law the plan is flown with
   is integrated along the plan's interpolants x(t), u(t), K(t), G(t) (:class:`Plan`),
   with Jacobians from CasADi (:meth:`Model.derivatives`), by classical RK4 with
   ``substeps`` steps per interval (the interpolants are polynomials on each interval and
   kink at the nodes, so the steps are aligned with the intervals):

   * cases 0, 1 (open loop, u = u(t)):            Sdot = f_x S + f_p              (3)
   * case 2 (feedback (8), K(t) piecewise linear): Sdot = (f_x + f_u K(t)) S + f_p  (9)
   * case 3 (predicted update (13) as flown, u = u(t) + G(t) (p - p0) with G the
     piecewise-linear interpolant of the node products K_k S_k, :meth:`Plan.update_gain`):
     du/dp = G(t), so                               Sdot = f_x S + f_u G(t) + f_p.
     This certifies what is flown; it is (9) wherever G(t) = K(t) S(t).

   all with S(t0) = 0 and f_x, f_u, f_p at x(t), u(t), p0. The plan's S(t) (its
   interpolant; case 0, which computes none, the open-loop S of
   :func:`~.guess.discrete_sensitivity` interpolated linearly, the one the validation
   predicts with) is compared with this S_true on the fine grid: per state i and parameter
   j the relative error

       e_ij = max_t |S_plan,ij - S_true,ij| / max(max_t |S_true,ij|, floor_ij),
       floor_ij = floor x scale_i / half width of P_j

   (the floor: an error smaller than ``floor`` of the state's scale over P counts as
   nothing). The plan is certified (``ok``) when every e_ij <= ``tolerance``.
   ``sensitivity_cost_true`` is cost (1)'s sensitivity term (and the terminal penalty)
   with S_true, beside the plan's own quadrature of its node values.

2. **Linearity.** The same integrator flies the plan's law without saturation at p0 and at
   every corner p0 + d of P (2^np corners, at most 64; beyond that the two bounds):
   the nonlinear deviation x(t; p0 + d) - x(t; p0) against the first-order predictions
   S_plan d and S_true d. This part is reported, not judged: it shows how much of the
   response over P is beyond first order (where neither S can help).

The certificate is computed after every solve (:func:`~.solve.make_plan`) and kept in the
plan (:attr:`Plan.certificate`, its JSON form, saved with the plan file).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core.codegen import compiled
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.guess import discrete_sensitivity
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.settings import CertificateSettings

#: the law whose sensitivity each case certifies
LAWS = {0: "open_loop", 1: "open_loop", 2: "feedback", 3: "predicted"}

#: the most corners of P flown for the linearity check (np <= 6); beyond: p_lb, p_ub
MAX_CORNERS = 64

MEANING = ("the plan's sensitivities S are not those of the continuous-time system that "
           "flies it (error {err:.3g} > tolerance {tol:g} in {state}): its sensitivity cost "
           "and its predicted deviations S (p - p0) are artefacts of the transcription, and "
           "the plan cannot vouch for the robustness it reports (the simulated deviations "
           "of the validation can)")


def corners(model: Model) -> np.ndarray:
    """Offsets p - p0 of the corners of P (rows), or of p_lb and p_ub for large np."""
    if model.np == 1 or 2 ** model.np > MAX_CORNERS:
        return np.array([model.p_lb - model.p0, model.p_ub - model.p0])
    pts = itertools.product(*[(q.lower, q.upper) for q in model.parameters])
    return np.array([np.array(c) - model.p0 for c in pts])


def _step_function(model: Model, law: str, n_corners: int) -> ca.Function:
    """One RK4 step of z = [S (row-major); x at p0; x at each corner] along the plan.

    Inputs: z, the reference rows at t, t + dt/2, t + dt (x_plan, u, K, G), dt, p0, the
    corner offsets (row-major). The sensitivity part is linear, with the Jacobians at the
    plan's interpolants; the state parts fly the law (unsaturated) at p0 and p0 + d.
    """
    return model.cached_function(("certificate", law, n_corners),
                                 lambda: compiled(_make_step_function(model, law, n_corners)))


def _make_step_function(model: Model, law: str, n_corners: int) -> ca.Function:
    nx, nu, npar = model.nx, model.nu, model.np
    nref = _nref(model, law)
    derivs = model.derivatives()
    nS = nx * npar
    z = ca.SX.sym("z", nS + nx * (1 + n_corners))
    refs = ca.SX.sym("refs", 3 * nref)
    dt = ca.SX.sym("dt")
    p0 = ca.SX.sym("p0", npar)
    D = ca.SX.sym("d", npar * n_corners)
    offsets = [ca.DM.zeros(npar)] + [D[c * npar:(c + 1) * npar] for c in range(n_corners)]

    def unpack(stage):
        r = refs[stage * nref:(stage + 1) * nref]
        xr, u = r[:nx], r[nx:nx + nu]
        K = G = None
        if law == "feedback":
            K = ca.reshape(r[nx + nu:nx + nu + nu * nx], nx, nu).T        # row-major
        if law == "predicted":
            G = ca.reshape(r[nx + nu:nx + nu + nu * npar], npar, nu).T
        return xr, u, K, G

    def rhs(stage, zz):
        xr, u, K, G = unpack(stage)
        S = ca.reshape(zz[:nS], npar, nx).T
        _, fx, fu, fp = derivs(xr, u, p0)
        A = fx + fu @ K if K is not None else fx
        Sd = A @ S + fp + (fu @ G if G is not None else 0)
        out = [ca.reshape(Sd.T, nS, 1)]
        for c, d in enumerate(offsets):
            xs = zz[nS + c * nx:nS + (c + 1) * nx]
            uc = u
            if K is not None:
                uc = u + K @ (xs - xr)                                      # (8)
            if G is not None:
                uc = u + G @ d                                              # (13)
            out.append(model.f(xs, uc, p0 + d))
        return ca.vertcat(*out)

    k1 = rhs(0, z)
    k2 = rhs(1, z + dt / 2 * k1)
    k3 = rhs(1, z + dt / 2 * k2)
    k4 = rhs(2, z + dt * k3)
    # cse: the Jacobians at the midpoint (k2, k3) and every repeated term once; the same
    # operations on the same numbers, so the same result bit for bit (1270 -> 1018
    # instructions, a fifth less time)
    return ca.Function("certificate_rk4", [z, refs, dt, p0, D],
                       [z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)], {"cse": True})


def _accumulated(model: Model, law: str, n_corners: int, steps: int) -> ca.Function:
    """:func:`_step_function` accumulated over ``steps`` steps (``mapaccum``, made once per
    model, law and length: 15 ms each time at N = 100 otherwise)."""
    return model.cached_function(("certificate", law, n_corners, steps), lambda: _step_function(
        model, law, n_corners).mapaccum("certificate", steps))


def _nref(model: Model, law: str) -> int:
    extra = {"open_loop": 0, "feedback": model.nu * model.nx, "predicted": model.nu * model.np}
    return model.nx + model.nu + extra[law]


def _refs(plan: Plan, law: str, t: np.ndarray) -> np.ndarray:
    cols = [plan.state(t), plan.control(t)]
    if law == "feedback":
        cols.append(plan.gain(t).reshape(len(t), -1))
    if law == "predicted":
        cols.append(plan.update_gain(t).reshape(len(t), -1))
    return np.hstack(cols)


def _substep_times(plan: Plan, substeps: int) -> np.ndarray:
    """The fine grid: ``substeps`` equal steps in each interval of the plan, and the
    stage times between (2 substeps N + 1 points, even indices on the fine grid)."""
    s = np.linspace(0.0, 1.0, 2 * substeps + 1)[:-1]
    t = plan.t
    return np.concatenate([t[:-1, None] + s[None] * np.diff(t)[:, None]]
                          + [t[-1:, None]], axis=None)


def plan_sensitivity(plan: Plan, model: Model, t: np.ndarray) -> np.ndarray:
    """The S the plan reports at times t: its interpolant, or for case 0 the open-loop S
    of the trapezoidal recursion at the nodes, interpolated linearly."""
    if plan.S is not None:
        return plan.sensitivity(t)
    Sn = discrete_sensitivity(model, plan.t, plan.x, plan.u)
    return np.stack([[np.interp(t, plan.t, Sn[:, i, j]) for j in range(model.np)]
                     for i in range(model.nx)]).transpose(2, 0, 1)


@dataclass
class Trajectories:
    """What the certificate's integrator produced on its fine grid."""

    t: np.ndarray          # (T,)
    S_true: np.ndarray     # (T, nx, np) the continuous-time sensitivity of the flown law
    x_nominal: np.ndarray  # (T, nx) the law flown at p0 (unsaturated)
    x_corners: np.ndarray  # (C, T, nx) the law flown at each corner p0 + d
    offsets: np.ndarray    # (C, np) the corner offsets d


def integrate(plan: Plan, model: Model, substeps: int = 20,
              law: Optional[str] = None) -> Trajectories:
    """Integrate the sensitivity ODE of the plan's law (module docstring) and the law's
    nonlinear flights at p0 and the corners of P, RK4 with ``substeps`` per interval."""
    law = law or LAWS[int(plan.case)]
    if law != "open_loop" and plan.K is None:
        raise ValueError(f"certificate: law {law!r} needs the gains of the plan")
    D = corners(model)
    tt = _substep_times(plan, substeps)                  # 2 n + 1 points
    R = _refs(plan, law, tt)
    refs = np.hstack([R[0:-1:2], R[1::2], R[2::2]]).T    # (3 nref, n)
    t = tt[0::2]
    dts = np.diff(t)
    nx, npar = model.nx, model.np
    z0 = np.concatenate([np.zeros(nx * npar), np.tile(plan.x[0], 1 + len(D))])
    run = _accumulated(model, law, len(D), len(dts))
    zs = np.array(run(z0, refs, dts[None, :], plan.p0, D.ravel()))
    Z = np.hstack([z0[:, None], zs]).T                   # (T, nz)
    nS = nx * npar
    X = Z[:, nS:].reshape(len(t), 1 + len(D), nx)
    return Trajectories(t, Z[:, :nS].reshape(len(t), nx, npar), X[:, 0],
                        X[:, 1:].transpose(1, 0, 2), D)


def certify(plan: Plan, model: Model, settings: CertificateSettings = CertificateSettings(),
            weights: Optional[np.ndarray] = None,
            terminal_weights: Optional[np.ndarray] = None) -> dict:
    """The certificate of ``plan`` (module docstring), as a JSON-ready dict:

    ``ok``, ``tolerance``, ``floor``, ``substeps``, ``law``, ``sensitivity_error`` (state ->
    the largest relative error over the parameters), ``sensitivity_error_by_parameter``
    (state -> parameter -> e_ij), ``S_max_nodes`` and ``S_max_true`` (state -> parameter ->
    max |S| of the plan's node values and of S_true), ``sensitivity_cost`` (the plan's)
    and ``sensitivity_cost_true``, ``worst`` (the state with the largest error),
    ``linearity`` (per corner: the parameters, and per state the max nonlinear deviation,
    the max predicted S_plan d and S_true d), and ``message`` (what a failure means).
    """
    tr = integrate(plan, model, settings.substeps)
    S_plan = plan_sensitivity(plan, model, tr.t)
    sn, pn = model.state_names, model.parameter_names
    scale = np.array([s.scale for s in model.states])
    half = np.array([q.half_width for q in model.parameters])
    floor = settings.floor * np.outer(scale, 1.0 / half)
    err = np.abs(S_plan - tr.S_true).max(axis=0)
    big = np.abs(tr.S_true).max(axis=0)
    rel = err / np.maximum(big, floor)                   # (nx, np)
    S_nodes = plan.S if plan.S is not None else discrete_sensitivity(
        model, plan.t, plan.x, plan.u)
    worst = np.unravel_index(int(np.argmax(rel)), rel.shape)
    ok = bool(np.all(rel <= settings.tolerance))

    def table(a):
        return {s: {p: float(a[i, j]) for j, p in enumerate(pn)} for i, s in enumerate(sn)}

    out = {
        "ok": ok, "applicable": True, "tolerance": settings.tolerance,
        "floor": settings.floor, "substeps": settings.substeps, "law": LAWS[int(plan.case)],
        "sensitivity_error": {s: float(rel[i].max()) for i, s in enumerate(sn)},
        "sensitivity_error_by_parameter": table(rel),
        "worst": {"state": sn[worst[0]], "parameter": pn[worst[1]],
                  "error": float(rel[worst])},
        "S_max_nodes": table(np.abs(S_nodes).max(axis=0)),
        "S_max_true": table(big),
        "sensitivity_cost": float(plan.cost.get("sensitivity", 0.0)),
        "sensitivity_cost_true": _true_cost(tr, weights, terminal_weights),
        "linearity": _linearity(tr, S_plan, model),
    }
    out["message"] = ("the plan's sensitivities are those of the continuous-time system "
                      "that flies it, within the tolerance" if ok else
                      MEANING.format(err=rel[worst], tol=settings.tolerance,
                                     state=f"dx_{sn[worst[0]]}/d{pn[worst[1]]}"))
    return out


def _true_cost(tr: Trajectories, weights, terminal_weights) -> float:
    """int sum_ij w_ij S_true,ij^2 dt (+ sum_ij wf_ij S_true,ij(tf)^2), by the
    trapezoidal rule on the fine grid."""
    cost = 0.0
    if weights is not None:
        phi = np.einsum("ij,tij->t", np.asarray(weights, float), tr.S_true ** 2)
        cost += float(np.sum(0.5 * (phi[1:] + phi[:-1]) * np.diff(tr.t)))
    if terminal_weights is not None:
        cost += float(np.sum(np.asarray(terminal_weights, float) * tr.S_true[-1] ** 2))
    return cost


def _linearity(tr: Trajectories, S_plan: np.ndarray, model: Model) -> list[dict]:
    out = []
    for d, xc in zip(tr.offsets, tr.x_corners):
        dev = np.abs(xc - tr.x_nominal).max(axis=0)
        pred = np.abs(np.einsum("tij,j->ti", S_plan, d)).max(axis=0)
        true = np.abs(np.einsum("tij,j->ti", tr.S_true, d)).max(axis=0)
        out.append({"p": (model.p0 + d).tolist(),
                    "nonlinear": dict(zip(model.state_names, dev.tolist())),
                    "predicted": dict(zip(model.state_names, pred.tolist())),
                    "first_order": dict(zip(model.state_names, true.tolist()))})
    return out


def summary(cert: Optional[dict]) -> str:
    """One short cell for tables: ``ok 0.015`` / ``FAIL 0.129`` (the largest relative
    error), ``-`` without a certificate."""
    if not cert:
        return "-"
    return f"{'ok' if cert['ok'] else 'FAIL'} {cert['worst']['error']:.3f}"


def warning(cert: Optional[dict], label: str = "") -> Optional[str]:
    """What a failed certificate means, with its numbers (None if it passed or is
    absent): the message, the largest sensitivity at the nodes against the continuous
    one for the worst state, and the sensitivity cost of the nodes against the true one."""
    if not cert or cert["ok"]:
        return None
    w = cert["worst"]
    s, p = w["state"], w["parameter"]
    return (f"{label + ': ' if label else ''}certificate failed: {cert['message']}. "
            f"max |dx_{s}/d{p}|: {cert['S_max_nodes'][s][p]:.4g} at the nodes, "
            f"{cert['S_max_true'][s][p]:.4g} in continuous time; sensitivity cost "
            f"{cert['sensitivity_cost']:.4g} (plan) against {cert['sensitivity_cost_true']:.4g} "
            "(continuous time)")
