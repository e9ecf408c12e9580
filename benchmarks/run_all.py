#!/usr/bin/env python3
"""The performance benchmark suite: one command, a table of medians, JSON.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/run_all.py [--repeats 3]
        [--nodes 50 100 200 400]
        [--sections solves flight np weights levers gain_hold replan replan_flight
                    replan_fixed_gains kernels zero_order_margin control e2e rockit]
        [--json benchmarks/results/run_all.json]

Sections:

* ``solves``: each case 0-3 at each N, cold: case 0 from the default guess, cases 1-3
  from case 0's plan (the shipped strategy). ``solve`` is the IPOPT call (wall, and
  CPU time of this process, which the other users of the machine disturb less),
  ``build`` the NLP construction (first in the process, then from the in-process
  structure cache), ``total`` = build + solve of case 0 + build + solve of case k with
  an empty cache ("from nothing" in a fresh process);
* ``flight``: cases 2 and 3 in the flight formulation (what the planner node flies);
* ``np``: np = 1, 2, 3 uncertain parameters (CD0; + m; + Tmax: config/uav_climb_np3.yaml);
* ``weights``: the number of penalized sensitivities (x; x, h; x, h, V);
* ``levers``: IPOPT / formulation variants at N = 100 against the reference (the
  shipped config), including the shipped speed options switched off;
* ``gain_hold``: coarser gains, K(t) held over blocks of M intervals (``ocp.gain_hold``),
  cases 2 and 3 at N = 100: solve time and the robustness it costs (worst-case
  deviations of the validation simulations, ``core.validation``);
* ``replan``: case 3 re-solved after the CD0 estimate or the initial state changed,
  warm (primal-dual, :meth:`RobustOCP.resolve`) and cold, and core.replan.replan_remaining;
* ``replan_flight``: the estimate-driven re-plan of the flown case 3 mid-climb by
  ``replan_remaining``'s two methods (``zero_order``, the default, and ``full``), and the
  stress loop flown with each and without a re-plan (worst deviations, re-plan solve times);
* ``replan_fixed_gains`` (not in the default list): the flown case 3's warm re-plan with its
  gains held at the previous plan's, against the full warm re-plan (a lever not kept);
* ``kernels`` (not in the default list): the certificate's integration and the
  validation's simulation of the flown case 3, compiled (``core/codegen.py``) and in
  CasADi's virtual machine, and whether they agree bit for bit;
* ``zero_order_margin`` (not in the default list): nine zero-order re-plans of the flown
  case 3 per margin on the back-offs: solves, IPOPT time, the climb the margin costs;
* ``control``: the control law (:func:`~robust_traj_ros.core.control.law.command`) and
  TrackingController.step per call (median; per law with the ideal and the shipped
  flight settings; benchmarks/bench_control.py);
* ``e2e`` (not in the default list; needs rclpy): state -> command latency through one
  SingleThreadedExecutor in one process, median / p95 and its parts (bench_control.py);
* ``rockit``: the same problem in rockit (cases 0, 1; benchmarks/bench_rockit.py),
  our time / rockit's time.

Every row carries the 1-minute load average when it was measured (``load``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_control import load  # noqa: E402  (the 1-minute load average, one definition)

from robust_traj_ros.core.ocp.robust_ocp import (  # noqa: E402
    Case,
    RobustOCP,
    SolveError,
    clear_build_cache,
    start_plan,
    start_settings,
)
from robust_traj_ros.core.problem import load_problem, problem_from_dict  # noqa: E402

CONFIG = HERE.parent / "config"


def med(v):
    return statistics.median(v) if v else float("nan")


def timed(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - t0, time.process_time() - c0


def built(ocp):
    """``ocp`` once its NLP is built: RobustOCP builds in a thread of its own from its
    construction on, so a construction is timed up to the end of that build."""
    ocp.build_time_s                    # waits for the build
    return ocp


def solve_row(problem, settings, case, base, repeats, label="", solver_options=None,
              total=True):
    """Median solve of one case (cases 1-3 from ``base``, case 0 cold)."""
    m = problem.model
    row = {"label": label, "N": settings.nodes, "case": int(case), "load_start": load()}
    if total:   # from nothing: empty structure cache, build + solve case 0 (+ case k)
        clear_build_cache()
        o0, b0, _ = timed(lambda: built(RobustOCP(
            m, settings if case == 0 else start_settings(settings), 0,
            solver_options=solver_options)))
        p0, s0, _ = timed(lambda: o0.solve())
        tot = b0 + s0
        if case != 0:
            ok, bk, _ = timed(lambda: built(RobustOCP(m, settings, case,
                                                      solver_options=solver_options)))
            _, sk, _ = timed(lambda: ok.solve(p0))
            tot += bk + sk
            row["build_first_s"] = bk
        else:
            row["build_first_s"] = b0
        row["total_from_nothing_s"] = tot
    walls, cpus, builds, plan = [], [], [], None
    try:
        for _ in range(repeats):
            o, b, _ = timed(lambda: built(RobustOCP(m, settings, case,
                                                    solver_options=solver_options)))
            builds.append(b)
            plan, w, c = timed(lambda: o.solve(None if case == 0 else base))
            walls.append(plan.stats.solve_time_s)
            cpus.append(c)
    except SolveError as e:
        row.update(status=e.status, iterations=e.iterations, solve_s=e.solve_time_s,
                   load=load())
        return row, None
    it = plan.stats.iterations
    row.update(status=plan.stats.status, iterations=it, solve_s=med(walls), cpu_s=med(cpus),
               per_iter_ms=1e3 * med(walls) / max(it, 1), build_cached_s=med(builds),
               tf=plan.tf, cost=plan.cost["total"], load=load())
    return row, plan


def section_solves(problem, nodes, repeats, out):
    rows = []
    for N in nodes:
        st = problem.ocp.with_(nodes=N)
        base = start_plan(problem.model, st)
        for case in Case:
            r, _ = solve_row(problem, st, case, base, repeats)
            rows.append(r)
            print(fmt_solve(r), flush=True)
    out["solves"] = rows


def section_flight(problem, repeats, out, N=100):
    """The plans that fly (config ``flight`` section: bounded updates, gain-rate limit,
    update delay, terminal weights), cases 2 and 3 from the starts the planner node's
    solve takes (RobustOCP's default: case 2 from the free-end case-0 plan, case 3 from
    the trim-ending one), and case 3 also from the free-end plan (its start before)."""
    rows = []
    m = problem.model
    st = problem.flight_ocp.with_(nodes=N)
    free = RobustOCP(m, st.with_(terminal_trim=False), 0).solve()
    trim = RobustOCP(m, st, 0).solve(free)
    for case, base, label in ((2, free, "flight formulation"),
                              (3, trim, "flight formulation"),
                              (3, free, "flight formulation, free-end case-0 start")):
        r, _ = solve_row(problem, st, case, base, repeats, label=label)
        rows.append(r)
        print(fmt_solve(r), flush=True)
    out["flight"] = rows


def np_problems():
    import yaml  # noqa: PLC0415
    raw3 = yaml.safe_load((CONFIG / "uav_climb_np3.yaml").read_text())
    raw2 = json.loads(json.dumps(raw3))
    del raw2["uncertain"]["Tmax"]
    raw2["name"] = "uav_climb_np2"
    return {1: load_problem(CONFIG / "uav_climb.yaml"),
            2: problem_from_dict(raw2, "np2 (m, CD0)"),
            3: load_problem(CONFIG / "uav_climb_np3.yaml")}


def section_np(repeats, out, N=100):
    rows = []
    for npar, pb in np_problems().items():
        st = pb.ocp.with_(nodes=N)
        base = start_plan(pb.model, st)
        for case in (1, 2, 3):
            r, _ = solve_row(pb, st, case, base, repeats, label=f"np={npar}", total=False)
            r["np"] = npar
            rows.append(r)
            print(fmt_solve(r), flush=True)
    out["np"] = rows


def section_weights(problem, repeats, out, N=100):
    rows = []
    names = problem.model.state_names
    st0 = problem.ocp.with_(nodes=N)
    base = start_plan(problem.model, st0)
    # the same weight per unit of predicted deviation over P: w (S * half width)^2
    sets = {"x": {"x": 2e-6}, "x,h": {"x": 2e-6, "h": 2e-6},
            "x,h,V": {"x": 2e-6, "h": 2e-6, "V": 2e-6 * 25}}
    for label, ws in sets.items():
        w = np.zeros((problem.model.nx, problem.model.np))
        for s, v in ws.items():
            w[names.index(s), 0] = v
        st = st0.with_(weights=w)
        for case in (1, 2, 3):
            r, _ = solve_row(problem, st, case, base, repeats, label=f"w on {label}",
                             total=False)
            r["penalized"] = len(ws)
            rows.append(r)
            print(fmt_solve(r), flush=True)
    out["weights"] = rows


#: the speed options of config/uav_climb.yaml (docs/performance.md, "Levers")
SPEED_KEYS = ("mumps_mem_percent", "case1.mu_init", "case0.mu_init", "start.mu_init")


def untuned(problem):
    """The problem with the shipped speed options removed from its solver section."""
    return problem.with_ocp(solver={k: v for k, v in problem.ocp.solver.items()
                                    if k not in SPEED_KEYS})


# on top of the config's options (per-case ones, e.g. case0.mu_init, still win)
LEVERS = {
    "reference (config)": {},
    "mu_init 0.1": {"mu_init": 0.1},
    "case0.mu_init 1e-3 (the start's)": {"case0.mu_init": 1e-3},
    "case2.mumps_pivtol 1e-8": {"case2.mumps_pivtol": 1e-8},
    "mu_strategy adaptive": {"mu_strategy": "adaptive"},
    "MUMPS AMD ordering": {"mumps_pivot_order": 0},
    "MUMPS PORD ordering": {"mumps_pivot_order": 4},
    "MUMPS no scaling": {"mumps_permuting_scaling": 0, "mumps_scaling": 0},
    "tol 1e-6": {"tol": 1e-6},
}


def section_levers(problem, repeats, out, N=100, configs=("uav_climb.yaml",
                                                         "uav_climb_wings_level.yaml")):
    rows = []
    for cfg in configs:
        pb = load_problem(CONFIG / cfg)
        st = pb.ocp.with_(nodes=N)
        base = start_plan(pb.model, st)
        ref = {}

        def record(r, case):
            """Row of this config, with tf and cost relative to the reference's."""
            r["config"] = cfg
            if "tf" in r and int(case) in ref:
                rc = ref[int(case)]
                r["tf_rel_diff"] = abs(r["tf"] - rc["tf"]) / rc["tf"]
                r["cost_rel_diff"] = abs(r["cost"] - rc["cost"]) / rc["cost"]
            rows.append(r)
            print(cfg, fmt_solve(r), flush=True)

        for label, opts in LEVERS.items():
            for case in Case:
                r, _ = solve_row(pb, st, case, base, repeats, label=label,
                                 solver_options=opts, total=False)
                record(r, case)                  # (the reference row: no difference)
                if label.startswith("reference"):
                    ref[int(case)] = r
        # the shipped speed options off (mumps_mem_percent, per-case mu_init)
        if any(k in pb.ocp.solver for k in SPEED_KEYS):
            pu = untuned(pb)
            stu = pu.ocp.with_(nodes=N)
            base_u = start_plan(pu.model, stu)
            for case in Case:
                record(solve_row(pu, stu, case, base_u, repeats, label="speed options off",
                                 total=False)[0], case)
    # exact vs limited-memory Hessian (case 0, 1 only: case 3 takes ~2850 iterations)
    pb = load_problem(CONFIG / "uav_climb.yaml")
    st = pb.ocp.with_(nodes=N)
    base = start_plan(pb.model, st)
    for case in (0, 1):
        r, _ = solve_row(pb, st, case, base, 1, label="limited-memory Hessian",
                         solver_options={"hessian_approximation": "limited-memory",
                                         "max_iter": 1000}, total=False)
        r["config"] = "uav_climb.yaml"
        rows.append(r)
        print(fmt_solve(r), flush=True)
    out["levers"] = rows


