"""Correctness of the speed levers (docs/performance.md). No wall-clock asserts: each lever must
give the same plan (tf, cost) as the reference formulation; the timings are in
benchmarks/run_all.py and docs/performance.md."""

import threading

import casadi as ca
import numpy as np
import pytest

from robust_traj_ros.core.ocp.cache import CACHE
from robust_traj_ros.core.ocp.options import ipopt_options, start_options
from robust_traj_ros.core.ocp.replan import replan_remaining, shrunk_parameters
from robust_traj_ros.core.ocp.robust_ocp import (
    RobustOCP,
    clear_build_cache,
    discrete_sensitivity,
    start_plan,
    start_settings,
)
from robust_traj_ros.core.ocp.solve import (
    STOPPED,
    WARM_START_OPTIONS,
    SolveError,
    ipopt_derivatives,
    stoppable,
)

N = 30
REL = 1e-6


def same(a, b, rel=REL):
    assert a.tf == pytest.approx(b.tf, rel=rel)
    assert a.cost["total"] == pytest.approx(b.cost["total"], rel=rel)
    assert a.cost["sensitivity"] == pytest.approx(b.cost["sensitivity"], rel=max(rel, 1e-4),
                                                  abs=1e-9)


@pytest.fixture(scope="module")
def small(problem):
    st = problem.ocp.with_(nodes=N)
    plans = {0: RobustOCP(problem.model, st, 0).solve()}
    for c in (1, 2, 3):
        plans[c] = RobustOCP(problem.model, st, c).solve(plans[0])
    return st, plans


# ------------------------------------------------ derivatives generated once
def test_the_derivatives_given_to_ipopt_are_the_ones_it_would_generate(problem):
    """ipopt_derivatives against IPOPT's interface's own functions (a solver built without
    them): the same values, bit for bit, at random points."""
    ocp = RobustOCP(problem.model, problem.ocp.with_(nodes=N), 3)
    sh = ocp._built.shared
    own = ca.nlpsol("reference", "ipopt", sh.nlp, sh.opts)     # generates its own
    rng = np.random.default_rng(7)
    for name in ("nlp_grad_f", "nlp_jac_g", "nlp_hess_l"):
        ours, ref = sh.solver.get_function(name), own.get_function(name)
        assert ours.sparsity_out(ours.n_out() - 1) == ref.sparsity_out(ref.n_out() - 1)
        args = [rng.standard_normal(ref.sparsity_in(i).shape) for i in range(ref.n_in())]
        for a, b in zip(ours.call(args), ref.call(args)):
            assert np.array_equal(np.array(a), np.array(b)), name


def test_the_warm_solver_takes_the_cold_ones_derivatives(problem):
    sh = RobustOCP(problem.model, problem.ocp.with_(nodes=N), 2)._built.shared
    warm = sh.warm(WARM_START_OPTIONS)
    for name, key in (("nlp_grad_f", "grad_f"), ("nlp_jac_g", "jac_g"),
                      ("nlp_hess_l", "hess_lag")):
        assert hash(sh.solver.get_function(name)) == hash(sh.instance_options[key]) == \
            hash(warm.get_function(name)), name                  # one function, not a copy


# ------------------------------------------------------------------ stop check
def test_the_stop_check_leaves_the_iterates_bit_for_bit(problem, small):
    """Every IPOPT instance carries the iteration callback of ``stoppable``; a solver built
    without it reaches the same solution, bit for bit, in the same iterations."""
    st, plans = small
    ocp = RobustOCP(problem.model, st, 3)
    b, sh = ocp._built, ocp._built.shared
    assert "iteration_callback" in sh.instance_options
    args = dict(x0=ocp._start(plans[0]), lbx=b.lbz, ubx=b.ubz, lbg=b.lbg, ubg=b.ubg,
                p=b.params)
    plain = ca.nlpsol("plain", "ipopt", sh.nlp, dict(sh.opts, **ipopt_derivatives(sh.nlp)))
    a, c = sh.solver(**args), plain(**args)
    assert sh.solver.stats()["iter_count"] == plain.stats()["iter_count"]
    assert sh.solver.stats()["return_status"] == "Solve_Succeeded"
    for key in ("x", "lam_g", "lam_x"):
        assert np.array_equal(np.array(a[key]), np.array(c[key])), key


