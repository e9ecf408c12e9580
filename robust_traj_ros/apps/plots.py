"""The figures of ``robust-traj``, in one style.

The style: :data:`STYLE` (matplotlib rc settings applied while a figure is built and
saved) and one look per role: the plan black, the flown aircraft orange, predictions
blue dashed, bounds red and named, targets grey dotted and named, the final time tf a
grey dashed line, the hold after tf a grey band (from the hold's first command); every
axis with its unit (angles in deg); legends above the panels, never on the data.

Figures are bare :class:`matplotlib.figure.Figure` objects with an Agg canvas of their
own: no pyplot, so the matplotlib backend stays the user's (``MPLBACKEND``; a notebook
keeps its inline figures) and nothing opens a window.

* ``robust-traj compare``: :func:`plot_deviation` (``deviation.png``, the headline),
  :func:`plot_case`, :func:`plot_gains`, :func:`plot_sensitivities`;
* ``robust-traj fly``: :func:`flight_figures` (``deviation.png``, ``states.png``,
  ``controls.png``, ``track.png``, ``estimate.png``) from a :class:`FlightData`.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

import matplotlib
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from robust_traj_ros.apps import forked
from robust_traj_ros.core.atomic import make_dirs, on_discard, save_figure, temp_files_of
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.guess import discrete_sensitivity
from robust_traj_ros.core.ocp.plan import Plan

#: matplotlib rc settings of every figure
STYLE = {
    "font.size": 9.5, "axes.titlesize": 10, "axes.labelsize": 9.5, "legend.fontsize": 8.5,
    "xtick.labelsize": 8.5, "ytick.labelsize": 8.5, "legend.frameon": False,
    "axes.grid": True, "grid.alpha": 0.3, "grid.linewidth": 0.6,
    "axes.spines.top": False, "axes.spines.right": False, "lines.linewidth": 1.4,
    "figure.facecolor": "white", "savefig.facecolor": "white", "savefig.dpi": 110,
}
PLAN = dict(color="k", lw=1.8)
FLOWN = dict(color="C1", lw=1.3)
PREDICTED = dict(color="C0", lw=1.2, ls="--")
COMMANDED = dict(color="C0", lw=1.0)
BOUND = dict(color="C3", lw=0.9)
TARGET = dict(color="0.35", lw=0.9, ls=":")
TF_LINE = dict(color="0.45", lw=0.9, ls="--")
HOLD_BAND = dict(color="0.92", lw=0)
SATURATED = dict(color="C3", alpha=0.18, lw=0)
RATE_LIMITED = dict(color="C4", alpha=0.18, lw=0)
#: dots per inch of the PNG files
DPI = STYLE["savefig.dpi"]
#: zlib level 1: a third of the encoding time of the default 6, files ~10 % larger
_PNG = {"compress_level": 1}


# ------------------------------------------------------------------ the style
@contextlib.contextmanager
def style():
    """The rc settings of :data:`STYLE` for the figures built and saved in the block."""
    with matplotlib.rc_context(STYLE):
        yield


def figure(figsize: tuple[float, float]) -> Figure:
    """A bare figure at the files' resolution with its own Agg canvas (the backend stays
    the user's) and constrained layout (legends outside the panels get their room)."""
    fig = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: Path) -> Path:
    """Write ``fig`` as PNG, atomically (complete or absent, drawn once:
    :func:`~.atomic.save_figure`)."""
    with style():
        return save_figure(fig, path, **_PNG)


def warm_up() -> None:
    """Build, draw and encode a small throwaway figure in the style: the fonts, the Agg
    canvas, the text layout and the PNG encoder are loaded once, ahead of the figures
    (nothing is written; the figures drawn afterwards are the same)."""
    import PIL.Image  # noqa: PLC0415 (what save_figure imports at its first call)

    with style():
        fig = figure((2.0, 1.5))
        ax = fig.add_subplot()
        ax.plot([0.0, 1.0], [0.0, 1.0], label="a")
        ax.set_xlabel(label("t", "s"))
        ax.set_ylabel(label("h", "m"))
        _legend_above(fig, ax.get_legend_handles_labels()[0], "warm-up")
        fig.canvas.draw()
        w, h = fig.canvas.get_width_height()
        PIL.Image.frombuffer("RGBA", (w, h), fig.canvas.buffer_rgba(), "raw", "RGBA", 0,
                             1).save(io.BytesIO(), format="png", **_PNG)


