#!/usr/bin/env python3
"""The flown plan's NLP lifted to stage-wise form and solved by fatrop (CasADi's
structure-exploiting interior-point solver), against IPOPT on the same NLPs.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_fatrop.py [--case 3] \
        [--nodes 100] [--max-iter 300] [--rho 0] [--json FILE]

Fatrop's Riccati recursion needs an optimal-control structure: stage variables in order
x_0, u_0, x_1, u_1, ..., x_N and explicit dynamics x_{k+1} = F(x_k, u_k) (CasADi's
``structure_detection: auto``). The trapezoidal defects (2), (9) are implicit in the next
node, so the NLP of :class:`~robust_traj_ros.core.ocp.robust_ocp.RobustOCP` is lifted
here, generically and without changing its solution set:

* stage state z_k = (every variable of node k: x, u, S, K; and a copy of tf), k = 0..N;
* stage control v_k = a copy of node k+1's variables, with the dynamics z_{k+1} =
  (v_k, tf_k): linear and explicit;
* every constraint row of the NLP couples at most two neighbouring nodes (checked): a
  row of nodes k and k+1 becomes a path constraint of stage k in (z_k, v_k), a row of
  node k alone one of stage k;
* the objective is the NLP's, in terms of the z_k; bounds stay on the z_k.

Rows: IPOPT on the shipped NLP (the reference), IPOPT on the lifted NLP (what the lifting
alone does) and fatrop on the lifted NLP, all from the start the planner uses (the
trim-ending case-0 plan) and the shipped IPOPT options (fatrop: the same mu_init, tol and
``--max-iter``). Prints iterations, solve time, ms per iteration, the share of it spent
evaluating CasADi functions, the return status and tf; writes JSON with ``--json``.
``--rho`` sets ``ocp.gain_regularization`` (unique gains: a positive definite Hessian in
the 15 directions of K per node that (9), (13)-(15) leave free).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import casadi as ca
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from run_all import stamp  # noqa: E402

from robust_traj_ros.core.ocp.robust_ocp import RobustOCP  # noqa: E402
from robust_traj_ros.core.problem import load_problem  # noqa: E402


def node_of_variables(ocp: RobustOCP) -> tuple[np.ndarray, int]:
    """The node of every NLP variable (-1 for tf) and tf's index."""
    V, N = ocp._built.vars, ocp.N
    node = -np.ones(V.size, int)
    for name, (sl, shape) in V.slices.items():
        if name == "tf":
            continue
        if shape[0] != N + 1:
            raise SystemExit(f"block {name} {shape}: not one entry per node (gain_hold, "
                             "Hermite-Simpson midpoints are not lifted here)")
        node[sl] = np.repeat(np.arange(N + 1), int(np.prod(shape[1:])))
    return node, V.slices["tf"][0].start


def lift(ocp: RobustOCP, z_start: np.ndarray) -> dict:
    """The stage-wise NLP of the module docstring with its bounds, start and the
    ``equality`` flags fatrop's structure detection takes."""
    b, N = ocp._built, ocp.N
    w, g = b.shared.nlp["x"], b.shared.nlp["g"]
    node, itf = node_of_variables(ocp)
    per_node = [np.flatnonzero(node == k) for k in range(N + 1)]
    nz = len(per_node[0])
    rows, cols = (np.asarray(a) for a in ca.jacobian(g, w).sparsity().get_triplet())
    first = np.full(g.numel(), N + 1)
    last = np.full(g.numel(), -1)
    on_node = node[cols] >= 0
    np.minimum.at(first, rows[on_node], node[cols[on_node]])
    np.maximum.at(last, rows[on_node], node[cols[on_node]])
    first[first == N + 1], last[last < 0] = 0, 0
    if np.any(last - first > 1):
        raise SystemExit("a constraint row couples more than two neighbouring nodes")
    Z = [ca.SX.sym(f"z{k}", nz + 1) for k in range(N + 1)]
    Vn = [ca.SX.sym(f"v{k}", nz) for k in range(N)]

    def w_of(k: int) -> ca.SX:
        """w with node k's variables from z_k, node k+1's from v_k, tf from z_k (other
        nodes zero: the rows of stage k do not read them)."""
        ws = ca.SX.zeros(w.numel())
        for j, i in enumerate(per_node[k]):
            ws[int(i)] = Z[k][j]
        if k < N:
            for j, i in enumerate(per_node[k + 1]):
                ws[int(i)] = Vn[k][j]
        ws[itf] = Z[k][nz]
        return ws

    w_all = ca.SX.zeros(w.numel())
    for k in range(N + 1):
        for j, i in enumerate(per_node[k]):
            w_all[int(i)] = Z[k][j]
    w_all[itf] = Z[0][nz]
    x, lbx, ubx, x0, G, lbg, ubg, eq = [], [], [], [], [], [], [], []
    for k in range(N + 1):
        idx = np.r_[per_node[k], itf]
        x.append(Z[k]), lbx.append(b.lbz[idx]), ubx.append(b.ubz[idx])
        x0.append(z_start[idx])
        if k < N:
            x.append(Vn[k]), lbx.append(np.full(nz, -np.inf)), ubx.append(np.full(nz, np.inf))
            x0.append(z_start[per_node[k + 1]])
            G.append(Z[k + 1] - ca.vertcat(Vn[k], Z[k][nz]))      # the dynamics, explicit
            lbg.append(np.zeros(nz + 1)), ubg.append(np.zeros(nz + 1))
            eq += [True] * (nz + 1)
        r = np.flatnonzero(first == k)
        if len(r):
            G.append(ca.substitute(g[[int(i) for i in r]], w, w_of(k)))
            lbg.append(b.lbg[r]), ubg.append(b.ubg[r])
            eq += list(b.lbg[r] == b.ubg[r])
    nlp = {"x": ca.vertcat(*x), "p": b.shared.nlp["p"], "g": ca.vertcat(*G),
           "f": ca.substitute(b.shared.nlp["f"], w, w_all)}
    return {"nlp": nlp, "lbx": np.concatenate(lbx), "ubx": np.concatenate(ubx),
            "x0": np.concatenate(x0), "lbg": np.concatenate(lbg), "ubg": np.concatenate(ubg),
            "equality": eq, "nx": nz + 1, "nu": nz, "tf_index": nz,
            "tf_scale": float(b.zscale[itf]), "row_stage": first, "N": N}


