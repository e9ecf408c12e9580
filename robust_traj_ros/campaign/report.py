"""Summary JSON, text table and figures of a campaign's result table.

Statistics are over the runs that completed (``ok``); diverged runs are included (their
large deviations are the point). ``p95`` is numpy's linear-interpolation percentile.
The dispersion ellipse is the 2-sigma ellipse of the sample covariance of the final
deviations of two states (``report.ellipse``, default x and h): semi-axes
2 sqrt(eigenvalues); it holds about 86 % of a Gaussian cloud.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Optional

import numpy as np
import pyarrow as pa

from robust_traj_ros.campaign.worker import problem_of
from robust_traj_ros.core.atomic import make_dirs, save_figure
from robust_traj_ros.version import __version__

SUMMARY_FORMAT = "robust_traj_ros/campaign-summary/1"
MAX_POINTS_PER_FIGURE = 6


def _arr(cols: dict, name: str) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in cols[name]], dtype=float)


def _stats(v: np.ndarray) -> dict:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"n": 0, "mean": None, "std": None, "p95": None, "max": None, "min": None}
    return {"n": int(v.size), "mean": float(v.mean()), "std": float(v.std()),
            "p95": float(np.percentile(v, 95)), "max": float(v.max()), "min": float(v.min())}


def ellipse(a: np.ndarray, b: np.ndarray, k: float = 2.0) -> dict:
    """Mean, covariance and the k-sigma ellipse (semi-axes, angle in deg) of points (a, b)."""
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size < 2:
        return {"n": int(a.size), "mean": None, "cov": None, "semi_axes": None,
                "angle_deg": None, "k_sigma": k}
    cov = np.cov(np.vstack([a, b]))
    vals, vecs = np.linalg.eigh(cov)
    vals = np.maximum(vals, 0.0)
    return {"n": int(a.size), "mean": [float(a.mean()), float(b.mean())],
            "cov": cov.tolist(), "semi_axes": [float(k * math.sqrt(vals[1])),
                                               float(k * math.sqrt(vals[0]))],
            "angle_deg": float(np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))), "k_sigma": k}


def pareto_front(tf: list, metric: list) -> list[bool]:
    """Non-dominated flags, minimizing both tf and the metric (None/NaN: never on it)."""
    pts = [(t, m) for t, m in zip(tf, metric)]
    good = [t is not None and m is not None and math.isfinite(t) and math.isfinite(m)
            for t, m in pts]
    out = []
    for i, (t, m) in enumerate(pts):
        if not good[i]:
            out.append(False)
            continue
        dominated = any(good[j] and pts[j][0] <= t and pts[j][1] <= m and
                        (pts[j][0] < t or pts[j][1] < m) for j in range(len(pts)) if j != i)
        out.append(not dominated)
    return out


def _groups(spec, cols: dict):
    point, case = np.array(cols["point"]), np.array(cols["case"])
    for p in spec.points:
        for c in spec.cases:
            yield p, c, np.flatnonzero((point == p.index) & (case == c))


def summarize(spec, store, table: pa.Table, stats: dict, figures: list) -> dict:
    cols = table.to_pydict()
    ok = np.array([bool(v) for v in cols["ok"]], dtype=bool) if table.num_rows else \
        np.zeros(0, bool)
    div = np.array([bool(v) for v in cols["diverged"]], dtype=bool) if table.num_rows else \
        np.zeros(0, bool)
    a, b = spec.ellipse
    terminal = [n[len("terminal_"):] for n in table.column_names if n.startswith("terminal_")]
    groups = []
    for p, c, idx in _groups(spec, cols):
        sel = idx[ok[idx]]
        g = {"point": p.index, "label": p.label, "sweep": p.values, "case": c,
             "runs": int(idx.size), "ok": int(sel.size), "errors": int(idx.size - sel.size),
             "diverged": int(div[sel].sum())}
        if idx.size:
            i0 = idx[0]
            g["law"] = cols["law"][i0]
            g["plan"] = {k: cols[f"plan_{k}"][i0] if f"plan_{k}" in cols else cols[k][i0]
                         for k in ("status", "ok", "iterations", "tf", "cost_sensitivity",
                                   "pred_dev_x_m", "pred_dev_h_m", "sens_int_x")}
            g["plan"]["solve_time_s"] = cols["solve_time_s"][i0]
            errs = sorted({cols["error"][i] for i in idx if cols["error"][i]})
            if errs:
                g["error_messages"] = errs[:5]
        for name in ("x_dev_max_m", "x_dev_final_m", "h_dev_max_m", "sat_max_s",
                     "estimate_error_pct", "control_bound_excess", "control_rate_excess"):
            g[name] = _stats(_arr(cols, name)[sel]) if idx.size else _stats(np.zeros(0))
        g["terminal_error"] = {}
        for s in terminal:
            v = _arr(cols, f"terminal_{s}")[sel] if idx.size else np.zeros(0)
            v = v[np.isfinite(v)]
            g["terminal_error"][s] = {"mean": float(v.mean()) if v.size else None,
                                      "std": float(v.std()) if v.size else None,
                                      "max_abs": float(np.abs(v).max()) if v.size else None}
        g["final_dev_ellipse"] = {"states": [a, b], **ellipse(
            _arr(cols, f"final_dev_{a}")[sel], _arr(cols, f"final_dev_{b}")[sel])} \
            if idx.size else {"states": [a, b], "n": 0}
        groups.append(g)

    pareto = []
    if len(spec.points) > 1:
        for c in spec.cases:
            gs = [g for g in groups if g["case"] == c]
            tf = [g.get("plan", {}).get("tf") for g in gs]
            worst = [g["x_dev_max_m"]["max"] for g in gs]
            p95 = [g["x_dev_max_m"]["p95"] for g in gs]
            fw, fp = pareto_front(tf, worst), pareto_front(tf, p95)
            pareto.append({"case": c, "points": [
                {"point": g["point"], "label": g["label"], "sweep": g["sweep"], "tf": t,
                 "x_dev_worst_m": w, "x_dev_p95_m": q,
                 "plan_pred_dev_x_m": g.get("plan", {}).get("pred_dev_x_m"),
                 "plan_sens_int_x": g.get("plan", {}).get("sens_int_x"),
                 "on_front_worst": f1, "on_front_p95": f2}
                for g, t, w, q, f1, f2 in zip(gs, tf, worst, p95, fw, fp)]})

    plans = store.manifest.get("plans", {})
    solve_total = sum(float(e.get("solve_time_s") or 0.0) for e in plans.values())
    solve_cpu = sum(float(e.get("cpu_s") or 0.0) for e in plans.values())
    sim = _arr(cols, "sim_time_s") if table.num_rows else np.zeros(0)
    sim_cpu = _arr(cols, "sim_cpu_s") if table.num_rows else np.zeros(0)
    runs_done = int(table.num_rows)
    return {
        "format": SUMMARY_FORMAT, "campaign": spec.name, "description": spec.description,
        "spec": spec.source, "spec_hash": spec.hash, "problem_config": spec.config_path,
        "software_version": __version__, "out_dir": str(store.out),
        "cases": list(spec.cases), "plan_options": spec.plan_options,
        "loop": {k: v for k, v in spec.loop.__dict__.items()},
        "seed": spec.seed, "samples": spec.samples, "draws_per_point_case": spec.draws,
        "sweep": {"mode": spec.sweep_mode, "paths": list(spec.sweep_paths),
                  "points": len(spec.points)},
        "dispersions": {d.name: {"dist": d.dist, "in_plan": d.in_plan,
                                 "support": list(d.support())} for d in spec.dispersions},
        "runs": {"total": spec.total_runs, "done": runs_done, "ok": int(ok.sum()),
                 "errors": int(runs_done - ok.sum()), "diverged": int(div[ok].sum()),
                 "missing": spec.total_runs - runs_done},
        "batches": {"total": len(store.batches), "done": len(store.done_batches()),
                    "failed": len(store.failed())},
        "failed_batches": store.failed(),
        "plans": [{"job": k, **{kk: e.get(kk) for kk in ("case", "start", "ok", "status",
                                                          "iterations", "solve_time_s", "error",
                                                          "worker")}}
                  for k, e in sorted(plans.items())],
        "groups": groups, "pareto": pareto,
        "timing": {"this_invocation": {
            "runs": stats["runs"], "wall_s": stats["wall_s"], "setup_s": stats["setup_s"],
            "runs_per_s": stats["runs"] / stats["wall_s"] if stats["wall_s"] > 0 else None,
            "n_workers": stats["n_workers"], "scheduler": stats["scheduler"]},
            "solve_s_total": solve_total,
            "solve_s_per_run": solve_total / runs_done if runs_done else None,
            "sim_s_per_run": float(np.nanmean(sim)) if sim.size else None,
            "plan_task_cpu_s_total": solve_cpu,
            "plan_task_cpu_s_per_run": solve_cpu / runs_done if runs_done else None,
            "sim_cpu_s_per_run": float(np.nanmean(sim_cpu)) if sim_cpu.size else None},
        "workers": stats["workers"],
        "files": {"results": str(store.out / "results.parquet"),
                  "manifest": str(store.manifest_path),
                  "summary": str(store.out / "summary.json"), "figures": figures},
    }


def format_summary(summary: dict) -> str:
    """A readable table of the groups (one line per sweep point and case)."""
    head = (f"{'point':>5} {'case':>4} {'law':>10} {'runs':>6} {'div':>4} {'err':>4} "
            f"{'tf [s]':>8} {'x worst':>8} {'x p95':>8} {'h p95':>8} {'sat max':>7} "
            f"{'x pred':>7}  sweep")
    lines = [f"campaign {summary['campaign']} ({summary['spec_hash']}): {summary['status']}, "
             f"{summary['runs']['done']}/{summary['runs']['total']} runs, "
             f"{summary['batches']['failed']} failed batch(es)", head, "-" * len(head)]

    def f(v, fmt):
        return "-" if v is None else format(v, fmt)
    for g in summary["groups"]:
        pl = g.get("plan", {})
        lines.append(
            f"{g['point']:>5} {g['case']:>4} {g.get('law', '-'):>10} {g['runs']:>6} "
            f"{g['diverged']:>4} {g['errors']:>4} {f(pl.get('tf'), '8.4f'):>8} "
            f"{f(g['x_dev_max_m']['max'], '8.3f'):>8} {f(g['x_dev_max_m']['p95'], '8.3f'):>8} "
            f"{f(g['h_dev_max_m']['p95'], '8.3f'):>8} {f(g['sat_max_s']['max'], '7.2f'):>7} "
            f"{f(pl.get('pred_dev_x_m'), '7.3f'):>7}  {g['label']}")
    for fb in summary["failed_batches"]:
        lines.append(f"failed batch {fb['batch']} (point {fb['point']}, case {fb['case']}, "
                     f"draws {fb['start']}-{fb['stop'] - 1}): {fb.get('error')}")
    t = summary["timing"]["this_invocation"]
    if t["runs"]:
        lines.append(f"{t['runs']} runs in {t['wall_s']:.1f} s on {t['n_workers']} worker(s): "
                     f"{t['runs_per_s']:.2f} runs/s (+ {t['setup_s']:.1f} s cluster start)")
    lines.append(f"results: {summary['files']['results']}")
    if summary["files"]["figures"]:
        lines.append("figures: " + ", ".join(Path(p).name for p in summary["files"]["figures"]))
    return "\n".join(lines)


# ----------------------------------------------------------------- figures
def _figure(w=10, h=7):
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415
    from matplotlib.figure import Figure  # noqa: PLC0415
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _shown_points(spec) -> list:
    pts = spec.points
    if len(pts) <= MAX_POINTS_PER_FIGURE:
        return pts
    idx = np.unique(np.linspace(0, len(pts) - 1, MAX_POINTS_PER_FIGURE).round().astype(int))
    return [pts[i] for i in idx]


def figures(spec, table: pa.Table, out_dir: Path, log: Callable = print,
            shown: Optional[Path] = None) -> list[str]:
    """PNG figures (matplotlib Agg): per case the histograms of the deviations and the
    final-deviation dispersion ellipse; across a sweep the Pareto front, in ``out_dir``
    (created if missing). Returns paths. ``shown``: the directory the log line names
    (where the figures go: ``out_dir`` is a staging directory)."""
    from matplotlib.patches import Ellipse  # noqa: PLC0415

    out_dir = Path(out_dir)
    make_dirs(out_dir)
    cols = table.to_pydict()
    ok = np.array([bool(v) for v in cols["ok"]])
    point, case = np.array(cols["point"]), np.array(cols["case"])
    a, b = spec.ellipse
    units = {st.name: st.unit for st in problem_of(spec.points[0].raw_json).model.states}
    points = _shown_points(spec)
    paths = []
    for c in spec.cases:
        # histograms
        fig = _figure()
        axes = fig.subplots(2, 2)
        for ax, name, label in zip(axes.ravel(), ("x_dev_max_m", "h_dev_max_m",
                                                   f"final_dev_{a}", f"final_dev_{b}"),
                                   ("max |x - x_plan| [m]", "max |h - h_plan| [m]",
                                    f"final deviation of {a} [{units[a]}]",
                                    f"final deviation of {b} [{units[b]}]")):
            v_all = _arr(cols, name)
            for p in points:
                v = v_all[(point == p.index) & (case == c) & ok]
                v = v[np.isfinite(v)]
                if v.size:
                    ax.hist(v, bins=max(5, min(40, int(np.sqrt(v.size)) * 2)),
                            histtype="step", label=p.label if len(points) > 1 else None)
            ax.set_xlabel(label)
            ax.set_ylabel("runs")
            if len(points) > 1:
                ax.legend(fontsize=7)
        fig.suptitle(f"{spec.name}: case {c}, {int(((case == c) & ok).sum())} runs")
        path = out_dir / f"histograms_case{c}.png"
        save_figure(fig, path, dpi=110)
        paths.append(str(path))
        # dispersion ellipse of the final deviations
        fig = _figure(7, 6)
        ax = fig.subplots()
        va, vb = _arr(cols, f"final_dev_{a}"), _arr(cols, f"final_dev_{b}")
        for k, p in enumerate(points):
            sel = (point == p.index) & (case == c) & ok
            x, y = va[sel], vb[sel]
            color = f"C{k % 10}"
            ax.scatter(x, y, s=8, alpha=0.5, color=color,
                       label=p.label if len(points) > 1 else "runs")
            e = ellipse(x, y)
            if e["mean"] is not None:
                w, h = 2 * e["semi_axes"][0], 2 * e["semi_axes"][1]
                ax.add_patch(Ellipse(e["mean"], w, h, angle=e["angle_deg"], fill=False,
                                     color=color, lw=1.5))
                ax.plot(*e["mean"], "+", color=color, ms=10)
        ax.set_xlabel(f"final deviation of {a} [{units[a]}]")
        ax.set_ylabel(f"final deviation of {b} [{units[b]}]")
        ax.set_title(f"case {c}: final state deviation, 2-sigma covariance ellipse")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        path = out_dir / f"dispersion_case{c}.png"
        save_figure(fig, path, dpi=110)
        paths.append(str(path))
    if len(spec.points) > 1:
        fig = _figure(11, 5)
        axes = fig.subplots(1, 2)
        x_dev = _arr(cols, "x_dev_max_m")
        tf_col = _arr(cols, "plan_tf")
        for k, c in enumerate(spec.cases):
            tf, worst, p95, labels = [], [], [], []
            for p in spec.points:
                sel = (point == p.index) & (case == c)
                v = x_dev[sel & ok]
                v = v[np.isfinite(v)]
                t = tf_col[sel]
                tf.append(t[0] if t.size else np.nan)
                worst.append(v.max() if v.size else np.nan)
                p95.append(np.percentile(v, 95) if v.size else np.nan)
                labels.append(p.label)
            for ax, metric, title in ((axes[0], worst, "worst case"), (axes[1], p95, "95th pct")):
                front = pareto_front(tf, metric)
                ax.plot(tf, metric, "o", color=f"C{k}", label=f"case {c}", alpha=0.8)
                fr = sorted((t, m) for t, m, f in zip(tf, metric, front) if f)
                if fr:
                    ax.plot(*zip(*fr), "-", color=f"C{k}", lw=1)
                for t, m, lab in zip(tf, metric, labels):
                    if np.isfinite(t) and np.isfinite(m) and len(spec.points) <= 12:
                        ax.annotate(lab, (t, m), fontsize=6, xytext=(3, 3),
                                    textcoords="offset points")
                ax.set_title(f"x deviation ({title}) against tf")
        for ax in axes:
            ax.set_xlabel("tf [s]")
            ax.set_ylabel("max |x - x_plan| [m]")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.suptitle(f"{spec.name}: robustness against flight time across the sweep")
        path = out_dir / "pareto.png"
        save_figure(fig, path, dpi=110)
        paths.append(str(path))
    log(f"figures: {len(paths)} PNG file(s) in {shown or out_dir}")
    return paths