def section_gain_hold(problem, repeats, out, N=100, holds=(1, 2, 5, 10)):
    """K(t) piecewise constant over blocks of M intervals: time and robustness."""
    from robust_traj_ros.core.evaluation.validation import validate_plan  # noqa: PLC0415
    rows = []
    st0 = problem.ocp.with_(nodes=N)
    base = start_plan(problem.model, st0)
    for case in (2, 3):
        for M in holds:
            st = st0.with_(gain_hold=M)
            r, plan = solve_row(problem, st, case, base, repeats, label=f"gain_hold {M}",
                                total=False)
            r["gain_hold"] = M
            if "tf" in r:
                v = validate_plan(plan, problem.model, problem.validation)
                r.update(n_gain_vars=RobustOCP(problem.model, st, case).gain_blocks()
                         * problem.model.nu * problem.model.nx,
                         worst_dev_x=v.worst("x"), worst_dev_h=v.worst("h"),
                         worst_dev_V=v.worst("V"), worst_final_x=v.worst("x", final=True),
                         mc_dev_x=v.worst("x", prefix="mc"))
                print(fmt_solve(r) + f" | worst dev x {r['worst_dev_x']:.3f} h "
                      f"{r['worst_dev_h']:.3f} V {r['worst_dev_V']:.3f} m, m/s", flush=True)
            rows.append(r)
    out["gain_hold"] = rows