# ------------------------------------------------------- figures in parallel
#: how long a figure worker may take before its figures are drawn here instead
WORKER_TIMEOUT_S = 120.0


@dataclass
class FigureJob:
    """One figure to draw: ``draw()`` builds it and writes ``path`` (:func:`save`);
    ``cost``: its relative drawing time (panels), to balance the workers."""

    path: Path
    draw: Callable[[], Path]
    cost: float = 1.0


def figure_workers() -> int:
    """Processes that may draw figures at once: the CPUs this process may run on, 1
    where ``os.fork`` is missing."""
    if not forked.available():
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:                      # not Linux
        return max(1, os.cpu_count() or 1)


def _balance(jobs: Sequence[FigureJob], n: int) -> list[list[int]]:
    """The jobs in ``n`` groups of about equal cost (longest first to the lightest)."""
    groups: list[list[int]] = [[] for _ in range(n)]
    load = [0.0] * n
    for i in sorted(range(len(jobs)), key=lambda i: -jobs[i].cost):
        g = load.index(min(load))
        groups[g].append(i)
        load[g] += jobs[i].cost
    return [sorted(g) for g in groups if g]


def _fork_worker(jobs: Sequence[FigureJob], group: list[int]) -> int:
    """Fork a process that draws the jobs of ``group`` and exits (status 0: all
    written). The child only draws and writes its PNG files: it touches no lock of the
    parent's other threads (ROS, DDS; the ones of :mod:`~robust_traj_ros.core.atomic`
    are renewed at the fork)."""
    def draw():
        for i in group:
            jobs[i].draw()
    names = ", ".join(jobs[i].path.name for i in group)
    return forked.fork(draw, f"figure worker: drawing {names} (drawn again in the main "
                             "process)")


def _remove_temps(jobs: Sequence[FigureJob], group: list[int], pid: int) -> None:
    for i in group:
        for tmp in temp_files_of(jobs[i].path, pid):
            with contextlib.suppress(OSError):
                tmp.unlink()


def render(jobs: Sequence[FigureJob], workers: Optional[int] = None) -> list[Path]:
    """Draw the figures of ``jobs`` and return their paths in order, in up to ``workers``
    processes at once (default :func:`figure_workers`; 1: one after another here).

    Most of a draw is Python (layout, ticks, text) under the GIL, so threads would not
    help; each extra group of figures is drawn by a forked copy of this process (the
    figures' data, the style and the imports come with it) while this one draws the
    first group. A worker that fails, dies or is still drawing after
    :data:`WORKER_TIMEOUT_S` is killed and its figures are drawn here (so are those of a
    worker that cannot be forked): no figure is lost, and an error is this process's. On
    an interrupt (:func:`~robust_traj_ros.core.atomic.discard`) the workers are killed
    and their temporary files removed."""
    n = min(figure_workers() if workers is None else max(1, int(workers)), len(jobs))
    if n <= 1:
        return [job.draw() for job in jobs]
    first, *rest = _balance(jobs, n)
    children: dict[int, list[int]] = {}

    def stop_workers():
        for pid, group in list(children.items()):
            forked.kill(pid)
            _remove_temps(jobs, group, pid)

    with on_discard(stop_workers):
        try:
            for group in rest:
                try:
                    children[_fork_worker(jobs, group)] = group
                except OSError:                 # no process to be had: drawn here
                    first = first + group
            for i in first:
                jobs[i].draw()
            deadline = time.perf_counter() + WORKER_TIMEOUT_S
            for pid in list(children):
                group = children[pid]
                ok = forked.reap(pid, deadline)
                del children[pid]
                if not ok:
                    _remove_temps(jobs, group, pid)
                    for i in group:
                        jobs[i].draw()
        finally:
            stop_workers()
    return [job.path for job in jobs]


def display(unit: str) -> tuple[float, str]:
    """(factor, shown unit) of a model unit: angles in deg."""
    return {"rad": (180 / math.pi, "deg"), "rad/s": (180 / math.pi, "deg/s")}.get(
        unit, (1.0, unit))


def label(name: str, unit: str) -> str:
    """``name [unit]`` with the shown unit (``-`` for a dimensionless quantity)."""
    return f"{name} [{display(unit)[1] or '-'}]"


