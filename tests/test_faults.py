"""Fault injection into the flown loop, each fault with its expected behaviour asserted.

ROS-free part: :func:`robust_traj_ros.core.evaluation.faults.fly_faulted` (the loop of
core/evaluation/flight.py: VehicleSim + DragEstimator + TrackingController, seeded noise
sigma_h = sigma_V = 0.05, 50 Hz, simulated time) with fault hooks between the sensors
and the controller. Plans: the shipped problem's flight formulation on N = 40 (case 2
for the feedback law, case 3 for the predicted law). At every tick: the applied command
is finite, within its bounds and within the rate limits against the previous command
(the only exception is the first tick of a restarted controller; its jump is bounded
separately). Measured outcome: max |x - x_plan(t)| over [0, tf] and the terminal error
at tf.

ROS part (lockstep bringup, simulated time, each body in a SIGKILL-guarded subprocess
via tests/ros_harness.py): the state topic dropped for 1 s in feedback mode, and the
controller node destroyed and re-created mid-flight (transient-local reference).

Numbers measured when written (CD0 = 0.0195 / 0.0105), see docs/reliability.md.
"""

import functools

import numpy as np
import pytest

from robust_traj_ros.core.evaluation.faults import Fault, fly_faulted, standard_campaign
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, SolveError
from robust_traj_ros.core.problem import load_problem

CD0_HI, CD0_LO = 0.0195, 0.0105
RATE_TOL, BOUND_TOL = 1e-9, 1e-12


@functools.cache
def _setup():
    pb = load_problem()
    # N = 40: on N = 30 the trim-ending climb of the flight formulation lands in another
    # local optimum (a weave to the right, y(tf) = 20 m) than on the finer grids (60 m)
    ocp = pb.flight_ocp.with_(nodes=40)
    fb = RobustOCP(pb.model, ocp, 2).solve()
    pr = RobustOCP(pb.model, ocp, 3).solve()
    return pb, ocp, fb, pr


@pytest.fixture(scope='module')
def setup():
    return _setup()


def _fly(setup, plan, faults, cd0=CD0_HI, **kw):
    pb = setup[0]
    return fly_faulted(plan, pb.model, [cd0], faults, LoopSettings.from_flight(pb.flight), **kw)


def _invariants(r):
    assert r.failure is None
    assert r.nonfinite == 0
    assert r.bound_excess <= BOUND_TOL
    assert r.rate_excess <= RATE_TOL, f'rate limit broken at t = {r.rate_excess_at}'
    assert np.all(np.isfinite(r.x))


def _mode_at(r, t):
    k = int(np.argmin(np.abs(r.t - t)))
    return r.reasons[k]


@pytest.fixture(scope='module')
def baselines(setup):
    _, _, fb, pr = setup
    return {'fb': _fly(setup, fb, []), 'pr': _fly(setup, pr, [])}


def test_baselines(setup, baselines):
    for r in baselines.values():
        _invariants(r)
    # measured 1.01 m (feedback, N = 30, noisy h and V) and 0.22 m (predicted)
    assert baselines['fb'].x_dev_max < 1.5
    assert baselines['pr'].x_dev_max < 0.4
    assert baselines['fb'].mode_names()[0] == 'feedback'


def test_without_faults_it_is_fly_loop(setup, baselines):
    """One loop: with no fault (and timeouts that never trigger) the faulted flight is
    fly_loop's, tick for tick."""
    pb, _, fb, pr = setup
    st = LoopSettings.from_flight(pb.flight, extra_time=0.5)    # fly_faulted's default
    for key, plan in (('fb', fb), ('pr', pr)):
        a = fly_loop(plan, pb.model, [CD0_HI], st)
        b = baselines[key]
        assert np.array_equal(a.t, b.t) and np.array_equal(a.x, b.x)
        assert np.array_equal(a.u, b.u)


@pytest.mark.parametrize('duration', [0.2, 1.0, 5.0])
def test_state_dropped(setup, baselines, duration):
    """Below state_timeout (0.25 s) feedback continues on the last state; above it the
    controller falls back to predicted (13), reports it, and returns to feedback."""
    r = _fly(setup, setup[2], [Fault('state_drop', 2.0, duration)])
    _invariants(r)
    names = r.mode_names()
    if duration < 0.25:
        assert 'predicted' not in names
    else:
        assert names[:3] == ['feedback', 'predicted', 'feedback']
        t_fb = r.modes[1][0]
        # last state stamped 1.98 s: stale once older than 0.25 s, at the next tick
        assert 1.98 + 0.25 < t_fb <= 1.98 + 0.25 + 0.02 + 1e-9
        assert 'state stale' in r.modes[1][1]
        assert _mode_at(r, 2.0 + duration + 0.04).startswith('feedback')
    # measured 1.01 / 1.01 / 0.27 m against 1.01 m without the fault
    assert r.x_dev_max < baselines['fb'].x_dev_max + 0.1


