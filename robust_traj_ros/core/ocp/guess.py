"""Initial guesses of the NLP: from the boundary conditions, from a plan, and the
sensitivities consistent with a guessed trajectory (discrete recursion of (3), (9)).

A guess is a dict of physical block values (:mod:`.variables`): ``tf`` (1,), ``x``
(N + 1, nx), ``u`` (N + 1, nu), and optionally ``S`` (N + 1, nx, np), ``K``
(N + 1, nu, nx) and the transcription's interior points ``x_mid``, ``S_mid``.
"""

from __future__ import annotations

from typing import Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.description import RobustProblem
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.settings import OCPSettings
from robust_traj_ros.core.ocp.transcription import Transcription


def default_guess(model: Model, settings: OCPSettings,
                  integrate: bool = True) -> dict[str, np.ndarray]:
    """A guess from the boundary conditions alone (no simulation that may diverge).

    States with initial and final values move on a straight line; a state with a free
    end starts at its initial value and follows its own derivative f_i evaluated along
    the guess (cumulative trapezoid, two passes; ``integrate=False``: the guess before
    them, where a free state stays at its one given value); controls sit mid-range (or at
    their fixed value); tf is ``final_time.guess`` or the middle of its bounds.
    """
    m, N = model, settings.nodes
    tf = settings.tf_guess or 0.5 * (settings.tf_lower + settings.tf_upper)

    def mid(lo, hi, fallback):
        if np.isfinite(lo) and np.isfinite(hi):
            return 0.5 * (lo + hi)
        return lo if np.isfinite(lo) else (hi if np.isfinite(hi) else fallback)

    u = np.array([c.fixed if c.fixed is not None else mid(c.lower, c.upper, 0.0)
                  for c in m.controls])
    t = np.linspace(0, tf, N + 1)
    X = np.zeros((N + 1, m.nx))
    free = []
    for i, s in enumerate(m.states):
        a = s.initial if s.initial is not None else (
            s.final if s.final is not None else mid(s.lower, s.upper, 0.0))
        b = s.final if s.final is not None else a
        X[:, i] = a + (b - a) * t / tf
        if s.final is None or s.initial is None:
            free.append(i)
    fmap = m.f.map(N + 1)
    for _ in range(2 if integrate else 0):
        F = np.array(fmap(X.T, np.tile(u, (N + 1, 1)).T, np.tile(m.p0, (N + 1, 1)).T)).T
        for i in free:
            inc = np.concatenate([[0.0], np.cumsum(0.5 * (F[1:, i] + F[:-1, i]) * tf / N)])
            X[:, i] = (X[0, i] + inc) if m.states[i].initial is not None else (
                X[-1, i] - inc[-1] + inc)
        X = np.clip(X, m.x_lb, m.x_ub)
    return {"tf": np.array([tf]), "x": X, "u": np.tile(u, (N + 1, 1))}


#: IPOPT's defaults of ``bound_push`` and ``bound_frac``: how far it moves a starting point
#: that is on (or near) a bound inside (:func:`start_point`)
BOUND_PUSH = BOUND_FRAC = 1e-2


def start_point(problem: RobustProblem, guess: dict) -> dict[str, np.ndarray]:
    """``tf``, ``x`` and ``u`` of ``guess`` moved into their bounds as IPOPT moves a
    starting point (with its default ``bound_push`` and ``bound_frac``, in the NLP's scaled
    variables): a value below lower + min(bound_push max(1, abs(lower)), bound_frac
    (upper - lower)) goes there, and likewise at the upper bound; a fixed value (lower =
    upper: an initial or final state, a ``fixed`` control) stays."""
    sc = problem.scales()
    out = dict(guess)
    for key, (lb, ub), scale in (("tf", problem.final_time_bounds(), sc.tf),
                                 ("x", problem.state_bounds(), sc.x),
                                 ("u", problem.control_bounds(), sc.u)):
        v = np.asarray(guess[key], float) / scale
        lo = np.broadcast_to(np.asarray(lb, float) / scale, v.shape)
        hi = np.broadcast_to(np.asarray(ub, float) / scale, v.shape)
        with np.errstate(invalid="ignore"):          # (inf - inf where a bound is infinite)
            pl = np.minimum(BOUND_PUSH * np.maximum(1.0, np.abs(lo)), BOUND_FRAC * (hi - lo))
            pu = np.minimum(BOUND_PUSH * np.maximum(1.0, np.abs(hi)), BOUND_FRAC * (hi - lo))
            free = lo < hi
            v = np.where(free & np.isfinite(lo), np.maximum(v, lo + pl), v)
            v = np.where(free & np.isfinite(hi), np.minimum(v, hi - pu), v)
        out[key] = v * scale
    return out