class _SetAfter(threading.Event):
    """An event that reads as set from its n-th check on: the stop check asks once per
    IPOPT iteration (iteration 0 included)."""

    def __init__(self, n):
        super().__init__()
        self.n, self.checks = n, 0

    def is_set(self):
        self.checks += 1
        return self.checks >= self.n


def test_stoppable_ends_the_solve_of_its_thread_at_the_next_iteration(problem, small):
    st, plans = small
    ocp = RobustOCP(problem.model, st, 3)
    ev = _SetAfter(5)
    with stoppable(ev), pytest.raises(SolveError) as e:
        ocp.solve(plans[0])
    assert e.value.status == STOPPED and e.value.iterations == 4
    assert ev.checks == 5
    # the same event, already set, in another thread's scope: this thread's solve runs on
    done = threading.Event()
    done.set()
    box = {}
    th = threading.Thread(target=lambda: box.update(cm=stoppable(done).__enter__()))
    th.start()
    th.join()
    assert ocp.solve(plans[0]).stats.status == "Solve_Succeeded"
    # and after the block, nothing stops this thread's solves
    with stoppable(done):
        pass
    assert ocp.solve(plans[0]).stats.status == "Solve_Succeeded"


def test_a_stopped_start_stops_a_solve_of_several_starts(problem, small, monkeypatch):
    """Case 1 tries several starts (``ocp.starts``). Stopped during its second start, after
    the first succeeded, the solve raises the stop: no plan of the starts so far."""
    st, plans = small
    ocp = RobustOCP(problem.model, st, 1)
    starts = st.starts_of(1)
    assert len(starts) > 1 and starts[0] == "guess", starts
    ev, seen, real = threading.Event(), [], RobustOCP._solve_start

    def solve_start(self, name, guess):
        seen.append(name)
        if len(seen) == 2:
            ev.set()
        return real(self, name, guess)

    monkeypatch.setattr(RobustOCP, "_solve_start", solve_start)
    with stoppable(ev), pytest.raises(SolveError) as e:
        ocp.solve(plans[0])
    assert e.value.status == STOPPED and seen == list(starts[:2]), (e.value, seen)


# ------------------------------------------------------------ structure cache
def test_cached_build_is_the_same_solver_and_the_same_plan(problem, small):
    st, plans = small
    a = RobustOCP(problem.model, st, 3)
    b = RobustOCP(problem.model, st, 3)
    assert a._built.shared is b._built.shared              # built once
    assert a._built.lbz is not b._built.lbz               # bounds are per instance
    clear_build_cache()
    c = RobustOCP(problem.model, st, 3)
    assert c._built.shared is not a._built.shared
    pa, pc = a.solve(plans[0]), c.solve(plans[0])
    assert pa.tf == pc.tf and pa.cost == pc.cost            # bit-identical
    np.testing.assert_array_equal(pa.K, pc.K)


def test_cache_is_bounded_lru_and_can_be_turned_off(problem, small, monkeypatch):
    st, _ = small
    m = problem.model
    clear_build_cache()
    monkeypatch.setattr(CACHE, "max_entries", 2)
    a = RobustOCP(m, st, 0)._built.shared
    b = RobustOCP(m, st, 1)._built.shared
    assert RobustOCP(m, st, 0)._built.shared is a          # hit: 0 becomes most recent
    RobustOCP(m, st, 2)._built                             # built: evicts 1, the least recent
    assert RobustOCP(m, st, 0)._built.shared is a
    assert RobustOCP(m, st, 1)._built.shared is not b
    monkeypatch.setattr(CACHE, "max_entries", 0)
    clear_build_cache()
    assert RobustOCP(m, st, 0)._built.shared is not RobustOCP(m, st, 0)._built.shared
    assert not CACHE.keys()


def test_cache_key_separates_structures_and_shares_bounds_only_changes(problem, small):
    st, _ = small
    m = problem.model
    base = RobustOCP(m, st, 3)._built
    w = np.array(st.weights) * 2
    assert RobustOCP(m, st.with_(weights=w), 3)._built.shared is not base.shared
    assert RobustOCP(m, st, 2)._built.shared is not base.shared
    assert RobustOCP(m, st.with_(nodes=N + 1), 3)._built.shared is not base.shared
    # another initial state, final time limit or p0: bounds / parameters, same NLP
    m2 = m.with_initial_state([0, 0, 31, 0, 0, 17]).with_parameters(
        shrunk_parameters(m, [0.016], [0.001]))
    same_S_scale = m.with_initial_state([0, 0, 31, 0, 0, 17])
    assert RobustOCP(same_S_scale, st, 3)._built.shared is base.shared
    assert RobustOCP(m2, st.with_(tf_upper=st.tf_upper), 3)._built.params[0] == \
        pytest.approx(0.016)