def test_state_delayed_duplicated_reordered_frozen(setup, baselines):
    fb = setup[2]
    base = baselines['fb']
    r = _fly(setup, fb, [Fault('state_delay', 0.0, 1e9, 0.1)])
    _invariants(r)
    assert 'predicted' not in r.mode_names()          # 0.1 s < state_timeout: no fallback
    assert r.x_dev_max < 3.0                           # measured 1.35 m: degraded, bounded
    r = _fly(setup, fb, [Fault('state_duplicate', 0.0, 1e9)])
    _invariants(r)
    assert np.array_equal(r.u, base.u)                 # duplicates change nothing
    r = _fly(setup, fb, [Fault('state_reorder', 0.0, 1e9)])
    _invariants(r)
    assert r.x_dev_max < 1.5                           # measured 0.24 m
    r = _fly(setup, fb, [Fault('state_freeze', 2.0, 1.0)])
    _invariants(r)
    assert r.mode_names()[:3] == ['feedback', 'predicted', 'feedback']
    assert 'state stale' in r.modes[1][1]
    assert r.x_dev_max < base.x_dev_max + 0.1


def test_estimate_faults(setup, baselines):
    pr = setup[3]
    r = _fly(setup, pr, [Fault('estimate_drop', 2.0, 3.0)])
    _invariants(r)
    assert 'estimate stale' in _mode_at(r, 4.5)           # after estimate_timeout = 2 s
    assert 'stale' not in _mode_at(r, 5.5)                # recovered
    r = _fly(setup, pr, [Fault('estimate_nan', 3.0, 1.0)])
    _invariants(r)
    assert 'estimate invalid' in _mode_at(r, 3.5) and 'keeping the last valid' in \
        _mode_at(r, 3.5)
    assert 'invalid' not in _mode_at(r, 4.5)
    assert r.x_dev_max < baselines['pr'].x_dev_max + 0.05
    # far outside P: clamped to P (measured: harmless at CD0 = p_ub, 4.7 m at p_lb,
    # where the clamped value is the wrong end of P for 1 s)
    for cd0, limit in ((CD0_HI, baselines['pr'].x_dev_max + 0.05), (CD0_LO, 6.0)):
        r = _fly(setup, pr, [Fault('estimate_far', 3.0, 1.0, 10.0)], cd0=cd0)
        _invariants(r)
        assert 'clamped to P' in _mode_at(r, 3.5)
        assert r.x_dev_max < limit


@pytest.mark.parametrize('bias,limit', [(-0.05, 0.8), (-0.20, 3.0)])
def test_estimate_biased(setup, baselines, bias, limit):
    """A biased estimate is not detectable by the controller: the outcome degrades with the
    bias (measured at CD0 = 0.0195: 0.54 m at -5 %, 2.28 m at -20 %; the README's
    imperfect-estimate figure is 0.5 m for 5 % of the nominal)."""
    r = _fly(setup, setup[3], [Fault('estimate_bias', 0.0, 1e9, bias)])
    _invariants(r)
    assert r.x_dev_max < limit
    assert r.x_dev_max > baselines['pr'].x_dev_max


def test_reference_faults(setup, baselines):
    pb, ocp, fb, pr = setup
    base = baselines['pr']
    # missing at start: no command while waiting, then late join
    r = _fly(setup, pr, [Fault('reference_missing', 0.0, 0.5)])
    _invariants(r)
    assert r.mode_names()[:2] == ['waiting_for_reference', 'predicted']
    assert not r.valid[r.t < 0.5 - 1e-9].any() and r.valid[r.t >= 0.5 - 1e-9].all()
    assert r.x_dev_max < 2.0                           # measured 1.33 m
    # truncated and mismatched: rejected, the flight identical to the unfaulted one
    for kind in ('reference_truncate', 'reference_mismatch'):
        r = _fly(setup, pr, [Fault(kind, 4.0)])
        _invariants(r)
        assert len(r.rejected) == 1
        assert np.array_equal(r.u, base.u)
    # replaced mid-flight by another solve (N = 50): accepted, limits hold at the switch
    repl = RobustOCP(pb.model, ocp.with_(nodes=50), 3).solve()
    r = _fly(setup, pr, [Fault('reference_replace', 4.0, replacement=repl)])
    _invariants(r)
    assert not r.rejected and r.x_dev_max < 0.5        # measured 0.16 m


