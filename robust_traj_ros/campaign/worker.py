"""The two work units, executed on the Dask workers (plain functions: any executor works).

* :func:`solve_plan`: one OCP solve (a sweep point's problem, one case), warm-started
  from that point's case-0 plan like ``robust-traj stress`` does. A solver failure is a
  result (status, error), not an exception: its runs are recorded with the status.
* :func:`run_batch`: the runs of draws [start, stop) of one sweep point and case, each
  flown with :func:`~robust_traj_ros.core.evaluation.flight.fly_loop` (or the ideal
  :func:`~robust_traj_ros.core.sim.simulate.simulate`) and scored with
  :func:`robust_traj_ros.core.evaluation.metrics.run_metrics`. One row (a dict) per run.

Everything a task needs travels in its arguments (problem files as canonical JSON,
the draw plan, the loop settings); problems are rebuilt and cached per worker process.
"""

from __future__ import annotations

import functools
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import casadi
import numpy as np

from robust_traj_ros.campaign.spec import Batch, DrawPlan, FaultInjection, LoopSpec, draw_values
from robust_traj_ros.core.evaluation.flight import FlightResult, fly_loop
from robust_traj_ros.core.evaluation.metrics import run_metrics
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.model.uav import build_fixed_wing_model
from robust_traj_ros.core.ocp.guess import discrete_sensitivity
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, start_settings
from robust_traj_ros.core.ocp.solve import SolveError
from robust_traj_ros.core.problem import Problem, problem_from_dict
from robust_traj_ros.core.sim.simulate import simulate
from robust_traj_ros.version import __version__

#: the estimator's constants
#: (:func:`~robust_traj_ros.core.estimation.drag_estimator.estimator_config`)
_EKF_CONSTANTS = ("m", "g", "rho", "S", "k", "Tmax")


class InjectedFault(RuntimeError):
    """Raised by the test-only fault injection (``fault_injection`` in the spec)."""


@functools.lru_cache(maxsize=64)
def problem_of(raw_json: str) -> Problem:
    """The :class:`Problem` of a problem file given as canonical JSON (cached per process)."""
    return problem_from_dict(json.loads(raw_json))


def worker_identity() -> dict:
    try:
        from distributed import get_worker  # noqa: PLC0415
        address = get_worker().address
    except (ImportError, ValueError):     # not inside a Dask worker
        address = "local"
    return {"worker": address, "hostname": socket.gethostname(), "pid": os.getpid()}


def software_versions() -> dict:

    return {"software_version": __version__, "casadi_version": casadi.__version__}


# -------------------------------------------------------------------- plans
@dataclass(frozen=True)
class PlanJob:
    """One OCP solve. ``guess``: id of the case-0 job it is warm-started from. ``start``:
    case 0 solved with the problem's ``start.`` solver options, the robust cases' start
    (core.ocp.robust_ocp.start_settings), not a case-0 result."""

    id: str
    case: int
    raw_json: str
    options: str                 # "flight" | "article"
    guess: Optional[str] = None
    start: bool = False


def plan_settings(problem: Problem, case: int, options: str):
    """The OCP settings a case is solved with (as ``robust-traj stress``): cases 2 and 3
    with the problem's ``flight`` options unless ``options == "article"``."""
    return problem.flight_ocp if case in (2, 3) and options == "flight" else problem.ocp


def plan_metrics(problem: Problem, plan: Plan) -> dict:
    """Sensitivity measures comparable across weights (unweighted, in state units).

    ``pred_dev_<s>_m``: max over the nodes of sum_j |S_sj| (P's half width)_j, the linear
    prediction of the worst deviation over the box; ``sens_int_<s>``: the integral of
    sum_j (S_sj half_width_j)^2 dt. Case 0 computes no S: its open-loop S along the plan.
    """
    m = problem.model
    S = plan.S if plan.S is not None else discrete_sensitivity(m, plan.t, plan.x, plan.u)
    half = np.array([q.half_width for q in m.parameters])
    scaled = S * half[None, None, :]                      # (N+1, nx, np)
    out = {"tf": plan.tf, "cost_total": float(plan.cost["total"]),
           "cost_sensitivity": float(plan.cost["sensitivity"])}
    for s in ("x", "h"):
        if s in m.state_names:
            i = m.state_names.index(s)
            out[f"pred_dev_{s}_m"] = float(np.max(np.sum(np.abs(scaled[:, i, :]), axis=1)))
            out[f"sens_int_{s}"] = float(np.trapezoid(np.sum(scaled[:, i, :] ** 2, axis=1),
                                                      plan.t))
    return out


