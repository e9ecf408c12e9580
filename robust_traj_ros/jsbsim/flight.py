"""A plan flown on the JSBSim vehicle by the sampled tracking controller (no ROS, no EKF).

:func:`fly_plan` is the loop of :func:`robust_traj_ros.core.evaluation.flight.fly_loop`
without the estimator: a :class:`~robust_traj_ros.core.control.tracking.TrackingController`
(the law of the plan, saturation, rate limits, reference taken mid-hold) sampled at
``rate_hz``, its command held on a :class:`~.vehicle.JSBSimVehicle` for one period. The
predicted law (13) uses a fixed parameter (``estimate``; default: the truth). The result
is a :class:`~robust_traj_ros.core.evaluation.flight.FlightResult`, so
:func:`~robust_traj_ros.core.evaluation.metrics.run_metrics` measures it like the
point-mass flights.

:func:`deviation_table` adds what the 6-DOF comparison needs: the deviation against the
aircraft's own nominal flight (the same plan flown at CD0 = p0) and the point-mass
prediction max |S (p - p0)| (the plan's closed-loop S for cases 2, 3; the open-loop S (3)
along the plan for cases 0, 1).

:func:`stress_rows` is ``robust-traj stress --vehicle jsbsim``: a plan flown through
:func:`~robust_traj_ros.core.evaluation.flight.fly_loop` (the EKF, noise, the
problem's flight settings) on the JSBSim vehicle at CD0 = p0 x each scale, per seed, and
its :func:`deviation_table` against the nominal flight of the same seed; :func:`worst_rows`
takes the worst over the seeds.
"""

from __future__ import annotations

import functools
from typing import Optional

import numpy as np

from robust_traj_ros.core.control.tracking import TrackingController
from robust_traj_ros.core.evaluation.flight import FlightResult, LoopSettings, fly_loop
from robust_traj_ros.core.evaluation.metrics import run_metrics
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.robust_ocp import discrete_sensitivity
from robust_traj_ros.core.sim.vehicle import whole_steps
from robust_traj_ros.jsbsim.fdm import OWN_AIRCRAFT
from robust_traj_ros.jsbsim.vehicle import JSBSimVehicle

#: the CD0 scales of the stress table (P's ends and the nominal for the shipped problem)
STRESS_SCALES = (0.7, 1.0, 1.3)


def fly_plan(plan: Plan, model: Model, p_true, rate_hz: float = 50.0,
             law: Optional[str] = None, estimate=None, hold_compensation: bool = True,
             extra_time: float = 0.0, vehicle: Optional[JSBSimVehicle] = None,
             launch: bool = True, **vehicle_options) -> FlightResult:
    """Fly ``plan`` once on JSBSim at the true CD0 ``p_true``; ``vehicle_options`` go to
    :class:`~.vehicle.JSBSimVehicle` (aircraft, dt, loop_hz, noise_std, seed, ...).

    ``launch``: the aircraft starts with the first command in effect, as the point mass
    does (:meth:`~.vehicle.JSBSimVehicle.step`); otherwise it starts trimmed in level
    flight and its inner loops take the first command from there."""
    T = 1.0 / rate_hz
    law = law or plan.control_law
    p_true = np.asarray(p_true, float).reshape(model.np)
    sim = vehicle if vehicle is not None else JSBSimVehicle(model, p_true, plan.x[0],
                                                            launch=launch, **vehicle_options)
    if whole_steps(T, sim.dt) is None:       # the vehicle advances whole steps
        raise ValueError(f"rate_hz: the control period 1/rate_hz = {T:g} s is not a whole "
                         f"number of JSBSim steps of {sim.dt:g} s")
    if vehicle is not None:
        sim.reset(plan.x[0])
    ctl = TrackingController(model, mode=law, state_timeout=10 * T, estimate_timeout=1e9,
                             lead=0.5 * T if hold_compensation else 0.0)
    ctl.set_reference(plan, 0.0)
    p_fix = p_true if estimate is None else np.asarray(estimate, float).reshape(model.np)
    ctl.set_fixed_parameter(np.clip(p_fix, model.p_lb, model.p_ub))   # rounding at P's ends
    n = int(np.ceil((plan.tf + extra_time) / T - 1e-9))
    ts, xs, us, uls, ps, modes, ach = [], [], [], [], [], [], []
    for k in range(n + 1):
        t = k * T
        y = sim.measure()
        out = ctl.step(t, state=y, state_stamp=t)
        ts.append(t)
        xs.append(sim.x.copy())
        us.append(out.u.copy())
        uls.append(out.u_law)
        ps.append(out.p_used if out.p_used is not None else np.full(model.np, np.nan))
        modes.append(out.mode)
        q = sim.quantities
        ach.append((q["C_L"], -q["mu_F"], q["T_x"] / sim.Tmax))
        if k < n:
            sim.step(out.u, T)
    r = FlightResult(np.array(ts), np.array(xs), np.array(us), np.array(uls), np.array(ps),
                     np.full(len(ts), np.nan), modes, sim.failure, p_true, T, [(0.0, plan)], [])
    #: (T, 3) what the aircraft flew at the samples: effective C_L, mu (manoeuvre frame),
    #: T_x / Tmax (compare with ``u``, the commands held from those samples on)
    r.achieved = np.array(ach)
    return r


