#!/usr/bin/env python3
"""A warm re-plan of the flown case 3 by SQP steps with HPIPM (a Riccati-based interior-point
QP solver shipped with CasADi), against IPOPT's warm re-solve.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rti_hpipm.py [--steps 8] \
        [--nodes 100] [--json FILE]

The change: the CD0 estimate +10 % (0.0165) with P shrunk to +-3 sigma (sigma 0.0005),
as the ``replan`` section of ``run_all.py``. The reference is
:meth:`RobustOCP.resolve <robust_traj_ros.core.ocp.robust_ocp.RobustOCP.resolve>`, IPOPT
warm-started from the previous primal-dual solution.

The SQP runs on the stage-wise NLP of ``bench_fatrop.lift``, which HPIPM's structure
detection accepts. It starts from the previous solution and its multipliers (the original
rows' multipliers carried to the lifted rows). A real-time iteration is its first step.
Each step:

* evaluates the Hessian of the Lagrangian, the constraint Jacobian and the gradient (one
  CasADi function);
* keeps the Hessian's stage blocks (z_k, v_k) and drops the couplings between stages that
  go through the one copy of tf in the objective, because HPIPM takes a stage-wise cost;
* makes each block positive definite by clipping its eigenvalues at ``--eig-min``;
* solves the QP with HPIPM and takes the full step with the QP's multipliers.

Prints per step the time of each part, HPIPM's iterations and status, the step, the
constraint violation and tf against the reference; writes JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

import bench_fatrop  # noqa: E402
from run_all import stamp  # noqa: E402

from robust_traj_ros.core.ocp.replan import shrunk_parameters  # noqa: E402
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP  # noqa: E402
from robust_traj_ros.core.problem import load_problem  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--eig-min", type=float, default=1e-4)
    ap.add_argument("--json", default=None, metavar="FILE")
    a = ap.parse_args(argv)
    problem = load_problem()
    m, st = problem.model, problem.flight_ocp.with_(nodes=a.nodes)
    ocp = RobustOCP(m, st, 3)
    ocp.solve()
    last = copy.deepcopy(ocp._last)
    new = shrunk_parameters(m, [0.0165], [0.0005])
    ow = RobustOCP(m, st, 3)
    ow._last = copy.deepcopy(last)
    ref = ow.resolve(parameters=new)
    ocp._rebound(m.with_parameters(new))
    L = bench_fatrop.lift(ocp, last["z"])
    nlp = L["nlp"]
    x, p, g, f = nlp["x"], nlp["p"], nlp["g"], nlp["f"]
    n, N = x.numel(), ocp.N
    lam = ca.SX.sym("lam", g.numel())
    H, _ = ca.hessian(f + ca.dot(lam, g), x)
    F = ca.Function("sqp_terms", [x, p, lam], [H, ca.jacobian(g, x), ca.gradient(f, x), g])
    # the stage blocks [z_k, v_k] of the lifted vector and the Hessian entries inside them
    size = L["nx"] + L["nu"]
    blocks = [np.arange(k * size, min((k + 1) * size, n)) for k in range(N + 1)]
    hr, hc = (np.asarray(v) for v in H.sparsity().get_triplet())
    stage = np.minimum(hr // size, N)
    keep = stage == np.minimum(hc // size, N)
    ri = np.concatenate([np.repeat(bl, len(bl)) for bl in blocks])
    ci = np.concatenate([np.tile(bl, len(bl)) for bl in blocks])
    Hsp = ca.Sparsity.triplet(n, n, [int(v) for v in ri], [int(v) for v in ci])
    t0 = time.perf_counter()
    qp = ca.conic("sqp_step", "hpipm", {"h": Hsp, "a": F.sparsity_out(1)},
                  {"error_on_fail": False})
    build_s = time.perf_counter() - t0
    xk, lk, P = L["x0"].copy(), bench_fatrop.lifted_rows(L, last["lam_g"]), ocp._built.params
    gfun = ca.Function("g", [x, p], [g])

    def violation(xv):
        gv = np.asarray(gfun(xv, P)).ravel()
        return float(max(np.max(L["lbg"] - gv, initial=0.0), np.max(gv - L["ubg"], initial=0.0),
                         np.max(L["lbx"] - xv, initial=0.0), np.max(xv - L["ubx"], initial=0.0)))

    tf_of = lambda xv: float(xv[L["tf_index"]]) * L["tf_scale"]     # noqa: E731
    steps = []
    for it in range(a.steps):
        t0 = time.perf_counter()
        Hv, J, gf, gv = F(xk, P, lk)
        t1 = time.perf_counter()
        vals = np.asarray(Hv.nonzeros())
        dense = np.zeros((N + 1, size, size))
        dense[stage[keep], hr[keep] - stage[keep] * size, hc[keep] - stage[keep] * size] = \
            vals[keep]
        hvals = []
        for k, bl in enumerate(blocks):
            B = dense[k, :len(bl), :len(bl)]
            e, V = np.linalg.eigh(0.5 * (B + B.T))
            hvals.append(((V * np.maximum(e, a.eig_min)) @ V.T).ravel())
        t2 = time.perf_counter()
        gv = np.asarray(gv).ravel()
        r = qp(h=ca.DM(Hsp, np.concatenate(hvals)), g=gf, a=J, lba=L["lbg"] - gv,
               uba=L["ubg"] - gv, lbx=L["lbx"] - xk, ubx=L["ubx"] - xk)
        t3 = time.perf_counter()
        d = np.asarray(r["x"]).ravel()
        xk, lk = xk + d, np.asarray(r["lam_a"]).ravel()
        s = qp.stats()
        steps.append({"step": it + 1, "eval_ms": 1e3 * (t1 - t0), "convexify_ms": 1e3 * (t2 - t1),
                      "qp_ms": 1e3 * (t3 - t2), "qp_iterations": int(s.get("iter_count", -1)),
                      "qp_status": s.get("return_status"), "step_max": float(np.max(np.abs(d))),
                      "violation": violation(xk), "tf": tf_of(xk),
                      "tf_error": tf_of(xk) - ref.tf})
    meta = {"nodes": a.nodes, "eig_min": a.eig_min, "hpipm_build_s": build_s,
            "ipopt_warm": {"iterations": ref.stats.iterations,
                           "solve_s": ref.stats.solve_time_s, "tf": ref.tf},
            "start": {"violation": violation(L["x0"]), "tf": tf_of(L["x0"])}, **stamp()}
    print(f"case 3 (flight), N = {a.nodes}: CD0 estimate 0.0165, P +-3 sigma; IPOPT warm "
          f"re-solve {ref.stats.iterations} it, {ref.stats.solve_time_s:.2f} s, tf "
          f"{ref.tf:.7f}; start violation {meta['start']['violation']:.1e}; HPIPM build "
          f"{build_s:.2f} s; load {meta['load']:.1f}")
    print(f"{'step':>4} {'eval':>7} {'convex':>7} {'QP [ms]':>8} {'QP it':>5} {'status':>6} "
          f"{'|d|max':>8} {'violation':>9} {'tf - tf_ipopt':>13}")
    for s in steps:
        print(f"{s['step']:4d} {s['eval_ms']:7.0f} {s['convexify_ms']:7.0f} {s['qp_ms']:8.0f} "
              f"{s['qp_iterations']:5d} {s['qp_status']!s:>6} {s['step_max']:8.1e} "
              f"{s['violation']:9.1e} {s['tf_error']:13.1e}")
    if a.json:
        Path(a.json).write_text(json.dumps({"meta": meta, "steps": steps}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