def solve_plan(job: PlanJob, guess: Optional[dict] = None) -> dict:
    """Solve ``job``; the result dict carries the plan (or None), status and metrics."""
    problem = problem_of(job.raw_json)
    settings = plan_settings(problem, job.case, job.options)
    if job.start:
        settings = start_settings(settings)
    guess_plan = guess.get("plan") if guess else None
    t0, c0 = time.perf_counter(), time.process_time()
    res = {"job": job.id, "case": job.case, "start": job.start, "plan": None,
           **worker_identity()}
    try:
        plan = RobustOCP(problem.model, settings, job.case).solve(guess_plan)
        res.update(plan=plan, ok=True, status=plan.stats.status,
                   iterations=plan.stats.iterations, solve_time_s=plan.stats.solve_time_s,
                   error=None, metrics=plan_metrics(problem, plan))
    except SolveError as e:
        res.update(ok=False, status=e.status, iterations=e.iterations,
                   solve_time_s=e.solve_time_s, error=str(e), metrics={})
    res["wall_s"] = time.perf_counter() - t0
    res["cpu_s"] = time.process_time() - c0
    return res


def identity(x):
    """A task returning its argument: a saved plan re-enters the graph as recomputable
    data (unlike scattered data, it survives the death of the worker holding it)."""
    return x


# ------------------------------------------------------------------ batches
@dataclass(frozen=True)
class RunContext:
    """What every batch of a campaign shares (small).

    ``vehicle``: the factory of the vehicle flown (:meth:`LoopSpec.factory`, resolved
    from ``loop.vehicle`` where the context is made; None: the point mass). It travels to
    the workers with the context: a worker process that unpickles the JSBSim vehicle's
    factory imports its package, which the worker module (a layer beside it) does not."""

    campaign: str
    spec_hash: str
    draws: DrawPlan
    loop: LoopSpec
    truth_constants: tuple          # (name, value): the base problem's constants
    truth_nominal: tuple            # (name, p0): the base problem's uncertain parameters
    truth_names: tuple
    fault: Optional[FaultInjection] = None
    vehicle: Any = None

    def __post_init__(self):
        if self.vehicle is None and self.loop.vehicle != "point_mass":
            object.__setattr__(self, "vehicle", self.loop.factory())


@dataclass(frozen=True)
class BatchJob:
    batch: Batch
    raw_json: str                   # the sweep point's problem file
    point_label: str
    sweep_columns: tuple            # (column, value)