def test_parameter_change_through_the_cache_equals_a_fresh_build(problem, small):
    """p0 and the worst-case offsets are NLP parameters: a cache hit with other values
    solves the same problem as a build from scratch."""
    st, plans = small
    m = problem.model
    RobustOCP(m, st, 3)                                    # populate the cache
    m2 = m.with_parameters(shrunk_parameters(m, [0.0165], [0.001]))
    hit = RobustOCP(m2, st, 3)
    p_hit = hit.solve(plans[3])
    clear_build_cache()
    p_new = RobustOCP(m2, st, 3).solve(plans[3])
    assert p_hit.tf == p_new.tf and p_hit.cost == p_new.cost
    assert p_hit.p0[0] == pytest.approx(0.0165)


# --------------------------------------------------------------- warm re-solve
@pytest.mark.parametrize("change", ["cd0", "x0", "none"])
def test_warm_resolve_converges_to_the_cold_solution(problem, small, change):
    st, plans = small
    m = problem.model
    ocp = RobustOCP(m, st, 3)
    ocp.solve(plans[0])
    kw, mm = {}, m
    if change == "cd0":
        kw = {"parameters": shrunk_parameters(m, [0.0165], [0.0005])}
        mm = m.with_parameters(kw["parameters"])
    elif change == "x0":
        kw = {"x0": plans[3].x[0] + np.array([0, 0, 0.5, 0, 0, -0.2])}
        mm = m.with_initial_state(kw["x0"])
    warm = ocp.resolve(**kw)
    cold = RobustOCP(mm, st, 3).solve(plans[0])
    same(warm, cold)
    np.testing.assert_allclose(warm.p0, mm.p0)
    np.testing.assert_allclose(warm.x[0], [s.initial for s in mm.states], atol=1e-9)
    if change == "none":
        assert warm.stats.iterations <= 5


def test_resolve_without_a_previous_solve_is_solve(problem, small):
    st, plans = small
    a = RobustOCP(problem.model, st, 0).resolve()
    same(a, plans[0])


@pytest.mark.parametrize("method", ["full", "zero_order"])
def test_replan_remaining_reuses_the_built_solver(problem, small, method):
    """A re-plan of the remaining flight keeps N, so it has the structure of the original
    (full) or of the original's zero-order NLP, and hits the build cache (no new NLP), on a
    finer grid of the remaining time."""
    st, plans = small
    RobustOCP(problem.model, st, 3, zero_order=method == "zero_order")._built   # built
    keys = CACHE.keys()
    t_now = 3.0
    new = replan_remaining(problem.model, st, 3, plans[3], t_now, plans[3].state(t_now),
                           [0.0165], [0.0005], u_now=plans[3].control(t_now), method=method)
    assert new.config["replan"]["method"] == method
    assert CACHE.keys() == keys
    assert len(new.t) == N + 1
    np.testing.assert_allclose(new.x[0], plans[3].state(t_now), atol=1e-9)
    assert 0.5 < new.tf / (plans[3].tf - t_now) < 1.5


# ----------------------------------------------------------- solver options
TUNED = {"case0.mu_init": 1e-2, "case1.mu_init": 1e-2}   # docs/performance.md
# the speed options of config/uav_climb.yaml: without them IPOPT must find the
# same optimum (the reference of the "same optimum" claim)
SPEED_KEYS = ("mumps_mem_percent", "case1.mu_init", "case0.mu_init", "start.mu_init")


def test_shipped_config_carries_the_speed_options(problem):
    assert all(k in problem.ocp.solver for k in SPEED_KEYS)


@pytest.mark.parametrize("variant", ["untuned", "pivot_order"])
def test_option_variants_reach_the_same_optimum(problem, plans, variant):
    """At the shipped N = 100 (on coarse grids the problem has several local optima, and
    the barrier's start decides which one a cold case 0 finds)."""
    solver = {k: v for k, v in problem.ocp.solver.items() if k not in SPEED_KEYS}
    if variant == "pivot_order":
        solver = {**problem.ocp.solver, "mumps_pivot_order": 0}
    st = problem.ocp.with_(solver=solver)
    p0 = RobustOCP(problem.model, st, 0).solve()
    same(p0, plans[0])
    for c in (1, 2, 3):     # each variant's own chain: case 0, then the case from it
        same(RobustOCP(problem.model, st, c).solve(p0), plans[c])


