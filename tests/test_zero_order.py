"""The zero-order robust solve (RobustOCP.solve_zero_order) and the re-plan that uses it.

Judged against the full robust NLP of the same case, which the zero-order NLP is not:
its constraint rows (the sensitivity defects of (9), the gain-rate rows, (13)-(15)) are
evaluated at the zero-order plan (its sensitivity defects check the propagated S), and
its optimum bounds the zero-order cost from below.
"""

import threading

import numpy as np
import pytest

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.evaluation.flight import LoopSettings
from robust_traj_ros.core.ocp.cache import CACHE
from robust_traj_ros.core.ocp.replan import replan_remaining, shrunk_parameters
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP
from robust_traj_ros.core.ocp.solve import STOPPED, SolveError, stoppable
from robust_traj_ros.core.ocp.transcription import HermiteSimpson

N = 30


@pytest.fixture(scope="module")
def flight(problem):
    """The flown formulation (case 3, N = 30) and its plan."""
    st = problem.flight_ocp.with_(nodes=N)
    return st, RobustOCP(problem.model, st, 3).solve()


def _full_rows(problem, st, model, plan, case=3):
    """The largest violation of the full NLP's rows and of its variable bounds at a plan
    (scaled as IPOPT sees them)."""
    full = RobustOCP(model, st, case)
    b = full._built
    z = b.vars.pack({"tf": [plan.tf], "x": plan.x, "u": plan.u, "S": plan.S,
                     "K": plan.K[::st.gain_hold]}, b.zscale)
    g = np.asarray(b.shared.row_function()(z, b.params)).ravel()
    rows = max(np.max(b.lbg - g), np.max(g - b.ubg), 0.0)
    bounds = max(np.max(b.lbz - z), np.max(z - b.ubz), 0.0)
    return rows, bounds


@pytest.mark.parametrize("case", [2, 3])
def test_a_zero_order_plan_is_feasible_for_the_full_robust_nlp(problem, flight, case):
    """A new estimate (CD0 +10 %, P shrunk): the zero-order plan satisfies every row of the
    full NLP of its case (case 2 with its bounded updates), whose own sensitivity defects
    the propagated S meets (an SX graph against the numeric recursion), and the full
    optimum is at most as costly."""
    st, plan = flight
    if case == 2:
        plan = RobustOCP(problem.model, st, 2).solve()
    m2 = problem.model.with_parameters(shrunk_parameters(problem.model,
                                                         1.1 * problem.model.p0, [5e-4]))
    zo = RobustOCP(m2, st, case, zero_order=True).solve_zero_order(plan)
    info = zo.config["zero_order"]
    assert 1 <= info["iterations"] <= 10 and info["violation"] <= 1e-6
    rows, bounds = _full_rows(problem, st, m2, zo, case)
    assert rows <= 2e-6 and bounds <= 1e-7
    np.testing.assert_allclose(zo.K, plan.K, rtol=0, atol=1e-12)   # held (the same grid)
    full = RobustOCP(m2, st, case).solve(plan)
    assert full.cost["total"] <= zo.cost["total"] * (1 + 1e-9)
    assert zo.tf == pytest.approx(full.tf, rel=0.015)      # observed 0.9 % at N = 30
    assert zo.stats.iterations == sum(info["ipopt_iterations"])


def test_the_gain_rate_limit_bounds_the_final_time(problem, flight):
    """With the gains held, |K_{k+1} - K_k| <= (tf / N) kdot_max is a lower bound on tf:
    gains that step by kdot_max * 9.5 / N per node allow no plan faster than 9.5 s."""
    st, plan = flight
    ocp = RobustOCP(problem.model, st, 3, zero_order=True)
    K = plan.gain(plan.t).copy()
    ramp = st.gain_rate_limit * 9.5 / N * (np.arange(N + 1) - ocp.delay_nodes() + 1)
    K[:, 0, 5] = np.clip(ramp, 0.0, st.gain_upper)   # C_L on V, from the first free node
    guess = {"tf": np.array([plan.tf]), "x": plan.x, "u": plan.u, "K": K}
    assert ocp._gain_rate_final_time(K) == pytest.approx(9.5)
    try:
        zo = ocp.solve_zero_order(guess)
    except SolveError as e:          # the ramp may not fit the worst-case rows: then it
        assert e.status != STOPPED   # says so; the bound itself is the claim above
        return
    assert zo.tf >= 9.5 - 1e-6
    dK = np.abs(np.diff(zo.K, axis=0)).max()
    assert dK <= zo.tf / N * st.gain_rate_limit * (1 + 1e-6)