def ratio_unit(num: str, den: str) -> str:
    """The unit of d(num)/d(den), both shown units: ``s/m`` for (-, m/s), ``1/m``,
    ``deg/m``, ``-`` for (deg, deg)."""
    num = "" if num in ("-", "") else num
    den = "" if den in ("-", "") else den
    if num == den:
        return "-"
    if not den:
        return num
    if den == "m/s":
        return f"{num} s/m".strip() if num else "s/m"
    return f"{num}/{den}" if num else f"1/{den}"


def _legend_above(fig: Figure, handles, title: str, ncol: Optional[int] = None):
    """The figure's legend above the panels, with the figure's title as its title (a
    suptitle would share the legend's room)."""
    fig.legend(handles=handles, loc="outside upper center", ncol=ncol or len(handles),
               title=title, title_fontsize=10.5)


def _tf_marks(ax, tf: float, d: Optional["FlightData"] = None,
              t_end: Optional[float] = None) -> None:
    """The final time tf, and the hold band of flight ``d`` from its first command to
    ``t_end`` (:func:`_holds`)."""
    ax.axvline(tf, **TF_LINE)
    if d is not None and _holds(d, t_end):
        ax.axvspan(d.hold_start, t_end, zorder=0, **HOLD_BAND)


def _holds(d: "FlightData", t_end: float) -> bool:
    """Whether flight ``d`` held after tf before ``t_end`` (a first hold command known)."""
    return d.hold_start is not None and t_end > d.hold_start


def _tf_handles(with_hold: bool) -> list:
    h = [Line2D([], [], label="final time tf", **TF_LINE)]
    if with_hold:
        h.append(Patch(label="hold after tf", facecolor=HOLD_BAND["color"]))
    return h


def _intervals(t: np.ndarray, flag: np.ndarray, dt: float) -> list[tuple[float, float]]:
    """Time intervals [t_i, t_i + dt) where ``flag`` is set, merged."""
    out: list[list[float]] = []
    for ti, f in zip(t, flag):
        if not f:
            continue
        if out and ti <= out[-1][1] + 1e-9:
            out[-1][1] = ti + dt
        else:
            out.append([ti, ti + dt])
    return [tuple(iv) for iv in out]


# ------------------------------------------------------------- compare figures
def plot_case(plan: Plan, model: Model, sims: dict, path: Path, title: str) -> Path:
    """States and controls of one case; ``sims`` maps a label to a SimResult (batch 1),
    drawn dashed and dotted; control bounds and final targets named."""
    styles = ["--", ":", "-."]
    with style():
        nx, nu, ncol = model.nx, model.nu, 3
        nrow = int(np.ceil((nx + nu) / ncol))
        fig = figure((13, 2.6 * nrow + 0.9))
        axes = fig.subplots(nrow, ncol, sharex=True).ravel()
        t = np.linspace(0, plan.tf, 400)
        xs, us = plan.state(t), plan.control(t)
        for i, s in enumerate(model.states):
            f = display(s.unit)[0]
            ax = axes[i]
            ax.plot(t, xs[:, i] * f, **PLAN)
            for j, sim in enumerate(sims.values()):
                ax.plot(sim.t, sim.x[0, :, i] * f, ls=styles[j % 3], lw=1.2, color=f"C{j}")
            if s.final is not None:
                ax.axhline(s.final * f, **TARGET)
            ax.set_ylabel(label(s.name, s.unit))
        for i, c in enumerate(model.controls):
            f = display(c.unit)[0]
            ax = axes[nx + i]
            ax.plot(t, us[:, i] * f, **PLAN)
            for j, sim in enumerate(sims.values()):
                ax.plot(sim.t, sim.u[0, :, i] * f, ls=styles[j % 3], lw=1.2, color=f"C{j}")
            for b in (c.lower, c.upper):
                ax.axhline(b * f, **BOUND)
            ax.set_ylabel(label(c.name, c.unit))
        for ax in axes[nx + nu:]:
            ax.axis("off")
        for ax in axes[-ncol:]:
            ax.set_xlabel("t [s]")
        handles = [Line2D([], [], label="nominal plan (p0)", **PLAN)]
        handles += [Line2D([], [], ls=styles[j % 3], lw=1.2, color=f"C{j}", label=lab)
                    for j, lab in enumerate(sims)]
        handles += [Line2D([], [], label="control bounds (Table 2)", **BOUND),
                    Line2D([], [], label="final target", **TARGET)]
        _legend_above(fig, handles, title)
        return save(fig, path)


