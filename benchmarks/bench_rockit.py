#!/usr/bin/env python3
"""The same problem in rockit (the peer): cases 0 and 1 of the shipped config.

Rockit cannot express piecewise-linear controls with node rate limits or our
trapezoidal collocation directly, so the closest transcription is used:

* the controls become states (C_L, mu, delta_T) driven by their rates v, which are
  rockit's (piecewise-constant) controls bounded by Table 2's rate limits; the
  controls are then piecewise linear exactly, as in our transcription;
* multiple shooting with one explicit trapezoidal (Heun) step per interval
  (``--intg heun``, the default; ``rk`` for RK4), same N;
* case 1: the open-loop sensitivities S = dx/dCD0 are 6 more states with
  Sdot = f_x S + f_u * 0 + f_p (3), penalized by tf + int w S_x^2 dt (29);
* same variable scales, same IPOPT options (the config's ``solver`` section), same
  initial guess (case 0: our default_guess; case 1: our case-0 plan with S from the
  discrete recursion, the shipped strategy).

``--expand``: rockit's NLP expanded to SX (CasADi ``expand``), the stronger peer; by
default rockit keeps its MX graph. The time reported is the second ``ocp.solve()``
(rockit builds its NLP on the first), i.e. the NLP solver call, as for ours.
Used by ``run_all.py``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from typing import Optional

import casadi as ca
import numpy as np

INSTALL = "pip install -e '.[bench]', i.e. rockit-meco"


def rockit_missing() -> Optional[str]:
    """Why rockit cannot be used here (it is not installed), or None."""
    if importlib.util.find_spec("rockit") is None:
        return f"rockit is not installed ({INSTALL})"
    return None


def build_rockit(problem, N: int, case: int, guess: dict, intg: str = "heun", expand=False):
    import rockit  # noqa: PLC0415

    from robust_traj_ros.core.ocp.options import ipopt_options  # noqa: PLC0415

    m = problem.model
    st = problem.ocp
    ocp = rockit.Ocp(T=rockit.FreeTime(float(guess["tf"][0])))
    X = [ocp.state(scale=s.scale) for s in m.states]
    Uc = [ocp.state(scale=c.scale) for c in m.controls]
    V = [ocp.control(scale=max(1e-3, c.rate_upper)) for c in m.controls]
    x, u = ca.vertcat(*X), ca.vertcat(*Uc)
    p0 = ca.DM(m.p0)
    derivs = m.derivatives()
    f, fx, _, fp = derivs(x, u, p0)
    for i, xi in enumerate(X):
        ocp.set_der(xi, f[i])
    for j, uj in enumerate(Uc):
        ocp.set_der(uj, V[j])
    if case == 1:
        xs = np.array([s.scale for s in m.states])
        dp = m.parameters[0].half_width
        S = [ocp.state(scale=float(xs[i] / dp * 0.1)) for i in range(m.nx)]
        Sv = ca.vertcat(*S)
        Sd = fx @ Sv + fp
        for i, si in enumerate(S):
            ocp.set_der(si, Sd[i])
            ocp.subject_to(ocp.at_t0(si) == 0)
        w = np.asarray(st.weights, float)[:, 0]
        ocp.add_objective(ocp.integral(ca.sum1(ca.DM(w) * Sv**2)))
    ocp.add_objective(ocp.T)
    ocp.subject_to(st.tf_lower <= (ocp.T <= st.tf_upper))
    for s, xi in zip(m.states, X):
        if np.isfinite(s.lower) and np.isfinite(s.upper):
            ocp.subject_to(s.lower <= (xi <= s.upper))
        elif np.isfinite(s.lower):
            ocp.subject_to(xi >= s.lower)
        if s.initial is not None:
            ocp.subject_to(ocp.at_t0(xi) == s.initial)
        if s.final is not None:
            ocp.subject_to(ocp.at_tf(xi) == s.final)
    for c, uj, vj in zip(m.controls, Uc, V):
        if c.fixed is not None:
            ocp.subject_to(uj == c.fixed)
        else:
            ocp.subject_to(c.lower <= (uj <= c.upper))
        ocp.subject_to(c.rate_lower <= (vj <= c.rate_upper))
    # initial guess on the control grid
    tgrid = np.linspace(0, 1, N + 1)
    for i, xi in enumerate(X):
        ocp.set_initial(xi, guess["x"][:, i])
    for j, uj in enumerate(Uc):
        ocp.set_initial(uj, guess["u"][:, j])
        du = np.diff(guess["u"][:, j]) / (float(guess["tf"][0]) / N)
        ocp.set_initial(V[j], du)
    if case == 1:
        for i, si in enumerate(S):
            ocp.set_initial(si, guess["S"][:, i, 0])
    del tgrid
    # the same IPOPT options as RobustOCP's case (per-case ones included), quiet
    opts = {**ipopt_options(case, problem.ocp.solver), "ipopt.print_level": 0,
            "expand": bool(expand)}
    ocp.solver("ipopt", opts)
    ocp.method(rockit.MultipleShooting(N=N, M=1, intg=intg))
    return ocp


def solve_rockit(problem, N: int, case: int, guess: dict, repeats: int = 3, intg="heun",
                 expand=False):
    ocp = build_rockit(problem, N, case, guess, intg, expand)
    t0 = time.perf_counter()
    sol = ocp.solve()                          # builds the NLP, then solves
    first = time.perf_counter() - t0
    times, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        sol = ocp.solve()
        times.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    stats = sol.stats
    T = float(sol.value(ocp.T))
    return {"case": case, "N": N, "solve_s": statistics.median(times),
            "cpu_s": statistics.median(cpus), "iterations": int(stats["iter_count"]),
            "status": stats["return_status"], "tf": T, "cost": float(sol.value(ocp.objective)),
            "build_and_first_solve_s": first, "intg": intg, "expand": bool(expand)}


def main(argv=None) -> int:
    from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP, start_plan  # noqa: PLC0415
    from robust_traj_ros.core.problem import load_problem  # noqa: PLC0415

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--nodes", type=int, nargs="+", default=[100])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--intg", default="heun")
    ap.add_argument("--expand", action="store_true", help="rockit with expand=True (SX)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    missing = rockit_missing()
    if missing:
        print(f"bench_rockit: {missing}", file=sys.stderr)
        return 1
    problem = load_problem(args.config)
    rows = []
    for N in args.nodes:
        st = problem.ocp.with_(nodes=N)
        o0 = RobustOCP(problem.model, st, Case.NOMINAL)
        g0 = o0.default_guess()
        plan0 = start_plan(problem.model, st, o0.solve())      # case 1's start
        o1 = RobustOCP(problem.model, st, Case.OPEN_LOOP)
        g1 = o1.complete_guess(o1.guess_from_plan(plan0))
        for case, g in ((0, g0), (1, g1)):
            r = solve_rockit(problem, N, case, g, args.repeats, args.intg, args.expand)
            rows.append(r)
            print(json.dumps(r), flush=True)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
