"""Tests of robust_traj_ros.core.control.tracking.TrackingController (ROS-free).

* the command is the plan's law: at the nodes u_k + K_k (x - x_k) (8) and
  u_k + K_k S_k dp (13) computed here from the plan arrays (the law itself is tested in
  tests/test_law.py);
* each watchdog: no reference, no/stale/future/invalid state (feedback ->
  predicted on the last valid estimate or p0), stale/invalid/out-of-P estimate,
  before the start / after tf (hold), plans without gains, p_fixed;
* over whole flights with random bad inputs mixed in, every output is finite,
  within the control bounds and within the rate limits for the actual period;
* closed loop at 50 Hz with an RK4 of the model written here: equal to
  simulate() with the matching actuator model (sample-and-hold at the
  controller period, saturation, rate limits) to 1e-6, and within a stated
  tolerance of simulate()'s continuous-time law.
"""

import functools
import math
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
from plan_cache import get_plan, problem

from robust_traj_ros.core.control.law import command
from robust_traj_ros.core.control.tracking import (
    MODE_FEEDBACK,
    MODE_HOLD,
    MODE_OPEN_LOOP,
    MODE_PREDICTED,
    MODE_WAITING,
    ControlOutput,
    PlanMismatchError,
    TrackingController,
)
from robust_traj_ros.core.sim.simulate import Actuators, simulate

T0 = 1000.0          # absolute start time of the plan in these tests
DT = 0.02            # 50 Hz


@pytest.fixture(scope='module')
def model():
    return problem().model


@pytest.fixture(scope='module')
def plan3():
    return get_plan(3)


@pytest.fixture(scope='module')
def plan2():
    return get_plan(2)


def make(model, plan, mode, **kw):
    c = TrackingController(model, mode=mode, **kw)
    c.set_reference(plan, T0)
    return c


def check_limits(model, out: ControlOutput, prev, t_prev):
    """The property every valid output must have."""
    u = out.u
    assert u is not None and u.shape == (model.nu,) and np.all(np.isfinite(u)), out
    assert np.all(u >= model.u_lb) and np.all(u <= model.u_ub), out
    if prev is not None:
        dt = out.t - t_prev
        du = u - prev
        if dt <= 0:
            assert np.all(du == 0), out
        else:
            tol = 1e-12 * (1 + np.abs(prev))
            assert np.all(du <= model.rate_ub * dt + tol), (du, dt, out)
            assert np.all(du >= model.rate_lb * dt - tol), (du, dt, out)


def test_core_does_not_import_rclpy():
    code = ('import sys; import robust_traj_ros.core.control.tracking; '
            'assert "rclpy" not in sys.modules, "rclpy imported"')
    subprocess.run([sys.executable, '-c', code], check=True)