@pytest.mark.parametrize("case", [2, 3])
def test_speed_options_leave_the_flown_plans_bit_for_bit(problem, case):
    """The shipped speed options must not move IPOPT's path for the plans that fly (their
    gains are not unique, so another path means other gains): identical K, u, tf."""
    fst = problem.flight_ocp.with_(nodes=N)
    off = fst.with_(solver={k: v for k, v in fst.solver.items() if k not in SPEED_KEYS})
    pa = RobustOCP(problem.model, fst, case).solve()       # from their starts, as flown
    pb = RobustOCP(problem.model, off, case).solve()
    assert pa.tf == pb.tf and pa.stats.iterations == pb.stats.iterations
    np.testing.assert_array_equal(pa.K, pb.K)
    np.testing.assert_array_equal(pa.u, pb.u)


def test_gain_regularization_makes_the_gains_unique(problem, small):
    """For np = 1 only K S enters (9), (13)-(15), so the rest of K is held only by the
    barrier (weakly: which gains IPOPT returns depends on its path). With rho > 0 two
    different starts reach the same, not larger gains, the same update gain K S, and tf
    moves by less than 1e-6 relative."""
    st, plans = small
    m = problem.model
    g1 = plans[0]
    g2 = RobustOCP(m, st, 0).guess_from_plan(plans[0])
    rng = np.random.default_rng(3)
    g2["K"] = rng.uniform(-0.05, 0.05, size=(N + 1, m.nu, m.nx))
    free = [RobustOCP(m, st, 3).solve(g) for g in (g1, g2)]
    assert free[0].tf == pytest.approx(free[1].tf, rel=1e-6)
    reg = st.with_(gain_regularization=1e-6)
    unique = [RobustOCP(m, reg, 3).solve(g) for g in (g1, g2)]
    np.testing.assert_allclose(unique[0].K, unique[1].K, atol=1e-5)
    assert unique[0].tf == pytest.approx(free[0].tf, rel=1e-6)
    assert np.linalg.norm(unique[0].K) <= np.linalg.norm(free[0].K) * (1 + 1e-6)
    assert unique[0].cost["gain_regularization"] > 0
    assert unique[0].cost["total"] == pytest.approx(
        unique[0].cost["mayer"] + unique[0].cost["sensitivity"]
        + unique[0].cost["gain_regularization"], rel=1e-12)
    # the update gain K S: nearly the same (rho trades a little of it where |K| is large)
    G = lambda p: np.einsum("kux,kxp->kup", p.K, p.S)            # noqa: E731
    np.testing.assert_allclose(G(unique[0]), G(free[0]), atol=0.05 * np.abs(G(free[0])).max())


def test_per_case_options_apply_to_their_case_only(problem):
    st = problem.ocp.with_(nodes=5, solver={**problem.ocp.solver, **TUNED})
    for c in range(4):
        o = ipopt_options(c, st.solver)
        assert o["ipopt.mu_init"] == (1e-2 if c in (0, 1) else problem.ocp.solver["mu_init"])
        assert not any(k.startswith("case") for k in o)


def test_start_options_are_the_robust_cases_start_only(problem):
    """``start.<option>`` is an option of the case-0 solve the robust cases start from: no
    case's own solve sees it, the start sees it in place of ``case0.<option>``."""
    solver = problem.ocp.solver
    assert solver["case0.mu_init"] == 1e-2 and solver["start.mu_init"] == 1e-3
    for c in range(4):
        assert not any(k.startswith("start") for k in ipopt_options(c, solver))
    assert ipopt_options(0, solver)["ipopt.mu_init"] == 1e-2
    assert ipopt_options(0, start_options(solver))["ipopt.mu_init"] == 1e-3
    assert start_options({"tol": 1e-8}) == {"tol": 1e-8}
    st = problem.ocp.with_(nodes=5)
    assert start_settings(st.with_(solver={"tol": 1e-8})).solver == {"tol": 1e-8}
    assert start_settings(st).solver["case0.mu_init"] == 1e-3