def checked_default_guess(problem: RobustProblem,
                          settings: Optional[OCPSettings] = None) -> dict[str, np.ndarray]:
    """:func:`default_guess` of ``problem``'s model and ``settings`` (default: the
    problem's), after refusing dynamics, or a term of the problem (Mayer, Lagrange, path
    constraints, boundary conditions), that are NaN or inf there: IPOPT would stop at its
    first evaluation (``Invalid_Number_Detected``). Only evaluates: the guess returned is
    :func:`default_guess`'s, and nothing of the problem changes.

    The terms are evaluated at the guess's nodes with p = p0 (Mayer term and boundary
    conditions at its ends). A value counts only if it is not finite both at the guess and
    at the guess moved into the bounds as IPOPT moves it (:func:`start_point`): a term
    singular on a bound that the guess sits on and that IPOPT moves away from passes.
    The :class:`~robust_traj_ros.core.checks.ConfigError` names the term (a problem
    file's field and text, or the function given to :class:`~.robust_ocp.RobustOCP`),
    the node, its time and the values of the arguments the term depends on there. A
    guess given to a solve is not checked here."""
    st = problem.settings if settings is None else settings
    model, N = problem.model, st.nodes
    guess = default_guess(model, st)
    point = guess
    if not all(np.isfinite(guess[k]).all() for k in ("x", "u")):
        # the dynamics made the integration of the free states non-finite: check them on
        # the guess before it
        point = default_guess(model, st, integrate=False)
    p0 = model.p0
    t = np.linspace(0.0, float(point["tf"][0]), N + 1)
    names = {"nodes": [model.state_names, model.control_names, model.parameter_names],
             "ends_tf": [[f"initial.{n}" for n in model.state_names],
                         [f"final.{n}" for n in model.state_names], ["tf"]],
             "ends_p": [[f"initial.{n}" for n in model.state_names],
                        [f"final.{n}" for n in model.state_names], model.parameter_names]}

    def args(where: str, g: dict) -> list:
        if where == "nodes":
            return [g["x"].T, g["u"].T, np.tile(p0, (N + 1, 1)).T]
        return [g["x"][0], g["x"][-1], g["tf"] if where == "ends_tf" else p0]

    points = [point, start_point(problem, point)]
    for labels, fn, where in problem.start_terms():
        mapped = where == "nodes"
        call = fn.map(N + 1) if mapped else fn
        values = [np.array(call(*args(where, g))).reshape(-1, N + 1 if mapped else 1).T
                  for g in points]
        bad = np.argwhere(np.logical_and.reduce([~np.isfinite(v) for v in values]))
        if not len(bad):
            continue
        k, r = bad[0]
        # where: the values of the arguments row r depends on
        given = [np.asarray(a)[:, k] if mapped else np.ravel(a) for a in args(where, point)]
        try:
            sym = fn.sx_in()
            row = fn.call(sym)[0][r]
            uses = [[bool(ca.depends_on(row, s_[j])) for j in range(s_.numel())] for s_ in sym]
        except RuntimeError:              # (an MX model: every argument)
            uses = [[True] * len(v) for v in given]
        at = ", ".join(f"{name} = {float(v):.6g}"
                       for used, names_, vals in zip(uses, names[where], given)
                       for name, v, u in zip(names_, vals, used) if u)
        when = f"at node {k} (t = {t[k]:.6g} s)" if mapped else "at the ends"
        hint = (" (the states' initial and final values and bounds, and the controls' bounds, "
                "set that point)" if fn is model.f else "")
        raise ConfigError(f"{labels[r]} is {values[0][k, r]} {when} of the default initial "
                          f"guess, where the solve starts ({at}); it must be finite there"
                          f"{hint}")
    return guess


