"""The sensitivity-augmented optimal control problem of one case, ready to solve.

:class:`RobustOCP` puts the pieces of the package together, in the spirit of rockit
and acados (the problem apart from its transcription and its solver):

* :mod:`.case` -- the four cases of Table 3 (:class:`Case`);
* :mod:`.description` -- the problem as mathematics (:class:`RobustProblem`): model,
  bounds (5), boundary conditions (4), cost (1) with the Mayer term (27), the case's
  sensitivity ODE (3) or (9), gain bounds (11), worst-case update constraints (14), (15);
* :mod:`.transcription` -- :class:`Trapezoidal` (the article's) and
  :class:`HermiteSimpson` collocation: defects, quadrature, plan interpolation data;
* :mod:`.variables`, :mod:`.nlp` -- the scaled decision variables and the NLP's rows;
* :mod:`.guess` -- initial guesses; :mod:`.cache` -- the built-solver cache;
* :mod:`.solve` -- IPOPT's options, the solve and the plan.

>>> ocp = RobustOCP(problem.model, problem.ocp, Case.PREDICTED)
>>> plan = ocp.solve()            # warm-started from case 0 by default
>>> RobustOCP(problem.model, problem.ocp, 3, transcription=HermiteSimpson()).solve(plan)
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core import symbolics
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.cache import CACHE, SharedSolver, clear_build_cache, structure_key
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.description import (
    BoundaryFn,
    LagrangeFn,
    MayerFn,
    PathConstraints,
    RobustProblem,
)
from robust_traj_ros.core.ocp.guess import (
    check_guess,
    checked_default_guess,
    complete_guess,
    default_guess,
    discrete_sensitivity,
    guess_from_plan,
)
from robust_traj_ros.core.ocp.nlp import (
    NLPBuilder,
    RowScales,
    declare_frozen,
    declare_variables,
)
from robust_traj_ros.core.ocp.options import (
    check_solver_options,
    ipopt_options,
    is_start_key,
    start_options,
)
from robust_traj_ros.core.ocp.plan import Plan, SolverStats
from robust_traj_ros.core.ocp.settings import STARTS, OCPSettings
from robust_traj_ros.core.ocp.solve import (
    STOPPED,
    WARM_START_OPTIONS,
    SolveError,
    instance_options,
    make_plan,
    run_ipopt,
)
from robust_traj_ros.core.ocp.transcription import (
    HermiteSimpson,
    Transcription,
    Trapezoidal,
    transcription_for,
)
from robust_traj_ros.core.ocp.variables import Variables

#: the factor on the weights of the first solve of the ``continuation`` start
CONTINUATION_FACTOR = 100.0
#: relative cost difference below which two starts' optima count as equal
TIE = 1e-6
#: iterations of :meth:`RobustOCP.solve_zero_order` at most (the flown case 3 takes 1-3,
#: case 2 at N = 30 six: the violation contracts by ~0.3 per iteration; the later ones
#: take 2-4 IPOPT iterations each), and the violation of the (scaled) rows by which it ends
ZERO_ORDER_ITERATIONS = 10
ZERO_ORDER_TOL = 1e-6
#: the default margin by which each zero-order solve tightens the worst-case back-offs
#: beyond the frozen S (:meth:`RobustOCP.solve_zero_order`): none. Re-planning the flown
#: case 3 at t = 3-5 s, the rows were violated by 1e-5 to 4.4e-5 after a first solve, and
#: 7 of 9 re-plans needed a second one; with a margin of 5e-5 every one ended after one
#: solve (IPOPT 79 -> 69 ms on average) with a remaining climb 5-8.5 ms longer, 2e-5 left
#: 3 of 9 at two solves (+2.3-3.5 ms) (docs/performance.md, "The whole re-plan call")
ZERO_ORDER_MARGIN = 0.0
#: IPOPT's warm start between zero-order iterations: only the frozen numbers moved, so
#: the previous primal-dual point is all but optimal and the barrier starts at 1e-8 (the
#: second solve of a re-plan of the flown case 3: 6 iterations instead of 14 with
#: WARM_START_OPTIONS' 1e-6, the same plan to 1e-8)
ZERO_ORDER_WARM_OPTIONS = {**WARM_START_OPTIONS, "mu_init": 1e-8}

__all__ = ["Case", "HermiteSimpson", "PathConstraints", "RobustOCP", "SolveError",
           "Transcription", "Trapezoidal", "WARM_START_OPTIONS", "clear_build_cache",
           "discrete_sensitivity", "pipelined", "solve_case"]


@dataclass
class _Built:
    """One OCP's NLP: the shared solver and this instance's numbers."""

    shared: SharedSolver
    vars: Variables
    lbz: np.ndarray
    ubz: np.ndarray
    zscale: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    gscale: np.ndarray
    params: np.ndarray  # [p0, worst-case offsets (row-major), variable scales, row scales,
    #                     the zero-order NLP's S and K]
    key: str = ""
    #: the zero-order NLP's parameter blocks S, K (:func:`~.nlp.declare_frozen`), or None
    frozen: Optional[Variables] = None

    @property
    def solver(self) -> ca.Function:
        return self.shared.solver

    @property
    def terms(self) -> ca.Function:
        return self.shared.terms


class _Background:
    """``fn()`` run in a thread of its own; :meth:`result` waits for it and returns its value
    or raises its error.

    Not a daemon thread: a process that ends while an NLP is being built (a node stopped by
    a signal while its case-0 start solves) waits for the build at exit. A daemon thread
    would still be inside CasADi while the interpreter finalizes, and the process would
    abort ("pure virtual method called", status 134) instead of ending with its status."""

    def __init__(self, fn: Callable[[], Any], name: str):
        self._value: Any = None
        self._error: Optional[BaseException] = None
        self.elapsed = 0.0                          #: wall seconds fn() took
        self._thread = threading.Thread(target=self._run, args=(fn,), name=name, daemon=False)
        self._thread.start()

    def _run(self, fn: Callable[[], Any]) -> None:
        t0 = time.perf_counter()
        try:
            self._value = fn()
        except BaseException as e:                 # noqa: BLE001 (re-raised by result)
            self._error = e
        self.elapsed = time.perf_counter() - t0

    def result(self) -> Any:
        self._thread.join()
        if self._error is not None:
            raise self._error
        return self._value


class RobustOCP:
    """The sensitivity-augmented OCP of one case for a model and settings.

    The problem's own functions (docs/api.md), each a function of CasADi SX symbols (a
    Python function or a ``ca.Function``); each replaces the term of the same name in
    ``settings.expressions`` (problem files):

    * ``mayer(x0, xf, tf)`` -> scalar: the Mayer term J of cost (1) (default: tf, (27));
      x0 = x(t0), xf = x(tf) (nx x 1), tf the final time;
    * ``lagrange(x, u, p)`` -> scalar: the Lagrange term of cost (1), int l dt over
      [t0, tf] at p = p0 by the transcription's own quadrature (reported as
      ``plan.cost["lagrange"]``);
    * ``path_constraints=(g, lower, upper)`` (or a :class:`PathConstraints`):
      ``g(x, u, p)`` -> column vector of n rows, lower <= g <= upper at every node (5)
      with p = p0; the rows that involve u or p also hold at the worst-case p, for the
      updated controls
      g(x, u + K S dp, p0 + dp) wherever (14), (15) are imposed (case 3);
    * ``boundary_conditions(x0, xf, p)`` -> column vector psi, psi = 0 (4) at p = p0,
      beside the states' ``initial`` and ``final`` values.

    ``solver_options``: IPOPT options on top of ``settings.solver``. ``transcription``:
    a :class:`Transcription` object (default: the one named by
    ``settings.method_of(case)``: ``method_by_case``, else ``method``).
    Every misuse (shape, type, symbols that are not the arguments) raises
    :class:`~robust_traj_ros.core.checks.ConfigError` naming what was expected, at
    construction. The NLP and its IPOPT instance are then built in a thread of their own
    (or taken from the structure cache); the first use waits for them and raises an error
    of the build. :meth:`solve` without a guess solves its case-0 start meanwhile, and
    :func:`pipelined` builds the next OCP while the caller solves the current one.

    A solve from the default initial guess (:meth:`solve` without a guess, in any case:
    the robust cases start from a case-0 solve from it; the ``slow_climb`` start) first
    evaluates the dynamics and the terms there (:func:`.guess.checked_default_guess`, the
    check a problem file gets when it is loaded) and raises ConfigError, naming the term,
    the node and the values, where IPOPT would stop at iteration 0
    (``Invalid_Number_Detected``); once per problem, a re-solve does not check again. A
    guess or plan given to :meth:`solve` is not checked.

    ``zero_order=True`` (cases 2 and 3, trapezoidal) builds the zero-order NLP instead, S
    and K as parameters, for :meth:`solve_zero_order` (the fast re-plan,
    :mod:`.replan`).
    """

    def __init__(self, model: Model, settings: OCPSettings, case: Case | int,
                 mayer: Optional[MayerFn] = None, solver_options: Optional[dict] = None,
                 transcription: Optional[Transcription] = None, *,
                 lagrange: Optional[LagrangeFn] = None,
                 path_constraints: Optional[PathConstraints | tuple] = None,
                 boundary_conditions: Optional[BoundaryFn] = None,
                 zero_order: bool = False):
        self.problem = RobustProblem(model, settings, case, mayer, lagrange,
                                     path_constraints, boundary_conditions)
        self.transcription = transcription or transcription_for(settings.method_of(case))
        #: the NLP of the zero-order solve (:meth:`solve_zero_order`): S and K parameters
        self.zero_order = bool(zero_order)
        if self.zero_order and not self.zero_order_supported(self.case, self.transcription):
            raise ValueError(f"zero_order: needs a case with gains (2, 3) and the "
                             f"trapezoidal transcription, got case {int(self.case)}, "
                             f"{self.transcription.name}")
        if solver_options:          # (settings.solver was checked when it was made)
            check_solver_options(solver_options, "solver_options")
        self.solver_options = dict(settings.solver)
        self.solver_options.update(solver_options or {})
        #: the ``start.`` keys of ``solver_options``: they override the settings' for the
        #: default start (:meth:`_default_start`); the other keys are this OCP's own
        self._start_options = {k: v for k, v in (solver_options or {}).items()
                               if is_start_key(k)}
        self._last: Optional[dict] = None   # primal-dual solution of the last solve
        #: the checked default guesses by start, with the problem they were checked for
        #: (:meth:`_checked_default_guess`)
        self._checked_guesses: dict[str, tuple[RobustProblem, dict]] = {}
        # the NLP and its IPOPT instance are built in a thread of their own (CasADi's
        # wheels release the GIL; the automatic differentiation of whole NLPs runs one at
        # a time, core/symbolics.py): the case-0 start of a robust case (solve) is built
        # and solved meanwhile; first use waits for it
        self._build_job = _Background(self._build, f"ocp-build-case{int(self.problem.case)}")

    @staticmethod
    def zero_order_supported(case: Case | int, transcription: Transcription) -> bool:
        """A zero-order OCP (``zero_order=True``) exists for this case and transcription:
        the case has gains (2, 3), and the propagation of S is the trapezoidal recursion."""
        return Case(int(case)).has_gains and isinstance(transcription, Trapezoidal)

    @property
    def _built(self) -> _Built:
        """This OCP's NLP (waits for its build; raises the build's error)."""
        return self._build_job.result()

    @property
    def build_time_s(self) -> float:
        """Wall seconds this OCP's build took (the NLP and its IPOPT instance, or taking them
        from the structure cache), in its own thread; waits for the build."""
        self._build_job.result()
        return self._build_job.elapsed

    # --------------------------------------------------------- the description
    @property
    def model(self) -> Model:
        return self.problem.model

    @property
    def settings(self) -> OCPSettings:
        return self.problem.settings

    @property
    def case(self) -> Case:
        return self.problem.case

    @property
    def mayer(self) -> MayerFn:
        return self.problem.mayer

    @property
    def weights(self) -> np.ndarray:
        return self.problem.weights

    @property
    def N(self) -> int:
        return self.problem.N

    @property
    def method(self) -> str:
        """The transcription's name (as in plans)."""
        return self.transcription.name

    def worst_case_deltas(self) -> np.ndarray:
        """Parameter offsets p - p0 at which (14), (15) are imposed, one per row."""
        return self.problem.worst_case_deltas()

    def delay_nodes(self) -> int:
        """Nodes whose gains are zero (``update_delay``), see :class:`RobustProblem`."""
        return self.problem.delay_nodes()

    def gain_blocks(self) -> int:
        """Number of gain variables K (nu x nx each): node k uses K[k // gain_hold]."""
        return self.problem.gain_blocks()

    # ------------------------------------------------------------------- build
    def _build(self) -> _Built:
        pb, tr = self.problem, self.transcription
        V = declare_variables(pb, tr, frozen=self.zero_order)
        F = declare_frozen(pb, tr) if self.zero_order else None
        _, lbz, ubz, zscale = V.vector()
        deltas = pb.worst_case_deltas()
        opts = ipopt_options(pb.case, self.solver_options)
        text, arrays = pb.structure()
        if self.zero_order:
            text = [*text, "zero_order"]
        key = structure_key([*text, repr(tr), sorted(opts.items(), key=str)], arrays)
        shared = CACHE.get(key)
        if shared is None:
            graph = NLPBuilder(pb, tr, V, len(deltas), F).build()
            name = f"robust_ocp_case{int(pb.case)}" + ("_zero_order" if F else "")
            with symbolics.LOCK:          # the AD of one NLP at a time (core/symbolics.py)
                shared_opts = instance_options(graph.nlp)     # once for the cold and warm
                solver = ca.nlpsol(name, "ipopt", graph.nlp, dict(opts, **shared_opts))
            shared = CACHE.put(key, SharedSolver(
                graph.nlp, solver, graph.lbg, graph.ubg, graph.gidx, graph.terms, opts,
                shared_opts, name))
        gscale = RowScales.table(pb.scales())[shared.gidx]
        params = np.concatenate([pb.model.p0, deltas.ravel(), zscale, gscale,
                                 np.zeros(F.size if F else 0)])
        return _Built(shared, V, lbz, ubz, zscale, shared.lo / gscale, shared.hi / gscale,
                      gscale, params, key, F)

    def widen_state_bounds(self, nodes: int, margin) -> None:
        """Widen the finite state bounds (5) of nodes 1 to ``nodes`` by ``margin`` (nx,
        in the states' units, >= 0); fixed states (initial, final) and the other nodes keep
        theirs.

        For a re-plan that continues from the applied control (:meth:`fix_initial_control`):
        it starts at the flown state, which can sit just inside a bound that the plan rides
        (the flown climb is at V = 20 m/s and gamma = 30 deg around t = 4 s). The controls,
        held at the applied values and rate-limited, cannot keep the next nodes inside that
        bound, and the NLP is infeasible (:func:`.replan.replan_remaining`)."""
        margin = np.asarray(margin, float).reshape(self.model.nx)
        if not np.all(np.isfinite(margin) & (margin >= 0)):
            raise ValueError(f"widen_state_bounds: margin must be finite and >= 0 per "
                             f"state, got {margin.tolist()}")
        b = self._built
        sl, _ = b.vars.slices["x"]
        nx = self.model.nx
        for k in range(1, min(int(nodes), self.N - 1) + 1):
            idx = sl.start + k * nx + np.arange(nx)
            lo, hi = b.lbz[idx] * b.zscale[idx], b.ubz[idx] * b.zscale[idx]
            free = lo < hi
            lo = np.where(free & np.isfinite(lo), lo - margin, lo)
            hi = np.where(free & np.isfinite(hi), hi + margin, hi)
            b.lbz[idx], b.ubz[idx] = lo / b.zscale[idx], hi / b.zscale[idx]

    def fix_initial_control(self, u0) -> None:
        """Fix U_0 (normally free) to ``u0``: a re-plan continues from the applied control,
        so the rate limits see no jump."""
        b = self._built
        sl, _ = b.vars.slices["u"]
        idx = np.arange(sl.start, sl.start + self.model.nu)
        u0 = np.clip(np.asarray(u0, float).reshape(self.model.nu), self.model.u_lb,
                     self.model.u_ub)
        b.lbz[idx] = b.ubz[idx] = u0 / b.zscale[idx]

    # ----------------------------------------------------------- initial guess
    def default_guess(self) -> dict[str, np.ndarray]:
        """A guess from the boundary conditions alone (:func:`.guess.default_guess`; not
        checked: a solve without a guess checks it, :func:`.guess.checked_default_guess`)."""
        return default_guess(self.model, self.settings)

    def _checked_default_guess(self, start: str,
                               settings: Optional[OCPSettings] = None) -> dict[str, np.ndarray]:
        """:func:`.guess.checked_default_guess` of this OCP's problem for the default start
        ``start`` (``settings``: the start's), checked once per problem: a re-solve from the
        default guess takes it again, unchecked; another model (:meth:`resolve`) checks
        anew. A copy, which the solve may change."""
        done = self._checked_guesses.get(start)
        if done is None or done[0] is not self.problem:
            done = (self.problem, checked_default_guess(self.problem, settings))
            self._checked_guesses[start] = done
        return {k: v.copy() for k, v in done[1].items()}

    def guess_from_plan(self, plan: Plan) -> dict[str, np.ndarray]:
        """Re-grid a previous plan (any case, any N) as the initial guess."""
        return guess_from_plan(self.problem, self.transcription, plan)

    def complete_guess(self, guess: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Fill interior points and sensitivities consistent with the discretized
        equations (:func:`.guess.complete_guess`)."""
        return complete_guess(self.problem, self.transcription, guess)

    def _pack(self, guess: dict) -> np.ndarray:
        """Scaled NLP vector of a guess whose gains are given per node (or per block)."""
        b = self._built
        K = guess.get("K")
        if K is not None and len(K) == self.N + 1 and self.settings.gain_hold > 1:
            guess = {**guess, "K": K[::self.settings.gain_hold]}   # first node of each block
        return b.vars.pack(guess, b.zscale)

    def _start(self, guess: Plan | dict) -> np.ndarray:
        return self._pack(self.complete_guess(self._guess_values(guess)))

    def _guess_values(self, guess: Plan | dict) -> dict[str, np.ndarray]:
        """A given guess as checked node values (:func:`.guess.check_guess`; a plan
        re-gridded first, :func:`.guess.guess_from_plan`): ConfigError naming the entry."""
        if isinstance(guess, Plan):
            return check_guess(self.problem, self.guess_from_plan(guess), "guess (the plan)")
        return check_guess(self.problem, guess)

    # ------------------------------------------------------------------- solve
    def solve(self, guess: Optional[Plan | dict] = None) -> Plan:
        """Solve the NLP; raise :class:`SolveError` with IPOPT's status on failure.

        Without a guess, the robust cases are warm-started from a case-0 solve of the
        same settings and transcription (the default initial-guess strategy, ending on a
        trim when the case does, :meth:`_default_start`); case 0 starts from
        :meth:`default_guess`, or with ``terminal_trim`` from the case-0 plan without the
        trim end. With several starts for this case
        (``settings.starts``, :data:`~.settings.STARTS`) each is solved and the plan of
        the lowest total cost is kept (:meth:`solve_from_starts`).
        """
        if self.zero_order:
            if guess is None:
                raise ValueError("solve: a zero-order OCP solves from a guess with gains "
                                 "(solve_zero_order)")
            return self.solve_zero_order(guess)
        starts = self.settings.starts_of(self.case)
        if starts != ("guess",):
            return self.solve_from_starts(starts, guess)
        return self._solve_guess(guess)

    def _default_start(self) -> Plan | dict:
        """The default start: for a robust case, a case-0 solve of the same settings and
        transcription that ends on a trim when this case's plan does (``terminal_trim``)
        and does not otherwise; for case 0, :meth:`default_guess`, or with
        ``terminal_trim`` the case-0 plan without the trim end (a continuation: from the
        default guess the trim end alone lands in another local optimum).

        A robust case's start is solved with the ``start.`` solver options
        (:func:`start_settings`), those of ``solver_options`` over the settings'.

        From the trim-ending case 0 a trim-ending robust case starts feasible at its end:
        the flown case 3 takes 40 instead of 50 iterations to the same plan at N = 100
        (the update gain K S within 5e-7), its solve 16 % less time (docs/performance.md,
        "The flown plans"). Case 2 (never trim-ending) starts from the case-0 plan
        without the trim end."""
        st, trim = self.settings, self.problem.has_terminal_trim
        if self.case == Case.NOMINAL:
            if not trim:       # (every default start begins here: checked, as a file is)
                return self._checked_default_guess("default")
            first = st.with_(terminal_trim=False)
        else:
            first = st if trim or not st.terminal_trim else st.with_(terminal_trim=False)
            if self._start_options:
                first = first.with_(solver={**first.solver, **self._start_options})
            first = start_settings(first)       # with the start's solver options
        return RobustOCP(self.model, first, Case.NOMINAL, transcription=self.transcription,
                         **self.problem.terms()).solve()

    def _solve_guess(self, guess: Optional[Plan | dict]) -> Plan:
        if guess is None:
            guess = self._default_start()           # while this OCP builds (__init__)
        b = self._built
        z0 = np.clip(self._start(guess), b.lbz, b.ubz)
        plan = self._run(b.solver, z0)
        wall = plan.stats.solve_time_s
        for _ in range(3):                      # (one is the rule; tf moves little)
            if not self._hold_gains_through_delay(plan):
                break
            plan = self._run(b.solver, np.clip(self._start(plan), b.lbz, b.ubz))
            wall += plan.stats.solve_time_s
            plan.stats.solve_time_s = wall
        return plan

    def _hold_gains_through_delay(self, plan: Plan) -> bool:
        """No update before ``update_delay`` (docs/method.md 8.3) at the plan's own tf.

        The gains held at zero (:meth:`~.description.RobustProblem.delay_nodes`) are
        placed before the solve with tf_guess, else tf_upper. Node k's gain acts after
        t_{k-1} (the gains are interpolated from the zero node before it), so nodes
        0..d-1 are zero with (d - 1) tf / N >= update_delay. If the plan's tf puts a free
        gain's interval before the delay -- a plan faster than the guess, or no guess and
        tf well below tf_upper -- the blocks it needs are held at zero in this OCP's
        bounds and True is returned: the caller solves again from the plan."""
        st, pb = self.settings, self.problem
        if not pb.case.has_gains or st.update_delay <= 0 or self.zero_order:
            return False
        N = self.N
        d = min(N + 1, int(np.ceil(st.update_delay / plan.tf * N - 1e-9)) + 1)
        b = self._built
        sl, shape = b.vars.slices["K"]
        per_block = int(np.prod(shape[1:]))
        idx = np.arange(sl.start, sl.start + min(-(-d // st.gain_hold), shape[0]) * per_block)
        if not (np.any(b.lbz[idx] != 0.0) or np.any(b.ubz[idx] != 0.0)):
            return False
        b.lbz[idx] = b.ubz[idx] = 0.0
        return True

    def solve_from_starts(self, starts=STARTS, guess: Optional[Plan | dict] = None) -> Plan:
        """Solve from each start and keep the plan of the lowest total cost (the earlier
        start unless a later one is lower by more than :data:`TIE` of it, so that IPOPT's
        tolerance does not pick between equal optima): a robust case can have several
        local optima (the wings-level case 1 has one next to the nominal trajectory and a
        better one at the tf limit), and which one IPOPT reaches depends on the start.
        The starts:

        * ``guess``: ``guess`` as :meth:`solve` takes it (default: case 0's plan);
        * ``slow_climb``: the boundary-condition guess (:meth:`default_guess`) stretched
          over the longest flight, tf = ``final_time.upper``;
        * ``continuation``: the case solved first with every sensitivity weight (and
          terminal weight) x :data:`CONTINUATION_FACTOR` from ``guess``, then with the
          weights of the settings from that plan (a continuation in the weight from the
          side where the sensitivity term dominates).

        The plan's ``stats`` carry the winning ``start`` and every start's tf, cost,
        status and iterations (``starts``); ``solve_time_s`` is the time of all of them.
        Raise the first :class:`SolveError` if no start succeeds, and at once the one of a
        start that :func:`~.solve.stoppable` stopped.
        """
        tried, best, first_error, wall = {}, None, None, 0.0
        if guess is None and ("guess" in starts or "continuation" in starts):
            guess = self._default_start()            # solved once for both
        for name in starts:
            try:
                plan = self._solve_start(name, guess)
            except SolveError as e:
                if e.status == STOPPED:      # stoppable: no plan from the starts so far
                    raise
                first_error = first_error or e
                wall += e.solve_time_s
                tried[name] = {"status": e.status, "iterations": e.iterations}
                continue
            wall += plan.stats.solve_time_s
            tried[name] = {"tf": plan.tf, "cost": plan.cost["total"],
                           "status": plan.stats.status, "iterations": plan.stats.iterations}
            # lower by more than TIE of the best's magnitude (a Mayer term such as -h(tf)
            # makes the cost negative, where best * (1 - TIE) would be above best)
            if best is None or plan.cost["total"] < best[1].cost["total"] - TIE * abs(
                    best[1].cost["total"]):
                best = (name, plan, self._last)
        if best is None:
            raise first_error
        name, plan, self._last = best
        plan.stats.start, plan.stats.starts, plan.stats.solve_time_s = name, tried, wall
        return plan

    def _solve_start(self, name: str, guess: Optional[Plan | dict]) -> Plan:
        if name == "guess":
            return self._solve_guess(guess)
        if name == "slow_climb":
            st = self.settings
            return self._solve_guess(self._checked_default_guess(
                "slow_climb", st.with_(tf_guess=st.tf_upper)))
        if name == "continuation":
            if not self.case.has_sensitivity:
                raise SolveError(f"case {int(self.case)}: no sensitivity weight to continue "
                                 "in", "not_applicable", 0)
            st = self.settings
            tw = self.problem.terminal_weights       # both per unit of S^2 (converted)
            heavy = st.with_(starts={}, weight_units="sensitivity",
                             weights=self.weights * CONTINUATION_FACTOR,
                             terminal_weights=None if tw is None else tw * CONTINUATION_FACTOR)
            first = RobustOCP(self.model, heavy, self.case, solver_options=self.solver_options,
                              transcription=self.transcription,
                              **self.problem.terms()).solve(guess)
            return self._solve_guess(first)
        raise ValueError(f"start {name!r} is not one of {list(STARTS)}")

    def _run(self, solver: ca.Function, z0: np.ndarray, lam_x0=None, lam_g0=None) -> Plan:
        b = self._built
        args = dict(x0=z0, lbx=b.lbz, ubx=b.ubz, lbg=b.lbg, ubg=b.ubg, p=b.params)
        if lam_x0 is not None:
            args.update(lam_x0=lam_x0, lam_g0=lam_g0)
        sol = run_ipopt(solver, args, b.shared.lock, self.case)
        # primal-dual solution, kept for a warm re-solve (resolve)
        self._last = {"z": sol.z, "lam_x": sol.lam_x, "lam_g": sol.lam_g}
        vals = b.vars.unpack(sol.z, b.zscale)
        cost = tuple(float(v) for v in b.terms(sol.z, b.params))
        K = vals.get("K")
        return make_plan(self.problem, self.transcription, vals, cost, sol.stats,
                         None if K is None else self.problem.expand_gains(K))

    # ---------------------------------------------------------------- re-solve
    def warm_solver(self) -> ca.Function:
        """The IPOPT instance of :meth:`resolve` (of the later iterations of
        :meth:`solve_zero_order` for a zero-order OCP; built on first use, shared like the
        cold one by every OCP of the same structure)."""
        return self._built.shared.warm(ZERO_ORDER_WARM_OPTIONS if self.zero_order
                                       else WARM_START_OPTIONS)

    def resolve(self, x0=None, parameters=None, u0=None, guess=None) -> Plan:
        """Re-solve after the initial state or the parameter estimate changed, warm-started
        from this OCP's previous primal-dual solution (IPOPT ``warm_start_init_point``).

        ``x0``: new initial state (every state's initial value fixed to it, bounds relaxed
        to contain it, as :meth:`Model.with_initial_state`); ``parameters``: new list of
        :class:`~.model.Parameter` (nominal p0 and interval P, e.g. the estimate and its
        confidence, see :func:`~.replan.shrunk_parameters`); ``u0``: fix the initial
        control (:meth:`fix_initial_control`); ``guess``: a primal guess (Plan or dict)
        instead of the previous solution (multipliers are still the previous ones).
        The NLP is not rebuilt: only bounds and parameters change (the variable and row
        scales stay those of this OCP). A changed model resets the bounds, so pass ``u0``
        again if the initial control was fixed. Without a previous solve this is
        :meth:`solve`.
        """
        if self.zero_order:
            raise ValueError("resolve: a zero-order OCP re-solves with solve_zero_order")
        last = self._last
        model = self.model
        if x0 is not None:
            model = model.with_initial_state(x0)
        if parameters is not None:
            model = model.with_parameters(parameters)
        if model is not self.model:
            self._rebound(model)
        if u0 is not None:
            self.fix_initial_control(u0)
        if last is None:
            return self.solve(guess)
        b = self._built
        z0 = last["z"] if guess is None else self._start(guess)
        z0 = np.clip(z0, b.lbz, b.ubz)
        return self._run(self.warm_solver(), z0, last["lam_x"], last["lam_g"])

    def _rebound(self, model: Model) -> None:
        """Take the variable bounds and NLP parameters of another model of the same
        structure (the built scales are kept: they are part of the NLP's expressions)."""
        pb = RobustProblem(model, self.settings, self.case, **self.problem.terms())
        V = declare_variables(pb, self.transcription, frozen=self.zero_order)
        _, lbz, ubz, zscale = V.vector()
        b = self._built
        if V.slices != b.vars.slices:
            raise ValueError("resolve: the new model changes the NLP's layout")
        self.problem = pb
        b.lbz = lbz * zscale / b.zscale     # re-scale the bounds with the built scales
        b.ubz = ubz * zscale / b.zscale
        nf = b.frozen.size if b.frozen else 0
        b.params = np.concatenate([model.p0, pb.worst_case_deltas().ravel(), b.zscale,
                                   b.gscale, b.params[b.params.size - nf:]])

    # -------------------------------------------------------------- zero order
    def solve_zero_order(self, guess: Plan | dict,
                         max_iterations: int = ZERO_ORDER_ITERATIONS,
                         tol: float = ZERO_ORDER_TOL,
                         margin: float = ZERO_ORDER_MARGIN) -> Plan:
        """A zero-order robust solve (zoRO; Zanelli et al. 2021, Frey et al. 2023) of an
        OCP built with ``zero_order=True``: the gains K are those of ``guess`` (a Plan
        or a dict with ``K``, re-gridded and clipped into the gain bounds (11)) and are
        kept; the sensitivities are frozen, so the NLP has the size of case 0.

        Each iteration solves the NLP over tf, x and u with S and K as parameters: (2),
        the nominal bounds and rates (5), and (13)-(15) for the updated controls
        u + G d, G = K S, at the worst-case offsets d, which are then numbers: the
        control bounds tightened by max_d G d and min_d G d (variable bounds), the rate
        rows by the change of G d over each interval (:meth:`_zero_order_numbers`); the
        sensitivity cost (1) is int sum w S^2 dt of the frozen S; the gain-rate limit is a
        lower bound on tf (tf >= N max |dK| / kdot_max). Then S is propagated along the
        new trajectory by the discretized closed-loop sensitivity ODE (9) with those gains
        (:func:`.guess.discrete_sensitivity`, the NLP's own trapezoidal recursion), and
        the rows and bounds are evaluated again with it. ``margin`` (of each control's
        scale, default none) tightens the back-offs of each solve beyond those of its S,
        so that they may still hold once S has moved with the trajectory and the loop ends
        sooner, for a more conservative plan (:data:`ZERO_ORDER_MARGIN`); the check is
        against the back-offs themselves. Once none is violated by more
        than ``tol`` (in the NLP's scaling) the result is a feasible point of the full
        robust NLP of this case with the gains held, with S consistent with x, u and K;
        it is not that NLP's optimum (the back-offs' dependence on the trajectory is left
        out, and K is not optimized). The first iteration starts IPOPT cold from
        ``guess``, the next ones warm from the previous primal-dual solution.

        Raise :class:`SolveError` with IPOPT's status if an iteration fails, with status
        ``zero_order_infeasible`` if the back-offs leave a control no room at a node (a
        fixed initial control included), and with ``zero_order_not_converged`` if a row is
        still violated after ``max_iterations``. The plan's ``config["zero_order"]``:
        iterations, IPOPT iterations per iteration and the final violation."""
        if not self.zero_order:
            raise ValueError("solve_zero_order: the OCP was not built with zero_order=True")
        if not 1 <= int(max_iterations) <= 100:
            raise ValueError(f"max_iterations: {max_iterations} is outside [1, 100]")
        if not 0.0 < tol < 1.0:
            raise ValueError(f"tol: {tol} is outside (0, 1)")
        if not 0.0 <= margin <= 0.1:
            raise ValueError(f"margin: {margin} is outside [0, 0.1]")
        pb, b = self.problem, self._built
        g = self._guess_values(guess)
        if g.get("K") is None:
            raise ValueError("solve_zero_order: the guess has no gains K to hold")
        K = np.asarray(g["K"], float)
        if len(K) != self.N + 1:
            K = pb.expand_gains(K)
        lo, hi = (pb.expand_gains(v) for v in pb.gain_bounds())
        K = np.clip(K, lo, hi)
        g = self.complete_guess({k: v for k, v in g.items() if k != "S"} | {"K": K})
        S = g["S"]                      # (9) along the guess, with the held gains
        params, lbz, ubz = self._zero_order_numbers(S, K, margin)
        z = np.clip(b.vars.pack(g, b.zscale), lbz, ubz)
        lam, wall, per_iteration, violation = None, 0.0, [], np.inf
        rows = b.shared.row_function()
        b.params = params
        for _ in range(int(max_iterations)):
            args = dict(x0=z, lbx=lbz, ubx=ubz, lbg=b.lbg, ubg=b.ubg, p=params)
            if lam is not None:
                args.update(lam_x0=lam[0], lam_g0=lam[1])
            solver = b.solver if lam is None else self.warm_solver()
            try:
                sol = run_ipopt(solver, args, b.shared.lock, self.case)
            except SolveError as e:
                raise SolveError(f"zero-order iteration {len(per_iteration) + 1}: the case "
                                 f"{int(self.case)} NLP with S and K held did not converge",
                                 e.status, sum(per_iteration) + e.iterations,
                                 wall + e.solve_time_s) from e
            wall += sol.stats.solve_time_s
            per_iteration.append(sol.stats.iterations)
            z, lam = sol.z, (sol.lam_x, sol.lam_g)
            vals = b.vars.unpack(z, b.zscale)
            t = np.linspace(0.0, float(vals["tf"][0]), self.N + 1)
            S = discrete_sensitivity(self.model, t, vals["x"], vals["u"], K)
            exact, lbz, ubz = self._zero_order_numbers(S, K)       # the check: no margin
            gz = np.asarray(rows(z, exact)).ravel()
            violation = float(max(np.max(b.lbg - gz, initial=0.0),
                                  np.max(gz - b.ubg, initial=0.0),
                                  np.max(lbz - z, initial=0.0), np.max(z - ubz, initial=0.0)))
            params = exact
            if violation > tol and margin:
                params, lbz, ubz = self._zero_order_numbers(S, K, margin)
            b.params = params
            if violation <= tol:
                break
        else:
            raise SolveError(
                f"zero-order solve: the rows are violated by {violation:.3g} with the "
                f"propagated sensitivities after {len(per_iteration)} iterations "
                f"(tolerance {tol:g})", "zero_order_not_converged", sum(per_iteration), wall)
        cost = tuple(float(v) for v in b.terms(z, b.params))
        stats = SolverStats(status=sol.stats.status, iterations=sum(per_iteration),
                            solve_time_s=wall)
        plan = make_plan(pb, self.transcription, {**vals, "S": S}, cost, stats, K)
        plan.config = {**plan.config, "zero_order": {
            "iterations": len(per_iteration), "ipopt_iterations": per_iteration,
            "violation": violation, "margin": float(margin)}}
        return plan

    def _gain_rate_final_time(self, K_blocks: np.ndarray) -> float:
        """The gain-rate limit |K_{k+1} - K_k| <= (tf / N) kdot_max with the gains held:
        tf >= N max |dK| / kdot_max over the block boundaries (0 without the limit)."""
        kr = self.settings.gain_rate_limit
        if kr is None or len(K_blocks) < 2:
            return 0.0
        return float(self.N * np.max(np.abs(np.diff(K_blocks, axis=0))) / kr)

    def _zero_order_numbers(self, S: np.ndarray, K: np.ndarray, margin: float = 0.0):
        """(NLP parameters, lbz, ubz) of the zero-order NLP for the frozen S (N + 1, nx,
        np) and the held gains K (N + 1, nu, nx): the worst-case offsets G d of the update
        gain G = K S tighten the control bounds (14), (15) (variable bounds; a fixed
        control, such as a re-plan's initial one, must leave room for them) and, by their
        change over each interval, the rate rows (parameters, :func:`~.nlp.declare_frozen`);
        the gain-rate limit bounds tf from below (:meth:`_gain_rate_final_time`).
        ``margin`` (of each control's scale) tightens the back-offs further, except for a
        fixed control (it is checked against the back-offs alone)."""
        pb, b, m = self.problem, self._built, self.model
        blocks = K[::self.settings.gain_hold]
        vals = {"S": S, "K": blocks}
        lbz, ubz = b.lbz.copy(), b.ubz.copy()
        tf_at = b.vars.slices["tf"][0].start
        lbz[tf_at] = max(lbz[tf_at], self._gain_rate_final_time(blocks) / b.zscale[tf_at])
        if pb.has_update_constraints:
            off = np.einsum("kij,kjl,dl->kdi", K, S, pb.worst_case_deltas())  # G_k d
            ridx = pb.rate_limited()
            change = np.diff(off, axis=0)[:, :, ridx]
            extra = margin * pb.scales().u                         # (nu,) physical
            vals["rate_backoff_hi"] = np.maximum(change.max(axis=1), 0.0) + extra[ridx]
            vals["rate_backoff_lo"] = np.maximum(-change.min(axis=1), 0.0) + extra[ridx]
            sl = b.vars.slices["u"][0]
            sc = b.zscale[sl]
            lo = (m.u_lb + np.maximum(-off.min(axis=1), 0.0)).ravel() / sc
            hi = (m.u_ub - np.maximum(off.max(axis=1), 0.0)).ravel() / sc
            fixed = b.lbz[sl] == b.ubz[sl]
            room = lo + margin <= hi - margin                      # (no margin where it
            lo_m, hi_m = np.where(room, lo + margin, lo), np.where(room, hi - margin, hi)
            lbz[sl] = np.where(fixed, b.lbz[sl], np.maximum(b.lbz[sl], lo_m))  # leaves none)
            ubz[sl] = np.where(fixed, b.ubz[sl], np.minimum(b.ubz[sl], hi_m))
            bad = np.flatnonzero((lbz[sl] > ubz[sl] + 1e-12)
                                 | (fixed & ((b.lbz[sl] < lo - 1e-9) | (b.lbz[sl] > hi + 1e-9))))
            if bad.size:
                k, j = divmod(int(bad[0]), m.nu)
                raise SolveError(
                    f"zero-order solve: at node {k} the worst-case updates u + K S d leave "
                    f"control {m.control_names[j]!r} no room within its bounds "
                    f"[{m.u_lb[j]:g}, {m.u_ub[j]:g}]", "zero_order_infeasible", 0)
        frozen = b.frozen.pack(vals, np.ones(b.frozen.size))
        return np.concatenate([b.params[:b.params.size - b.frozen.size], frozen]), lbz, ubz


def pipelined(makers: Iterable[Callable[[], "RobustOCP"]]) -> Iterator["RobustOCP"]:
    """The OCPs of ``makers`` in order, each made (its build started, :class:`RobustOCP`)
    as the one before it is handed out: the next NLP builds while the caller solves the
    current one, two at a time on two cores."""
    made: list[RobustOCP] = []
    for make in makers:
        made.append(make())                 # built from now on, beside the solve of
        if len(made) == 2:                  # the one before it, handed out here
            yield made.pop(0)
    yield from made


def start_settings(settings: OCPSettings) -> OCPSettings:
    """The settings of the case-0 solve that the robust cases of ``settings`` start from:
    the ``solver`` section with its ``start.<option>`` keys in place of
    ``case0.<option>`` (:func:`~.options.start_options`); ``settings`` itself without them.

    The shipped config solves case 0's own plan with ``case0.mu_init`` 1e-2 (35 instead
    of 87 iterations to the same optimum at N = 100) and the start with ``start.mu_init``
    1e-3: on coarse grids the two reach different local optima, and the robust cases'
    gains fly well from the start of 1e-3 (docs/performance.md, "Case 0 in 35
    iterations")."""
    solver = start_options(settings.solver)
    return settings if solver == dict(settings.solver) else settings.with_(solver=solver)


def start_plan(model: Model, settings: OCPSettings, plan0: Optional[Plan] = None) -> Plan:
    """The case-0 plan that the robust cases of ``settings`` start from: ``plan0`` (case
    0's own plan of ``settings``) when the start's solver options are case 0's, else
    case 0 solved with them (:func:`start_settings`)."""
    first = start_settings(settings)
    if plan0 is not None and first is settings:
        return plan0
    return RobustOCP(model, first, Case.NOMINAL).solve()


def solve_case(problem, case: Case | int, guess: Optional[Plan] = None, **overrides) -> Plan:
    """Convenience: solve one case of a loaded :class:`~robust_traj_ros.core.problem.Problem`
    (``overrides``: :class:`OCPSettings` fields)."""
    settings = problem.ocp.with_(**overrides) if overrides else problem.ocp
    return RobustOCP(problem.model, settings, case).solve(guess)