def _gain_groups(model: Model) -> list[tuple[str, list[int]]]:
    """The states grouped by shown unit, in the model's order: [(unit, [i, ...])]."""
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(model.states):
        groups.setdefault(display(s.unit)[1], []).append(i)
    return list(groups.items())


def plot_gains(plan: Plan, model: Model, path: Path, title: str,
               bounds: Optional[tuple[float, float]] = None) -> Path:
    """K(t) of a closed-loop case: one panel per control (rows) and group of states of
    one unit (columns), each gain in its unit (``dC_L/dV [s/m]``); ``bounds``: the
    element-wise gain bounds (11)/(30) in model units, drawn in each panel's unit (or
    named as off scale when far outside the gains)."""
    with style():
        groups = _gain_groups(model)
        fig = figure((4.1 * len(groups) + 0.6, 2.3 * model.nu + 1.0))
        axes = fig.subplots(model.nu, len(groups), sharex=True, squeeze=False)
        t = np.linspace(0, plan.tf, 400)
        K = plan.gain(t)
        for r, c in enumerate(model.controls):
            fu, cu = display(c.unit)
            for col, (xu, idx) in enumerate(groups):
                ax = axes[r, col]
                fx = display(model.states[idx[0]].unit)[0]
                scale = fu / fx
                for n, i in enumerate(idx):
                    ax.plot(t, K[:, r, i] * scale, color=f"C{n}",
                            label=f"d{c.name}/d{model.states[i].name}")
                unit = ratio_unit(cu, xu)
                names = ", ".join(model.states[i].name for i in idx)
                ax.set_ylabel(f"d{c.name}/d({names}) [{unit}]" if len(idx) > 1
                              else f"d{c.name}/d{names} [{unit}]")
                # above the panel on the right (the axis' offset text is on the left)
                ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=len(idx),
                          borderaxespad=0.1, handlelength=1.5)
                if bounds is not None:
                    _gain_bounds(ax, np.array(bounds) * scale, K[:, r, idx] * scale, unit)
        for ax in axes[-1]:
            ax.set_xlabel("t [s]")
        fig.suptitle(title)
        return save(fig, path)


def _gain_bounds(ax, b: np.ndarray, data: np.ndarray, unit: str) -> None:
    lo, hi = float(np.min(data)), float(np.max(data))
    span = max(hi - lo, 1e-12)
    shown = [v for v in b if lo - 3 * span <= v <= hi + 3 * span]
    for v in shown:
        ax.axhline(v, **BOUND)
    if shown:
        ax.text(0.99, 0.02, "red: gain bounds (30)", transform=ax.transAxes, ha="right",
                va="bottom", fontsize=7.5, color=BOUND["color"])
    else:
        ax.text(0.99, 0.02, f"gain bounds (30) {b[0]:+.3g} / {b[1]:+.3g} {unit}: off scale",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=7.5,
                color=BOUND["color"])


def plot_sensitivities(sens: dict, model: Model, path: Path, param: int = 0) -> Path:
    """The first-order deviation at the ends of P, |S_i(t)| times the half-width of the
    parameter's interval, of every state on a log scale, in the state's unit; ``sens``
    maps a label to (t, S)."""
    with style():
        q = model.parameters[param]
        dp = q.half_width
        ncol = 3
        nrow = int(np.ceil(model.nx / ncol))
        fig = figure((13, 2.6 * nrow + 1.0))
        axes = fig.subplots(nrow, ncol, sharex=True).ravel()
        for i, s in enumerate(model.states):
            f, u = display(s.unit)
            for n, (t, S) in enumerate(sens.values()):
                axes[i].semilogy(t, np.maximum(np.abs(S[:, i, param]) * dp * f, 1e-9),
                                 color=f"C{n}")
            axes[i].set_ylabel(f"|d{s.name}/d{q.name}| x {dp:g} [{u or '-'}]")
            axes[i].grid(alpha=0.3, which="both")
        for ax in axes[model.nx:]:
            ax.axis("off")
        for ax in axes[-ncol:]:
            ax.set_xlabel("t [s]")
        _legend_above(fig, [Line2D([], [], color=f"C{n}", label=lab)
                            for n, lab in enumerate(sens)],
                      f"State sensitivities S = dx/d{q.name} times the half-width of P "
                      f"({q.name} = {q.nominal:g} +- {dp:g}): the first-order deviation at "
                      "the ends of P (log scale)",
                      # long labels (a failed certificate) in two columns: in the figure
                      ncol=min(len(sens), 4 if max(map(len, sens)) < 40 else 2))
        return save(fig, path)