def test_start_options_in_an_ocps_own_solver_options_reach_its_start(problem):
    """``RobustOCP(solver_options={"start.mu_init": v})`` solves the default start with v
    (as the same key in settings.solver does), not silently as the settings say."""
    st = problem.ocp.with_(nodes=N)
    given = RobustOCP(problem.model, st, 2, solver_options={"start.mu_init": 1e-2})
    in_settings = st.with_(solver={**st.solver, "start.mu_init": 1e-2})
    ref = RobustOCP(problem.model, in_settings, 2)
    np.testing.assert_array_equal(given._default_start().x, ref._default_start().x)
    own = RobustOCP(problem.model, st, 0).solve()             # case0.mu_init 1e-2
    np.testing.assert_array_equal(given._default_start().x, own.x)


def test_the_robust_cases_start_from_the_start_not_from_case_0s_plan(problem):
    """On the N = 30 grid the two barrier starts reach different case-0 optima: case 0's
    own plan (``case0.mu_init`` 1e-2) is faster than the start (1e-3). The default start of
    a robust case and :func:`start_plan` (compare's, stress's and the campaign's start) are
    the case-0 plan solved with ``case0.mu_init`` 1e-3 itself; the robust case from either
    is the same plan."""
    st = problem.ocp.with_(nodes=N)
    own = RobustOCP(problem.model, st, 0).solve()
    ref = RobustOCP(problem.model, st, 0, solver_options={"case0.mu_init": 1e-3}).solve()
    assert own.tf < ref.tf - 0.05                       # two optima on this grid
    first = start_plan(problem.model, st, own)
    assert first is not own
    np.testing.assert_array_equal(first.x, ref.x)
    ocp = RobustOCP(problem.model, st, 2)
    np.testing.assert_array_equal(ocp._default_start().x, ref.x)
    same(ocp.solve(), RobustOCP(problem.model, st, 2).solve(ref), rel=1e-9)
    plain = st.with_(solver={k: v for k, v in st.solver.items() if not k.startswith("start.")})
    assert start_plan(problem.model, plain, own) is own      # no start options: case 0's