def section_replan(problem, repeats, out, N=100):
    from robust_traj_ros.core.ocp.replan import replan_remaining, shrunk_parameters  # noqa: PLC0415
    from robust_traj_ros.core.sim.simulate import simulate  # noqa: PLC0415

    m = problem.model
    st = problem.ocp.with_(nodes=N)
    base = start_plan(m, st)
    o = RobustOCP(m, st, 3)
    plan3 = o.solve(base)
    _, wbuild, _ = timed(o.warm_solver)
    last = dict(o._last)
    x0 = plan3.x[0].copy()
    scen = {
        "CD0 estimate +10 %, P shrunk to +-3 sigma": dict(
            parameters=shrunk_parameters(m, [0.0165], [0.0005])),
        "CD0 estimate -10 %, P shrunk to +-3 sigma": dict(
            parameters=shrunk_parameters(m, [0.0135], [0.0005])),
        "initial state h +0.5 m, V -0.2 m/s": dict(x0=x0 + np.array([0, 0, 0.5, 0, 0, -0.2])),
        "unchanged (re-solve)": {},
    }
    rows = []
    for label, kw in scen.items():
        walls, cpus, its = [], [], []
        for _ in range(repeats):
            ow = RobustOCP(m, st, 3)
            ow._last = dict(last)
            pw, _, c = timed(lambda: ow.resolve(**kw))
            walls.append(pw.stats.solve_time_s)
            cpus.append(c)
            its.append(pw.stats.iterations)
        mm = m
        if "x0" in kw:
            mm = mm.with_initial_state(kw["x0"])
        if "parameters" in kw:
            mm = mm.with_parameters(kw["parameters"])
        oc = RobustOCP(mm, st, 3)
        pc, _, cc = timed(lambda: oc.solve(plan3))
        r = {"label": label, "N": N, "warm_iterations": int(med(its)), "warm_solve_s": med(walls),
             "warm_cpu_s": med(cpus), "warm_tf": pw.tf, "warm_cost": pw.cost["total"],
             "cold_iterations": pc.stats.iterations, "cold_solve_s": pc.stats.solve_time_s,
             "cold_cpu_s": cc, "cold_tf": pc.tf, "cold_cost": pc.cost["total"],
             "tf_rel_diff": abs(pw.tf - pc.tf) / pc.tf,
             "cost_rel_diff": abs(pw.cost["total"] - pc.cost["total"]) / pc.cost["total"],
             "warm_solver_build_s": wbuild, "load": load()}
        rows.append(r)
        print(f"replan {label:45s} warm {r['warm_iterations']:3d} it {r['warm_solve_s']:.3f} s"
              f" | cold {r['cold_iterations']:3d} it {r['cold_solve_s']:.3f} s"
              f" | tf rel {r['tf_rel_diff']:.1e} load {r['load']}", flush=True)
    # core.replan.replan_remaining mid-flight (t = 3 s, CD0 = 0.0165 true, estimate known)
    sim = simulate(plan3, m, np.array([[0.0165]]))
    k = int(np.argmin(np.abs(sim.t - 3.0)))
    fst = problem.ocp.with_(nodes=N)
    for label, clear, method in (
            ("replan_remaining full (new structure: build + solve)", True, "full"),
            ("replan_remaining full (structure cached)", False, "full"),
            ("replan_remaining zero_order (new structure)", True, "zero_order"),
            ("replan_remaining zero_order (structure cached)", False, "zero_order")):
        if clear:
            clear_build_cache()
        new, w, c = timed(lambda: replan_remaining(m, fst, 3, plan3, 3.0, sim.x[0, k],
                                                   [0.0165], [0.0005], method=method))
        r = {"label": label, "N": new.N, "warm_iterations": new.stats.iterations,
             "warm_solve_s": new.stats.solve_time_s, "total_s": w, "cpu_s": c, "load": load()}
        rows.append(r)
        print(f"replan {label:45s} {new.stats.iterations:3d} it solve {new.stats.solve_time_s:.3f}"
              f" s, total {w:.3f} s (N = {new.N}) load {r['load']}", flush=True)
    out["replan"] = rows