def plot_deviation(devs: dict, model: Model, bounds: dict, case_labels: dict, path: Path,
                   states=("x", "h")) -> Path:
    """|x_i(t) - x_i,nom(t)| of ``states`` on a log scale, one panel per state: one colour
    per case, one line style per parameter value; the legends (above the panels) give each
    case's largest deviation.

    ``devs``: ``{case: {bound label: (t, |dev| (T, nx))}}``; ``bounds``: ``{bound label:
    p}`` (the parameter values, in the order of the line styles); ``case_labels``:
    ``{case: label}``.
    """
    return save(deviation_figure(devs, model, bounds, case_labels, states), path)


def deviation_figure(devs: dict, model: Model, bounds: dict, case_labels: dict,
                     states=("x", "h")) -> Figure:
    """The figure of :func:`plot_deviation` (a bare figure with an Agg canvas)."""
    with style():
        styles = dict(zip(bounds, ["-", "--", ":", "-."]))
        idx = [model.state_names.index(s) for s in states]
        scale = [display(model.states[i].unit)[0] for i in idx]
        units = [display(model.states[i].unit)[1] for i in idx]
        fig = figure((11, 2.8 * len(states) + 1.6))
        axes = fig.subplots(len(states), 1, sharex=True, squeeze=False)[:, 0]
        for k, runs in enumerate(devs.values()):
            for lab, (t, d) in runs.items():
                for ax, i, f in zip(axes, idx, scale):
                    ax.semilogy(t, np.where(d[:, i] > 0, d[:, i] * f, np.nan), styles[lab],
                                color=f"C{k}", lw=1.4)

        def largest(runs, i):
            return max(float(np.max(d[:, i])) for _, d in runs.values())

        for ax, i, f, s, u in zip(axes, idx, scale, states, units):
            smallest = min(float(np.max(d[:, i])) for runs in devs.values()
                           for _, d in runs.values()) * f      # the smallest run's largest
            ax.set_ylim(bottom=max(smallest / 100, 1e-9))
            ax.set_ylabel(f"|{s} - {s}_nom| [{u}]")
            ax.grid(alpha=0.3, which="both")
        axes[-1].set_xlabel("t [s]")
        cases = [Line2D([], [], color=f"C{k}", lw=1.8,
                        label=f"{case_labels[c]}: max " + ", ".join(
                            f"{s} {largest(runs, i) * f:.3g} {u}"
                            for s, i, f, u in zip(states, idx, scale, units)))
                 for k, (c, runs) in enumerate(devs.items())]
        names = ", ".join(model.parameter_names)
        ends = [Line2D([], [], color="0.3", ls=styles[lab], lw=1.4,
                       label=f"{lab}: {names} = " + ", ".join(f"{v:g}" for v in p))
                for lab, p in bounds.items()]
        fig.legend(handles=cases, loc="outside upper left", fontsize=8.5)
        fig.legend(handles=ends, loc="outside upper right", fontsize=8.5,
                   title="true parameter", title_fontsize=8.5)
        # the title on the top panel: a suptitle would share the legends' room
        axes[0].set_title("Deviation from the nominal plan: nonlinear model, each case "
                          f"flown with its own law, {names} at both ends of P", fontsize=11)
        return fig