def predicted_deviation(plan: Plan, model: Model, t: np.ndarray, p) -> np.ndarray:
    """The point-mass prediction S(t) (p - p0) at times ``t`` (T, nx)."""
    if plan.S is not None:
        S = plan.sensitivity(t)
    else:
        Sn = discrete_sensitivity(model, plan.t, plan.x, plan.u)
        S = np.stack([[np.interp(t, plan.t, Sn[:, i, j]) for j in range(model.np)]
                      for i in range(model.nx)]).transpose(2, 0, 1)
    return np.einsum("tij,j->ti", S, np.asarray(p, float) - plan.p0)


def deviation_table(plan: Plan, problem, flights: dict, nominal: FlightResult) -> list[dict]:
    """One row per flight of ``plan`` (``flights``: label -> FlightResult): its metrics
    against the plan (:func:`run_metrics`), against ``nominal`` (the same plan flown at
    p0) and the point-mass prediction."""
    m = problem.model
    ix, ih = m.state_names.index("x"), m.state_names.index("h")
    rows = []
    for label, r in flights.items():
        met = run_metrics(plan, problem, r)
        kf = r.final_index                   # as run_metrics: the last sample of the plan
        nk = min(kf, len(nominal.t) - 1)
        d = r.x[:nk + 1] - nominal.x[:nk + 1]
        pred = predicted_deviation(plan, m, r.t[:kf + 1], r.p_true)
        ref = plan.state(r.t[kf])
        rows.append({
            "label": label, "case": plan.case, "p_true": float(r.p_true[0]),
            "x_dev_plan_m": met["x_dev_max_m"], "h_dev_plan_m": met["h_dev_max_m"],
            "x_dev_nominal_m": float(np.max(np.abs(d[:, ix]))),
            "h_dev_nominal_m": float(np.max(np.abs(d[:, ih]))),
            "x_pred_m": float(np.max(np.abs(pred[:, ix]))),
            "h_pred_m": float(np.max(np.abs(pred[:, ih]))),
            "x_tf_plan_m": float(r.x[kf, ix] - ref[ix]), "h_tf_plan_m": float(r.x[kf, ih]
                                                                              - ref[ih]),
            "h_tf_m": float(r.x[kf, ih]),
            "terminal_error": met["terminal_error"], "failure": r.failure,
            "saturation_s": met["saturation_s"],
            "estimate_error_pct": met["estimate_error_pct"], "diverged": met["diverged"],
        })
    return rows


def scaled_parameter(model: Model, scale: float) -> np.ndarray:
    """p0 x ``scale``, kept inside P (the rounding at its ends)."""
    return np.clip(model.p0 * scale, model.p_lb, model.p_ub)


def stress_rows(plan: Plan, problem, settings: LoopSettings, seeds=(0,),
                scales=STRESS_SCALES, aircraft: str = OWN_AIRCRAFT,
                ocp_settings=None) -> list[dict]:
    """``plan`` flown by :func:`fly_loop` on the JSBSim ``aircraft`` at p0 x each of
    ``scales`` for each seed; one :func:`deviation_table` row per (seed, scale), against
    the flight of the same seed at scale 1 (flown too if not among ``scales``)."""
    m = problem.model
    make = functools.partial(JSBSimVehicle, aircraft=aircraft)
    rows = []
    for seed in seeds:
        flights = {}
        for s in sorted(set(scales) | {1.0}):
            flights[f"x{s:g}"] = fly_loop(plan, m, scaled_parameter(m, s), settings,
                                          seed=seed, ocp_settings=ocp_settings, vehicle=make)
        nominal = flights["x1"]
        for row in deviation_table(plan, problem, flights, nominal):
            scale = float(row["label"][1:])
            if scale in scales:
                rows.append({**row, "seed": seed, "scale": scale})
    return rows


#: the deviations of :func:`deviation_table` a worst row takes the largest of
_WORST = ("x_dev_plan_m", "h_dev_plan_m", "x_dev_nominal_m", "h_dev_nominal_m", "x_pred_m",
          "h_pred_m")


def worst_rows(rows: list[dict]) -> list[dict]:
    """Per scale (in order of appearance), the worst over the seeds: the largest
    deviations, the signed value of largest magnitude of x(tf) - x_plan(tf), h(tf) -
    h_plan(tf) and each terminal error, the largest estimate error."""
    out: dict[float, dict] = {}
    for r in rows:
        w = out.get(r["scale"])
        if w is None:
            out[r["scale"]] = w = {"scale": r["scale"], "case": r["case"],
                                   "p_true": r["p_true"], "runs": 0, "failures": []}
            w.update({k: -np.inf for k in _WORST})
            w.update(x_tf_plan_m=0.0, h_tf_plan_m=0.0, terminal_error={},
                     estimate_error_pct=float("nan"), diverged=False)
        w["runs"] += 1
        for k in _WORST:
            w[k] = max(w[k], r[k])
        for k in ("x_tf_plan_m", "h_tf_plan_m"):
            if abs(r[k]) > abs(w[k]):
                w[k] = r[k]
        for k, v in r["terminal_error"].items():
            if abs(v) >= abs(w["terminal_error"].get(k, 0.0)):
                w["terminal_error"][k] = v
        e = r["estimate_error_pct"]
        if np.isfinite(e) and not (e <= w["estimate_error_pct"]):
            w["estimate_error_pct"] = e
        w["diverged"] = w["diverged"] or r["diverged"]
        if r["failure"]:
            w["failures"].append(f"seed {r['seed']}: {r['failure']}")
    return list(out.values())