def section_replan_flight(problem, repeats, out):
    """The estimate-driven re-plan of the flown case 3 (flight formulation, N = 100):
    ``replan_remaining``'s two methods mid-climb (t = 4 s, from the plan's state and
    control there, CD0 estimate 0.0165 or 0.0185 +- 0.0005), medians of ``repeats``
    after one call that builds; then the stress loop (five seeds, both ends of P,
    latency 0.1 s) flown without a re-plan and with each method: worst deviations and the
    re-plans' solve times."""
    from robust_traj_ros.apps.stress import run_stress  # noqa: PLC0415 (this section only)
    from robust_traj_ros.core.ocp.replan import METHODS, replan_remaining  # noqa: PLC0415

    m, st = problem.model, problem.flight_ocp
    plan = RobustOCP(m, st, 3).solve()
    t_now = 4.0
    x_now, u_now = plan.state(t_now), plan.control(t_now)
    rows = []
    for estimate in (0.0165, 0.0185):
        for method in METHODS:
            def once():
                return replan_remaining(m, st, 3, plan, t_now, x_now, [estimate], [0.0005],
                                        u_now=u_now, method=method)
            _, first, _ = timed(once)               # builds the method's NLP (cached after)
            runs = [timed(once) for _ in range(repeats)]
            new = runs[-1][0]
            r = {"estimate": estimate, "method": new.config["replan"]["method"],
                 "requested": method, "first_call_s": first,
                 "solve_s": med([p.stats.solve_time_s for p, _, _ in runs]),
                 "total_s": med([w for _, w, _ in runs]), "cpu_s": med([c for _, _, c in runs]),
                 "iterations": new.stats.iterations, "tf_remaining": new.tf,
                 "cost": new.cost["total"], "sensitivity_cost": new.cost["sensitivity"],
                 "zero_order": new.config.get("zero_order"), "load": load()}
            rows.append(r)
            print(f"replan_flight CD0 {estimate} {method:10s} {r['iterations']:3d} it solve "
                  f"{r['solve_s']:.3f} s total {r['total_s']:.3f} s (first {first:.2f} s) "
                  f"tf {new.tf:.4f} sens {r['sensitivity_cost']:.2e} load {r['load']}",
                  flush=True)
    flights = []
    for method in (None, *METHODS):
        t0 = time.perf_counter()
        res = run_stress(problem, seeds=range(5), plans={"3": plan}, replan=method is not None,
                         replan_latency=0.1, replan_method=method or "zero_order",
                         progress=lambda *a, **k: None)["cases"]["3"]
        events = [e for run in res["per_run"] for e in run["replans"]]
        f = {"replan": method or "none", "x_dev_max_m": res["x_dev_max_m"],
             "h_dev_max_m": res["h_dev_max_m"], "h_tf_m": res["terminal_error"]["h"],
             "V_tf_m_s": res["terminal_error"]["V"],
             "replan_methods": sorted({e.get("method", "") for e in events}),
             "replan_solve_s": med([e["solve_time_s"] for e in events if "solve_time_s" in e]),
             "replan_solve_max_s": max((e["solve_time_s"] for e in events
                                        if "solve_time_s" in e), default=float("nan")),
             "wall_s": time.perf_counter() - t0, "load": load()}
        flights.append(f)
        print(f"replan_flight stress {f['replan']:10s} x {f['x_dev_max_m']:.3f} m h "
              f"{f['h_dev_max_m']:.3f} m h(tf) {f['h_tf_m']:.3f} m V(tf) {f['V_tf_m_s']:.3f}"
              f" | re-plan solve median {f['replan_solve_s']:.3f} s max "
              f"{f['replan_solve_max_s']:.3f} s ({f['wall_s']:.0f} s) load {f['load']}",
              flush=True)
    out["replan_flight"] = {"N": plan.N, "t_now": t_now, "rows": rows, "flights": flights}