def test_infeasible_replan_keeps_last_good_plan(setup, baselines):
    pb, ocp, _, pr = setup
    bad = ocp.with_(tf_upper=3.0, tf_guess=2.0, solver=dict(ocp.solver, max_iter=30))
    calls = []

    def solve():
        calls.append(1)
        return RobustOCP(pb.model, bad, 3).solve()

    with pytest.raises(SolveError):
        solve()
    r = _fly(setup, pr, [Fault('replan_infeasible', 4.0, solve=solve)])
    _invariants(r)
    assert len(calls) == 2 and len(r.rejected) == 1
    assert np.array_equal(r.u, baselines['pr'].u)


@pytest.mark.parametrize('law', ['pr', 'fb'])
def test_controller_restart_late_join(setup, baselines, law):
    """A new TrackingController given the same reference recovers. Its first tick has no
    estimate yet (volatile topic) and is only saturated, not rate-limited (it does not know
    the last applied command). Measured at CD0 = 0.0195, restart at 4 s: predicted: C_L
    jumps 0.035 in one tick (limit 0.1/s x 0.02 s = 0.002), x dev 0.22 -> 0.80 m;
    feedback: jump 0.011 rad in mu (= its rate limit x T), x dev unchanged."""
    plan = setup[3] if law == 'pr' else setup[2]
    r = _fly(setup, plan, [Fault('controller_restart', 4.0)])
    _invariants(r)                      # every tick but the restart tick
    assert r.restart_jump is not None
    assert np.all(r.restart_jump < [0.05, 0.05, 0.02])
    assert r.x_dev_max < max(1.0, baselines[law].x_dev_max + 0.1)
    assert r.mode_names()[-2] in ('predicted', 'feedback')


def test_controller_restart_respects_rate_limit(setup):
    """A restarted controller gets the latched estimate (transient local) with the latched
    reference, so its first command continues the old one within one rate-limit step."""
    pb = setup[0]
    r = _fly(setup, setup[3], [Fault('controller_restart', 4.0)])
    T = 0.02
    assert np.all(r.restart_jump <= np.maximum(pb.model.rate_ub, -pb.model.rate_lb) * T + 1e-9)


def test_campaign_table_runs(setup):
    """The whole table of docs/reliability.md at CD0 = 0.0195 keeps the invariants."""
    _, _, fb, pr = setup
    for name, plan, faults in standard_campaign(fb, pr, bias_sign=-1.0):
        _invariants(_fly(setup, plan, faults))


# ====================================================================== ROS
def body_ros_state_drop(drop_start=3.0, drop_len=1.0):
    """Feedback flight (case 2) in the lockstep bringup; the sim's state publisher drops
    every message in [drop_start, drop_start + drop_len) of plan time."""
    from robust_traj_ros.apps.bringup import Bringup
    with Bringup(case=2, mode='feedback', true_parameters={'CD0': CD0_HI},
                 planner_params={'nodes': 30}) as b:
        b.wait_for_plan()
        pub = b.sim._state_pub
        real = pub.publish
        dropped = []

        def publish(msg):
            tau = b.sim.vehicle.t - b.start_time
            if drop_start <= tau < drop_start + drop_len:
                dropped.append(tau)
                return
            real(msg)

        pub.publish = publish
        b.fly()
        s = b.summary()
        u = np.array([u for _, u in b.log.controls])
        tc = np.array([t for t, _ in b.log.controls])
        m = b.model
        du = np.diff(u, axis=0)
        dt = np.diff(tc)[:, None]
        rate_exc = float(np.max(np.maximum(du - m.rate_ub * dt, m.rate_lb * dt - du)))
        bound_exc = float(np.max(np.maximum(u - m.u_ub, m.u_lb - u)))
        modes = [(t - b.start_time, s_) for t, s_ in b.log.modes]
    return {'x_dev': s['x_dev_max_m'], 'modes': modes, 'dropped': len(dropped),
            'rate_exc': rate_exc, 'bound_exc': bound_exc, 'finite': bool(np.isfinite(u).all()),
            'n_controls': len(u)}