#: the blocks a guess may give (:mod:`.variables`); those the NLP of a case or
#: transcription lacks (S for case 0, x_mid for the trapezoidal one) are ignored
GUESS_BLOCKS = ("tf", "x", "u", "x_mid", "S", "S_mid", "K")


def check_guess(problem: RobustProblem, guess, what: str = "guess") -> dict[str, np.ndarray]:
    """A guess of :meth:`~.robust_ocp.RobustOCP.solve` (a dict of physical node values) as
    float arrays, after refusing with :class:`ConfigError` what would otherwise reach IPOPT
    or numpy unexplained: not a dict, an unknown block or a missing ``tf``, ``x`` or ``u``,
    a block of another shape than the problem's (tf a number or one value; ``x`` (N + 1,
    nx), ``u`` (N + 1, nu), ``x_mid`` (N, nx), ``S`` (N + 1, nx, np), ``S_mid`` (N, nx,
    np), ``K`` (N + 1, nu, nx) or one per gain block), a value that is not finite (IPOPT
    stops at iteration 0 on it, ``Invalid_Number_Detected``). An entry None is left out.
    Values outside their bounds are not refused: the solve moves the guess into them."""
    m, N = problem.model, problem.N
    if not isinstance(guess, dict):
        raise ConfigError(f"{what}: expected a Plan or a dict of node values "
                          f"{list(GUESS_BLOCKS)}, got {type(guess).__name__}")
    unknown = [k for k in guess if k not in GUESS_BLOCKS]
    if unknown:
        raise ConfigError(f"{what}: unknown entries {unknown}; a guess holds "
                          f"{list(GUESS_BLOCKS)} ('tf', 'x' and 'u' required)")
    missing = [k for k in ("tf", "x", "u") if guess.get(k) is None]
    if missing:
        raise ConfigError(f"{what}: lacks {missing}; a guess holds 'tf', 'x' and 'u' (and "
                          f"optionally {list(GUESS_BLOCKS[3:])})")
    nx, nu, npar = m.nx, m.nu, m.np
    shapes = {"tf": [(1,), ()], "x": [(N + 1, nx)], "u": [(N + 1, nu)],
              "x_mid": [(N, nx)], "S": [(N + 1, nx, npar)], "S_mid": [(N, nx, npar)],
              "K": [(N + 1, nu, nx), (problem.gain_blocks(), nu, nx)]}
    what_shape = {"tf": "one number", "x": "(N + 1, nx)", "u": "(N + 1, nu)",
                  "x_mid": "(N, nx)", "S": "(N + 1, nx, np)", "S_mid": "(N, nx, np)",
                  "K": "(N + 1, nu, nx) or one per gain block"}
    out = {}
    for key, value in guess.items():
        if value is None:
            continue
        try:
            a = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError(f"{what}[{key!r}]: expected numbers, got "
                              f"{type(value).__name__}") from None
        if a.shape not in shapes[key]:
            raise ConfigError(f"{what}[{key!r}]: expected shape {shapes[key][0]} "
                              f"{what_shape[key]} (N = {N}, nx = {nx}, nu = {nu}, np = "
                              f"{npar}), got {a.shape}")
        bad = np.argwhere(~np.isfinite(a))
        if len(bad):
            at = tuple(int(i) for i in bad[0])
            raise ConfigError(f"{what}[{key!r}]{list(at) if at else ''} is "
                              f"{a[at] if at else float(a)}; every value of a guess must be "
                              f"finite")
        out[key] = a.reshape(1) if key == "tf" else a
    return out