# ------------------------------------------------ coarser gains (ocp.gain_hold)
@pytest.mark.parametrize("case", [2, 3])
def test_gain_hold_gives_block_constant_gains_and_consistent_sensitivities(problem, small,
                                                                            case):
    """K(t) held over blocks of 4 intervals, with the flight's update delay: the gains are
    constant inside each block, zero until the delay, within (30), and the plan's S is the
    trapezoidal recursion of (9) along the plan with those gains (an independent check
    that the NLP used the block gains at every node)."""
    st, plans = small
    M = 4
    fst = problem.flight_ocp.with_(nodes=N, gain_hold=M)
    ocp = RobustOCP(problem.model, fst, case)
    assert ocp.gain_blocks() == N // M + 1
    assert ocp._built.vars.slices["K"][1][0] == N // M + 1
    plan = ocp.solve(plans[0])
    K = plan.K
    assert K.shape == (N + 1, problem.model.nu, problem.model.nx)
    for k in range(N + 1):
        np.testing.assert_array_equal(K[k], K[(k // M) * M])
    d = ocp.delay_nodes()
    assert np.all(K[:-(-d // M) * M] == 0.0)
    assert np.all(np.abs(K) <= 0.5 + 1e-9)
    S = discrete_sensitivity(problem.model, plan.t, plan.x, plan.u, K)
    np.testing.assert_allclose(plan.S, S, atol=1e-6 * np.abs(S).max())


def test_gain_hold_one_is_the_per_node_formulation(problem, small):
    st, plans = small
    a = RobustOCP(problem.model, st, 3)
    b = RobustOCP(problem.model, st.with_(gain_hold=1), 3)
    assert a._built.shared is b._built.shared           # same structure key, same NLP
    assert RobustOCP(problem.model, st.with_(gain_hold=2), 3)._built.shared is not a._built.shared


# ------------------------------------------------------------- the benchmark script
def test_bench_vs_rockit_measures_what_its_table_says(tmp_path, capsys):
    """benchmarks/bench_vs_rockit.py (ours only here; rockit is a bench extra): each row is
    the plan of that case, transcription and N (the re-solve reaches the first solve's
    plan), the table has a first-solve and a re-solve line per case and N, and the growth
    line spans the grids. No time is asserted."""
    import sys
    from pathlib import Path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
    import bench_vs_rockit
    out = tmp_path / "vs.json"
    assert bench_vs_rockit.main(["--nodes", "12", "16", "--repeats", "1", "--no-rockit",
                                 "--json", str(out)]) == 0
    import json
    data = json.loads(out.read_text())
    rows = data["rows"]
    assert {(r["who"], r["N"], r["case"]) for r in rows} == {
        (w, n, c) for w in ("ours trapezoidal", "ours hermite-simpson") for n in (12, 16)
        for c in (0, 1)}
    for r in rows:
        assert r["tf"] == pytest.approx(r["first_tf"], rel=1e-6)
        assert r["iterations"] > 0 and r["resolve_s"] > 0 and r["first_s"] >= r["resolve_s"]
    # case 1's first solve counts case 0's construction and solve
    for w in ("ours trapezoidal", "ours hermite-simpson"):
        for n in (12, 16):
            r0, r1 = (next(r for r in rows if (r["who"], r["N"], r["case"]) == (w, n, c))
                      for c in (0, 1))
            assert r1["first_s"] > r0["first_s"]
    text = capsys.readouterr().out
    assert text.count("construction + first solve") == 4 and text.count("re-solve") == 4
    assert "ours trapezoidal, case 1: time per iteration ~ N^" in text
    assert data["machine"]["nproc"] and data["started"]


# ------------------------------------------------------------ the other benchmark scripts
def _benchmarks():
    import sys
    from pathlib import Path
    path = str(Path(__file__).resolve().parent.parent / "benchmarks")
    if path not in sys.path:
        sys.path.insert(0, path)


def test_run_all_times_each_construction_to_the_end_of_its_build(problem, monkeypatch):
    """RobustOCP builds its NLP in a thread of its own from its construction on: the
    ``build`` of run_all's rows (first and cached) must time a construction until that
    build has ended, not the constructor's return. Every OCP solve_row times is built by
    the time its timing stops (each build made to last a little, so that it cannot end
    before the constructor returns)."""
    import time

    _benchmarks()
    import run_all
    real_build, real_timed, seen = RobustOCP._build, run_all.timed, []

    def slow_build(self):
        time.sleep(0.05)
        return real_build(self)

    def timed(fn):
        out = real_timed(fn)
        if isinstance(out[0], RobustOCP):
            seen.append(out[0]._build_job._thread.is_alive())
        return out

    st = problem.ocp.with_(nodes=12)
    base = start_plan(problem.model, st)
    monkeypatch.setattr(RobustOCP, "_build", slow_build)
    monkeypatch.setattr(run_all, "timed", timed)
    row, plan = run_all.solve_row(problem, st, 3, base, 1)
    assert plan is not None and row["status"] == "Solve_Succeeded"
    assert seen == [False, False, False]      # case 0 and 3 from nothing, the repeat


def test_rockit_benchmarks_without_rockit_say_so(problem, monkeypatch, capsys):
    """rockit is a bench extra: without it bench_rockit exits 1 and bench_vs_rockit 2 (a
    usage error pointing to --no-rockit), each naming the package to install, and
    run_all's rockit section, one of its defaults, is skipped with a message, before any
    solve; none raises ModuleNotFoundError."""
    import sys

    _benchmarks()
    import bench_rockit
    import bench_vs_rockit
    import run_all
    monkeypatch.setitem(sys.modules, "rockit", None)          # not importable
    assert bench_rockit.main(["--nodes", "12", "--repeats", "1"]) == 1
    assert "rockit is not installed" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        bench_vs_rockit.main(["--nodes", "12", "--repeats", "1", "--json", "/dev/null"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "rockit-meco" in err and "--no-rockit" in err
    out = {}
    run_all.section_rockit(problem, 1, out, nodes=(12,))
    assert "rockit" not in out and "skipped" in capsys.readouterr().out


def body_bench_control_e2e() -> dict:
    """(child) benchmarks/bench_control.py's e2e latency, a few ticks of each law."""
    _benchmarks()
    import bench_control
    from plan_cache import get_plan, problem

    plan = get_plan(3)
    rows = [bench_control.e2e_latency(problem(), plan, law, n=5, warmup=2)
            for law in ("predicted", "feedback")]
    return {r["law"]: {"n": r["n"], "lost": r["lost"], "mode": r["mode"]} for r in rows}


@pytest.mark.ros
def test_bench_control_e2e_runs_through_the_shipped_controller_node():
    """The e2e section drives the shipped (managed) controller node: configured and
    active, each state answered by a command, in the law's mode."""
    pytest.importorskip("rclpy")
    from ros_harness import run_ros

    r = run_ros("test_performance:body_bench_control_e2e", {}, timeout=120)
    for law in ("predicted", "feedback"):
        assert r[law]["n"] == 5 and r[law]["lost"] == 0, r
        assert r[law]["mode"].startswith(law), r