# ----------------------------------------------------------------- fly figures
@dataclass
class FlightData:
    """What the fly figures show, in plan time (t = 0 at the plan's start).

    ``t``, ``x``: the true state (T, nx); ``ctl_*``: the controller's ticks (the law's
    command before the limits, the applied command, per control whether it was
    saturated or rate-limited); ``est_*``: the estimator's outputs (p and variance per
    parameter); ``p_true``: the true parameters; ``title``: what was flown; ``hold_start``:
    the plan time of the terminal hold's first command (the controller's first ``hold``
    after tf, :func:`robust_traj_ros.apps.fly.hold_start`: the summary's hold starts
    there too), None if no hold was flown (no hold band)."""

    t: np.ndarray
    x: np.ndarray
    ctl_t: np.ndarray
    u_law: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    rate_limited: np.ndarray
    est_t: np.ndarray
    est_p: np.ndarray
    est_var: np.ndarray
    p_true: np.ndarray
    title: str
    period: float
    hold_start: Optional[float] = None


def plan_sensitivity(plan: Plan, model: Model) -> np.ndarray:
    """The plan's S at its nodes; case 0's open-loop one by the trapezoidal recursion."""
    if plan.S is not None:
        return plan.S
    return discrete_sensitivity(model, plan.t, plan.x, plan.u)


def flight_figures(model: Model, plan: Plan, d: FlightData, out_dir: Path,
                   workers: Optional[int] = None) -> list[Path]:
    """The fly figures of the module docstring, in ``out_dir``; returns their paths.
    ``workers``: processes drawing at once (:func:`render`)."""
    make_dirs(out_dir)                  # (not after an interrupt: core.atomic)

    def job(draw, name: str, panels: float) -> FigureJob:
        path = out_dir / name
        return FigureJob(path, lambda: draw(model, plan, d, path), panels)

    jobs = [job(_fly_deviation, "deviation.png", 4), job(_fly_states, "states.png", 6),
            job(_fly_controls, "controls.png", 3)]
    if {"x", "y", "h"} <= set(model.state_names):
        jobs.append(job(_fly_track, "track.png", 2))
    jobs.append(job(_fly_estimate, "estimate.png", model.np))
    with style():
        return render(jobs, workers)


def _fly_deviation(model: Model, plan: Plan, d: FlightData, path: Path) -> Path:
    names = [n for n in ("x", "y", "h", "V") if n in model.state_names] or model.state_names
    idx = [model.state_names.index(n) for n in names]
    inside = d.t <= plan.tf + 1e-9
    t = d.t[inside]
    dev = d.x[inside] - plan.state(t)
    S = plan_sensitivity(plan, model)
    St = np.array([np.interp(t, plan.t, S[:, i, j]) for i in range(model.nx)
                   for j in range(model.np)]).T.reshape(len(t), model.nx, model.np)
    pred = St @ (d.p_true - plan.p0)
    truth = ", ".join(f"{n} = {v:g}" for n, v in zip(model.parameter_names, d.p_true))
    fig = figure((11, 1.9 * len(idx) + 1.3))
    axes = fig.subplots(len(idx), 1, sharex=True, squeeze=False)[:, 0]
    for ax, i in zip(axes, idx):
        s = model.states[i]
        f = display(s.unit)[0]
        ax.axhline(0.0, color="0.6", lw=0.7)
        ax.plot(t, dev[:, i] * f, **FLOWN)
        ax.plot(t, pred[:, i] * f, **PREDICTED)
        ax.set_ylabel(label(f"{s.name} - {s.name}_plan", s.unit))
    axes[-1].set_xlabel("plan time t [s]")
    axes[-1].set_xlim(0, plan.tf)
    _legend_above(fig, [Line2D([], [], label="flown - plan", **FLOWN),
                        Line2D([], [], label=f"first-order prediction S(t) (p - p0), {truth}",
                               **PREDICTED)],
                  f"Deviation from the plan over [0, tf]: {d.title}")
    return save(fig, path)


def _fly_states(model: Model, plan: Plan, d: FlightData, path: Path) -> Path:
    ncol = 3
    nrow = int(np.ceil(model.nx / ncol))
    fig = figure((13, 2.5 * nrow + 1.2))
    axes = fig.subplots(nrow, ncol, sharex=True).ravel()
    tp = np.linspace(0.0, plan.tf, 400)
    Xp = plan.state(tp)
    t_end = float(d.t[-1])
    for i, (s, ax) in enumerate(zip(model.states, axes)):
        f = display(s.unit)[0]
        _tf_marks(ax, plan.tf, d, t_end)
        ax.plot(tp, Xp[:, i] * f, **PLAN)
        ax.plot(d.t, d.x[:, i] * f, **FLOWN)
        if s.final is not None:
            ax.axhline(s.final * f, **TARGET)
        ax.set_ylabel(label(s.name, s.unit))
    for ax in axes[model.nx:]:
        ax.axis("off")
    for ax in axes[-ncol:]:
        ax.set_xlabel("plan time t [s]")
    _legend_above(fig, [Line2D([], [], label="plan (nominal p0)", **PLAN),
                        Line2D([], [], label="flown (true state)", **FLOWN),
                        Line2D([], [], label="final target", **TARGET)]
                  + _tf_handles(_holds(d, t_end)), f"States: {d.title}")
    return save(fig, path)


