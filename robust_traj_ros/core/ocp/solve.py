"""The solve: one IPOPT call, and the plan built from its solution (with its certificate,
:mod:`.certificate`); IPOPT's options and their check are :mod:`.options`."""

from __future__ import annotations

import contextlib
import threading
import time
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core.ocp.certificate import certify
from robust_traj_ros.core.ocp.description import RobustProblem
from robust_traj_ros.core.ocp.plan import Plan, SolverStats
from robust_traj_ros.core.ocp.transcription import Transcription

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
#: IPOPT's status of a solve ended by :func:`stoppable`
STOPPED = "User_Requested_Stop"

#: IPOPT options of the warm re-solve (:meth:`RobustOCP.resolve`): start from the
#: previous primal-dual solution, with a small barrier parameter and bound push
WARM_START_OPTIONS = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
    "mu_init": 1e-6,
}


class SolveError(RuntimeError):
    """The NLP solver failed; carries IPOPT's status and iteration count."""

    def __init__(self, message: str, status: str, iterations: int, solve_time_s: float = 0.0):
        super().__init__(f"{message} (solver status: {status}, iterations: {iterations})")
        self.status = status
        self.iterations = iterations
        self.solve_time_s = solve_time_s


def ipopt_derivatives(nlp: dict) -> dict:
    """The derivative functions IPOPT's interface would generate for ``nlp`` (the
    gradient of f, the Jacobian of g, the upper triangle of the Hessian of the
    Lagrangian), made by the same ``Function.factory`` calls, as nlpsol options
    (``grad_f``, ``jac_g``, ``hess_lag``). Given to every IPOPT instance of one NLP (the
    cold and the warm one), they are generated once (~1.2 s of the 1.45 s IPOPT build of
    the flown case 3): the same functions, so the same iterates bit for bit."""
    f = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]], ["x", "p"], ["f", "g"])
    return {
        "grad_f": f.factory("nlp_grad_f", ["x", "p"], ["f", "grad:f:x"]),
        "jac_g": f.factory("nlp_jac_g", ["x", "p"], ["g", "jac:g:x"]),
        "hess_lag": f.factory("nlp_hess_l", ["x", "p", "lam:f", "lam:g"],
                              ["triu:hess:gamma:x:x"], {"gamma": ["f", "g"]}),
    }


class _StopCheck(ca.Callback):
    """IPOPT's iteration callback (nlpsol ``iteration_callback``): a nonzero answer ends
    the solve at this iteration with status ``User_Requested_Stop``. It answers 1 once the
    stop event of the thread that solves is set (:func:`stoppable`), else 0; it reads
    nothing of the iterate, so the iterates are the same with or without it."""

    def __init__(self, nx: int, ng: int, npar: int):
        ca.Callback.__init__(self)
        self._sizes = {"x": nx, "f": 1, "g": ng, "lam_x": nx, "lam_g": ng, "lam_p": npar}
        self.construct("stop_check", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "stop"

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self._sizes[ca.nlpsol_out(i)])

    def eval(self, arg):
        event = getattr(_STOP, "event", None)
        return [1 if event is not None and event.is_set() else 0]


_STOP = threading.local()


@contextlib.contextmanager
def stoppable(event: threading.Event):
    """Within the block, every IPOPT solve of this thread ends at its next iteration once
    ``event`` is set (another thread sets it), raising :class:`SolveError` with status
    :data:`STOPPED`; a solve of several starts (:meth:`RobustOCP.solve_from_starts`)
    raises it too, even after a start succeeded. The planner node's end uses it: a running
    solve need not finish before the node can go."""
    before = getattr(_STOP, "event", None)
    _STOP.event = event
    try:
        yield
    finally:
        _STOP.event = before


def stop_check(nlp: dict) -> dict:
    """The nlpsol options that let :func:`stoppable` end a solve of ``nlp`` (the callback
    object must outlive its solvers)."""
    return {"iteration_callback": _StopCheck(nlp["x"].numel(), nlp["g"].numel(),
                                             nlp["p"].numel())}


def instance_options(nlp: dict) -> dict:
    """The nlpsol options every IPOPT instance of ``nlp`` takes, cold or warm: its
    derivative functions (:func:`ipopt_derivatives`) and the stop check
    (:func:`stop_check`). Made once per NLP; the shared entry of the build cache keeps
    them."""
    return {**ipopt_derivatives(nlp), **stop_check(nlp)}



@dataclass
class Solution:
    """IPOPT's primal-dual solution (scaled) and its statistics."""

    z: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    stats: SolverStats


def run_ipopt(solver: ca.Function, args: dict, lock, case: int) -> Solution:
    """One IPOPT call (under ``lock``: one solve per IPOPT instance at a time); raise
    :class:`SolveError` unless it succeeded."""
    with lock:
        t0 = time.perf_counter()
        sol = solver(**args)
        wall = time.perf_counter() - t0
        st = solver.stats()
    status = st.get("return_status", "unknown")
    # IPOPT stopped before its first iteration: its iteration count is not set
    iters = 0 if status == "Invalid_Option" else int(st.get("iter_count", -1))
    if status not in SUCCESS:
        raise SolveError(f"case {int(case)} OCP did not converge", status, iters, wall)
    return Solution(np.array(sol["x"]).ravel(), np.array(sol["lam_x"]).ravel(),
                    np.array(sol["lam_g"]).ravel(),
                    SolverStats(status=status, iterations=iters, solve_time_s=wall,
                                success=True))


def make_plan(problem: RobustProblem, transcription: Transcription, vals: dict,
              cost: tuple[float, ...], stats: SolverStats,
              K: Optional[np.ndarray] = None) -> Plan:
    """The plan of a solution: node values ``vals`` (physical, gains per node in ``K``),
    the derivatives f (2) and Sdot (3)/(9) at the nodes, the transcription's
    interpolation data, the cost terms (Mayer, sensitivity, gain regularization and,
    when the problem has one, the Lagrange term) and the certificate of its sensitivities
    (:func:`.certificate.certify`)."""
    m, N = problem.model, problem.N
    tf = float(vals["tf"][0])
    X, U, S = vals["x"], vals["u"], vals.get("S")
    d = m.derivatives_along(X, U, m.p0)
    xdot = np.zeros_like(X)
    Sdot = None if S is None else np.zeros_like(S)
    for k in range(N + 1):
        f, Sd = problem.rates([v[k] for v in d], None if S is None else S[k],
                              None if K is None else K[k])
        xdot[k] = f
        if S is not None:
            Sdot[k] = Sd
    mayer, sens, reg, *lagrange = cost      # (Mayer, sensitivity, regularization[, l])
    lag = {"lagrange": lagrange[0]} if lagrange else {}
    plan = Plan(
        case=int(problem.case), method=transcription.name, t=np.linspace(0.0, tf, N + 1),
        x=X, u=U, xdot=xdot, S=S, Sdot=Sdot, K=K, state_names=m.state_names,
        control_names=m.control_names, parameter_names=m.parameter_names, p0=m.p0,
        p_lb=m.p_lb, p_ub=m.p_ub,
        cost={"total": mayer + sum(lag.values()) + sens + reg, "mayer": mayer, **lag,
              "sensitivity": sens,
              **({"gain_regularization": reg} if reg else {})},
        stats=stats, **transcription.plan_data(problem, vals, K))
    st = problem.settings
    plan.certificate = certify(plan, m, st.certificate, problem.weights,
                               problem.terminal_weights)     # both per unit of S^2
    return plan