def section_kernels(problem, repeats, out):
    """The numeric kernels of every plan, compiled (``core/codegen.py``) against CasADi's
    virtual machine: the certificate's integration of the flown case 3 (N = 100, 2000 RK4
    steps, ``certificate.integrate``) and the validation's simulation of 20 runs of it
    (10 000 steps each, ``simulate``), medians of ``repeats`` after a first call; and
    whether both give the same numbers."""
    from robust_traj_ros.core.model import model as model_module  # noqa: PLC0415
    from robust_traj_ros.core.ocp.certificate import integrate  # noqa: PLC0415
    from robust_traj_ros.core.sim.simulate import simulate  # noqa: PLC0415

    m = problem.model
    plan = RobustOCP(m, problem.flight_ocp, 3).solve()
    P = np.linspace(m.p_lb[0], m.p_ub[0], 20)[:, None]
    kernels = {"certificate": lambda: integrate(plan, m, 20).S_true,
               "validation": lambda: simulate(plan, m, P).x}
    saved = os.environ.get("ROBUST_TRAJ_CODEGEN")
    rows, results = [], {}
    try:
        for mode in ("1", "0"):
            os.environ["ROBUST_TRAJ_CODEGEN"] = mode
            model_module._FUNCTIONS.clear()             # made (and compiled) anew
            for name, run in kernels.items():
                _, first, _ = timed(run)
                runs = [timed(run) for _ in range(repeats)]
                results[name, mode] = runs[-1][0]
                r = {"kernel": name, "compiled": mode == "1", "first_s": first,
                     "median_s": med([w for _, w, _ in runs]), "load": load()}
                rows.append(r)
                print(f"kernels {name:12s} {'compiled' if mode == '1' else 'VM':8s} "
                      f"{1e3 * r['median_s']:8.2f} ms (first call {first:.3f} s) "
                      f"load {r['load']}", flush=True)
    finally:
        if saved is None:
            os.environ.pop("ROBUST_TRAJ_CODEGEN", None)
        else:
            os.environ["ROBUST_TRAJ_CODEGEN"] = saved
        model_module._FUNCTIONS.clear()
    same = {name: bool(np.array_equal(results[name, "1"], results[name, "0"]))
            for name in kernels}
    print(f"kernels the same numbers compiled and in the VM: {same}", flush=True)
    out["kernels"] = {"rows": rows, "bit_for_bit": same}