def _fly_controls(model: Model, plan: Plan, d: FlightData, path: Path) -> Path:
    fig = figure((11, 2.2 * model.nu + 1.3))
    axes = fig.subplots(model.nu, 1, sharex=True, squeeze=False)[:, 0]
    tp = np.linspace(0.0, plan.tf, 400)
    Up = plan.control(tp)
    t_end = float(max(d.t[-1], d.ctl_t[-1] + d.period if len(d.ctl_t) else 0.0))
    for j, (c, ax) in enumerate(zip(model.controls, axes)):
        f = display(c.unit)[0]
        _tf_marks(ax, plan.tf, d, t_end)
        for a, b in _intervals(d.ctl_t, d.saturated[:, j], d.period):
            ax.axvspan(a, b, zorder=0.5, **SATURATED)
        for a, b in _intervals(d.ctl_t, d.rate_limited[:, j], d.period):
            ax.axvspan(a, b, zorder=0.5, **RATE_LIMITED)
        for bound in (c.lower, c.upper):
            ax.axhline(bound * f, **BOUND)
        ax.plot(tp, Up[:, j] * f, color="0.55", lw=1.0)
        if len(d.ctl_t):
            ax.step(d.ctl_t, d.u_law[:, j] * f, where="post", **COMMANDED)
            ax.step(d.ctl_t, d.u[:, j] * f, where="post", **FLOWN)
            lo = min(c.lower, float(np.min(d.u_law[:, j])))
            hi = max(c.upper, float(np.max(d.u_law[:, j])))
            pad = 0.05 * (hi - lo)
            ax.set_ylim((lo - pad) * f, (hi + pad) * f)
        sat = d.saturated[:, j].sum() * d.period
        rl = d.rate_limited[:, j].sum() * d.period
        ax.set_title(f"saturated {sat:.2f} s, rate-limited {rl:.2f} s", loc="right",
                     fontsize=8, color="0.3")
        ax.set_ylabel(label(c.name, c.unit))
    axes[-1].set_xlabel("plan time t [s]")
    axes[-1].set_xlim(min(0.0, float(d.ctl_t[0]) if len(d.ctl_t) else 0.0), t_end)
    _legend_above(fig, [Line2D([], [], color="0.55", lw=1.0, label="nominal u(t; p0)"),
                        Line2D([], [], label="commanded (the law, before the limits)",
                               **COMMANDED),
                        Line2D([], [], label="applied", **FLOWN),
                        Line2D([], [], label="bounds (Table 2)", **BOUND),
                        Patch(label="saturated (command outside the bounds)",
                              facecolor=SATURATED["color"], alpha=SATURATED["alpha"]),
                        Patch(label="rate-limited", facecolor=RATE_LIMITED["color"],
                              alpha=RATE_LIMITED["alpha"])]
                  + _tf_handles(_holds(d, t_end)), f"Controls: {d.title}", ncol=4)
    return save(fig, path)