def test_misuse_is_refused_with_the_reason(problem, flight):
    st, plan = flight
    with pytest.raises(ValueError, match="zero_order: needs a case with gains"):
        RobustOCP(problem.model, st, 1, zero_order=True)
    with pytest.raises(ValueError, match="trapezoidal"):
        RobustOCP(problem.model, st, 3, transcription=HermiteSimpson(), zero_order=True)
    ocp = RobustOCP(problem.model, st, 3, zero_order=True)
    with pytest.raises(ValueError, match="solves from a guess with gains"):
        ocp.solve()
    with pytest.raises(ValueError, match="resolve: a zero-order OCP"):
        ocp.resolve()
    with pytest.raises(ValueError, match=r"max_iterations: 0 is outside \[1, 100\]"):
        ocp.solve_zero_order(plan, max_iterations=0)
    with pytest.raises(ValueError, match=r"tol: 0.0 is outside \(0, 1\)"):
        ocp.solve_zero_order(plan, tol=0.0)
    with pytest.raises(ValueError, match=r"margin: -1e-05 is outside \[0, 0.1\]"):
        ocp.solve_zero_order(plan, margin=-1e-5)
    with pytest.raises(ValueError, match="the guess has no gains K"):
        ocp.solve_zero_order({"tf": np.array([plan.tf]), "x": plan.x, "u": plan.u})
    with pytest.raises(ValueError, match="the OCP was not built with zero_order=True"):
        RobustOCP(problem.model, st, 3).solve_zero_order(plan)
    with pytest.raises(ConfigError, match="replan_method: 'fast' is not one of"):
        LoopSettings(replan=True, replan_method="fast")
    with pytest.raises(ValueError, match="method: 'fast' is not one of"):
        replan_remaining(problem.model, st, 3, plan, 3.0, plan.state(3.0), [0.0165],
                         [5e-4], method="fast")


def test_a_margin_ends_the_loop_sooner_with_a_feasible_more_conservative_plan(problem,
                                                                               flight):
    """Without a margin the new estimate's re-plan needs a second solve (the back-offs
    of the propagated S exceed those of the first solve's); with back-offs tightened by
    5e-5 of each control's scale one solve is enough. The plan is feasible for the full
    NLP all the same, and slower, the price of the margin."""
    st, plan = flight
    m2 = problem.model.with_parameters(shrunk_parameters(problem.model,
                                                         1.1 * problem.model.p0, [5e-4]))
    exact = RobustOCP(m2, st, 3, zero_order=True).solve_zero_order(plan)
    fast = RobustOCP(m2, st, 3, zero_order=True).solve_zero_order(plan, margin=5e-5)
    assert exact.config["zero_order"]["iterations"] >= 2
    assert fast.config["zero_order"]["iterations"] == 1
    assert fast.config["zero_order"]["violation"] <= 1e-6
    rows, bounds = _full_rows(problem, st, m2, fast)
    assert rows <= 2e-6 and bounds <= 1e-7
    assert exact.tf < fast.tf < exact.tf * (1 + 1e-3)     # observed +2.1 ms of 10.016 s


def test_the_replan_passes_its_margin_to_the_zero_order_solve(problem, flight):
    st, plan = flight
    runs = {m: replan_remaining(problem.model, st, 3, plan, 5.0, plan.state(5.0), [0.0165],
                                [5e-4], u_now=plan.control(5.0), zero_order_margin=m)
            for m in (0.0, 5e-5)}
    assert runs[0.0].config["zero_order"]["iterations"] >= 2
    fast = runs[5e-5].config["zero_order"]
    assert fast["iterations"] == 1 and fast["margin"] == 5e-5
    assert fast["ipopt_iterations"] == [runs[5e-5].stats.iterations]
    assert runs[0.0].tf < runs[5e-5].tf


def test_a_zero_order_solve_that_does_not_converge_says_so(problem, flight):
    st, plan = flight
    m2 = problem.model.with_parameters(shrunk_parameters(problem.model,
                                                         1.1 * problem.model.p0, [5e-4]))
    with pytest.raises(SolveError, match="violated by") as e:
        RobustOCP(m2, st, 3, zero_order=True).solve_zero_order(plan, max_iterations=1,
                                                               tol=1e-15)
    assert e.value.status == "zero_order_not_converged" and e.value.iterations > 0