def section_zero_order_margin(problem, repeats, out):
    """The zero-order re-plan's margin on the worst-case back-offs
    (``solve_zero_order(margin=m)``): nine re-plans of the flown case 3 (t = 3, 4, 5 s from
    the plan's state and control; CD0 estimates 0.0105, 0.0165, 0.0195 +- 0.0005) per
    margin: solves per re-plan, IPOPT time and the remaining climb against no margin."""
    from robust_traj_ros.core.ocp.replan import replan_remaining  # noqa: PLC0415

    m, st = problem.model, problem.flight_ocp
    plan = RobustOCP(m, st, 3).solve()
    cases = [(est, t) for est in (0.0105, 0.0165, 0.0195) for t in (3.0, 4.0, 5.0)]
    rows, base = [], None
    for margin in (0.0, 2e-5, 5e-5, 1e-4):
        per = []
        for est, t_now in cases:
            def once():
                return replan_remaining(m, st, 3, plan, t_now, plan.state(t_now), [est],
                                        [0.0005], u_now=plan.control(t_now),
                                        zero_order_margin=margin)
            once()
            runs = [once() for _ in range(repeats)]
            p = runs[-1]
            per.append({"estimate": est, "t_now": t_now, "method": p.config["replan"]["method"],
                        "solves": p.config.get("zero_order", {}).get("iterations", 0),
                        "ipopt_s": med([q.stats.solve_time_s for q in runs]), "tf": p.tf})
        if base is None:
            base = [r["tf"] for r in per]
        for r, b in zip(per, base):
            r["tf_minus_no_margin_ms"] = 1e3 * (r["tf"] - b)
        row = {"margin": margin, "replans": per, "load": load(),
               "two_or_more_solves": sum(r["solves"] > 1 for r in per),
               "ipopt_total_s": sum(r["ipopt_s"] for r in per)}
        rows.append(row)
        dtf = [r["tf_minus_no_margin_ms"] for r in per]
        print(f"zero_order_margin {margin:7.0e}: {row['two_or_more_solves']} of {len(per)} "
              f"with 2+ solves, IPOPT {1e3 * row['ipopt_total_s']:.0f} ms in all, climb "
              f"{min(dtf):+.1f} to {max(dtf):+.1f} ms load {row['load']}", flush=True)
    out["zero_order_margin"] = rows