def _fly_track(model: Model, plan: Plan, d: FlightData, path: Path) -> Path:
    ix, iy, ih = (model.state_names.index(n) for n in ("x", "y", "h"))
    tp = np.linspace(0.0, plan.tf, 400)
    Xp = plan.state(tp)
    # the hold dotted from its first command on (the sample there in both lines)
    hold = d.hold_start if _holds(d, float(d.t[-1])) else math.inf
    after = d.t >= hold - 1e-9
    before = d.t <= hold + 1e-9
    fig = figure((13, 5.2))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(Xp[:, ix], Xp[:, iy], **PLAN)
    ax.plot(d.x[before, ix], d.x[before, iy], **FLOWN)
    if after.any():
        ax.plot(d.x[after, ix], d.x[after, iy], color=FLOWN["color"], lw=1.0, ls=":")
    ax.plot(Xp[0, ix], Xp[0, iy], "o", color="k", ms=5)
    ax.plot(Xp[-1, ix], Xp[-1, iy], "s", color="k", ms=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(label("x", model.states[ix].unit))
    ax.set_ylabel(label("y", model.states[iy].unit))
    ax.set_title("ground track")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.plot(Xp[:, ix], Xp[:, iy], Xp[:, ih], **PLAN)
    ax3.plot(d.x[before, ix], d.x[before, iy], d.x[before, ih], **FLOWN)
    if after.any():
        ax3.plot(d.x[after, ix], d.x[after, iy], d.x[after, ih], color=FLOWN["color"],
                 lw=1.0, ls=":")
    ax3.set_xlabel(label("x", model.states[ix].unit))
    ax3.set_ylabel(label("y", model.states[iy].unit))
    ax3.set_zlabel(label("h", model.states[ih].unit))
    ax3.set_title("plan and flight in 3D")
    ax3.view_init(elev=22, azim=-62)
    handles = [Line2D([], [], label="plan (nominal p0)", **PLAN),
               Line2D([], [], label="flown", **FLOWN)]
    if after.any():
        handles.append(Line2D([], [], color=FLOWN["color"], lw=1.0, ls=":",
                              label="flown, hold after tf"))
    handles += [Line2D([], [], marker="o", color="k", ls="", label="start"),
                Line2D([], [], marker="s", color="k", ls="", label="end of plan (tf)")]
    _legend_above(fig, handles, f"Track: {d.title}")
    return save(fig, path)


def _fly_estimate(model: Model, plan: Plan, d: FlightData, path: Path) -> Path:
    fig = figure((9, 2.8 * model.np + 1.2))
    axes = fig.subplots(model.np, 1, sharex=True, squeeze=False)[:, 0]
    t_end = float(d.t[-1])
    for i, (q, ax) in enumerate(zip(model.parameters, axes)):
        _tf_marks(ax, plan.tf, d, t_end)
        ax.axhspan(q.lower, q.upper, color="C2", alpha=0.08, lw=0)
        ax.axhline(q.nominal, color="0.5", lw=0.9, ls="-.")
        ax.axhline(d.p_true[i], color="k", lw=1.5)
        if len(d.est_t) and not np.isfinite(d.est_p[:, i]).any():
            ax.text(0.5, 0.5, "not estimated: p0 used", transform=ax.transAxes,
                    ha="center")
        elif len(d.est_t):
            ep, es = d.est_p[:, i], np.sqrt(np.maximum(d.est_var[:, i], 0.0))
            ax.fill_between(d.est_t, ep - 2 * es, ep + 2 * es, color="C0", alpha=0.2, lw=0)
            ax.plot(d.est_t, ep, color="C0", lw=1.4)
            # P, the estimate and the true value (outside P, maybe beyond the clamp)
            lo = min(q.lower, float(np.min(ep)), d.p_true[i]) - 0.2 * (q.upper - q.lower)
            hi = max(q.upper, float(np.max(ep)), d.p_true[i]) + 0.2 * (q.upper - q.lower)
            ax.set_ylim(lo, hi)
        else:
            ax.text(0.5, 0.5, "no estimator in the loop", transform=ax.transAxes,
                    ha="center")
        ax.set_ylabel(label(q.name, q.unit))
    axes[-1].set_xlabel("plan time t [s]")
    axes[-1].set_xlim(0.0, t_end)
    _legend_above(fig, [Line2D([], [], color="k", lw=1.5, label="true value"),
                        Line2D([], [], color="C0", lw=1.4, label="estimate"),
                        Patch(facecolor="C0", alpha=0.2, label="+- 2 sigma"),
                        Patch(facecolor="C2", alpha=0.15, label="design interval P"),
                        Line2D([], [], color="0.5", lw=0.9, ls="-.", label="nominal p0")]
                  + _tf_handles(_holds(d, t_end)), f"Parameter estimate: {d.title}", ncol=4)
    return save(fig, path)


def figure_names(paths: Sequence[Path]) -> str:
    """``a.png, b.png`` of written figures."""
    return ", ".join(Path(p).name for p in paths)