def _fault_armed(fault: Optional[FaultInjection], batch: int):
    """Count this execution of ``batch`` with a marker file; the fault (or None) if armed."""
    spec = fault.for_batch(batch) if fault else None
    if spec is None:
        return None, 0
    d = Path(fault.marker_dir)
    d.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        try:
            fd = os.open(d / f"batch-{batch}.execution-{n}", os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            n += 1
            continue
        os.write(fd, f"{os.getpid()}\n".encode())
        os.close(fd)
        return (spec if n <= spec.times else None), n


def _fire(spec, batch: int, n: int) -> None:
    if spec.action == "exit":
        os._exit(17)                # the worker process dies mid-batch
    raise InjectedFault(f"injected fault in batch {batch} (execution {n})")


def truth_model(model: Model, constants: dict) -> Model:
    """The vehicle flown: ``model`` with its constants set to ``constants`` (the entries
    that are uncertain parameters of ``model`` are ignored: p_true sets those)."""
    own = {k: v for k, v in constants.items() if k not in model.parameter_names}
    if all(model.constants.get(k) == v for k, v in own.items()):
        return model
    values = {**model.constants, **own}
    return build_fixed_wing_model(values, model.parameters, model.states, model.controls,
                                  name=model.name)


def _as_flight_result(plan: Plan, sim, hold_period: Optional[float]) -> FlightResult:
    """One run of :func:`simulate` as a :class:`FlightResult` (sampled at the hold instants
    when there is a hold period), so :func:`run_metrics` scores both simulators alike."""
    t = sim.t
    idx = np.arange(len(t))
    dt = float(t[1] - t[0])
    T = dt
    if hold_period is not None:
        hs = max(1, int(round(hold_period / dt)))
        idx = np.arange(0, len(t), hs)
        if idx[-1] != len(t) - 1:
            idx = np.r_[idx, len(t) - 1]
        T = hs * dt
    x = sim.x[0][idx]
    failure = None if np.all(np.isfinite(sim.x[0])) else "non-finite state in the simulation"
    return FlightResult(t[idx], x, sim.u[0][idx], sim.u_cmd[0][idx],
                        np.tile(sim.p_est[0], (len(idx), 1)), np.full(len(idx), np.nan), [],
                        failure, sim.p_true[0], T, [(0.0, plan)], [])


def fly_one(plan: Plan, problem: Problem, loop: LoopSpec, p_true, constants: dict,
            noise_seed: int, vehicle=None) -> FlightResult:
    """Fly one run: the plan's law, the vehicle at the true values (``vehicle``: the
    flown loop's vehicle factory, default the point mass; see :class:`RunContext`)."""
    m = problem.model
    truth = truth_model(m, constants)
    if loop.simulator == "flown":
        ekf = {k: m.constants[k] for k in _EKF_CONSTANTS if k in m.constants} \
            if loop.estimator else None
        if vehicle is None and loop.vehicle != "point_mass":
            vehicle = loop.factory()
        return fly_loop(plan, truth, p_true, loop.loop_settings(), seed=noise_seed,
                        estimator_overrides=ekf, vehicle=vehicle)
    act = loop.actuators()
    sim = simulate(plan, truth, np.atleast_2d(p_true), dt=loop.sim_dt, actuators=act,
                   lead=None if loop.hold_compensation else 0.0)
    return _as_flight_result(plan, sim, act.hold_period)


def _outcome(plan: Plan, problem: Problem, r: FlightResult) -> dict:
    mt = run_metrics(plan, problem, r)
    m = problem.model
    kf = r.final_index                                   # as run_metrics
    ref = r.reference_state()
    row = {k: mt[k] for k in ("x_dev_max_m", "x_dev_final_m", "h_dev_max_m",
                              "x_dev_vs_original_m", "estimate_error_pct",
                              "control_bound_excess", "control_rate_excess", "t_end",
                              "diverged", "failure")}
    for s, v in mt["terminal_error"].items():
        row[f"terminal_{s}"] = v
    for i, s in enumerate(m.state_names):
        row[f"final_{s}"] = float(r.x[kf, i])
        row[f"final_dev_{s}"] = float(r.x[kf, i] - ref[kf, i])
    for c, v in mt["saturation_s"].items():
        row[f"sat_{c}_s"] = v
    row["sat_max_s"] = max(mt["saturation_s"].values())
    return row


def run_batch(ctx: RunContext, job: BatchJob, plan_result: dict) -> dict:
    """Fly the draws of ``job.batch``; return ``{"batch", "rows", "wall_s", worker...}``."""
    t0 = time.perf_counter()
    b = job.batch
    fault, execution = _fault_armed(ctx.fault, b.id)
    problem = problem_of(job.raw_json)
    m = problem.model
    ident = worker_identity()
    versions = software_versions()
    plan: Optional[Plan] = plan_result.get("plan")
    pm = plan_result.get("metrics") or {}
    base_consts = dict(ctx.truth_constants)
    base_nominal = dict(ctx.truth_nominal)
    common = {"campaign": ctx.campaign, "spec_hash": ctx.spec_hash, "point": b.point,
              "point_label": job.point_label, **dict(job.sweep_columns), "case": b.case,
              "law": plan.control_law if plan is not None else
              {0: "open_loop", 1: "open_loop", 2: "feedback", 3: "predicted"}[b.case],
              "batch": b.id, "plan_status": plan_result.get("status"),
              "plan_ok": bool(plan_result.get("ok")),
              "plan_iterations": plan_result.get("iterations"),
              "solve_time_s": plan_result.get("solve_time_s"),
              "plan_tf": pm.get("tf"), "plan_cost_total": pm.get("cost_total"),
              "plan_cost_sensitivity": pm.get("cost_sensitivity"),
              "plan_pred_dev_x_m": pm.get("pred_dev_x_m"),
              "plan_pred_dev_h_m": pm.get("pred_dev_h_m"),
              "plan_sens_int_x": pm.get("sens_int_x"), **ident, **versions}
    rows = []
    for i, d in enumerate(range(b.start, b.stop)):
        if fault is not None and i == fault.after_runs:
            _fire(fault, b.id, execution)
        values, noise_seed, node = draw_values(ctx.draws, d)
        truth = {n: values.get(n, base_nominal.get(n, base_consts.get(n)))
                 for n in ctx.truth_names}
        row = {**common, "draw": d, "grid_node": node, "noise_seed": noise_seed,
               **{f"true_{n}": v for n, v in truth.items()}}
        ts, cs = time.perf_counter(), time.process_time()
        if plan is None:
            row.update(ok=False, error=f"no plan: {plan_result.get('error')}")
        else:
            p_true = np.array([values.get(n, base_nominal[n]) for n in m.parameter_names])
            constants = {**base_consts, **{k: v for k, v in values.items()
                                           if k not in m.parameter_names}}
            try:
                r = fly_one(plan, problem, ctx.loop, p_true, constants, noise_seed,
                            vehicle=ctx.vehicle)
                row.update(ok=True, error=None, **_outcome(plan, problem, r))
            except Exception as e:  # noqa: BLE001 - one bad run must not lose its batch
                row.update(ok=False, error=f"{type(e).__name__}: {e}")
        row["sim_time_s"] = time.perf_counter() - ts
        row["sim_cpu_s"] = time.process_time() - cs
        rows.append(row)
    if fault is not None and fault.after_runs >= b.size:
        _fire(fault, b.id, execution)
    return {"batch": b.id, "rows": rows, "wall_s": time.perf_counter() - t0, **ident}