def section_replan_fixed_gains(problem, repeats, out):
    """A lever measured, not kept: the warm re-plan of the flown case 3 (flight
    formulation, the planner's N) with its gains K held at the previous plan's (their
    bounds pinned, so IPOPT takes them as parameters: ``fixed_variable_treatment``
    make_parameter), against the full warm re-plan. Without K the 15 free gain directions
    per node are gone, and so is the re-centring they cost a warm start."""
    from robust_traj_ros.core.ocp.replan import shrunk_parameters  # noqa: PLC0415

    m, st = problem.model, problem.flight_ocp
    o = RobustOCP(m, st, 3)
    plan = o.solve()
    o.warm_solver()
    last = dict(o._last)
    scen = {"CD0 estimate +10 %, P shrunk to +-3 sigma":
            dict(parameters=shrunk_parameters(m, [0.0165], [0.0005])),
            "CD0 estimate -10 %, P shrunk to +-3 sigma":
            dict(parameters=shrunk_parameters(m, [0.0135], [0.0005])),
            "initial state h +0.5 m, V -0.2 m/s":
            dict(x0=plan.x[0] + np.array([0, 0, 0.5, 0, 0, -0.2]))}
    rows = []
    for label, kw in scen.items():
        r = {"label": label, "N": plan.N, "load": load()}
        for variant in ("full", "gains_fixed"):
            its, walls, tfs = [], [], []
            for _ in range(repeats):
                ow = RobustOCP(m, st, 3)
                ow._last = dict(last)
                if variant == "full":
                    p = ow.resolve(**kw)
                else:
                    mm = m.with_initial_state(kw["x0"]) if "x0" in kw else m
                    mm = mm.with_parameters(kw["parameters"]) if "parameters" in kw else mm
                    ow._rebound(mm)
                    b = ow._built
                    sl = b.vars.slices["K"][0]
                    b.lbz[sl] = b.ubz[sl] = last["z"][sl]
                    p = ow._run(ow.warm_solver(), np.clip(last["z"], b.lbz, b.ubz),
                                last["lam_x"], last["lam_g"])
                its.append(p.stats.iterations)
                walls.append(p.stats.solve_time_s)
                tfs.append(p.tf)
            r[variant] = {"iterations": int(med(its)), "solve_s": med(walls),
                          "ms_per_iteration": 1e3 * med(walls) / max(med(its), 1),
                          "tf": tfs[-1], "status": p.stats.status}
        r["tf_gains_fixed_minus_full"] = r["gains_fixed"]["tf"] - r["full"]["tf"]
        rows.append(r)
        f, g = r["full"], r["gains_fixed"]
        print(f"replan, gains fixed: {label:42s} full {f['iterations']:3d} it "
              f"{f['solve_s']:.3f} s | K fixed {g['iterations']:3d} it {g['solve_s']:.3f} s"
              f" | tf {r['tf_gains_fixed_minus_full']:+.1e} s load {r['load']}", flush=True)
    out["replan_fixed_gains"] = rows


def section_control(problem, out, n=20000, repeats=5):
    """Per call, in-process, per law: the control law alone and TrackingController.step,
    with the ideal and the shipped flight settings (benchmarks/bench_control.py: 50 Hz
    ticks inside the plan, the reference re-set untimed after each pass, median of
    repeats)."""
    import bench_control  # noqa: PLC0415

    m = problem.model
    base = start_plan(m, problem.ocp)
    plan = RobustOCP(m, problem.ocp, 3).solve(base)
    rows = bench_control.section_step(problem, plan, n, repeats, {})
    out["control"] = rows


def section_e2e(problem, out, n=2000):
    """State -> command latency through one SingleThreadedExecutor in one process
    (benchmarks/bench_control.py: the controller node, median / p95 and where it goes)."""
    try:
        import rclpy  # noqa: F401, PLC0415
    except ImportError:
        print("e2e: rclpy not importable, skipped", flush=True)
        return
    import bench_control  # noqa: PLC0415
    plan = bench_control.solve_plan(problem, 3)
    bench_control.section_e2e(problem, plan, n, out)


def section_rockit(problem, repeats, out, nodes=(100,), expand=(True, False)):
    """Ours vs rockit with the config's IPOPT options and without the speed options (case
    0 with mu_init 1e-3 then); both get the same options each time. Skipped, saying so,
    without rockit."""
    import bench_rockit  # noqa: PLC0415
    missing = bench_rockit.rockit_missing()
    if missing:
        print(f"rockit: {missing}, skipped", flush=True)
        return
    rows = []
    for label, pb in (("config", problem), ("speed options off", untuned(problem))):
        rows += _rockit_rows(pb, repeats, nodes, expand, label)
    out["rockit"] = rows