# ================================================================ laws
@pytest.mark.parametrize('law', [MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED])
def test_law_at_the_nodes_from_the_plan_arrays(model, plan3, law):
    """t0 = 0, so that tau is the node time itself; u_law against the plan arrays."""
    rng = np.random.default_rng(0)
    c = TrackingController(model, mode=law)
    c.set_reference(plan3, 0.0)
    for k in range(plan3.N + 1):
        tau = float(plan3.t[k])
        x = plan3.x[k] + rng.normal(0, [2, 2, 2, 0.05, 0.05, 0.5])
        p = rng.uniform(plan3.p_lb, plan3.p_ub)
        out = c.step(tau, x, tau, p, tau)
        assert out.valid and out.mode == law and out.tau == tau
        if law == MODE_FEEDBACK:
            want = plan3.u[k] + plan3.K[k] @ (x - plan3.x[k])                      # (8)
        elif law == MODE_PREDICTED:
            want = plan3.u[k] + (plan3.K[k] @ plan3.S[k]) @ (p - plan3.p0)        # (13)
            assert np.array_equal(out.p_used, p)
        else:
            want = plan3.u[k]
        np.testing.assert_allclose(out.u_law, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize('law', [MODE_FEEDBACK, MODE_PREDICTED])
def test_lead_takes_the_law_mid_hold(model, plan3, law):
    """lead: controls and gains at tau + lead, the nominal state at tau."""
    lead = 0.01
    c = make(model, plan3, law, lead=lead)
    k = 7
    tau = float(plan3.t[k]) - lead
    x = plan3.state(tau) + 0.5
    out = c.step(T0 + tau, x, T0 + tau, [0.018], T0 + tau)
    want = command(plan3, law, out.tau, x=x, p_est=[0.018], lead=lead)
    np.testing.assert_array_equal(out.u_law, want)
    if law == MODE_FEEDBACK:
        np.testing.assert_allclose(want, plan3.u[k] + plan3.K[k] @ (x - plan3.state(tau)),
                                   rtol=0, atol=1e-9)


def test_first_output_is_only_saturated_then_rate_limited(model, plan3):
    k = int(np.argmax(np.abs(plan3.K[:, 1, 1])))                 # strong mu <- y gain
    tau = plan3.t[k]
    c = make(model, plan3, MODE_FEEDBACK)
    x = plan3.state(tau) + np.array([0, 100.0, 0, 0, 0, 0])     # far off: law saturates
    out = c.step(T0 + tau, x, T0 + tau)
    assert np.array_equal(out.u, np.clip(out.u_law, model.u_lb, model.u_ub))
    assert out.saturated[1] and not out.rate_limited.any()
    out2 = c.step(T0 + tau + DT, plan3.state(tau + DT), T0 + tau + DT)
    check_limits(model, out2, out.u, T0 + tau)
    assert out2.rate_limited[1]


# =========================================================== watchdogs
def test_no_reference_no_command(model):
    c = TrackingController(model)
    out = c.step(5.0, np.zeros(6), 5.0, [0.015], 5.0)
    assert not out.valid and out.u is None and out.mode == MODE_WAITING
    assert out.mode_string == 'waiting_for_reference: no reference received'
    assert out.mode_changed and not c.step(5.02).mode_changed


def test_set_reference_validates(model, plan3):
    c = TrackingController(model)
    bad = get_plan(3)
    bad.state_names = ['x', 'y', 'h', 'chi', 'gamma', 'airspeed']
    with pytest.raises(PlanMismatchError, match='plan states'):
        c.set_reference(bad, 0.0)
    bad = get_plan(3)
    bad.K = bad.K[:, :2]
    with pytest.raises(PlanMismatchError, match="'K' has shape"):
        c.set_reference(bad, 0.0)
    bad = get_plan(3)
    bad.u[4, 1] = math.nan
    with pytest.raises(PlanMismatchError, match='NaN'):
        c.set_reference(bad, 0.0)
    with pytest.raises(PlanMismatchError, match='t0'):
        c.set_reference(plan3, math.nan)
    assert c.plan is None



def test_preparing_a_reference_changes_nothing_until_it_is_installed(model, plan3):
    """prepare_reference runs in the controller node's converter thread while ticks go on:
    neither a plan it accepts nor one it rejects may become current before
    install_reference. A plan that passes the message checks but has no hold law about its
    final state (V(tf) = 0) is rejected, naming the hold, and the current plan flies on."""
    c = make(model, plan3, MODE_PREDICTED)
    before = c.step(T0 + 1.0).u.copy()
    other = get_plan(3)
    prepared = c.prepare_reference(other, T0 + 50.0)
    assert c.plan is plan3 and c.t0 == T0
    bad = get_plan(3)
    bad.x[-1, model.state_names.index('V')] = 0.0
    with pytest.raises(PlanMismatchError, match="no hold law about the plan's final state"):
        c.prepare_reference(bad, T0 + 60.0)
    assert c.plan is plan3 and c.t0 == T0
    out = c.step(T0 + 1.02)
    assert out.mode == MODE_PREDICTED and out.tau == pytest.approx(1.02)
    assert np.all(np.abs(out.u - before) <= np.abs(model.rate_ub) * 0.02 + 1e-12)
    c.install_reference(prepared)
    assert c.plan is other and c.t0 == T0 + 50.0

def test_settings_validate(model):
    with pytest.raises(ValueError, match='mode'):
        TrackingController(model, mode='pid')
    with pytest.raises(ValueError, match='state_timeout'):
        TrackingController(model, state_timeout=0.0)
    with pytest.raises(ValueError, match=r'CD0 in \[0.0105, 0.0195\]'):
        TrackingController(model, p_fixed=[0.03])
    with pytest.raises(ValueError, match='fixed parameter'):
        TrackingController(model, p_fixed=[0.015, 0.015])
    with pytest.raises(ValueError, match='finite'):
        TrackingController(model).step(math.nan)


@pytest.mark.parametrize('state, stamp, reason', [
    (None, None, 'no state received'),
    ('stale', -0.3, 'state stale (older than 0.25 s)'),
    ('ok', +0.3, 'state stamped in the future (more than 0.25 s ahead)'),
    ('nan', 0.0, 'state invalid (non-finite or wrong size)'),
    ('short', 0.0, 'state invalid (non-finite or wrong size)'),
    ('junk', 0.0, 'state invalid (non-finite or wrong size)'),
])
def test_feedback_falls_back_to_predicted(model, plan2, state, stamp, reason):
    c = make(model, plan2, MODE_FEEDBACK)
    tau = 3.0
    t = T0 + tau
    x = plan2.state(tau) + 1.0
    arg = {None: None, 'stale': x, 'ok': x, 'nan': np.r_[x[:5], math.nan], 'short': x[:5],
           'junk': 'abc'}[state]
    # no estimate yet: predicted on p0
    out = c.step(t, arg, None if stamp is None else t + stamp)
    assert out.valid and out.mode == MODE_PREDICTED
    assert out.reasons[0] == f'{reason}: falling back to predicted feedback (13)'
    assert 'no estimate received: using p0' in out.reasons
    assert np.array_equal(out.p_used, plan2.p0)
    np.testing.assert_array_equal(out.u_law, plan2.control(out.tau))     # p0: nominal


def test_a_future_state_is_refused_beyond_the_future_tolerance_whatever_the_timeout(
        model, plan2):
    """With a long state_timeout (5 s) a state stamped 1 s ahead of the clock is still
    refused: the future tolerance (0.25 s) bounds how far ahead a stamp may be, the timeout
    only how old. (It was accepted up to the timeout ahead, and stayed fresh that much
    longer after the stream stopped.)"""
    c = make(model, plan2, MODE_FEEDBACK, state_timeout=5.0)
    t = T0 + 3.0
    x = plan2.state(3.0)
    out = c.step(t, x, t + 1.0)
    assert out.mode == MODE_PREDICTED
    assert out.reasons[0] == ('state stamped in the future (more than 0.25 s ahead): '
                              'falling back to predicted feedback (13)')
    out = c.step(t + DT, x, t + DT + 0.2)                 # within the tolerance: used
    assert out.mode == MODE_FEEDBACK
    out = c.step(t + 4.0, x, t - 0.5)                     # 4.5 s old: within the timeout
    assert out.mode == MODE_FEEDBACK


def test_gps_loss_uses_last_valid_estimate(model, plan2):
    """Spec section 3.2: measurements drop out -> continue on the last estimate."""
    c = make(model, plan2, MODE_FEEDBACK, state_timeout=0.1, estimate_timeout=5.0)
    t = T0 + 1.0
    out = c.step(t, plan2.state(1.0), t, [0.018], t)
    assert out.mode == MODE_FEEDBACK and out.p_used is None
    assert out.mode_string == 'feedback: update (8) with the measured state'
    last_state_t = t
    for k in range(1, 20):
        t = T0 + 1.0 + k * DT
        out = c.step(t, plan2.state(1.0), last_state_t, [0.018], T0 + 1.0)
    assert out.mode == MODE_PREDICTED and out.reasons == (
        'state stale (older than 0.1 s): falling back to predicted feedback (13)',)
    assert np.array_equal(out.p_used, [0.018])
    tau = out.tau
    assert np.array_equal(out.u_law, command(plan2, 'predicted', tau, p_est=[0.018]))
    # the state comes back: feedback again
    out = c.step(t + DT, plan2.state(tau), t + DT)
    assert out.mode == MODE_FEEDBACK and out.mode_changed


def test_estimate_watchdogs(model, plan3):
    c = make(model, plan3, MODE_PREDICTED, estimate_timeout=1.0)
    t = T0 + 2.0
    out = c.step(t, None, None, None, None)
    assert out.mode_string == 'predicted: no estimate received: using p0'
    assert np.array_equal(out.p_used, plan3.p0)
    out = c.step(t + DT, None, None, [0.017], t + DT)
    assert out.mode_string == 'predicted: update (13) with the parameter estimate'
    assert np.array_equal(out.p_used, [0.017])
    # stale (the same old message seen again): keep it, say so
    out = c.step(t + 1.5, None, None, [0.017], t + DT)
    assert np.array_equal(out.p_used, [0.017])
    assert out.reasons == ('estimate stale (older than 1 s): keeping the last valid one',)
    # invalid: keep the last valid one
    for bad in ([math.nan], [0.01, 0.02], [math.inf]):
        out = c.step(t + 1.6, None, None, bad, t + 1.6)
        assert np.array_equal(out.p_used, [0.017])
        assert out.reasons[0] == ('estimate invalid (non-finite or wrong size): keeping the last '
                                  'valid one')
    # outside P: clamped to P
    out = c.step(t + 1.7, None, None, [0.05], t + 1.7)
    assert np.array_equal(out.p_used, plan3.p_ub)
    assert out.reasons[-1] == 'parameter outside P (CD0 in [0.0105, 0.0195]): clamped to P'
    out = c.step(t + 1.8, None, None, [-1.0], t + 1.8)
    assert np.array_equal(out.p_used, plan3.p_lb)
    # invalid with no valid estimate ever: p0
    c2 = make(model, plan3, MODE_PREDICTED)
    out = c2.step(t, None, None, [math.nan], t)
    assert np.array_equal(out.p_used, plan3.p0)
    assert out.reasons == ('estimate invalid (non-finite or wrong size): using p0',)


def test_older_estimate_does_not_replace_newer(model, plan3):
    c = make(model, plan3, MODE_PREDICTED)
    t = T0 + 1.0
    c.step(t, None, None, [0.012], t)
    out = c.step(t + DT, None, None, [0.018], t - 0.5)      # arrives late, older stamp
    assert np.array_equal(out.p_used, [0.012])


def test_fixed_parameter(model, plan3):
    c = make(model, plan3, MODE_PREDICTED, p_fixed=[0.011])
    t = T0 + 4.0
    out = c.step(t, None, None, [0.019], t)
    assert np.array_equal(out.p_used, [0.011])
    assert out.mode_string == 'predicted: fixed parameter p = [0.011]'
    assert np.array_equal(out.u_law, command(plan3, 'predicted', out.tau, p_est=[0.011]))
    c.set_fixed_parameter(None)
    assert np.array_equal(c.step(t + DT, None, None, [0.019], t + DT).p_used, [0.019])


def test_hold_after_tf_and_before_start(model, plan3):
    c = make(model, plan3, MODE_PREDICTED)
    prev, t_prev = None, None
    holds = []
    t = T0 - 0.5
    while t < T0 + plan3.tf + 12.0:
        out = c.step(t, None, None, [0.0195], t)
        check_limits(model, out, prev, t_prev)
        prev, t_prev = out.u, out.t
        if out.mode == MODE_HOLD:
            holds.append(out)
        t += DT
    before = [o for o in holds if o.tau < 0]
    after = [o for o in holds if o.tau > plan3.tf]
    assert before and after and len(before) + len(after) == len(holds)
    assert before[0].reasons == ('before the plan start (t0 = 1000.000 s): holding the initial '
                                 'nominal control',)
    assert np.array_equal(before[0].u_law, plan3.u[0])
    assert after[0].reasons == (f'plan finished (tf = {plan3.tf:.6g} s): holding h = 100 m, '
                                'chi = 0 deg, gamma = 0 deg, V = 17 m/s (LQR feedback on the '
                                'measured state about the trim)',
                                'no state received: holding the trim without feedback')
    # without a state the hold command is the level-flight trim at the final state
    # (V = 17 m/s, gamma = 0) for the estimate CD0 = 0.0195, written out from the model
    # equations: L = m g, mu = 0, T = D
    q = 0.5 * 1.225 * 17.0**2 * 0.7
    cl = 6.0 * 9.81 / q
    trim = np.array([cl, 0.0, q * (0.0195 + 0.02 * cl**2) / 70.632])
    assert all(np.allclose(o.u_law, trim, atol=1e-6) for o in after), after[0].u_law
    # said once: the mode string changes on the first hold tick only
    assert after[0].mode_changed and not any(o.mode_changed for o in after[1:])
    # rate-limited convergence to the defined hold command (12 s is enough at Table 2 rates)
    assert np.allclose(after[-1].u, trim, atol=1e-6)


def test_hold_reports_the_estimate_reasons_as_the_flight_does(model, plan3):
    """The hold's trim uses the estimate, so its mode says what became of it as the
    predicted law's does before tf: an estimate above P clamped, then a stale one kept
    (the hold dropped both, so the flight mode history showed neither after tf)."""
    c = make(model, plan3, MODE_PREDICTED)
    x = plan3.x[-1]
    t = T0 + plan3.tf - 0.5
    flight = c.step(t, x, t, [0.025], t)
    assert flight.mode == MODE_PREDICTED
    clamped = 'parameter outside P (CD0 in [0.0105, 0.0195]): clamped to P'
    assert flight.reasons[-1] == clamped
    t = T0 + plan3.tf + 0.5
    hold = c.step(t, x, t, [0.025], t)
    assert hold.mode == MODE_HOLD and np.array_equal(hold.p_used, [0.0195])
    assert hold.reasons == (c._hold_text, clamped)
    assert hold.mode_string == f'hold: {c._hold_text}; {clamped}'
    # the estimate back inside P: the reason goes, the mode string changes
    back = c.step(t + DT, x, t + DT, [0.019], t + DT)
    assert back.reasons == (c._hold_text,) and back.mode_changed
    # no new estimate for longer than the timeout: the last valid one kept, and said so
    t_late = t + DT + c.estimate_timeout + 0.5
    stale = c.step(t_late, x, t_late)
    kept = f'estimate stale (older than {c.estimate_timeout:g} s): keeping the last valid one'
    assert stale.reasons == (c._hold_text, kept) and np.array_equal(stale.p_used, [0.019])
    # (the same text as the flight's own, before tf)
    c2 = make(model, plan3, MODE_PREDICTED)
    c2.step(T0 + 1.0, x, T0 + 1.0, [0.019], T0 + 1.0)
    t_late = T0 + 1.0 + c2.estimate_timeout + 0.5
    assert c2.step(t_late, x, t_late).reasons == (kept,)


def test_plan_without_gains_runs_open_loop(model):
    plan1 = get_plan(1)
    c = make(model, plan1, MODE_FEEDBACK)
    out = c.step(T0 + 1.0, plan1.state(1.0) + 5.0, T0 + 1.0)
    assert out.mode == MODE_OPEN_LOOP
    assert out.reasons == ('plan of case 1 has no gains K: open loop',)
    assert np.array_equal(out.u_law, plan1.control(out.tau))


def test_clock_jump_backwards_holds_command(model, plan3):
    c = make(model, plan3, MODE_OPEN_LOOP)
    a = c.step(T0 + 2.0)
    b = c.step(T0 + 1.0)
    assert np.array_equal(a.u, b.u) and 'clock jumped backwards' in b.reasons[-1]
    c2 = c.step(T0 + 1.0)        # same time again: no change either, and the mode says so
    assert np.array_equal(c2.u, a.u)
    assert c2.reasons[-1] == 'clock did not advance: previous command held'
    d = c.step(T0 + 1.0 + DT)
    assert d.reasons == ('nominal controls u(t; p0)',) and d.mode_changed


# =============================================== property: whole flights
@pytest.mark.parametrize('seed', [1, 2, 3])
def test_limits_hold_at_every_tick_with_bad_inputs(model, seed):
    rng = np.random.default_rng(seed)
    plans = [get_plan(3), get_plan(2), get_plan(0), get_plan(3, 'hermite-simpson')]
    c = TrackingController(model, mode=MODE_FEEDBACK, state_timeout=0.1, estimate_timeout=0.5)
    c.set_reference(plans[0], T0)
    t, prev, t_prev = T0 - 0.3, None, None
    seen = {'saturated': 0, 'rate_limited': 0, 'modes': set()}
    last_good_state_t, est, est_t = None, None, None
    n = 0
    while t < T0 + 11.0:
        n += 1
        plan = c.plan
        tau = t - c.t0
        r = rng.random()
        x = plan.state(np.clip(tau, 0, plan.tf)) + rng.normal(0, [3, 3, 3, 0.1, 0.1, 1])
        if r < 0.05:
            x *= 100.0                                   # wild but finite
        if r < 0.1:
            state, sstamp = np.r_[x[:3], math.nan, x[4:]], t
        elif r < 0.15:
            state, sstamp = x[:4], t
        elif r < 0.25:
            state, sstamp = x, (last_good_state_t if last_good_state_t is not None else t - 1)
        elif r < 0.3:
            state, sstamp = None, None
        else:
            state, sstamp = x, t
            last_good_state_t = t
        q = rng.random()
        if q < 0.2:
            est, est_t = [rng.uniform(-0.05, 0.08)], t          # often outside P
        elif q < 0.3:
            est, est_t = [math.nan], t
        elif q < 0.35:
            est, est_t = [0.01, 0.02], t
        elif q < 0.6:
            est, est_t = [rng.uniform(0.0105, 0.0195)], t
        # else: the previous estimate again (goes stale)
        if rng.random() < 0.02:
            c.set_mode(rng.choice([MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED]))
        if rng.random() < 0.01:
            c.set_fixed_parameter(None if rng.random() < 0.5 else [rng.uniform(0.0105, 0.0195)])
        if rng.random() < 0.005:
            c.set_reference(plans[rng.integers(len(plans))], t - rng.uniform(0, 3))
        out = c.step(t, state, sstamp, est, est_t)
        assert out.valid
        check_limits(model, out, prev, t_prev)
        seen['saturated'] += bool(out.saturated.any())
        seen['rate_limited'] += bool(out.rate_limited.any())
        seen['modes'].add(out.mode)
        prev, t_prev = out.u, out.t
        # time: 50 Hz with jitter, sometimes a repeated or backward tick, sometimes a gap
        s = rng.random()
        t += 0.0 if s < 0.01 else (-0.05 if s < 0.015 else (0.5 if s < 0.02 else
                                                            DT * rng.uniform(0.5, 1.5)))
    assert n > 400
    assert seen['saturated'] > 10 and seen['rate_limited'] > 10
    assert {MODE_FEEDBACK, MODE_PREDICTED, MODE_HOLD} <= seen['modes']


# ===================================================== closed loop at 50 Hz
@functools.lru_cache(maxsize=None)
def _rk4_step(substeps: int):
    """x(t + h) of xdot = f(x, u; p) with u held, by ``substeps`` classical RK4 steps."""
    m = problem().model
    x, u, p, h = ca.SX.sym('x', m.nx), ca.SX.sym('u', m.nu), ca.SX.sym('p', m.np), ca.SX.sym('h')
    y, d = x, h / substeps
    for _ in range(substeps):
        k1 = m.f(y, u, p)
        k2 = m.f(y + d / 2 * k1, u, p)
        k3 = m.f(y + d / 2 * k2, u, p)
        k4 = m.f(y + d * k3, u, p)
        y = y + d / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function('rk4', [x, u, p, h], [y])


def fly(model, plan, law, p_true, period, p_est=None, lead=0.0):
    """Fly the plan with the TrackingController at ``period``; plant by RK4 (5 substeps)."""
    step = _rk4_step(5)
    c = make(model, plan, law)
    c.set_lead(lead)
    x = plan.x[0].copy()
    K = int(math.floor(plan.tf / period + 1e-9))
    xs, us = [x.copy()], []
    prev, t_prev = None, None
    p_est = p_true if p_est is None else p_est
    for k in range(K):
        t = T0 + k * period
        out = c.step(t, x, t, [p_est], t)
        assert out.mode == law
        check_limits(model, out, prev, t_prev)
        prev, t_prev = out.u, out.t
        us.append(out.u)
        x = np.array(step(x, out.u, p_true, period)).ravel()
        xs.append(x.copy())
    return np.arange(K + 1) * period, np.array(xs), np.array(us)


CL_CASES = [(2, MODE_FEEDBACK), (3, MODE_PREDICTED), (0, MODE_OPEN_LOOP)]


@pytest.mark.parametrize('case, law', CL_CASES)
@pytest.mark.parametrize('p_true', [0.0105, 0.0195])
def test_closed_loop_matches_simulate(model, case, law, p_true):
    """Tolerances.

    (a) Against simulate() with the controller's actuator model -- sample-and-hold
        at the controller period (20 simulate steps), saturation, rate limits --
        the states agree to 1e-6 (m, rad, m/s) and the controls to 1e-9: the only
        difference is RK4 at 4 ms vs 1 ms (observed ~1e-8).
    (b) Against simulate()'s continuous-time law (evaluated at every RK4 stage)
        with the same saturation and rate limits, i.e. the effect of sampling at
        50 Hz: within 0.5 m in position, 0.02 rad in chi/gamma and 0.25 m/s in V
        for the open-loop and predicted laws (observed <= 0.27 m, 0.008 rad,
        0.14 m/s for N = 30 and 100). Not asserted for case 2: its feedback (8)
        has no update constraints, and sampling it changes the flight by metres.
    """
    plan = get_plan(case)
    n = round(plan.tf / 1e-3)
    period = 20 * plan.tf / n                  # simulate's hold period for dt = 1e-3
    assert period == pytest.approx(DT, rel=1e-3)
    t, xs, us = fly(model, plan, law, p_true, period)
    idx = np.arange(len(t)) * 20
    zoh = simulate(plan, model, [p_true], law=law, dt=1e-3, lead=0.0,
                   actuators=Actuators(saturate=True, rate_limit=True, hold_period=period))
    assert np.allclose(zoh.t[idx], t, atol=1e-12)
    assert np.max(np.abs(xs - zoh.x[0, idx])) < 1e-6
    assert np.max(np.abs(us - zoh.u[0, idx[:-1]])) < 1e-9
    if case != 2:
        cont = simulate(plan, model, [p_true], law=law, dt=1e-3,
                        actuators=Actuators(saturate=True, rate_limit=True, hold_period=None))
        d = np.max(np.abs(xs - cont.x[0, idx]), axis=0)
        assert np.all(d[:3] < 0.5) and np.all(d[3:5] < 0.02) and d[5] < 0.25, d


def test_closed_loop_predicted_rejects_drag_error(model):
    """Case 3 with the true parameter beats open loop on the same plan at the worst cases."""
    plan = get_plan(3)
    for p_true in (0.0105, 0.0195):
        t, x_pred, _ = fly(model, plan, MODE_PREDICTED, p_true, DT)
        _, x_ol, _ = fly(model, plan, MODE_OPEN_LOOP, p_true, DT)
        ref = plan.state(t[-1])
        e_pred = abs(x_pred[-1, 0] - ref[0])
        e_ol = abs(x_ol[-1, 0] - ref[0])
        assert e_pred < 0.5 * e_ol, (p_true, e_pred, e_ol)


# ================================================== more watchdog paths
@pytest.mark.parametrize('stamp', [math.nan, 'x', math.inf])
def test_state_with_invalid_stamp_falls_back(model, plan2, stamp):
    c = make(model, plan2, MODE_FEEDBACK)
    t = T0 + 2.0
    out = c.step(t, plan2.state(2.0), stamp)
    assert out.mode == MODE_PREDICTED
    assert out.reasons[0] == ('state time stamp invalid: falling back to predicted '
                              'feedback (13)')


def test_estimate_with_invalid_stamp_is_invalid(model, plan3):
    c = make(model, plan3, MODE_PREDICTED)
    t = T0 + 2.0
    out = c.step(t, None, None, [0.012], math.nan)
    assert np.array_equal(out.p_used, plan3.p0)
    assert out.reasons == ('estimate invalid (non-finite or wrong size): using p0',)
    assert c.last_estimate is None


def test_confidence_weighting(model, plan3):
    """shrink: p = p0 + lambda (p_est - p0), lambda = s_P^2 / (s_P^2 + var), s_P^2 the
    variance of the uniform distribution on P (half width^2 / 3)."""
    c = make(model, plan3, MODE_PREDICTED, estimate_weighting='shrink')
    hw = (plan3.p_ub[0] - plan3.p_lb[0]) / 2
    prior = hw ** 2 / 3
    t = T0 + 3.0
    var = prior                                        # lambda = 1/2
    out = c.step(t, None, None, [0.018], t, [var])
    assert out.p_used[0] == pytest.approx(plan3.p0[0] + 0.5 * (0.018 - plan3.p0[0]), rel=1e-12)
    assert out.reasons == ('estimate weighted by its confidence (lambda < 0.99)',)
    for k in range(1, 4):                # a shrinking variance: lambda moves, the mode not
        out = c.step(t + k * DT / 4, None, None, [0.018], t + k * DT / 4, [var / (k + 1)])
        assert out.p_used[0] > plan3.p0[0] + 0.5 * (0.018 - plan3.p0[0])
        assert not out.mode_changed
    out = c.step(t + DT, None, None, [0.018], t + DT, [1e-12 * prior])   # converged
    assert out.p_used[0] == pytest.approx(0.018, rel=1e-9)
    assert out.reasons == ('update (13) with the parameter estimate',)
    # no confidence information (a variance missing, non-finite, negative or of the wrong
    # size): lambda = 0, p0, said in the mode
    no_var = ('estimate variance missing or invalid (non-finite, negative or wrong size): '
              'no confidence, using p0 for it')
    for k, v in enumerate([[-1.0], [math.nan], [math.inf], None, [1e-12, 1e-12], 'x']):
        tk = t + (2 + k / 10) * DT
        out = c.step(tk, None, None, [0.018], tk, v)
        assert np.array_equal(out.p_used, plan3.p0), v
        assert out.reasons == (no_var,), v
    out = c.step(t + 2.7 * DT, None, None, [0.018], t + 2.7 * DT, [1e-12 * prior])
    assert out.p_used[0] == pytest.approx(0.018, rel=1e-9)   # a valid one again: weighted
    # the value flown, as the re-plan of the flown loop asks for it (no change to c)
    assert c.flown_parameter([0.018], [var])[0] == pytest.approx(
        plan3.p0[0] + 0.5 * (0.018 - plan3.p0[0]), rel=1e-12)
    assert np.array_equal(c.flown_parameter([0.018], [-1.0]), plan3.p0)
    assert c.flown_parameter([1.0], [0.0])[0] == plan3.p_ub[0]             # clamped to P
    assert c.last_estimate[0] == 0.018
    with pytest.raises(ValueError, match='flown_parameter: estimate must be 1 finite'):
        c.flown_parameter([math.nan], [var])
    c.set_estimate_weighting('none')
    out = c.step(t + 3 * DT, None, None, [0.018], t + 3 * DT, [var])
    assert out.p_used[0] == 0.018
    with pytest.raises(ValueError, match="estimate_weighting: 'x'"):
        c.set_estimate_weighting('x')


@pytest.mark.parametrize('lead', [0.0, 0.01])
def test_non_finite_law_command_falls_back_to_the_nominal_control(model, lead):
    plan2 = get_plan(2)
    plan2.K = plan2.K * 1e10                             # finite gains ...
    c = make(model, plan2, MODE_FEEDBACK, lead=lead)
    t = T0 + 2.0
    with np.errstate(over='ignore', invalid='ignore'):
        out = c.step(t, np.full(model.nx, 1e300), t)     # ... and state; (8) overflows
    assert out.mode == MODE_FEEDBACK and out.valid
    assert out.reasons[-1] == 'law produced a non-finite command: nominal control used'
    # the nominal control the law itself takes: mid-hold with the sample-and-hold lead
    np.testing.assert_array_equal(out.u_law, plan2.control(2.0 + lead))
    assert np.all(np.isfinite(out.u))


def test_non_finite_hold_command_falls_back_to_the_trim(model, plan3):
    c = TrackingController(model, mode=MODE_PREDICTED)
    prepared = c.prepare_reference(plan3, T0)
    prepared.hold.K[:] = 1e10                            # finite gains ...
    c.install_reference(prepared)
    t = T0 + plan3.tf + 1.0
    x = plan3.x[-1].copy()
    x[prepared.hold.states[:2]] = [1e300, -1e300]        # ... and state; inf - inf
    with np.errstate(over='ignore', invalid='ignore'):
        out = c.step(t, x, t, [0.017], t)
    assert out.mode == MODE_HOLD and out.valid
    assert out.reasons[-1] == ('hold produced a non-finite command: holding the trim without '
                               'feedback')
    np.testing.assert_array_equal(out.u_law, prepared.hold.command(None, [0.017]))
    assert np.all(np.isfinite(out.u))


def test_reset_restarts_the_rate_limiter_and_forgets_the_estimate(model, plan2):
    c = make(model, plan2, MODE_FEEDBACK)
    t = T0 + 2.0
    c.step(t, plan2.state(2.0), t, [0.018], t)
    assert c.last_estimate is not None and c.last_output is not None
    c.reset()
    assert c.last_estimate is None and c.last_output is None
    x = plan2.state(2.0) + np.array([0, 100.0, 0, 0, 0, 0])
    out = c.step(t + DT, x, t + DT)
    assert not out.rate_limited.any() and out.mode_changed
    np.testing.assert_array_equal(out.u, np.clip(out.u_law, model.u_lb, model.u_ub))
    out = c.step(t + 2 * DT, None)                       # fallback on p0: no estimate kept
    assert np.array_equal(out.p_used, plan2.p0)


def test_settings_errors_name_the_field(model):
    c = TrackingController(model)
    with pytest.raises(ValueError, match=r'lead: must be a time in \[0, 1\] s'):
        c.set_lead(2.0)
    with pytest.raises(ValueError, match='estimate_timeout: must be a finite number'):
        c.set_timeouts(estimate_timeout=-1.0)
    with pytest.raises(ValueError, match='step: t must be a finite time'):
        c.step('now')


# ===================================== property: random ticks, every input path
def _plan_np3(plan, rng):
    """``plan`` with two more (synthetic) uncertain parameters, for the model of
    config/uav_climb_np3.yaml: (13) with a (3,) @ (3, nu) contraction."""
    import copy
    from pathlib import Path

    from robust_traj_ros.core.problem import load_problem
    m3 = load_problem(Path(__file__).resolve().parents[1] / 'config' / 'uav_climb_np3.yaml').model
    p = copy.deepcopy(plan)
    extra = rng.normal(size=p.S.shape[:2] + (2,)) * np.abs(p.S).max()
    p.S = np.concatenate([p.S, extra], axis=2)
    p.Sdot = np.concatenate([p.Sdot, np.gradient(extra, p.t, axis=0)], axis=2)
    if p.S_mid is not None:
        p.S_mid = 0.5 * (p.S[1:] + p.S[:-1])
        p.Sdot_mid = 0.5 * (p.Sdot[1:] + p.Sdot[:-1])
    p.parameter_names = list(m3.parameter_names)
    p.p0, p.p_lb, p.p_ub = m3.p0.copy(), m3.p_lb.copy(), m3.p_ub.copy()
    return m3, p


def _random_ticks(model, plan, seed, n):
    """Random times (before, inside, after the plan, held, backwards), states, estimates,
    stamps, variances (some NaN, wrong size, stale, future, out of P, exactly p0) and
    settings changes; every output checked for the controller's invariants."""
    rng = np.random.default_rng(seed)
    laws = [MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED]
    c = TrackingController(model, mode=str(rng.choice(laws)),
                           lead=float(rng.choice([0.0, 0.01])),
                           estimate_weighting=str(rng.choice(['none', 'shrink'])),
                           state_timeout=0.25, estimate_timeout=float(rng.choice([0.5, 2.0])))
    lo, hi = plan.p_lb, plan.p_ub
    t0 = 50.0
    t = t0 - 0.3
    prev, t_prev, prev_ms = None, None, None
    seen = set()
    for i in range(n):
        if i == 5 or rng.uniform() < 0.002 or t - t0 > plan.tf + 0.3:
            t0 = t + float(rng.uniform(-1, 1))
            c.set_reference(plan, t0)
        u = rng.uniform()
        if u < 0.003:
            c.reset()
            prev = t_prev = prev_ms = None
        elif u < 0.008:
            c.set_mode(str(rng.choice(laws)))
        elif u < 0.013:
            c.set_fixed_parameter(None if rng.uniform() < 0.5 else
                                  rng.uniform(model.p_lb, model.p_ub).tolist())
        elif u < 0.018:
            c.set_estimate_weighting(str(rng.choice(['none', 'shrink'])))
        elif u < 0.02:
            c.set_lead(float(rng.choice([0.0, 0.01, 0.5])))
        t += 0.02 if rng.uniform() < 0.9 else float(rng.choice([0.0, -0.05, 0.5, 3.0]))
        tau = min(max(t - t0, 0.0), plan.tf)
        x = plan.state(tau) + rng.normal(size=model.nx) * 0.05
        u = rng.uniform()
        if u < 0.03:
            x = None
        elif u < 0.05:
            x[2] = np.nan
        elif u < 0.06:
            x = x[:4]
        elif u < 0.08:
            x = x.tolist()
        x_stamp = {0: None, 1: t - 0.01, 2: t - 0.01, 3: t - 0.01, 4: t - 1.0, 5: t + 1.0,
                   6: math.nan, 7: 'x'}[int(rng.integers(8))]
        e = rng.uniform(lo, hi)
        u = rng.uniform()
        if u < 0.1:
            e = None
        elif u < 0.13:
            e = rng.uniform(2 * lo - hi, 2 * hi - lo)
        elif u < 0.15:
            e = np.full(model.np, np.nan)
        elif u < 0.16:
            e = e.tolist()
        elif u < 0.17:
            e = plan.p0.copy()
        elif u < 0.18:
            e = np.append(e, 1.0)
        e_stamp = {0: None, 1: t, 2: t, 3: t, 4: t - 0.3, 5: t - 5.0, 6: math.nan}[
            int(rng.integers(7))]
        u = rng.uniform()
        var = None if u < 0.3 else 10 ** rng.uniform(-12, -4, size=model.np)
        if 0.3 <= u < 0.33:
            var = -var
        out = c.step(t, x, x_stamp, e, e_stamp, var)
        if c.plan is None:
            assert not out.valid and out.u is None and out.mode == MODE_WAITING
            prev_ms = out.mode_string
            continue
        assert out.valid and out.mode in (MODE_OPEN_LOOP, MODE_FEEDBACK, MODE_PREDICTED,
                                          MODE_HOLD), out
        check_limits(model, out, prev, t_prev)
        assert np.all(np.isfinite(out.u_law))
        np.testing.assert_array_equal(out.saturated, (out.u_law < model.u_lb) |
                                      (out.u_law > model.u_ub))
        assert out.mode_changed == (out.mode_string != prev_ms)
        if out.mode == MODE_PREDICTED or (out.mode == MODE_HOLD and out.tau > 0):
            # (13) and the terminal hold's trim use the estimate, clamped to P
            assert np.all(out.p_used >= lo) and np.all(out.p_used <= hi)
        else:
            assert out.p_used is None
        if out.mode == MODE_FEEDBACK:      # only on a valid, fresh state
            xa = np.asarray(x, float)
            assert xa.shape == (model.nx,) and np.all(np.isfinite(xa))
            assert x_stamp is None or abs(t - x_stamp) <= 0.25
        np.testing.assert_array_equal(c.last_output, out.u)
        prev, t_prev, prev_ms = out.u, out.t, out.mode_string
        seen.add(out.mode)
    return seen


@pytest.mark.parametrize('case, method, np3', [(3, 'trapezoidal', False),
                                               (2, 'trapezoidal', False),
                                               (1, 'trapezoidal', False),
                                               (3, 'hermite-simpson', False),
                                               (3, 'trapezoidal', True)])
def test_random_ticks_keep_the_invariants(model, case, method, np3):
    plan = get_plan(case, method)
    m = model
    if np3:
        m, plan = _plan_np3(plan, np.random.default_rng(case))
    seen = set()
    for seed in range(3):
        seen |= _random_ticks(m, plan, seed, 1500)
    assert MODE_HOLD in seen and (MODE_OPEN_LOOP in seen if case == 1 else
                                  {MODE_FEEDBACK, MODE_PREDICTED} & seen)
