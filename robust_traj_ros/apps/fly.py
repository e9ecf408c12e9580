"""``robust-traj fly``: one simulated flight through the real ROS nodes, in lockstep.

:func:`fly` runs :class:`robust_traj_ros.apps.bringup.Bringup` (planner, drag estimator,
controller and simulated UAV in one process, on simulated time) and returns a summary:

* ``tf``, ``x_dev_max_m`` (max |x(t) - x_nom(t)| over [0, tf], true state),
  ``max_abs_deviation`` (the same for every state; both None if nothing was flown: the
  simulation failed at the start, e.g. a JSBSim aircraft that cannot take its first
  command), ``final_error`` (flown - target at t = tf for each state with a final target:
  h, chi, gamma, V), ``final_state`` (both None if the simulation failed before tf);
* ``flight_time_s``: the simulated time, plan time of the last sample (the first control
  instant at or after tf + ``hold_time``);
* ``sim_failure`` (None, or why the simulated vehicle stopped, ``"t=... s: reason"``, t in
  plan time) and ``sim_failure_t``: its state is frozen from then on (the simulated time
  goes on to ``flight_time_s``), and the deviations, final errors and hold are those of
  the flight before it; the text's first line then says how long was flown;
* per uncertain parameter p of the model (lower case: ``cd0`` for the shipped problem)
  ``<p>_true``, ``<p>_estimate`` and ``<p>_estimate_sigma``: the true value, the last
  estimate and its standard deviation (None without an estimator, and for a parameter
  the estimator does not estimate: the drag EKF estimates CD0 alone, the controller holds
  the others at p0), and ``<p>_estimate_clamped`` (the estimate is at an end of the
  estimator's clamp range, [0.0015, 0.0285] for the shipped problem: the true value may
  lie beyond it);
* ``mode`` (the law flown: ``--mode``, else the case's own; cases 0 and 1, whose plans
  have no gains, fly ``open_loop`` only, and another ``--mode`` is refused with exit
  status 2) and ``watchdog_events`` (every controller mode change,
  ``t`` in plan time);
* ``vehicle`` (``point_mass`` or ``jsbsim``: the simulator node's ``vehicle``) and
  ``aircraft`` (the JSBSim aircraft; None for the point mass);
* ``controls_within_bounds``, ``controls_max_bound_excess`` and ``controls_rate_excess``
  (the commands the controller sent vs Table 2's bounds and rate limits; the rate excess
  per control, the largest excess of its rate over its limit as a fraction of the limit,
  so that mu's rad/s and C_L's 1/s compare; the simulator saturates what it applies);
* ``hold``: the terminal hold after tf, from its first command (the first control instant
  after tf) on (:func:`hold_summary`: ``start_s``, ``duration_s``, ``h_final_m``,
  ``h_tf_m``, ``h_loss_max_m``, ``h_dev_max_m``, ``gamma_min_deg``, ``gamma_max_deg``,
  ``V_dev_max_mps``, ``within_targets``; None if no hold was flown); the flight goes on
  ``hold_time`` (default 5 s) past tf;
* ``plan_source``: ``solved`` or the plan file flown (``--plan``: no solve);
* ``figures`` (PNG files, with ``out_dir``: ``deviation.png``, ``states.png``,
  ``controls.png``, ``track.png``, ``estimate.png``, :mod:`robust_traj_ros.apps.plots`)
  and ``recording`` (MCAP file, topics and message counts, with ``record_dir``);
* ``ros_domain_id`` (the flight's own ROS domain) and ``foreign_nodes`` (nodes of another
  process seen on it: none unless ``--discoverable`` and another run shares the domain);
* ``wall_time_phases``: wall and CPU seconds (``{"wall_s", "cpu_s"}``) of ``startup``
  (process start to :func:`fly`: interpreter, imports; Linux only), ``bringup`` (node
  modules and nodes), ``plan`` (until the controller holds the first plan), ``flight``,
  ``summary``, ``close`` (the nodes) and ``plots`` (the figures: drawn after the nodes are
  closed by the figure process forked before them, which has imported matplotlib during
  the flight, :mod:`robust_traj_ros.apps.figure_process`, and its worker); CPU time
  counts every thread of this process, not the figure processes.

``register(subparsers)`` and ``run(args)`` plug it into the ``robust-traj`` command line
(also ``python -m robust_traj_ros.apps.fly``): ``robust-traj fly [--case N] [--mode
open_loop|feedback|predicted] [--true-cd0 VALUE] [--vehicle point_mass|jsbsim]
[--aircraft NAME] [--config FILE] [--plan FILE] [--hold-time S] [--record DIR
[--overwrite]] [--out-dir DIR] [--discoverable] [--json]``. ``--vehicle jsbsim`` flies the
same nodes against the 6-DOF JSBSim aircraft (docs/jsbsim.md); ``--true-cd0`` then sets the
aircraft's CD0 scale so that its CD0 is that value. Isolation: every flight runs on a ROS
domain of its own with discovery off (:mod:`robust_traj_ros.apps.bringup`), and its
``--out-dir`` is locked while it runs, so flights in parallel do not disturb each other.
With ``--json`` stdout carries exactly one JSON object (everything else, including
output of C libraries, is sent to stderr while the flight runs). Every option and output
path is checked before the flight (exit status 2). The figures are drawn into a temporary
directory inside ``--out-dir`` and moved into place together at the end
(:class:`~robust_traj_ros.apps.common.OutDir`).
An interrupted flight (SIGINT 130, SIGTERM 143) removes the recording it had started, its
temporary figures and the lock file, and an ``--out-dir`` it created: the directory keeps
the figures it had, of one whole earlier flight, or none. A flight killed by SIGKILL
leaves its lock file (unlocked) and temporary directory, which the next flight into that
directory takes over.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from robust_traj_ros.apps.common import (
    CASE_HELP,
    CASE_NAMES,
    CONFIG_HELP,
    EXIT_OUTPUT,
    MAX_SEED,
    OutDir,
    Ticker,
    check_output_dir,
    check_positive,
    check_seed,
    check_vehicle,
    exit_codes,
    print_json,
    print_output,
    standalone,
    stderr,
)
from robust_traj_ros.apps.figure_process import FigureProcess
from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError, check_number
from robust_traj_ros.core.model.uav import STATE_NAMES

LAW_CHOICES = ("open_loop", "feedback", "predicted")
VEHICLE_CHOICES = ("point_mass", "jsbsim")
#: --true-cd0 accepts (0, MAX_TRUE_CD0] (the simulated UAV's own check)
MAX_TRUE_CD0 = 0.2
#: --noise-std accepts [0, MAX_NOISE_STD] per state (SI units)
MAX_NOISE_STD = 100.0
#: how long ``fly`` goes on after tf (the terminal hold), and the hold's targets
HOLD_TIME_S = 5.0
HOLD_H_TOL_M, HOLD_GAMMA_TOL_DEG = 0.5, 3.0


def _process_age() -> Optional[float]:
    """Wall seconds since this process started (Linux /proc), or None."""
    try:
        with open("/proc/self/stat") as fh:
            start_ticks = float(fh.read().rsplit(")", 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return None


class _Phases:
    """Wall and CPU time (the whole process, every thread) of consecutive phases.

    The first phase, ``startup``, is the time from the process's start to the creation of
    this object (interpreter, imports, argument parsing), when it can be read (Linux).
    """

    def __init__(self):
        self.phases: dict[str, dict[str, float]] = {}
        age = _process_age()
        self._wall, self._cpu = time.perf_counter(), time.process_time()
        if age is not None:
            self.phases["startup"] = {"wall_s": age, "cpu_s": self._cpu}

    def mark(self, name: str) -> None:
        """End the phase ``name`` now (it began at the previous mark)."""
        wall, cpu = time.perf_counter(), time.process_time()
        self.phases[name] = {"wall_s": wall - self._wall, "cpu_s": cpu - self._cpu}
        self._wall, self._cpu = wall, cpu


def fly(case: Optional[int] = None, mode: Optional[str] = None,
        true_cd0: Optional[float] = None, config: Optional[str] = None,
        record_dir: Optional[str] = None, out_dir: Optional[str] = None,
        noise_std: Optional[Sequence[float]] = None, seed: int = 0,
        hold_time: float = HOLD_TIME_S, plan_file: Optional[str] = None,
        vehicle: str = "point_mass", aircraft: Optional[str] = None,
        overwrite: bool = False, discovery: str = "off", **bringup_kw) -> dict:
    """Fly one case and return the summary dict (see the module docstring).

    ``case``: default 3, or the case of ``plan_file``. Progress lines go to stderr (the
    command line's ``--json`` prints the returned dict on stdout). ``noise_std``:
    measurement noise std per state (SI units), default noise-free. ``hold_time``: how long
    to fly after tf (the terminal hold). ``plan_file``: a plan of ``robust-traj solve
    --out`` flown without solving (the planner's ``plan_file``). ``vehicle``/``aircraft``:
    the simulator node's parameters of the same names (``aircraft`` only with
    ``vehicle="jsbsim"``; default the package's own aircraft). ``mode``: one of the
    case's laws (:func:`check_mode`). ``out_dir`` is locked for the run
    (:class:`~robust_traj_ros.apps.common.OutDir`:
    another run writing there is refused before any work; the figures replace the ones
    there together, at the end); ``overwrite``: replace the bag of an earlier
    recording in ``record_dir`` (else an existing ``record_dir`` is refused);
    ``discovery``: ``off`` (the flight's own ROS domain, invisible) or ``localhost``. Extra
    keyword arguments go to :class:`~robust_traj_ros.apps.bringup.Bringup` (e.g.
    ``estimator_params``).
    """
    ph = _Phases()
    check_number("hold_time", hold_time, 0.0, 3600.0)
    sim_params = dict(bringup_kw.pop("sim_params", None) or {})
    sim_params.update(_vehicle_params(vehicle, aircraft))
    out = OutDir(out_dir) if out_dir is not None else None     # refused before any work
    with contextlib.ExitStack() as stack:
        if out is not None:               # closed at the end and on an interrupt, after the
            stack.enter_context(out)      # figure process (entered inside it) is gone
        # forked before the nodes (no ROS thread yet): imports matplotlib meanwhile
        figures = None if out is None else stack.enter_context(FigureProcess(out.staging))
        # inside the --out-dir: an interrupt removes a bag in it before the directory is
        # closed (and removed, if this run created it)
        stack.enter_context(_recording_removed_on_interrupt(record_dir))
        return _fly(ph, case, mode, true_cd0, config, record_dir, figures, out, noise_std,
                    seed, hold_time, plan_file, overwrite, discovery, sim_params,
                    **bringup_kw)


def _fly(ph, case, mode, true_cd0, config, record_dir, figures, out, noise_std, seed,
         hold_time, plan_file, overwrite, discovery, sim_params, **bringup_kw) -> dict:
    from robust_traj_ros.apps.bringup import Bringup  # noqa: PLC0415 (rclpy: only to fly)

    def say(msg: str) -> None:
        if not atomic.discarded():        # an interrupted run has said its last line
            stderr(msg)
    case = _case_of(case, plan_file, config)
    check_mode(case, mode)
    if plan_file is not None:
        bringup_kw["planner_params"] = dict(bringup_kw.get("planner_params") or {},
                                            plan_file=str(plan_file))
    # the command line's --true-cd0 names the drag coefficient; the sim node checks it
    true_parameters = None if true_cd0 is None else {"CD0": true_cd0}
    b = Bringup(case=case, mode=mode, true_parameters=true_parameters, config=config,
                record_dir=record_dir, noise_std=noise_std, seed=seed, sim_params=sim_params,
                overwrite=overwrite, discovery=discovery, **bringup_kw)
    ph.mark("bringup")
    try:
        what = f"loading {plan_file}" if plan_file else "solving (build + IPOPT)"
        say(f"fly: case {b.case}, law {b.mode}, true {_truth(b)}, ROS domain {b.domain_id} "
            f"(discovery {discovery}); {what} ...")
        with Ticker(say, f"fly: {'loading' if plan_file else 'solving'} case {b.case}"):
            b.wait_for_plan()
        ph.mark("plan")
        source = (f"loaded from {plan_file}" if plan_file else
                  f"solved in {b.wall_solve_s:.1f} s wall")
        say(f"fly: plan tf = {b.plan.tf:.3f} s ({source}); flying to tf + {hold_time:g} s ...")
        b.controller.core.record_outputs()
        with Ticker(say, "fly: flying"):
            b.fly(margin=hold_time)
        ph.mark("flight")
        summary = b.summary()
        summary["vehicle"] = b.sim.vehicle_kind
        summary["aircraft"] = sim_params.get("aircraft")
        summary["plan_source"] = str(plan_file) if plan_file else "solved"
        summary["hold"] = hold_summary(b)
        ph.mark("summary")
    finally:
        b.close()
    ph.mark("close")
    paths = []
    if figures is not None:               # after the nodes are gone (a fallback forks here)
        say(f"fly: figures to {out.path} ...")
        try:
            with Ticker(say, "fly: drawing the figures"):
                paths = out.commit(figures.flight_figures(b.model, b.plan, flight_data(b)))
        except OSError as e:              # the flight's summary is not lost with them
            where = f" {out.final(e.filename)}" if e.filename else ""
            summary["figures_error"] = f"cannot write{where}: {e.strerror or e}"
            say(f"fly: figures not written: {summary['figures_error']} (the figures in "
                f"{out.path} are unchanged)")
    summary["figures"] = [str(p) for p in paths]
    ph.mark("plots")
    summary["wall_time_phases"] = ph.phases
    if record_dir is not None and b.recorder is not None:
        rec = b.recorder
        summary["recording"] = {
            "directory": str(rec.directory), "file": str(rec.path),
            "messages": rec.message_count,
            "topics": {t.name: t.count for t in rec.topics}}
    else:
        summary["recording"] = None
    if summary.get("foreign_nodes"):
        say(f"fly: WARNING: nodes of another run were on this flight's ROS domain "
                  f"{b.domain_id}: {summary['foreign_nodes']}")
    say(f"fly: done ({b.wall_flight_s:.1f} s wall for {summary['flight_time_s']:.2f} s "
        "simulated)")
    return summary


def _vehicle_params(vehicle: str, aircraft: Optional[str]) -> dict:
    """The simulator node's ``vehicle`` and ``aircraft`` parameters (checked here, so a bad
    choice fails before any node starts)."""
    import robust_traj_ros.jsbsim  # noqa: F401, PLC0415 (registers the jsbsim vehicle)
    from robust_traj_ros.core.sim.vehicles import vehicle_options  # noqa: PLC0415

    if vehicle not in VEHICLE_CHOICES:
        raise ValueError(f"vehicle: {vehicle!r} is not one of {list(VEHICLE_CHOICES)}")
    if vehicle != "jsbsim":
        if aircraft is not None:
            raise ValueError("aircraft: only with vehicle jsbsim")
        return {"vehicle": vehicle}
    return {"vehicle": vehicle, **vehicle_options(vehicle, {"aircraft": aircraft})}


def _case_of(case: Optional[int], plan_file: Optional[str], config: Optional[str]) -> int:
    """The case to fly: the plan file's (checked against ``case`` if both are given)."""
    if plan_file is None:
        return 3 if case is None else case
    from robust_traj_ros.core.ocp.plan_file import load_plan_for  # noqa: PLC0415 (fly only)
    from robust_traj_ros.core.problem import load_problem  # noqa: PLC0415 (fly only)

    problem = load_problem(config or None)
    plan = load_plan_for(plan_file, problem.model, problem.raw)
    if case is not None and case != plan.case:
        raise ConfigError(f"--case {case}: the plan file {plan_file} holds case {plan.case}")
    return plan.case


def check_mode(case: int, mode: Optional[str]) -> None:
    """``--mode`` for ``case``: a law its plan can fly (:attr:`Case.laws
    <robust_traj_ros.core.ocp.case.Case.laws>`): the plans of cases 0 and 1 have no gains
    K, so ``feedback`` and ``predicted`` would fly open loop; ConfigError naming
    ``--mode`` and the laws allowed for the case (exit status 2)."""
    from robust_traj_ros.core.ocp.case import Case  # noqa: PLC0415 (the command's import)

    allowed = Case(case).laws
    if mode is not None and mode not in allowed:
        raise ConfigError(f"--mode {mode}: the plan of case {case} ({CASE_NAMES[case]}) has no "
                          f"gains K and flies open loop only; allowed for case {case}: "
                          f"{', '.join(allowed)} (its default), the other laws with --case 2 "
                          "or 3")


def _truth(b) -> str:
    return ", ".join(f"{n} = {v:g}" for n, v in b.true_parameters.items())


def hold_start(b) -> Optional[float]:
    """Plan time of the terminal hold's first command: the controller's first report of
    mode ``hold`` at or after tf (its mode log; the first control instant after tf), or
    None if it reported none."""
    from robust_traj_ros.core.control.tracking import MODE_HOLD  # noqa: PLC0415

    tf = b.plan.tf
    for tt, mode in b.log.modes:
        tau = tt - b.start_time
        if tau >= tf - 1e-9 and mode.split(":", 1)[0] == MODE_HOLD:
            return float(tau)
    return None


def hold_summary(b) -> Optional[dict]:
    """The terminal hold, from its first command (:func:`hold_start`) on, from the true
    state: ``start_s`` (plan time of that command), ``duration_s`` (from then to the last
    sample flown), ``h_final_m`` (the plan's final altitude, the one held), ``h_tf_m`` (the
    flown h at tf), ``h_loss_max_m`` (the largest drop below h(tf)), ``h_dev_max_m`` (max
    |h - h_final|), ``gamma_min_deg``, ``gamma_max_deg``, ``V_dev_max_mps`` (max |V -
    V_final|) and ``within_targets`` (h within 0.5 m of its final value and |gamma| < 3
    deg throughout). None if the model has no h, gamma, V or no hold was flown: the
    controller never held, the flight ended at the hold's first command (``hold_time``
    0), or the simulation failed before (the samples after a failure are left out:
    :func:`~robust_traj_ros.apps.bringup.flown_samples`)."""
    from robust_traj_ros.apps.bringup import flown_samples  # noqa: PLC0415 (rclpy)

    names = b.model.state_names
    if not {"h", "gamma", "V"} <= set(names):
        return None
    start = hold_start(b)
    flown = flown_samples(b)
    t = np.asarray(b.log.t)[flown] - b.start_time
    X = np.asarray(b.log.x_true)[flown]
    if start is None or not (t > start + 1e-9).any():
        return None
    sel = t >= start - 1e-9         # from the state the hold's first command was given at
    tf = b.plan.tf
    ih, ig, iv = (names.index(n) for n in ("h", "gamma", "V"))
    h_final, v_final = float(b.plan.x[-1, ih]), float(b.plan.x[-1, iv])
    h_tf = float(np.interp(tf, t, X[:, ih]))
    h, g, v = X[sel, ih], np.degrees(X[sel, ig]), X[sel, iv]
    out = {"start_s": start, "duration_s": float(t[sel][-1] - start), "h_final_m": h_final,
           "h_tf_m": h_tf, "h_loss_max_m": float(max(0.0, np.max(h_tf - h))),
           "h_dev_max_m": float(np.max(np.abs(h - h_final))),
           "gamma_min_deg": float(np.min(g)), "gamma_max_deg": float(np.max(g)),
           "V_dev_max_mps": float(np.max(np.abs(v - v_final)))}
    out["within_targets"] = bool(out["h_dev_max_m"] <= HOLD_H_TOL_M and
                                 max(abs(out["gamma_min_deg"]), abs(out["gamma_max_deg"]))
                                 < HOLD_GAMMA_TOL_DEG)
    return out


# ------------------------------------------------------------------- plots
def flight_data(b) -> dict:
    """The fields of the :class:`~robust_traj_ros.apps.plots.FlightData` of a finished
    flight (also after :meth:`Bringup.close <robust_traj_ros.apps.bringup.Bringup.close>`:
    the logs stay), as a dict: matplotlib is not imported here (``FlightData(**fields)``
    in the process that draws)."""
    m = b.model
    t0 = b.start_time
    outs = [o for o in b.controller.core.recorded if o.valid]
    nu, npar = m.nu, m.np
    est = b.log.estimates

    def arr(rows, width, dtype=float):
        return np.array(rows, dtype=dtype).reshape(-1, width)

    u_law, u = arr([o.u_law for o in outs], nu), arr([o.u for o in outs], nu)
    # a limit that changed the command by more than rounding (the controller's own flags
    # also mark a nominal control that rides its rate limit, clipped by 1e-16)
    tol = 1e-6 * np.array([c.scale for c in m.controls])
    within = np.clip(u_law, m.u_lb, m.u_ub)
    return dict(
        t=np.asarray(b.log.t) - t0, x=np.asarray(b.log.x_true),
        ctl_t=np.array([o.t - t0 for o in outs]), u_law=u_law, u=u,
        saturated=np.abs(u_law - within) > tol, rate_limited=np.abs(u - within) > tol,
        est_t=np.array([e[0] - t0 for e in est]), est_p=arr([e[1] for e in est], npar),
        est_var=arr([e[2] for e in est], npar),
        p_true=np.array([b.true_parameters[n] for n in m.parameter_names]),
        title=f"case {b.case}, {b.mode}, true {_truth(b)}", period=b.period,
        hold_start=hold_start(b))


# --------------------------------------------------------------------- CLI
def format_summary(s: dict) -> str:
    """The summary as readable text."""
    deg = 180 / math.pi
    source = s.get("plan_source", "solved")
    failed_at = s.get("sim_failure_t") if s.get("sim_failure") else None
    flown = (f"flown {s['flight_time_s']:.2f} s" if failed_at is None else   # (plan time)
             f"flown {max(failed_at, 0.0):.2f} s before the simulation failed (of "
             f"{s['flight_time_s']:.2f} s simulated)")
    lines = [f"flight: case {s['case']}, law {s['mode']}, tf = {s['tf']:.4f} s, {flown}"
             + (f", on JSBSim ({s['aircraft']})" if s.get("vehicle") == "jsbsim" else "")
             + "; plan " + ("solved" if source == "solved" else f"loaded from {source}")]
    nothing_flown = s["x_dev_max_m"] is None
    if s.get("sim_failure"):              # first: every number below stops there
        at = s.get("sim_failure_t")
        lines.append("  SIMULATION FAILED: " + s["sim_failure"] + (
            "; nothing was flown (the state is frozen at the start)" if nothing_flown else
            "" if at is None else f"; the state is frozen from then on: the numbers below "
            f"are over [0, {at:.2f}] s"))
    for key in (k[:-len("_true")] for k in s if k.endswith("_true")):   # per parameter
        est = s.get(f"{key}_estimate")
        lines.append(f"  {key}: true {s[f'{key}_true']:.5g}, estimate "
                     + (f"{est:.5g} +- {s[f'{key}_estimate_sigma']:.2g}" if est is not None
                        else "none (no estimator)" if s.get("estimator_updates") is None
                        else "none (not estimated: p0 used)")
                     + (" (at the end of the estimator's clamp range: the true value may "
                        "lie beyond)" if s.get(f"{key}_estimate_clamped") else ""))
    lines.append("  max |x - x_nom(t)|: none (nothing was flown)" if nothing_flown else
                 f"  max |x - x_nom(t)| = {s['x_dev_max_m']:.3f} m")
    fe = s["final_error"]
    if fe is None:
        lines.append("  final error (flown - target at tf): none (the simulation failed "
                     "before tf)")
    else:
        parts = []
        for k, v in fe.items():
            parts.append(f"{k} {v * deg:+.3f} deg" if k in ("chi", "gamma") else
                         f"{k} {v:+.3f}{' m' if k == 'h' else ' m/s' if k == 'V' else ''}")
        lines.append("  final error (flown - target at tf): " + ", ".join(parts))
    rates = s["controls_rate_excess"]           # per control, a fraction of its limit
    worst = max(rates, key=rates.get, default=None)
    lines.append(f"  controls within bounds: {s['controls_within_bounds']} (" + (
        "no rate limit exceeded" if worst is None or not rates[worst] > 0 else
        f"max rate excess {rates[worst]:.2g} of {worst}'s limit") + ")")
    hold = s.get("hold")
    if hold:
        lines.append(f"  hold after tf, from t = {hold['start_s']:.2f} s "
                     f"({hold['duration_s']:.2f} s): h within "
                     f"{hold['h_dev_max_m']:.3f} m of {hold['h_final_m']:.4g} m (at most "
                     f"{hold['h_loss_max_m']:.3f} m below h(tf) = {hold['h_tf_m']:.2f} m), "
                     f"gamma in [{hold['gamma_min_deg']:+.2f}, {hold['gamma_max_deg']:+.2f}] "
                     f"deg, V within {hold['V_dev_max_mps']:.3f} m/s of its final value: "
                     + ("within" if hold["within_targets"] else "OUTSIDE")
                     + f" the targets (h {HOLD_H_TOL_M:g} m, gamma {HOLD_GAMMA_TOL_DEG:g} deg)")
    lines.append("  controller modes:")
    for ev in s["watchdog_events"]:
        lines.append(f"    t = {ev['t']:+7.2f} s  {ev['mode']}")
    ph = s.get("wall_time_phases", {})
    if ph:
        lines.append("  wall time: " + ", ".join(
            f"{name} {ph[key]['wall_s']:.1f} s" for key, name in (
                ("startup", "start-up"), ("bringup", "nodes"),
                ("plan", "plan (build + IPOPT)" if source == "solved" else "plan (loaded)"),
                ("flight", "flight"), ("plots", "figures")) if key in ph))
    if s.get("figures"):
        lines.append("  figures: " + ", ".join(s["figures"]))
    if s.get("figures_error"):
        lines.append(f"  figures not written: {s['figures_error']}")
    if s.get("recording"):
        r = s["recording"]
        lines.append(f"  recording: {r['file']} ({r['messages']} messages, "
                     f"{len(r['topics'])} topics)")
    return "\n".join(lines)


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``fly`` to the ``robust-traj`` subcommands (it registers without rclpy, which
    the flight imports)."""
    p = subparsers.add_parser(
        "fly",
        epilog=exit_codes("3 no plan, 4 simulation failure, ")
        + "; with figures that cannot be written (6) the summary is still printed",
        description="Plan, estimate, control and simulate one flight in one process on "
                    "simulated time, then hold the final altitude, course and speed for "
                    "--hold-time s; print a summary and write the figures.")
    p.add_argument("--case", type=int, choices=(0, 1, 2, 3), default=None,
                   help=f"{CASE_HELP} (default 3, or the --plan file's)")
    p.add_argument("--plan", default=None, metavar="FILE",
                   help="fly this plan of 'robust-traj solve --out' instead of solving "
                        "(checked against the problem: names, sizes, bounds, dynamics, "
                        "version)")
    p.add_argument("--mode", choices=LAW_CHOICES, default=None,
                   help="controller law (default: the case's own); cases 0 and 1 have "
                        "no gains and fly open_loop only, feedback and predicted need case 2 "
                        "or 3")
    p.add_argument("--true-cd0", type=float, default=None, metavar="V",
                   help=f"true CD0 of the simulated UAV, in (0, {MAX_TRUE_CD0:g}] (default: "
                        "nominal)")
    p.add_argument("--vehicle", choices=VEHICLE_CHOICES, default="point_mass",
                   help="what the simulator node flies: the point mass (default) or the 6-DOF "
                        "JSBSim aircraft")
    p.add_argument("--aircraft", default=None, metavar="NAME",
                   help="with --vehicle jsbsim: the aircraft (default rtr_uav, the package's "
                        "own)")
    p.add_argument("--config", default=None, metavar="FILE", help=CONFIG_HELP)
    p.add_argument("--hold-time", type=float, default=HOLD_TIME_S, metavar="S",
                   help=f"fly this long after tf, holding the final altitude, course and "
                        f"speed (default {HOLD_TIME_S:g})")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="record every topic to an MCAP bag in DIR (ros2 bag info DIR); DIR "
                        "must not exist unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="with --record: replace the bag of an earlier recording in DIR")
    p.add_argument("--discoverable", action="store_true",
                   help="let ROS tools on this host see the flight (its ROS domain is "
                        "printed); default: discovery off, the flight is isolated")
    p.add_argument("--out-dir", default="out/fly", metavar="DIR",
                   help="where to write the PNG figures, locked while the flight runs; "
                        "they replace the ones there together, at the end (default out/fly; "
                        "'' for none)")
    p.add_argument("--noise-std", type=float, nargs="+", default=None, metavar="STD",
                   help="measurement noise std, one value for all states or one per state, "
                        f"each in [0, {MAX_NOISE_STD:g}]")
    p.add_argument("--seed", type=int, default=0,
                   help=f"seed of the measurement noise, in [0, {MAX_SEED}]")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout (progress stays on stderr)")
    # the closed loop's resources are released by the time the summary is printed; the
    # console command then exits without the interpreter's teardown (cli._exit_now)
    p.set_defaults(func=run, exit_now=True)
    return p


def check_arguments(args) -> None:
    """Every option of ``fly`` before anything is built or solved: ConfigError naming the
    option and its allowed range (exit status 2)."""
    if args.true_cd0 is not None:
        check_positive("--true-cd0", args.true_cd0, MAX_TRUE_CD0)
    check_number("--hold-time", args.hold_time, 0.0, 3600.0)   # fly()'s hold_time range
    check_seed("--seed", args.seed)
    for v in args.noise_std or ():
        check_number("--noise-std", v, 0.0, MAX_NOISE_STD)
    if args.noise_std is not None and len(args.noise_std) not in (1, len(STATE_NAMES)):
        raise ConfigError(f"--noise-std: {len(args.noise_std)} values; expected 1 (all "
                          f"states) or {len(STATE_NAMES)} (one per state: "
                          f"{', '.join(STATE_NAMES)})")
    check_vehicle(args)
    if args.case is not None:             # (with --plan alone: once the file is read)
        check_mode(args.case, args.mode)
    if args.out_dir:
        check_output_dir("--out-dir", args.out_dir)
    if args.overwrite and args.record is None:
        raise ConfigError("--overwrite: only with --record (it replaces the bag there)")
    if args.record is not None:
        rec = check_output_dir("--record", args.record)
        if args.out_dir and rec.resolve() == Path(args.out_dir).resolve():
            raise ConfigError(f"--record: {str(rec)!r} is the --out-dir as well; a bag takes a "
                              "directory of its own")
        if rec.exists() and not args.overwrite:       # as ros2 bag record (ros/recording)
            raise ConfigError(f"--record: {str(rec)!r} exists; pass --overwrite to replace "
                              "its bag, or choose a new directory")


@contextlib.contextmanager
def _recording_removed_on_interrupt(record_dir: Optional[str]):
    """An interrupted flight leaves no half-written bag: the directory it created is
    removed, or the bag files it was writing into an existing one."""
    if record_dir is None:
        yield
        return
    d = Path(record_dir)
    existed = d.exists()

    def remove():
        if not existed:
            shutil.rmtree(d, ignore_errors=True)
            return
        base = d.resolve().name or "bag"
        for f in (d / f"{base}_0.mcap", d / "metadata.yaml"):
            with contextlib.suppress(OSError):
                f.unlink()

    with atomic.on_discard(remove):
        yield


def run(args) -> int:
    """``robust-traj fly``: 0 on success, 2 invalid arguments (an --out-dir in use by another
    run included), 3 no plan, 4 sim failure, 6 figures not written (the summary is printed;
    130 / 143 interrupted: see :mod:`robust_traj_ros.apps.common`)."""
    check_arguments(args)
    from robust_traj_ros.apps.bringup import BringupError  # noqa: PLC0415 (rclpy: extra 'ros')
    from robust_traj_ros.ros.isolation import DirectoryInUseError  # noqa: PLC0415 (as above)

    out_dir = args.out_dir or None
    try:
        summary = fly(case=args.case, mode=args.mode, true_cd0=args.true_cd0,
                      config=args.config, record_dir=args.record, out_dir=out_dir,
                      noise_std=args.noise_std, seed=args.seed,
                      hold_time=args.hold_time, plan_file=args.plan,
                      vehicle=args.vehicle, aircraft=args.aircraft,
                      overwrite=args.overwrite,
                      discovery="localhost" if args.discoverable else "off")
    except DirectoryInUseError as e:
        print(f"robust-traj fly: {e}", file=sys.stderr)
        return 2
    except BringupError as e:
        print(f"robust-traj fly: {e}", file=sys.stderr)
        return 3
    except ConfigError:
        raise                                   # exit status 2 with the field's name
    except ValueError as e:
        print(f"robust-traj fly: invalid arguments: {e}", file=sys.stderr)
        return 2
    if args.json:
        print_json(summary)
    else:
        print_output(format_summary(summary))
    if summary.get("sim_failure"):
        return 4
    return EXIT_OUTPUT if summary.get("figures_error") else 0


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.fly ...`` (= ``robust-traj fly``)."""
    return standalone(register, "fly", argv)


if __name__ == "__main__":
    raise SystemExit(main())