def body_ros_controller_restart(restart_at=4.0, down_ticks=0):
    """Case 3 flight; at plan time ``restart_at`` the controller node is destroyed and a new
    one created in the same context; it must get the transient-local reference again."""
    from rclpy.parameter import Parameter

    from robust_traj_ros.apps.bringup import Bringup, BringupError
    from robust_traj_ros.nodes.controller import ControllerNode
    from robust_traj_ros.nodes.runner import autostart
    with Bringup(case=3, true_parameters={'CD0': CD0_HI}, planner_params={'nodes': 30}) as b:
        b.wait_for_plan()
        plan0, t0 = b.controller.core.plan, b.controller.core.t0
        end = b.start_time + plan0.tf + 1.0
        v = b.sim.vehicle
        b.log.t.append(v.t)
        b.log.x_true.append(v.x.copy())
        b.log.u_applied.append(b.sim.u_cmd.copy())
        while v.t < b.start_time + restart_at - 1e-9:
            b.step()
        n_before = len(b.log.controls)
        old = b.controller
        b.executor.remove_node(old)
        b.nodes.remove(old)
        old.destroy_node()
        for _ in range(down_ticks):
            b.step()
        new = ControllerNode(context=b.context, lockstep=True, parameter_overrides=[
            Parameter('use_sim_time', value=True), Parameter('mode', value='predicted'),
            Parameter('rate_hz', value=int(round(1 / b.period)))])
        b._add(new)
        autostart(new, True, BringupError)      # configure + activate, as the bringup does
        b.controller = new
        got = b.spin_wall(30.0, lambda: new.core.plan is not None)
        while v.t < end - 1e-9:
            b.step()
        s = b.summary()
        u = np.array([u for _, u in b.log.controls])
        bound_exc = float(np.max(np.maximum(u - b.model.u_ub, b.model.u_lb - u)))
        tc = np.array([t for t, _ in b.log.controls])
        jump = np.abs(u[n_before] - u[n_before - 1]).tolist() if len(u) > n_before else None
        gap = float(tc[n_before] - tc[n_before - 1]) if len(u) > n_before else None
        modes = [(t - b.start_time, s_) for t, s_ in b.log.modes]
    return {'jump': jump, 'gap': gap, 'modes': modes, 'got_reference': bool(got),
            'same_t0': new.core.t0 == t0,
            'same_tf': new.core.plan.tf == plan0.tf if got else False,
            'x_dev': s['x_dev_max_m'], 'references': new.references,
            'ticks': new.ticks, 'bound_exc': bound_exc, 'finite': bool(np.isfinite(u).all())}


@pytest.mark.ros
def test_ros_state_drop_feedback_falls_back_and_recovers():
    pytest.importorskip('rclpy')
    from ros_harness import run_ros
    r = run_ros('test_faults:body_ros_state_drop', {}, timeout=240)
    assert r['dropped'] >= 45                          # 1 s at 50 Hz
    names = [m.split(':')[0] for _, m in r['modes']]
    i = names.index('predicted')
    t_pred = r['modes'][i][0]
    assert 3.0 + 0.25 - 1e-6 <= t_pred <= 3.0 + 0.25 + 0.05
    assert 'state stale' in r['modes'][i][1]
    assert names[i + 1] == 'feedback' and r['modes'][i + 1][0] <= 4.0 + 0.05
    assert r['finite'] and r['bound_exc'] <= BOUND_TOL and r['rate_exc'] <= 1e-9
    assert r['x_dev'] < 1.5


@pytest.mark.ros
def test_ros_controller_recreated_gets_reference_again():
    pytest.importorskip('rclpy')
    from ros_harness import run_ros
    r = run_ros('test_faults:body_ros_controller_restart', {}, timeout=240)
    assert r['got_reference'] and r['same_t0'] and r['same_tf'] and r['references'] == 1
    assert r['finite'] and r['bound_exc'] <= BOUND_TOL
    # measured 0.78 m against 0.21 m without the restart: the first tick of the new node
    # runs on p0 (no estimate yet) and is not rate-limited (C_L jump 0.035, see
    # test_controller_restart_respects_rate_limit)
    assert r['x_dev'] < 1.0