def _rockit_rows(problem, repeats, nodes, expand, label):
    import bench_rockit  # noqa: PLC0415
    rows = []
    for N in nodes:
        st = problem.ocp.with_(nodes=N)
        o0 = RobustOCP(problem.model, st, 0)
        g0 = o0.default_guess()
        ours0, _ = solve_row(problem, st, 0, None, repeats, total=False)
        plan0 = start_plan(problem.model, st, o0.solve())    # case 1's start
        o1 = RobustOCP(problem.model, st, 1)
        g1 = o1.complete_guess(o1.guess_from_plan(plan0))
        ours1, _ = solve_row(problem, st, 1, plan0, repeats, total=False)
        for ex in expand:
            for case, g, ours in ((0, g0, ours0), (1, g1, ours1)):
                r = bench_rockit.solve_rockit(problem, N, case, g, repeats, expand=ex)
                r.update(options=label, ours_solve_s=ours["solve_s"], ours_cpu_s=ours["cpu_s"],
                         ours_iterations=ours["iterations"], ours_tf=ours["tf"],
                         ratio_wall=ours["solve_s"] / r["solve_s"],
                         ratio_cpu=ours["cpu_s"] / r["cpu_s"], load=load())
                rows.append(r)
                print(f"rockit [{label}] N={N} case {case} expand={ex}: "
                      f"rockit {r['solve_s']:.3f} s "
                      f"{r['iterations']} it (tf {r['tf']:.4f}) | ours {ours['solve_s']:.3f} s "
                      f"{ours['iterations']} it (tf {ours['tf']:.4f}) | ours/rockit "
                      f"{r['ratio_wall']:.2f} (cpu {r['ratio_cpu']:.2f}) load {r['load']}",
                      flush=True)
    return rows


def fmt_solve(r):
    if "cpu_s" not in r:
        return (f"{r.get('label', ''):24s} N={r['N']:4d} case {r['case']} FAILED "
                f"{r.get('status')} ({r.get('iterations')} it)")
    tot = r.get("total_from_nothing_s")
    return (f"{r.get('label', ''):24s} N={r['N']:4d} case {r['case']} it {r['iterations']:4d} "
            f"solve {r['solve_s']:7.3f} s cpu {r['cpu_s']:7.3f} s {r['per_iter_ms']:6.2f} ms/it "
            f"build {r['build_cached_s']:6.3f} s"
            + (f" (first {r['build_first_s']:.2f} s) total {tot:6.2f} s" if tot else "")
            + f" tf {r['tf']:.6f} J {r['cost']:.6f} load {r['load']}")


def machine():
    import casadi  # noqa: PLC0415
    return {"platform": platform.platform(), "python": platform.python_version(),
            "casadi": casadi.__version__, "nproc": os.cpu_count(),
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS")}


def stamp() -> dict:
    """When, where and under what load a measurement ran: ``date`` (UTC), ``machine``
    (:func:`machine`) and ``load`` (1-minute load average)."""
    return {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": machine(), "load": os.getloadavg()[0]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--nodes", type=int, nargs="+", default=[50, 100, 200, 400])
    ap.add_argument("--sections", nargs="+",
                    default=["solves", "flight", "np", "weights", "levers", "gain_hold",
                             "replan", "replan_flight", "control", "rockit"])
    ap.add_argument("--rockit-expanded-only", action="store_true",
                    help="skip rockit's default MX variant (its build takes minutes)")
    ap.add_argument("--lever-repeats", type=int, default=1,
                    help="repeats of each lever variant (default 1: many variants)")
    ap.add_argument("--json", default=str(HERE / "results" / "run_all.json"))
    args = ap.parse_args(argv)
    problem = load_problem(CONFIG / "uav_climb.yaml")
    out = {"machine": machine(), "repeats": args.repeats, "started": time.ctime(),
           "load_start": os.getloadavg()}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    for sec in args.sections:
        t0 = time.perf_counter()
        if sec == "solves":
            section_solves(problem, args.nodes, args.repeats, out)
        elif sec == "flight":
            section_flight(problem, args.repeats, out)
        elif sec == "np":
            section_np(args.repeats, out)
        elif sec == "weights":
            section_weights(problem, args.repeats, out)
        elif sec == "levers":
            section_levers(problem, args.lever_repeats, out)
        elif sec == "gain_hold":
            section_gain_hold(problem, args.repeats, out)
        elif sec == "replan":
            section_replan(problem, args.repeats, out)
        elif sec == "replan_flight":
            section_replan_flight(problem, args.repeats, out)
        elif sec == "replan_fixed_gains":
            section_replan_fixed_gains(problem, args.repeats, out)
        elif sec == "kernels":
            section_kernels(problem, args.repeats, out)
        elif sec == "zero_order_margin":
            section_zero_order_margin(problem, args.repeats, out)
        elif sec == "control":
            section_control(problem, out)
        elif sec == "e2e":
            section_e2e(problem, out)
        elif sec == "rockit":
            section_rockit(problem, args.repeats, out,
                           expand=(True,) if args.rockit_expanded_only else (True, False))
        else:
            raise SystemExit(f"unknown section {sec!r}")
        print(f"[{sec}: {time.perf_counter() - t0:.0f} s]", file=sys.stderr, flush=True)
        out["load_end"] = os.getloadavg()
        path.write_text(json.dumps(out, indent=2, default=float))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
