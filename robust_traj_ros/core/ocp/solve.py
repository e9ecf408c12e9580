"""The solve: IPOPT's options (checked against IPOPT's own list), one IPOPT call, and the
plan built from its solution (with its certificate, :mod:`.certificate`)."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import io
import math
import os
import re
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Mapping, Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core.checks import ConfigError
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


#: the head of a ``solver`` key that applies to the case-0 solve a robust case starts
#: from (:func:`start_options`), not to case 0's own plan
START = "start"


def is_start_key(key: str) -> bool:
    """``key`` is a ``start.<option>`` key of the ``solver`` section (:func:`start_options`)."""
    return key.partition(".")[0] == START


def start_options(solver_options: Mapping) -> dict:
    """The ``solver`` section of the case-0 solve that a robust case starts from (its
    default start, and the start ``compare`` and ``stress`` give cases 1-3): every
    ``start.<name>`` in place of ``case0.<name>``. Without ``start.`` keys this is the
    section itself, and the robust cases start from case 0's own plan."""
    out = {k: v for k, v in solver_options.items() if not is_start_key(k)}
    for key, val in solver_options.items():
        if is_start_key(key):
            out[f"case0.{key.partition('.')[2]}"] = val
    return out


def ipopt_options(case: int, solver_options: dict) -> dict:
    """nlpsol options from the ``solver`` section: IPOPT options by their name (or
    ``ipopt.<name>``, or another plugin's ``<plugin>.<name>``); ``case<N>.<name>``
    applies to case N only, after the common ones. ``start.<name>`` keys are not
    options of any case's own solve (:func:`start_options`)."""
    sopts = {k: v for k, v in solver_options.items() if not is_start_key(k)}
    opts = {
        "ipopt.print_level": int(sopts.pop("print_level", 0)),
        "print_time": False,
        "ipopt.sb": "yes",
        "error_on_fail": False,
    }
    case_opts = {}
    for key, val in sopts.items():
        head, _, rest = key.partition(".")
        if head.startswith("case") and head[4:].isdigit() and rest:
            if int(head[4:]) == int(case):
                case_opts[rest] = val
            continue
        opts[key if "." in key else f"ipopt.{key}"] = val
    for key, val in case_opts.items():
        if key == "print_level":
            opts["ipopt.print_level"] = int(val)
        else:
            opts[key if "." in key else f"ipopt.{key}"] = val
    return opts


_CASE_KEY = re.compile(r"^case(\d+)$")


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


def per_case(key: str):
    """(case, option) of a ``case<N>.<option>`` key, else None."""
    head, _, rest = key.partition(".")
    m = _CASE_KEY.match(head)
    return (int(m.group(1)), rest) if m else None


def flush_c_stdio() -> None:
    """Flush the C library's stdio buffers (IPOPT prints with printf: what it printed
    reaches fd 1 only when flushed, so flush before fd 1 is redirected back)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):      # no libc to flush through
        pass


@contextlib.contextmanager
def _captured_stdout():
    """Python's sys.stdout (where CasADi's Python interface sends IPOPT's messages) and fd
    1 (C output) into buffers while the block runs; yields a function that returns what
    was captured."""
    sys.stdout.flush()
    flush_c_stdio()
    saved = os.dup(1)
    text = io.StringIO()
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)

        def read():
            flush_c_stdio()
            tmp.seek(0)
            return text.getvalue() + tmp.read().decode(errors="replace")
        try:
            with contextlib.redirect_stdout(text):
                yield read
        finally:
            flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)


def _creation_error(opts: dict) -> Optional[str]:
    """Why IPOPT (through CasADi) refuses the nlpsol options ``opts`` on a one-variable
    NLP, or None: CasADi checks its own option names and types, IPOPT every name, type
    and range against its registered options when the solver is created, and what an
    option needs when IPOPT starts (the library of a linear solver: ``linear_solver
    ma27`` is a valid setting, but without HSL's library IPOPT stops with
    ``Invalid_Option``) when it solves that NLP."""
    x = ca.SX.sym("x")
    with _captured_stdout() as out:
        try:
            solver = ca.nlpsol("option_check", "ipopt", {"x": x, "f": x * x},
                               {**opts, "ipopt.print_level": 1, "error_on_fail": False})
        except Exception as e:  # noqa: BLE001 - CasADi raises RuntimeError with the reason
            text = str(e)
            printed = out()
        else:
            solver(x0=0.5)
            if solver.stats().get("return_status") != "Invalid_Option":
                return None
            m = re.search(r"Exception message: (.+)", out())
            return "refused by IPOPT when it starts" + (f": {m.group(1).strip()[:200]}"
                                                        if m else "")
    if "No such IPOPT option" in text:
        return "not an IPOPT option"
    m = re.search(r"Unknown option: (\S+)", text)
    if m:
        return f"unknown option {m.group(1)!r} (neither CasADi's nor IPOPT's)"
    if "type mismatch" in text or "is_" in text:
        return "wrong type for this option"
    m = re.search(r'Setting: "([^"]*)" is not a valid setting for Option: (\S+)', printed)
    if m:
        lines = [ln.strip() for ln in printed.splitlines() if ln.strip()]
        detail = ""
        for i, ln in enumerate(lines):
            if ln.startswith("Description:") and i + 1 < len(lines):
                detail = lines[i + 1]
                if detail.startswith("Valid Settings"):
                    detail = "valid: " + ", ".join(v.split(" (")[0] for v in lines[i + 2:]
                                                   if not v.startswith(("Default", "###")))
                break
        return f"{m.group(1)!r} is not a valid setting ({detail})" if detail else \
            f"{m.group(1)!r} is not a valid setting"
    first = text.strip().splitlines()[-1] if text.strip() else type(text).__name__
    return f"refused by IPOPT: {first[:200]}"


@functools.lru_cache(maxsize=256)
def _option_type(name: str) -> Optional[str]:
    """The type nlpsol's IPOPT interface takes for option ``name`` (``ipopt.max_iter``):
    'int', 'double', 'string' or 'bool', None if unknown. CasADi converts a float given to
    an integer option (``max_iter: .inf`` becomes 0, ``2.5`` becomes 2), so the type is
    asked for: a list value fails its type assertion, which names the type."""
    x = ca.SX.sym("x")
    with _captured_stdout():
        try:
            ca.nlpsol("option_type", "ipopt", {"x": x, "f": x * x},
                      {name: [0], "print_time": False, "ipopt.sb": "yes",
                       "ipopt.print_level": 0})
        except Exception as e:  # noqa: BLE001 - the assertion names the type
            m = re.search(r'Assertion "is_(int|double|string|bool)\(\)" failed', str(e))
            return m.group(1) if m else None
    return None


def _integer_value_error(name: str, val) -> Optional[str]:
    """Why the float ``val`` is no value of IPOPT's integer option ``name``, or None."""
    if not isinstance(val, float) or _option_type(name if "." in name else
                                                  f"ipopt.{name}") != "int":
        return None
    if not math.isfinite(val) or val != int(val):
        return f"{val!r} is not an integer (an integer option of IPOPT)"
    if not -2 ** 31 <= val < 2 ** 31:
        return f"{val!r} is outside IPOPT's integer range [-2^31, 2^31 - 1]"
    return None


