"""Fault injection into the flown loop (ROS-free, seeded, simulated time).

:func:`fly_faulted` is the loop of :mod:`robust_traj_ros.core.evaluation.flight`
(:class:`~robust_traj_ros.core.evaluation.flight.FlownLoop`: the vehicle at the true
parameter, measured with seeded noise, the drag estimator and the tracking controller
at a fixed rate, the controller holding the *latest received* state and estimate
messages (value + stamp), as ``ControllerNode`` holds them). Between the sensors and
the controller sit its hooks, the faults (:class:`Fault`):

=====================  ====================================================================
kind                   what the controller (or the estimator) receives during the window
=====================  ====================================================================
``state_drop``         no new state message (the last one ages)
``state_delay``        the measurement of ``t - value`` stamped ``t - value`` (latency)
``state_duplicate``    every message delivered twice (identical stamp)
``state_reorder``      consecutive messages swapped in pairs (older one arrives last)
``state_freeze``       the same message (value and stamp) repeated: a frozen sensor driver
``estimate_drop``      no new estimate message
``estimate_nan``       NaN estimate (and variance)
``estimate_far``       ``value`` x the upper bound of P (far outside P), variance 1e-12
``estimate_bias``      the estimate multiplied by ``1 + value``
``reference_missing``  no reference until ``t_start + duration`` (late join)
``reference_replace``  at ``t_start``: ``replacement`` plan, same t0
``reference_truncate`` at ``t_start``: a truncated copy of the plan (arrays cut): must be rejected
``reference_mismatch`` at ``t_start``: a plan with an extra state: must be rejected
``replan_infeasible``  at ``t_start``: the planner's re-solve fails (``SolveError``): keep flying
``controller_restart`` at ``t_start``: a new TrackingController receives the same reference
=====================  ====================================================================

Every tick is checked: the applied command is finite,
within the control bounds and within the rate limits against the previous
applied command. The outcome is measured against the plan: max |x - x_plan(t)|
over the plan's duration, the terminal error (flown - plan state) at tf, the
controller's mode changes and the rejected inputs.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from robust_traj_ros.core.control.tracking import PlanMismatchError
from robust_traj_ros.core.evaluation.flight import FlownLoop, LoopHooks, LoopSettings, Tick
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.ocp.plan import Plan
from robust_traj_ros.core.ocp.solve import SolveError

STATE_FAULTS = ('state_drop', 'state_delay', 'state_duplicate', 'state_reorder', 'state_freeze')
ESTIMATE_FAULTS = ('estimate_drop', 'estimate_nan', 'estimate_far', 'estimate_bias')
REFERENCE_FAULTS = ('reference_missing', 'reference_replace', 'reference_truncate',
                    'reference_mismatch', 'replan_infeasible', 'controller_restart')
FAULT_KINDS = STATE_FAULTS + ESTIMATE_FAULTS + REFERENCE_FAULTS

#: rate-limit tolerance of the per-tick check (floating point of prev + rate * dt)
RATE_TOL = 1e-9


@dataclass(frozen=True)
class Fault:
    kind: str
    t_start: float = 0.0            # s of simulated time (plan time: the plan's t0 = 0)
    duration: float = 0.0           # s (window faults)
    value: float = 0.0              # latency [s], bias fraction, far factor
    replacement: Plan | None = None       # reference_replace
    solve: Callable[[], Plan] | None = None   # replan_infeasible: the failing re-solve

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f'fault kind {self.kind!r} is not one of {list(FAULT_KINDS)}')

    def active(self, t: float) -> bool:
        return self.t_start - 1e-9 <= t < self.t_start + self.duration - 1e-9

    def at(self, t: float, T: float) -> bool:
        """True at the one tick where an event fault fires."""
        return self.t_start - 1e-9 <= t < self.t_start + T - 1e-9


@dataclass
class FaultResult:
    faults: tuple
    t: np.ndarray
    x: np.ndarray            # true states at the ticks
    u: np.ndarray            # applied commands (nan where none)
    valid: np.ndarray        # bool: a command was produced
    modes: list              # (t, mode_string) on every change
    reasons: list            # every tick's mode string
    rejected: list           # (t, what, message) of rejected inputs (references)
    events: list             # (t, text) of injected events
    bound_excess: float      # max over ticks of the command outside its bounds
    rate_excess: float       # max over ticks of |du/dt| beyond the rate limits (rad, -/s)
    rate_excess_at: float | None
    nonfinite: int           # ticks with a non-finite valid command
    x_dev_max: float         # max |x - x_plan(t)| over [0, tf] (m)
    terminal_error: dict     # flown - plan at tf, per state
    failure: str | None
    estimate_final: float | None
    restart_jump: np.ndarray | None = None   # |du| at a controller restart tick

    def mode_names(self) -> list:
        return [m.split(':')[0] for _, m in self.modes]

    def summary(self) -> dict:
        return {'x_dev_max_m': round(self.x_dev_max, 4),
                'terminal_error': {k: round(v, 4) for k, v in self.terminal_error.items()},
                'modes': [(round(t, 3), m) for t, m in self.modes],
                'bound_excess': self.bound_excess, 'rate_excess': self.rate_excess,
                'nonfinite': self.nonfinite, 'rejected': len(self.rejected),
                'failure': self.failure}


def truncated_plan(plan: Plan) -> Plan:
    """A corrupted copy: the state table cut to half its rows (t keeps all its nodes)."""
    bad = copy.deepcopy(plan)
    bad.x = bad.x[: len(bad.t) // 2]
    return bad


def mismatched_plan(plan: Plan) -> Plan:
    """A copy with one extra state column (a plan of another model)."""
    bad = copy.deepcopy(plan)
    bad.state_names = list(bad.state_names) + ['extra']
    bad.x = np.hstack([bad.x, np.zeros((bad.x.shape[0], 1))])
    if bad.xdot is not None:
        bad.xdot = np.hstack([bad.xdot, np.zeros((bad.xdot.shape[0], 1))])
    return bad


class _Injector(LoopHooks):
    """The fault hooks of :func:`fly_faulted` and the per-tick check."""

    def __init__(self, plan: Plan, faults: tuple, T: float):
        self.plan, self.faults, self.T = plan, faults, T
        self.by_kind: dict = {}
        for f in faults:
            self.by_kind.setdefault(f.kind, []).append(f)
        missing = self.by_kind.get('reference_missing')
        self.missing = bool(missing)
        self.ref_at = (missing[0].t_start + missing[0].duration) if missing else 0.0
        self.have_ref = False
        self.history = []               # (stamp, y) of every measurement, for delay
        self.st_msg = None              # the controller's latest received state (stamp, y)
        self.pending_swap = None        # reorder: the held-back message
        self.est_msg = None             # (stamp, p, var) latest received estimate
        self.restarted = False
        self.reasons, self.modes, self.rejected, self.events = [], [], [], []
        self.prev_u, self.prev_t = None, None
        self.bound_x, self.rate_x, self.rate_at, self.nonfinite, self.jump = \
            0.0, 0.0, None, 0, None

    def active(self, kind, t):
        return next((f for f in self.by_kind.get(kind, ()) if f.active(t)), None)

    def fires(self, kind, t):
        return next((f for f in self.by_kind.get(kind, ()) if f.at(t, self.T)), None)

    # ------------------------------------------------------------- reference
    def before_tick(self, loop: FlownLoop, t: float, y: np.ndarray) -> None:
        plan = self.plan
        self.history.append((t, y))
        if not self.have_ref and t >= self.ref_at - 1e-9:
            loop.ctl.set_reference(plan, 0.0)
            self.have_ref = True
            if self.missing:
                self.events.append((t, 'reference received (late)'))
        for kind in ('reference_replace', 'reference_truncate', 'reference_mismatch'):
            f = self.fires(kind, t)
            if f is None:
                continue
            new = {'reference_replace': f.replacement, 'reference_truncate': truncated_plan(plan),
                   'reference_mismatch': mismatched_plan(plan)}[kind]
            try:
                loop.ctl.set_reference(new, 0.0)
                self.events.append((t, f'{kind}: accepted'))
            except PlanMismatchError as e:
                self.rejected.append((t, kind, str(e)))
                self.events.append((t, f'{kind}: rejected, current plan kept'))
        f = self.fires('replan_infeasible', t)
        if f is not None:
            try:
                new = f.solve()
                loop.ctl.set_reference(new, 0.0)
                self.events.append((t, 'replan: unexpectedly succeeded'))
            except SolveError as e:
                self.rejected.append((t, 'replan', str(e)))
                self.events.append((t, 'replan failed, last good plan kept'))
        self.restarted = False
        if self.fires('controller_restart', t) is not None:
            loop.ctl = loop.new_controller()
            loop.ctl.set_reference(plan, 0.0)   # the transient-local reference, received again
            self.st_msg = None                  # no state yet; the estimate topic is latched
            #                                     (transient local): the last estimate arrives
            self.restarted = True
            self.events.append((t, 'controller restarted'))

    # ----------------------------------------------------------------- state
    def state_message(self, loop: FlownLoop, t: float, y: np.ndarray):
        active = self.active
        msg = (t, y)
        f = active('state_delay', t)
        if f is not None:
            lag = int(round(f.value / self.T))
            msg = self.history[max(0, len(self.history) - 1 - lag)]
        if active('state_drop', t):
            pass
        elif active('state_freeze', t):
            if self.st_msg is None:
                self.st_msg = msg
        elif active('state_reorder', t):
            if self.pending_swap is None:   # hold this one back, deliver it after the next
                self.pending_swap = msg
            else:
                self.st_msg = msg           # the newer one first ...
                self.st_msg = self.pending_swap   # ... then the older one: the latest received
                self.pending_swap = None
        else:
            if self.pending_swap is not None:
                self.pending_swap = None
            self.st_msg = msg
            if active('state_duplicate', t):
                self.st_msg = msg           # the same message again: same value and stamp
        return self.st_msg

    # -------------------------------------------------------------- estimate
    def estimate_message(self, loop: FlownLoop, t: float, latest):
        # a restarted controller ticks before its first (volatile) estimate arrives
        if latest is not None and not self.restarted:
            stamp, p, var = latest
            npar = loop.model.np
            if self.active('estimate_drop', t):
                pass
            elif self.active('estimate_nan', t):
                self.est_msg = (stamp, np.full(npar, np.nan), np.full(npar, np.nan))
            elif (f := self.active('estimate_far', t)) is not None:
                self.est_msg = (stamp, self.plan.p_ub * f.value, np.full(npar, 1e-12))
            elif (f := self.active('estimate_bias', t)) is not None:
                self.est_msg = (stamp, p * (1.0 + f.value), var)
            else:
                self.est_msg = latest
        return self.est_msg

    # ----------------------------------------------------------------- check
    def after_tick(self, loop: FlownLoop, tick: Tick) -> None:
        out, t, m = tick.out, tick.t, loop.model
        self.reasons.append(out.mode_string)
        if out.mode_changed:
            self.modes.append((t, out.mode_string))
        if not out.valid:
            return
        u = np.asarray(out.u, float)
        if not np.all(np.isfinite(u)):
            self.nonfinite += 1
        self.bound_x = max(self.bound_x, float(np.max(np.maximum(u - m.u_ub, m.u_lb - u))))
        if self.prev_u is not None:
            dt = t - self.prev_t
            du = u - self.prev_u
            exc = np.max(np.maximum(du - m.rate_ub * dt, m.rate_lb * dt - du))
            if self.restarted:
                self.jump = np.abs(du)
            elif exc > self.rate_x:
                self.rate_x, self.rate_at = float(exc), t
        self.prev_u, self.prev_t = u.copy(), t


def fly_faulted(plan: Plan, model: Model, p_true, faults: Sequence[Fault] = (),
                settings: LoopSettings = LoopSettings(),
                seed: int = 0, state_timeout: float = 0.25, estimate_timeout: float = 2.0,
                extra_time: float = 0.5) -> FaultResult:
    """Fly ``plan`` (t0 = 0) at ``p_true`` with ``faults`` injected; check every tick.

    The loop of :func:`~robust_traj_ros.core.evaluation.flight.fly_loop` (``extra_time``
    past tf) with the fault hooks between the sensors and the controller."""
    faults = tuple(faults)
    loop = FlownLoop(plan, model, p_true, replace(settings, extra_time=extra_time), seed,
                     state_timeout=state_timeout, estimate_timeout=estimate_timeout)
    hooks = _Injector(plan, faults, loop.T)
    ticks = loop.run(hooks)
    t_arr, x_arr = np.array([k.t for k in ticks]), np.array([k.x for k in ticks])
    u_arr = np.array([k.applied if k.out.valid else np.full(model.nu, np.nan) for k in ticks])
    valid = np.array([bool(k.out.valid) for k in ticks])
    inside = t_arr <= plan.tf + 1e-9
    jx = model.state_names.index('x') if 'x' in model.state_names else 0
    ref = plan.state(t_arr[inside])
    x_dev = float(np.max(np.abs(x_arr[inside, jx] - ref[:, jx]))) if inside.any() else math.nan
    xf = np.array([np.interp(plan.tf, t_arr, x_arr[:, i]) for i in range(model.nx)])
    term = {name: float(xf[i] - plan.x[-1, i]) for i, name in enumerate(model.state_names)}
    h = hooks
    return FaultResult(faults, t_arr, x_arr, u_arr, valid, h.modes, h.reasons, h.rejected,
                       h.events, h.bound_x, h.rate_x, h.rate_at, h.nonfinite, x_dev, term,
                       loop.sim.failure, None if loop.ekf is None else loop.ekf.cd0, h.jump)


def standard_campaign(plan_feedback: Plan, plan_predicted: Plan, infeasible_solve=None,
                      replacement: Plan | None = None, bias_sign: float = 1.0) -> list:
    """(name, plan, faults) of the campaign in docs/reliability.md. ``bias_sign``: +1 at
    the lower end of P, -1 at the upper end (a bias outward would just be clamped to P)."""
    b = '+' if bias_sign > 0 else '-'
    fb, pr = plan_feedback, plan_predicted
    runs = [('baseline feedback', fb, []), ('baseline predicted', pr, [])]
    for d in (0.2, 1.0, 5.0):
        runs.append((f'state dropped {d:g} s (feedback)', fb, [Fault('state_drop', 2.0, d)]))
    runs += [
        ('state delayed 0.1 s (feedback)', fb, [Fault('state_delay', 0.0, 1e9, 0.1)]),
        ('state duplicated (feedback)', fb, [Fault('state_duplicate', 0.0, 1e9)]),
        ('state out of order (feedback)', fb, [Fault('state_reorder', 0.0, 1e9)]),
        ('state frozen 1 s (feedback)', fb, [Fault('state_freeze', 2.0, 1.0)]),
        ('estimate dropped 3 s (predicted)', pr, [Fault('estimate_drop', 2.0, 3.0)]),
        ('estimate NaN 1 s (predicted)', pr, [Fault('estimate_nan', 3.0, 1.0)]),
        ('estimate far outside P 1 s (predicted)', pr, [Fault('estimate_far', 3.0, 1.0, 10.0)]),
        (f'estimate biased {b}5 % (predicted)', pr,
         [Fault('estimate_bias', 0.0, 1e9, 0.05 * bias_sign)]),
        (f'estimate biased {b}20 % (predicted)', pr,
         [Fault('estimate_bias', 0.0, 1e9, 0.20 * bias_sign)]),
        ('reference missing for 0.5 s at start', pr, [Fault('reference_missing', 0.0, 0.5)]),
        ('reference truncated mid-flight', pr, [Fault('reference_truncate', 4.0)]),
        ('reference mismatched dimensions', pr, [Fault('reference_mismatch', 4.0)]),
        ('controller restarted mid-flight (predicted)', pr, [Fault('controller_restart', 4.0)]),
        ('controller restarted mid-flight (feedback)', fb, [Fault('controller_restart', 4.0)]),
    ]
    if replacement is not None:
        runs.append(('reference replaced mid-flight', pr,
                     [Fault('reference_replace', 4.0, replacement=replacement)]))
    if infeasible_solve is not None:
        runs.append(('infeasible re-plan mid-flight', pr,
                     [Fault('replan_infeasible', 4.0, solve=infeasible_solve)]))
    return runs


def fault_row(name: str, r: FaultResult) -> str:
    te = r.terminal_error
    modes = ' -> '.join(dict.fromkeys(r.mode_names()))
    return (f'| {name} | {r.x_dev_max:.3f} | {te.get("h", math.nan):+.3f} | '
            f'{te.get("V", math.nan):+.3f} | {len(r.modes)} | {modes} | {len(r.rejected)} | '
            f'{r.bound_excess:.1e} | {r.rate_excess:.1e} |')