def test_back_offs_that_leave_a_control_no_room_are_infeasible(problem, flight):
    """Worst-case offsets K S d wider than a control's range leave no nominal control
    there: the zero-order numbers name the node and the control (IPOPT would be handed
    lbx > ubx). The numbers themselves: the tightened bounds and rate back-offs of
    (14), (15) for the frozen S."""
    st, plan = flight
    ocp = RobustOCP(problem.model, st, 3, zero_order=True)
    m, K, S = problem.model, plan.K, plan.S
    params, lbz, ubz = ocp._zero_order_numbers(S, K)
    b = ocp._built
    sl = b.vars.slices["u"][0]
    off = np.einsum("kij,kjl,dl->kdi", K, S, ocp.worst_case_deltas())
    hi = np.minimum(m.u_ub, m.u_ub - off.max(axis=1))
    np.testing.assert_allclose(ubz[sl].reshape(N + 1, m.nu) * b.zscale[sl].reshape(N + 1, -1),
                               np.minimum(hi, b.ubz[sl].reshape(N + 1, -1)
                                          * b.zscale[sl].reshape(N + 1, -1)), rtol=1e-12)
    with pytest.raises(SolveError, match=r"at node \d+ the worst-case updates u \+ K S d "
                                         r"leave control '\w+' no room") as e:
        ocp._zero_order_numbers(1e3 * S, K)
    assert e.value.status == "zero_order_infeasible"


def _replan(problem, st, plan, **kw):
    t_now = 3.0
    return replan_remaining(problem.model, st, 3, plan, t_now, plan.state(t_now), [0.0165],
                            [5e-4], u_now=plan.control(t_now), **kw)


def test_the_zero_order_replan_reuses_its_build_and_falls_back_to_the_full_one(
        problem, flight, monkeypatch):
    """The default re-plan is the zero-order one: a second one builds nothing; when it
    fails the full re-solve makes the plan, and the plan says so."""
    st, plan = flight
    first = _replan(problem, st, plan)
    note = first.config["replan"]
    assert note["method"] == "zero_order" and note["initial_control_fixed"]
    assert "state_bounds_widened" in note
    keys = CACHE.keys()
    assert _replan(problem, st, plan).config["replan"]["method"] == "zero_order"
    assert CACHE.keys() == keys
    np.testing.assert_allclose(first.x[0], plan.state(3.0), atol=1e-9)

    def fail(self, guess, **kw):
        raise SolveError("zero-order solve: forced", "zero_order_not_converged", 3)
    monkeypatch.setattr(RobustOCP, "solve_zero_order", fail)
    fallback = _replan(problem, st, plan)
    note = fallback.config["replan"]
    assert note["method"] == "full" and note["initial_control_fixed"]
    assert note["zero_order_status"] == "zero_order_not_converged"
    full = _replan(problem, st, plan, method="full")
    assert full.config["replan"]["method"] == "full"
    assert "zero_order_status" not in full.config["replan"]
    np.testing.assert_array_equal(fallback.x, full.x)


def test_a_replan_without_a_zero_order_nlp_is_the_full_one(problem, flight):
    """Hermite-Simpson has no zero-order NLP (its S is not the trapezoidal recursion): the
    default re-plan of such a problem is the full re-solve, not an error."""
    st, _ = flight
    hs = st.with_(method="hermite-simpson")
    plan = RobustOCP(problem.model, hs, 3).solve()
    new = _replan(problem, hs, plan)
    note = new.config["replan"]
    assert note["method"] == "full" and "zero_order_status" not in note
    assert new.method == "hermite-simpson"


def test_a_stopped_zero_order_replan_is_not_retried(problem, flight, monkeypatch):
    st, plan = flight
    calls = []
    real = RobustOCP.solve

    def counted(self, guess=None):
        calls.append(self.zero_order)
        return real(self, guess)
    monkeypatch.setattr(RobustOCP, "solve", counted)
    stop = threading.Event()
    stop.set()
    with stoppable(stop), pytest.raises(SolveError) as e:
        _replan(problem, st, plan)
    assert e.value.status == STOPPED and calls == []    # no full re-solve after the stop