def check_plan_names(model: Model, plan: Plan, sensitivities: bool) -> None:
    """Refuse (:class:`ConfigError`) a plan of another model as a guess: its columns are
    taken by position, so states or controls of other names or order would start IPOPT
    from a wrong point; the parameters count where its S is used."""
    pairs = [("state", plan.state_names, model.state_names),
             ("control", plan.control_names, model.control_names)]
    if sensitivities and plan.S is not None:
        pairs.append(("parameter", plan.parameter_names, model.parameter_names))
    for kind, have, want in pairs:
        if list(have) != list(want):
            raise ConfigError(f"guess: the plan's {kind}s {list(have)} are not the model's "
                              f"{list(want)}; a plan is a guess for a model of the same "
                              f"{kind}s in the same order")


def guess_from_plan(problem: RobustProblem, transcription: Transcription,
                    plan: Plan) -> dict[str, np.ndarray]:
    """Re-grid a previous plan (any case, any N, any transcription) on the problem's
    grid; its gains are clipped into the gain bounds (11). A plan of other states,
    controls (or, for its S, parameters) is refused (:func:`check_plan_names`)."""
    check_plan_names(problem.model, plan, problem.case.has_sensitivity)
    tau = np.linspace(0.0, 1.0, problem.N + 1)
    t = tau * plan.tf
    guess = {"tf": np.array([plan.tf]), "x": plan.state(t), "u": plan.control(t)}
    tm = transcription.interior_times(t)
    if tm is not None:
        guess["x_mid"] = plan.state(tm)
    case, st = problem.case, problem.settings
    if case.has_sensitivity and plan.S is not None:
        guess["S"] = plan.sensitivity(t)
        if tm is not None:
            guess["S_mid"] = plan.sensitivity(tm)
    if case.has_gains and plan.K is not None:
        guess["K"] = np.clip(plan.gain(t), st.gain_lower, st.gain_upper)
    return guess


def complete_guess(problem: RobustProblem, transcription: Transcription,
                   guess: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Fill what a guess lacks: interior points on the straight line between nodes,
    sensitivities from :func:`discrete_sensitivity` along the guess (with its gains)."""
    m, N, case = problem.model, problem.N, problem.case
    guess = dict(guess)
    X, U, tf = guess["x"], guess["u"], float(guess["tf"][0])
    if transcription.has_midpoints and "x_mid" not in guess:
        guess["x_mid"] = transcription.interior_guess(X)
    if case.has_sensitivity and "S" not in guess:
        K = guess.get("K") if case.has_gains else None
        S = discrete_sensitivity(m, np.linspace(0, tf, N + 1), X, U, K)
        guess["S"] = S
        if transcription.has_midpoints:
            guess["S_mid"] = transcription.interior_guess(S)
    return guess


def discrete_sensitivity(model: Model, t, X, U, K: Optional[np.ndarray] = None) -> np.ndarray:
    """S along a trajectory from the trapezoidal recursion of (3) (or (9) with gains K).

    (I - h/2 A_{k+1}) S_{k+1} = (I + h/2 A_k) S_k + h/2 (f_p,k + f_p,k+1), S_0 = 0,
    with A = f_x (+ f_u K). Used for initial guesses and to show case 0's open-loop
    sensitivity, which case 0 does not compute.
    """
    _, FX, FU, Fp = model.derivatives_along(X, U, model.p0)
    A = FX + np.matmul(FU, K) if K is not None else FX
    t = np.asarray(t, float)
    h2 = ((t[1:] - t[:-1]) / 2)[:, None, None]
    eye = np.eye(model.nx)
    lhs, rhs = eye - h2 * A[1:], eye + h2 * A[:-1]     # element-wise: the numbers of the
    forcing = h2 * (Fp[:-1] + Fp[1:])                  # per-interval products, in one go
    S = np.zeros((len(t), model.nx, model.np))
    for k in range(len(t) - 1):
        S[k + 1] = np.linalg.solve(lhs[k], rhs[k] @ S[k] + forcing[k])
    return S

