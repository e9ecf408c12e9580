"""The tracking controller's core, free of ROS: modes, watchdogs, actuator limits.

:class:`TrackingController` is what the ``controller`` node wraps. It holds
the current :class:`~robust_traj_ros.core.ocp.plan.Plan` (started at absolute time
``t0``) and, at every tick ``t``, returns a :class:`ControlOutput`:

1. the law (``open_loop``, update (8) ``feedback`` or update (13) ``predicted``) at
   the plan time ``tau = t - t0`` is :func:`robust_traj_ros.core.control.law.command`,
   the one implementation the simulation and the flight loops use too;
2. the command is saturated to the control bounds and rate-limited against
   the previous output with the model's rate limits (Table 2) times the
   actual elapsed period; the first output is only saturated (the initial
   controls are free, as in :func:`~robust_traj_ros.core.sim.simulate.simulate`).

Watchdogs (each names its reason in ``ControlOutput.reasons``; reason texts
are stable while the condition lasts, so ``mode_string`` changes only when
the situation does):

* no reference: no command (``valid=False``, mode ``waiting_for_reference``);
* ``feedback`` with no, stale (age > ``state_timeout``), future-stamped or
  invalid (non-finite, wrong size) state: falls back to ``predicted`` with the
  last valid estimate, or p0 if none (the GPS-loss case of spec section 3.2);
* estimate stale (age > ``estimate_timeout``), invalid, or stamped more than
  ``future_tolerance`` ahead of ``t``: the last valid estimate is kept (p0 if none);
  a future-stamped estimate is never kept, so it cannot hide the valid ones that
  follow it (nor can a kept one whose stamp the clock has fallen behind, after a
  clock reset); an estimate outside the plan's interval P is clamped to P;
* ``tau`` after the plan's tf: mode ``hold``, the terminal hold
  (:class:`~robust_traj_ros.core.control.hold.HoldLaw`): the states with a final
  target (for the UAV altitude, course, flight-path angle and speed) held at their
  final values by LQR feedback on the measured state about the trim of the final
  state, the trim corrected for the parameter estimate (with the estimate's reasons,
  clamped to P, stale, ..., as under ``predicted``); without a valid state, or
  when the feedback's command is not finite, the trim alone. Before the plan's start:
  ``hold`` on the initial nominal control (both saturated and rate-limited like every
  command);
* a plan without gains (cases 0, 1) runs ``open_loop`` whatever law is asked;
* ``p_fixed``: the predicted law uses this fixed parameter instead of the estimate;
* a non-finite command of the law: the nominal control instead (the open loop, with the
  same lead); a clock that does not move forward: the previous command held.

Every valid output is finite, within the control bounds and within the rate
limits with respect to the previous output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from robust_traj_ros.core.checks import FUTURE_TOLERANCE_S
from robust_traj_ros.core.control.hold import HoldLaw
from robust_traj_ros.core.control.law import LAWS, command
from robust_traj_ros.core.model.model import Model
from robust_traj_ros.core.model.trim import trim_control
from robust_traj_ros.core.ocp.plan import Plan, PlanFileError

MODE_WAITING = 'waiting_for_reference'
MODE_OPEN_LOOP = 'open_loop'
MODE_FEEDBACK = 'feedback'
MODE_PREDICTED = 'predicted'
MODE_HOLD = 'hold'
MODES = (MODE_WAITING, MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED, MODE_HOLD)
assert tuple(LAWS) == (MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED)

_NOMINAL_REASON = {
    MODE_OPEN_LOOP: 'nominal controls u(t; p0)',
    MODE_FEEDBACK: 'update (8) with the measured state',
    MODE_PREDICTED: 'update (13) with the parameter estimate',
}


class PlanMismatchError(ValueError):
    """A plan does not fit the controller's model (names, sizes, values)."""