@functools.lru_cache(maxsize=256)
def _check_cached(items: tuple) -> Optional[tuple[str, str]]:
    solver = {k: v for k, _, v in items}
    for key, val in solver.items():
        pc = per_case(key)
        if pc is not None and (pc[0] not in (0, 1, 2, 3) or not pc[1]):
            return key, "per-case options are case0.<option> ... case3.<option>"
        start, rest = is_start_key(key), key.partition(".")[2]
        if start and (not rest or per_case(rest) is not None or is_start_key(rest)):
            return key, ("start options are start.<option>, an option of the case-0 solve "
                         "the robust cases start from")
        name = pc[1] if pc is not None else (rest if start else key)
        if isinstance(val, int) and not isinstance(val, bool) and not (
                -2 ** 31 <= val < 2 ** 31):       # IPOPT's Index: it would wrap around
            return key, f"{val!r} is outside IPOPT's integer range [-2^31, 2^31 - 1]"
        why = _integer_value_error(name, val)
        if why:
            return key, why
        if name in ("print_level", "ipopt.print_level") and not (
                isinstance(val, int) and not isinstance(val, bool) and 0 <= val <= 12):
            return key, f"{val!r} is outside the allowed range [0, 12] (an integer)"
    quiet = {"print_time": False, "ipopt.sb": "yes", "ipopt.print_level": 0}
    start = start_options(solver)
    # each case's own solve, then the case-0 solve the robust cases start from
    for case, section in ((0, solver), (1, solver), (2, solver), (3, solver), (0, start)):
        opts = ipopt_options(case, section)
        if _creation_error({**opts, "ipopt.print_level": 0}) is None:
            continue
        # name the culprit: each of this case's options alone
        for key in solver:
            alone = {key: solver[key]}
            if section is start:
                alone = start_options(alone)
            pc = per_case(next(iter(alone)))
            if pc is not None and pc[0] != case:
                continue
            one = ipopt_options(case, alone)
            why = _creation_error({**quiet, **one, "ipopt.print_level": 0}) if key not in (
                "print_level", f"case{case}.print_level", f"{START}.print_level") else None
            if why:
                if why.startswith("wrong type"):
                    why += f" (got {type(solver[key]).__name__} {solver[key]!r})"
                return key, why
        return "", _creation_error({**opts, "ipopt.print_level": 0}) or "refused by IPOPT"
    return None


def check_solver_options(solver_options: Mapping, where: str = "solver") -> None:
    """Raise :class:`ConfigError` naming ``<where>.<key>`` unless every option of the
    ``solver`` section is one CasADi's IPOPT interface accepts for every case, with a
    valid value: names, types and ranges are IPOPT's own (checked by creating the solver of
    a one-variable NLP with them, a few ms, cached). ``case<N>.<option>`` needs N in 0-3;
    ``start.<option>`` is checked as an option of case 0 (:func:`start_options`)."""
    try:
        # (with each value's type: True == 1 hashes alike, but IPOPT refuses a boolean
        # where it takes an integer)
        items = tuple(sorted((k, type(v).__name__, v) for k, v in dict(solver_options).items()))
        hash(items)
    except TypeError as e:
        raise ConfigError(f"{where}: expected option names mapped to numbers or strings "
                          f"({e})") from e
    bad = _check_cached(items)
    if bad is not None:
        key, why = bad
        raise ConfigError(f"{where}.{key}: {why}" if key else f"{where}: {why}")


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