def lifted_rows(L: dict, values: np.ndarray) -> np.ndarray:
    """Per-row values of the shipped NLP (e.g. its multipliers) in the lifted row order;
    the copy dynamics get 0."""
    first, N = L["row_stage"], L["N"]
    out = []
    for k in range(N + 1):
        if k < N:
            out.append(np.zeros(L["nx"]))
        out.append(values[first == k])
    return np.concatenate(out)


def run(solver: ca.Function, args: dict, tf_index: int, tf_scale: float) -> dict:
    t0 = time.perf_counter()
    res = solver(**args)
    wall = time.perf_counter() - t0
    st = solver.stats()
    it = int(st.get("iter_count", 0))
    fun = sum(v for k, v in st.items() if k.startswith("t_wall_nlp_"))
    return {"iterations": it, "solve_s": wall, "ms_per_iteration": 1e3 * wall / max(it, 1),
            "function_share": fun / wall, "status": st.get("return_status"),
            "success": bool(st.get("success")),
            "tf": float(res["x"][tf_index]) * tf_scale}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", type=int, default=3, choices=(0, 1, 2, 3))
    ap.add_argument("--nodes", type=int, default=100)
    ap.add_argument("--max-iter", type=int, default=300)
    ap.add_argument("--rho", type=float, default=0.0, help="ocp.gain_regularization")
    ap.add_argument("--json", default=None, metavar="FILE")
    a = ap.parse_args(argv)
    problem = load_problem()
    st = problem.flight_ocp.with_(nodes=a.nodes, gain_regularization=a.rho)
    ocp = RobustOCP(problem.model, st, a.case)
    start = np.clip(ocp._start(ocp._default_start()), ocp._built.lbz, ocp._built.ubz)
    b = ocp._built
    node, itf = node_of_variables(ocp)
    args = dict(x0=start, lbx=b.lbz, ubx=b.ubz, lbg=b.lbg, ubg=b.ubg, p=b.params)
    rows = {"ipopt": run(b.solver, args, itf, float(b.zscale[itf]))}
    t0 = time.perf_counter()
    L = lift(ocp, start)
    lift_s = time.perf_counter() - t0
    largs = dict(x0=L["x0"], lbx=L["lbx"], ubx=L["ubx"], lbg=L["lbg"], ubg=L["ubg"],
                 p=b.params)
    ipopt_opts = dict(b.shared.opts, **{"ipopt.max_iter": a.max_iter})
    t0 = time.perf_counter()
    lifted_ipopt = ca.nlpsol("lifted_ipopt", "ipopt", L["nlp"], ipopt_opts)
    build_ipopt = time.perf_counter() - t0
    rows["ipopt, lifted"] = run(lifted_ipopt, largs, L["tf_index"], L["tf_scale"])
    so = st.solver
    fatrop_opts = {"structure_detection": "auto", "equality": L["equality"], "expand": True,
                   "print_time": False, "error_on_fail": False,
                   "fatrop": {"mu_init": float(so.get("mu_init", 1e-3)),
                              "tol": float(so.get("tol", 1e-8)), "max_iter": a.max_iter,
                              "print_level": 0}}
    t0 = time.perf_counter()
    fatrop = ca.nlpsol("lifted_fatrop", "fatrop", L["nlp"], fatrop_opts)
    build_fatrop = time.perf_counter() - t0
    rows["fatrop, lifted"] = run(fatrop, largs, L["tf_index"], L["tf_scale"])
    meta = {"case": a.case, "nodes": a.nodes, "rho": a.rho, "max_iter": a.max_iter,
            "variables": int(b.vars.size), "rows": int(b.lbg.size),
            "lifted_variables": int(L["x0"].size), "lifted_rows": int(L["lbg"].size),
            "stage_states": L["nx"], "stage_controls": L["nu"], "lift_s": lift_s,
            "build_ipopt_lifted_s": build_ipopt, "build_fatrop_s": build_fatrop,
            **stamp()}
    print(f"case {a.case} (flight), N = {a.nodes}, rho = {a.rho:g}: {meta['variables']} "
          f"variables, {meta['rows']} rows; lifted {meta['lifted_variables']} variables, "
          f"{meta['lifted_rows']} rows, stages of {L['nx']} states + {L['nu']} controls; "
          f"load {meta['load']:.1f}")
    print(f"{'solver':16} {'iter':>5} {'solve [s]':>10} {'ms/it':>7} {'functions':>9} "
          f"{'tf [s]':>12}  status")
    for name, r in rows.items():
        print(f"{name:16} {r['iterations']:5d} {r['solve_s']:10.2f} "
              f"{r['ms_per_iteration']:7.1f} {100 * r['function_share']:8.0f}% "
              f"{r['tf']:12.7f}  {r['status']}")
    if a.json:
        Path(a.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