@dataclass(frozen=True)
class ControlOutput:
    """One tick of the controller."""

    t: float
    u: Optional[np.ndarray]          # applied command (saturated, rate-limited); None if invalid
    mode: str
    reasons: tuple[str, ...]
    valid: bool
    tau: Optional[float] = None      # plan time t - t0
    u_law: Optional[np.ndarray] = None     # the law's command before the actuator limits
    p_used: Optional[np.ndarray] = None    # parameter value fed to (13), after clamping
    saturated: Optional[np.ndarray] = None     # bool per control: clipped to its bounds
    rate_limited: Optional[np.ndarray] = None  # bool per control: slew-limited
    mode_changed: bool = False       # mode_string differs from the previous tick's

    @property
    def mode_string(self) -> str:
        """``mode: reason; reason`` as published on the controller-mode topic."""
        return _mode_string(self.mode, self.reasons)


def _mode_string(mode: str, reasons: tuple[str, ...]) -> str:
    return f'{mode}: {"; ".join(reasons)}' if reasons else mode


def _fmt(v: np.ndarray) -> str:
    return '[' + ', '.join(f'{x:.6g}' for x in np.atleast_1d(v)) + ']'


def _clip(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``np.clip(a, lo, hi)``: the same operations (maximum, then minimum), without
    np.clip's argument handling (about 1 us of each call's 2)."""
    return np.minimum(np.maximum(a, lo), hi)


def _interval(names: Sequence[str], lb: np.ndarray, ub: np.ndarray) -> str:
    return ', '.join(f'{n} in [{lo:.6g}, {hi:.6g}]' for n, lo, hi in zip(names, lb, ub))


@dataclass(frozen=True)
class PreparedReference:
    """A checked plan with its start time, confidence prior and terminal hold law
    (:meth:`TrackingController.prepare_reference`), ready to install in O(1)."""

    plan: Plan
    t0: float
    prior: np.ndarray
    hold: HoldLaw
    hold_text: str
    model: object


class TrackingController:
    """Modes, watchdogs and actuator limits around the control law (see the module
    docstring)."""

    def __init__(self, model: Model, mode: str = MODE_PREDICTED, state_timeout: float = 0.25,
                 estimate_timeout: float = 2.0, p_fixed: Optional[Sequence[float]] = None,
                 lead: float = 0.0, estimate_weighting: str = 'none',
                 future_tolerance: float = FUTURE_TOLERANCE_S):
        self.model = model
        self.set_lead(lead)
        self.set_estimate_weighting(estimate_weighting)
        self._u_lb, self._u_ub = model.u_lb, model.u_ub
        self._r_lb, self._r_ub = model.rate_lb, model.rate_ub
        self.set_mode(mode)
        self.set_timeouts(state_timeout, estimate_timeout, future_tolerance)
        self.set_fixed_parameter(p_fixed)
        self._plan: Optional[Plan] = None
        self._t0 = 0.0
        self._hold: Optional[HoldLaw] = None
        self._prev_u: Optional[np.ndarray] = None   # the previous output
        self._prev_t: Optional[float] = None
        self._prev_mode_string: Optional[str] = None
        self._est: Optional[np.ndarray] = None
        self._est_var: Optional[np.ndarray] = None
        self._est_stamp = -math.inf
        self._recorded: Optional[list] = None

    # ------------------------------------------------------------ settings
    def set_lead(self, lead: float) -> None:
        """Sample-and-hold compensation: evaluate the reference ``lead`` seconds ahead
        (half the control period: the middle of the interval the command is held over)."""
        if not (isinstance(lead, (int, float)) and math.isfinite(lead) and 0 <= lead <= 1.0):
            raise ValueError(f'lead: must be a time in [0, 1] s, got {lead!r}')
        self._lead = float(lead)

    @property
    def lead(self) -> float:
        return self._lead

    def set_estimate_weighting(self, weighting: str) -> None:
        """``none``: use the estimate as it is; ``shrink``: weight it by its confidence,
        p = p0 + lambda (p_est - p0) with lambda = s_P^2 / (s_P^2 + var_est) per parameter,
        s_P^2 = half_width^2 / 3 the variance of a uniform distribution over P: the
        posterior mean of p under a Gaussian prior about p0 of that variance (docs/method.md
        8.6), so an estimate whose variance is still large moves the update little, and
        one that has converged moves it fully. A parameter whose variance is missing,
        non-finite or negative (or a variance of the wrong size) carries no confidence
        information: it is weighted as an infinite variance, lambda = 0, so the law flies
        p0 for it and the mode says so. That is the limit of the rule itself, and the safe
        side: the plan is designed about p0, and an estimator that reports no usable
        variance is not one whose estimate may move the update fully unnoticed."""
        if weighting not in ('none', 'shrink'):
            raise ValueError(f"estimate_weighting: {weighting!r} is not one of ['none', 'shrink']")
        self._weighting = weighting

    @property
    def estimate_weighting(self) -> str:
        return self._weighting

    @property
    def mode(self) -> str:
        """The requested law (the effective mode of a tick is in its output)."""
        return self._mode

    def set_mode(self, mode: str) -> None:
        if mode not in LAWS:
            raise ValueError(f'mode: {mode!r} is not one of {list(LAWS)}')
        self._mode = mode

    def set_timeouts(self, state_timeout: Optional[float] = None,
                     estimate_timeout: Optional[float] = None,
                     future_tolerance: Optional[float] = None) -> None:
        for name, v in (('state_timeout', state_timeout), ('estimate_timeout', estimate_timeout),
                        ('future_tolerance', future_tolerance)):
            if v is None:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f'{name}: must be a finite number of seconds > 0, got {v!r}')
            setattr(self, '_' + name, float(v))

    @property
    def state_timeout(self) -> float:
        return self._state_timeout

    @property
    def estimate_timeout(self) -> float:
        return self._estimate_timeout

    @property
    def future_tolerance(self) -> float:
        return self._future_tolerance

    @property
    def p_fixed(self) -> Optional[np.ndarray]:
        return None if self._p_fixed is None else self._p_fixed.copy()

    def set_fixed_parameter(self, p_fixed: Optional[Sequence[float]]) -> None:
        """Use ``p_fixed`` (within the model's P) in (13) instead of the estimate; None: off."""
        if p_fixed is None:
            self._p_fixed = None
            return
        m = self.model
        p = np.asarray(p_fixed, dtype=float).ravel()
        if p.shape != (m.np,) or not np.all(np.isfinite(p)) or np.any(p < m.p_lb) or \
                np.any(p > m.p_ub):
            raise ValueError(f'fixed parameter: expected {m.np} finite value(s) with '
                             f'{_interval(m.parameter_names, m.p_lb, m.p_ub)}, '
                             f'got {np.asarray(p_fixed).tolist()}')
        self._p_fixed = p

    # ------------------------------------------------------------ reference
    @property
    def plan(self) -> Optional[Plan]:
        return self._plan

    @property
    def t0(self) -> float:
        return self._t0

    def set_reference(self, plan: Plan, t0: float) -> None:
        """Track ``plan`` with its t = 0 at absolute time ``t0``; raise if it doesn't fit."""
        self.install_reference(self.prepare_reference(plan, t0))

    def prepare_reference(self, plan: Plan, t0: float) -> "PreparedReference":
        """The checks and tables of :meth:`set_reference`, without changing the controller
        (reads the model only: a thread of its own may prepare a large plan while
        :meth:`step` runs); :meth:`install_reference` then makes it current."""
        m = self.model
        for what, got, want in (('states', plan.state_names, m.state_names),
                                ('controls', plan.control_names, m.control_names),
                                ('parameters', plan.parameter_names, m.parameter_names)):
            if list(got) != list(want):
                raise PlanMismatchError(f'reference: plan {what} {list(got)} do not match the '
                                        f'model {what} {list(want)}')
        try:
            plan.check()
        except PlanFileError as e:
            raise PlanMismatchError(f'reference: {e}') from e
        for key in ('p_lb', 'p_ub'):
            if getattr(plan, key) is None or getattr(plan, key).shape != (m.np,):
                raise PlanMismatchError(f'reference: plan field {key!r} must have {m.np} value(s)')
        if not (isinstance(t0, (int, float)) and math.isfinite(t0)):
            raise PlanMismatchError(f'reference: start time t0 must be finite, got {t0!r}')
        # end-of-plan hold about the trim of the plan's final state (for the UAV: wings
        # level, lift = weight, thrust = drag). Holding the final nominal control instead
        # would keep a minimum-time manoeuvre's last, pitching-down command and dive.
        try:
            u_end = trim_control(m, plan.x[-1], plan.p0)
            u_end = u_end if np.all(np.isfinite(u_end)) else plan.u[-1].copy()
        except Exception:  # noqa: BLE001 - a failed trim must not reject a valid plan
            u_end = plan.u[-1].copy()
        if plan.K is not None and plan.S is not None:
            plan.node_update_gains()             # the O(N) products K_k S_k of (13), now
        # confidence weighting: the variance of the uniform distribution on P
        prior = ((plan.p_ub - plan.p_lb) / 2) ** 2 / 3
        try:
            hold = HoldLaw(m, plan.x[-1], u_end, plan.p0)
        except Exception as e:  # noqa: BLE001 - no hold about this final state: rejected
            raise PlanMismatchError(f'reference: no hold law about the plan\'s final state '
                                    f'({type(e).__name__}: {e})') from e
        hold_text = f'plan finished (tf = {plan.tf:.6g} s): {hold.describe()}'
        return PreparedReference(plan, float(t0), prior, hold, hold_text, m)

    def install_reference(self, prepared: "PreparedReference") -> None:
        """Make a :meth:`prepare_reference` result the current reference (O(1))."""
        if prepared.model is not self.model:
            raise PlanMismatchError('reference: prepared for another model')
        self._plan, self._t0 = prepared.plan, prepared.t0
        self._prior = prepared.prior
        self._hold, self._hold_text = prepared.hold, prepared.hold_text

    def reset(self) -> None:
        """Forget the previous output (the rate limiter restarts) and the estimate."""
        self._prev_u = self._prev_t = self._prev_mode_string = None
        self._est, self._est_stamp, self._est_var = None, -math.inf, None

    def record_outputs(self, on: bool = True) -> None:
        """Keep every tick's :class:`ControlOutput` in :attr:`recorded` (for figures of a
        flight: the law's command, saturation and rate-limit flags); off: forget them."""
        self._recorded = [] if on else None

    @property
    def recorded(self) -> list:
        """The outputs kept since :meth:`record_outputs` (empty when not recording)."""
        return [] if self._recorded is None else self._recorded

    @property
    def last_output(self) -> Optional[np.ndarray]:
        return None if self._prev_u is None else self._prev_u.copy()

    @property
    def last_estimate(self) -> Optional[np.ndarray]:
        return None if self._est is None else self._est.copy()

    # ------------------------------------------------------------------ tick
    def _vector(self, v, n: int) -> Optional[np.ndarray]:
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            return None
        if a.shape != (n,) or not np.isfinite(a).all():
            return None
        return a

    def _age_problem(self, t: float, stamp, timeout: float, what: str) -> Optional[str]:
        """Why a stamp cannot be used at ``t``: invalid, older than ``timeout``, or ahead
        of the clock by more than the future tolerance (whatever the timeout: a state
        stamped ahead would also stay fresh that much longer after its stream stops)."""
        if stamp is None:
            return None
        try:
            stamp = float(stamp)
        except (TypeError, ValueError):
            return f'{what} time stamp invalid'
        if not math.isfinite(stamp):
            return f'{what} time stamp invalid'
        age = t - stamp
        if age > timeout:
            return f'{what} stale (older than {timeout:g} s)'
        if age < -self._future_tolerance:
            return f'{what} stamped in the future (more than {self._future_tolerance:g} s ahead)'
        return None

    def _parameter(self, t, estimate, estimate_stamp, reasons: list,
                   variance=None) -> np.ndarray:
        plan, m = self._plan, self.model
        if estimate is not None:
            p = self._vector(estimate, m.np)
            var = self._variance(variance, m.np)
            stamp = t if estimate_stamp is None else estimate_stamp
            try:
                stamp = float(stamp)
            except (TypeError, ValueError):
                stamp = math.nan
            future = False
            if p is None or not math.isfinite(stamp):
                invalid = True
            elif stamp > t + self._future_tolerance:
                invalid, future = False, True       # refused: never the reference
            else:
                invalid = False
                # the newest stamp wins; a kept stamp the clock has fallen far behind (a
                # clock reset) no longer counts
                if stamp >= self._est_stamp or self._est_stamp > t + self._future_tolerance:
                    self._est, self._est_stamp, self._est_var = p, stamp, var
        else:
            invalid = future = False
        future_reason = (f'estimate stamped in the future (more than '
                         f'{self._future_tolerance:g} s ahead)') if future else None
        if self._p_fixed is not None:
            p = self._p_fixed.copy()
            reasons.append(f'fixed parameter p = {_fmt(p)}')
        elif self._est is None:
            p = plan.p0.copy()
            reasons.append(('estimate invalid (non-finite or wrong size)' if invalid
                            else future_reason or 'no estimate received') + ': using p0')
        else:
            p = self._weighted(self._est, self._est_var, reasons)
            if invalid:
                reasons.append('estimate invalid (non-finite or wrong size): keeping the last '
                               'valid one')
            if future_reason:
                reasons.append(f'{future_reason}: keeping the last valid one')
            problem = self._age_problem(t, self._est_stamp, self._estimate_timeout, 'estimate')
            if problem:
                reasons.append(f'{problem}: keeping the last valid one')
        return self._clamped(p, reasons)

    @staticmethod
    def _variance(v, n: int) -> np.ndarray:
        """``v`` as (n,) variances, NaN for each one missing, non-finite or negative (all
        of them for None or a wrong size)."""
        out = np.full(n, math.nan)
        if v is None:
            return out
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            return out
        if a.shape != (n,):
            return out
        return np.where(np.isfinite(a) & (a >= 0), a, math.nan)

    def _weighted(self, p: np.ndarray, var: np.ndarray, reasons: list) -> np.ndarray:
        """The estimate ``p`` as the weighting takes it (see :meth:`set_estimate_weighting`;
        a NaN variance: lambda = 0)."""
        p = p.copy()
        if self._weighting != 'shrink':
            return p
        plan = self._plan
        known = np.isfinite(var)
        lam = np.where(known, self._prior / (self._prior + np.where(known, var, 0.0)), 0.0)
        p = plan.p0 + lam * (p - plan.p0)
        if not known.all():
            reasons.append('estimate variance missing or invalid (non-finite, negative or '
                           'wrong size): no confidence, using p0 for it')
        elif (lam < 0.99).any():
            # a text that stays while the condition lasts: lambda itself changes
            # with every estimate (the weighted value is the output's p_used)
            reasons.append('estimate weighted by its confidence (lambda < 0.99)')
        return p

    def _clamped(self, p: np.ndarray, reasons: list) -> np.ndarray:
        plan = self._plan
        clamped = _clip(p, plan.p_lb, plan.p_ub)
        if (clamped != p).any():
            interval = _interval(plan.parameter_names, plan.p_lb, plan.p_ub)
            reasons.append(f'parameter outside P ({interval}): clamped to P')
        return clamped

    def flown_parameter(self, estimate, variance=None) -> np.ndarray:
        """The parameter the predicted law (13) flies with for a valid ``estimate`` (np,)
        of ``variance`` (np,) or None: ``p_fixed`` if set, else the estimate weighted (see
        :meth:`set_estimate_weighting`) and clamped to the current plan's P, as
        :meth:`step` takes it (without its time-stamp watchdogs, and without changing the
        controller). Raises ValueError without a reference or for an invalid estimate."""
        if self._plan is None:
            raise ValueError('flown_parameter: no reference')
        if self._p_fixed is not None:
            return self._p_fixed.copy()
        p = self._vector(estimate, self.model.np)
        if p is None:
            raise ValueError(f'flown_parameter: estimate must be {self.model.np} finite '
                             f'value(s), got {estimate!r}')
        return self._clamped(self._weighted(p, self._variance(variance, self.model.np), []), [])

    def step(self, t: float, state=None, state_stamp: Optional[float] = None, estimate=None,
             estimate_stamp: Optional[float] = None, estimate_variance=None) -> ControlOutput:
        """One control tick at absolute time ``t`` (seconds, same clock as t0 and the stamps).

        ``state``: latest measured state (nx,) or None; ``estimate``: latest parameter
        estimate (np,) or None; ``estimate_variance``: its variance (np,) or None. A stamp
        of None means "measured now".
        """
        if not (isinstance(t, (int, float, np.floating)) and math.isfinite(t)):
            raise ValueError(f'step: t must be a finite time in seconds, got {t!r}')
        t = float(t)
        plan, m = self._plan, self.model
        reasons: list[str] = []
        if plan is None:
            return self._finish(t, None, MODE_WAITING, ('no reference received',), False)
        tau = t - self._t0
        p_used = None
        if tau < plan.t[0]:
            mode = MODE_HOLD
            reasons.append(f'before the plan start (t0 = {self._t0:.3f} s): holding the initial '
                           'nominal control')
            cmd = plan.u[0].copy()
        elif tau > plan.tf:
            mode = MODE_HOLD
            reasons.append(self._hold_text)
            x = None if state is None else self._vector(state, m.nx)
            problem = ('no state received' if state is None else
                       'state invalid (non-finite or wrong size)' if x is None else
                       self._age_problem(t, state_stamp, self._state_timeout, 'state'))
            if problem:
                reasons.append(f'{problem}: holding the trim without feedback')
                x = None
            # the trim uses the parameter: its reasons (clamped, stale, ...) as in (13)
            p_used = self._parameter(t, estimate, estimate_stamp, reasons, estimate_variance)
            cmd = self._hold.command(x, p_used)
            if x is not None and not np.isfinite(cmd).all():
                reasons.append('hold produced a non-finite command: holding the trim without '
                               'feedback')
                cmd = self._hold.command(None, p_used)
        else:
            law = self._mode
            if law != MODE_OPEN_LOOP and plan.K is None:
                reasons.append(f'plan of case {plan.case} has no gains K: open loop')
                law = MODE_OPEN_LOOP
            x = None
            if law == MODE_FEEDBACK:
                x = None if state is None else self._vector(state, m.nx)
                if state is None:
                    problem = 'no state received'
                elif x is None:
                    problem = 'state invalid (non-finite or wrong size)'
                else:
                    problem = self._age_problem(t, state_stamp, self._state_timeout, 'state')
                if problem:
                    reasons.append(f'{problem}: falling back to predicted feedback (13)')
                    law = MODE_PREDICTED
            if law == MODE_PREDICTED or estimate is not None:
                # keep tracking the newest valid estimate in every mode (for the fallback)
                preasons: list[str] = []
                p_used = self._parameter(t, estimate, estimate_stamp, preasons,
                                         estimate_variance)
                if law == MODE_PREDICTED:
                    reasons += preasons
                else:
                    p_used = None
            mode = law
            if not reasons or all(r.endswith('clamped to P') for r in reasons):
                reasons.insert(0, _NOMINAL_REASON[law])
            cmd = command(plan, law, tau, x=x, p_est=p_used, lead=self._lead)   # (8), (13)
            if not np.isfinite(cmd).all():
                reasons.append('law produced a non-finite command: nominal control used')
                cmd = command(plan, MODE_OPEN_LOOP, tau, lead=self._lead)
        u_law = np.asarray(cmd, dtype=float).copy()
        u = _clip(u_law, self._u_lb, self._u_ub)
        saturated = u != u_law
        rate_limited = np.zeros(m.nu, dtype=bool)
        prev_u = self._prev_u
        if prev_u is not None:
            dt = t - self._prev_t
            if dt > 0:
                lo = prev_u + self._r_lb * dt
                hi = prev_u + self._r_ub * dt
                ur = _clip(u, lo, hi)
                rate_limited = ur != u
                u = _clip(ur, self._u_lb, self._u_ub)
            else:
                reasons.append('clock jumped backwards: previous command held' if dt < 0 else
                               'clock did not advance: previous command held')
                rate_limited = u != prev_u
                u = prev_u.copy()
        return self._finish(t, u, mode, tuple(reasons), True, tau, u_law, p_used, saturated,
                            rate_limited)

    def _finish(self, t, u, mode, reasons, valid, tau=None, u_law=None, p_used=None,
                saturated=None, rate_limited=None) -> ControlOutput:
        """The tick's output; remembers it (rate limiter) and its mode string."""
        ms = _mode_string(mode, reasons)
        changed = ms != self._prev_mode_string
        self._prev_mode_string = ms
        if valid:
            self._prev_u, self._prev_t = u.copy(), t
        out = ControlOutput(t, u, mode, reasons, valid, tau, u_law, p_used, saturated,
                            rate_limited, changed)
        if self._recorded is not None:
            self._recorded.append(out)
        return out
