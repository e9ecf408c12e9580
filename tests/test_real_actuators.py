"""Robust gains that real actuators can fly (sampled, saturated, rate-limited loop).

Independent checks: a fine time grid for the update constraints, the fine-step
simulation and the ROS-free flown loop (VehicleSim + EKF + TrackingController)."""

import json
import math

import numpy as np
import pytest

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.control.tracking import TrackingController
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.evaluation.metrics import run_metrics
from robust_traj_ros.core.ocp.robust_ocp import Case, RobustOCP
from robust_traj_ros.core.sim.simulate import Actuators, deviation_from_plan, simulate


@pytest.fixture(scope='module')
def flown(problem, plans):
    """Plans with the flight options: case 2 with bounded updates, case 3."""
    st = problem.flight_ocp
    return {2: RobustOCP(problem.model, st, Case.CLOSED_LOOP).solve(plans[0]),
            3: RobustOCP(problem.model, st, Case.PREDICTED).solve(plans[0])}


def test_update_constraints_hold_between_nodes(problem, plans, flown):
    """(14),(15) with their rate limits hold on a fine grid of the flown update
    u + G(t) dp, G = K S interpolated linearly; the product K(t) S(t) of the separately
    interpolated factors would break the mu rate limit between nodes."""
    m = problem.model
    for plan in (plans[3], flown[3], flown[2]):
        t = np.linspace(0, plan.tf, 20001)
        for p in (m.p_lb, m.p_ub):
            up = plan.control(t) + plan.predicted_update(t, p)
            assert np.all(up >= m.u_lb - 1e-7) and np.all(up <= m.u_ub + 1e-7)
            rate = np.diff(up, axis=0) / np.diff(t)[:, None]
            assert np.all(rate <= m.rate_ub + 1e-6) and np.all(rate >= m.rate_lb - 1e-6), \
                np.max(rate - m.rate_ub, axis=0)
    # the naive product interpolation K(t) S(t) (dp) exceeds the mu rate limit
    plan = plans[3]
    t = np.linspace(0, plan.tf, 20001)
    naive = plan.control(t) + np.einsum('tij,tjk,k->ti', plan.gain(t), plan.sensitivity(t),
                                        m.p_lb - m.p0)
    excess = np.max(np.abs(np.diff(naive, axis=0) / np.diff(t)[:, None]) - m.rate_ub, axis=0)
    assert excess[1] > 0.05, excess


def test_flight_plan_options(problem, flown):
    m, st = problem.model, problem.flight_ocp
    for plan in flown.values():
        dK = np.abs(np.diff(plan.K, axis=0)) / np.diff(plan.t)[:, None, None]
        assert dK.max() <= st.gain_rate_limit + 1e-6            # gain-rate limit
        early = plan.t < st.update_delay
        assert np.all(plan.K[early] == 0.0)                     # no update before EKF convergence
        # the minimum-time climb that ends on a trim (flight.terminal_trim; the nominal
        # case 0 with it: 9.9129 s)
        assert plan.tf < 9.9129 * 1.001
        assert abs(plan.S[-1, 2, 0]) < 1.0                      # robust terminal altitude
    assert m is problem.model


def test_sample_and_hold_compensation_at_20_50_100_hz(problem, flown):
    """Holding each command for one period shifts the flown path by itself, even at the
    nominal CD0; taking the reference at the middle of the hold interval removes it."""
    m, plan = problem.model, flown[3]
    results = {}
    for hz in (20, 50, 100):
        act = Actuators(saturate=True, rate_limit=True, hold_period=1.0 / hz)
        d = {}
        for name, lead in (('naive', 0.0), ('mid-hold', None)):
            sim = simulate(plan, m, m.p0[None], actuators=act, lead=lead)
            d[name] = deviation_from_plan(plan, sim)['max'][0, 0]
        results[hz] = d
        assert d['mid-hold'] < 0.25 * d['naive'], (hz, d)
        assert d['mid-hold'] < 0.03, (hz, d)
    # the naive shift grows with the period (about V T / 2 in x)
    assert results[20]['naive'] > results[50]['naive'] > results[100]['naive']


def test_confidence_weighting_of_the_estimate(problem, plans):
    m, plan = problem.model, plans[3]
    c = TrackingController(m, estimate_weighting='shrink')
    c.set_reference(plan, 0.0)
    x = plan.x[0]
    wide = c.step(1.0, x, 1.0, [0.0195], 1.0, estimate_variance=[1e-3])   # sigma >> P
    assert abs(wide.p_used[0] - m.p0[0]) < 0.1 * (0.0195 - m.p0[0])
    assert any('confidence' in r for r in wide.reasons)
    sharp = c.step(1.02, x, 1.02, [0.0195], 1.02, estimate_variance=[1e-10])
    assert sharp.p_used[0] == pytest.approx(0.0195, rel=1e-4)
    with pytest.raises(ValueError, match='estimate_weighting'):
        c.set_estimate_weighting('median')


def test_controller_lead_matches_the_compensated_simulation(problem, flown):
    """TrackingController with lead = T/2 flies exactly what simulate() predicts."""
    m, plan = problem.model, flown[3]
    T = plan.tf / 444                       # 1 ms sim steps, 20 per hold period
    sim = simulate(plan, m, m.p_ub[None], dt=plan.tf / (444 * 20),
                   actuators=Actuators(True, True, T))
    c = TrackingController(m, lead=T / 2)
    c.set_reference(plan, 0.0)
    for k in range(0, 444, 37):
        out = c.step(k * T, sim.x[0, 20 * k], k * T, m.p_ub, k * T)
        assert np.allclose(out.u_law, sim.u_cmd[0, 20 * k], atol=1e-9)


def test_flown_loop_targets(problem, plans, flown):
    """The real-actuator targets with the EKF in the loop, 50 Hz, both ends of P, 3 seeds."""
    m = problem.model
    settings = LoopSettings.from_flight(problem.flight)
    article2 = plans[2]
    worst = {}
    for key, plan in (('1', plans[1]), ('2', flown[2]), ('3', flown[3]), ('2-article', article2)):
        devs, term = [], []
        for p in (m.p_lb, m.p_ub):
            for seed in (0, 1, 2):
                r = fly_loop(plan, m, p, settings, seed=seed)
                assert r.failure is None
                # no control ever outside its bounds or rate limits as commanded
                assert np.all(r.u >= m.u_lb - 1e-12) and np.all(r.u <= m.u_ub + 1e-12)
                rate = np.diff(r.u, axis=0) / r.hold_period
                assert np.all(rate <= m.rate_ub + 1e-9) and np.all(rate >= m.rate_lb - 1e-9)
                inside = r.t <= plan.tf + 1e-9     # after tf the plan's x is frozen
                devs.append(np.max(np.abs(r.x[inside, 0] - plan.state(r.t[inside])[:, 0])))
                kf = int(np.flatnonzero(inside)[-1])
                term.append((abs(r.x[kf, 2] - 100.0), abs(r.x[kf, 5] - 17.0)))
        worst[key] = (max(devs), np.max(term, axis=0))
    assert worst['3'][0] <= 0.3, worst                       # case 3: <= 0.3 m
    assert worst['3'][1][0] < 1.0 and worst['3'][1][1] < 0.5  # terminal h, V within tolerance
    assert worst['2'][0] < worst['1'][0], worst               # bounded case 2 beats case 1
    assert worst['2'][0] < 1.0                                # and does not diverge
    # the article's unconstrained case 2 loses the aircraft under real actuators
    assert worst['2-article'][0] > 5.0, worst


def test_stress_command_json(capfd):
    """The command in this process (its solves reuse the session's built NLPs); stdout holds
    exactly the JSON object."""
    from robust_traj_ros.apps import cli
    rc = cli.main(['stress', '--seeds', '0', '1', '--json'])
    r = capfd.readouterr()
    assert rc == 0, r.err
    out = json.loads(r.out)
    for key in ('0', '1', '2', '3'):
        c = out['cases'][key]
        for field in ('x_dev_max_m', 'x_dev_final_m', 'h_dev_max_m', 'diverged',
                      'estimate_error_pct'):
            assert field in c
        assert c['control_bound_excess'] <= 1e-12 and c['control_rate_excess'] <= 1e-9
    assert out['cases']['3']['x_dev_max_m'] <= 0.3
    assert out['cases']['3']['estimate_error_pct'] < 5.0
    assert out['cases']['2']['diverged'] is False and out['cases']['2-article']['diverged'] is True
    assert out['cases']['0']['estimate_error_pct'] is None
    assert math.isfinite(out['cases']['1']['x_dev_max_m'])


def test_estimate_driven_replan_of_the_remaining_flight(problem, flown):
    """Once the EKF has converged, the rest of the flight is re-solved from the predicted
    state with the estimate as p0 and P shrunk to +-3 sigma; the new plan continues from
    the applied control, flies within bounds and rate limits and meets the targets."""
    m, plan = problem.model, flown[3]
    settings = LoopSettings.from_flight(problem.flight, replan=True)
    for p in (m.p_lb, m.p_ub):
        r = fly_loop(plan, m, p, settings, seed=0, ocp_settings=problem.flight_ocp)
        assert len(r.replan_events) == 1 and r.replan_events[0]['status'] == 'Solve_Succeeded'
        t_go, new = r.segments[1]
        assert 1.5 < t_go < plan.tf - 1.0
        assert new.p_lb[0] >= m.p_lb[0] and new.p_ub[0] <= m.p_ub[0]     # P shrunk inside P
        assert abs(new.p0[0] - p[0]) < 0.05 * p[0]                        # p0 := the estimate
        k = int(round(t_go / r.hold_period))
        assert np.abs(new.x[0] - r.x[k])[[0, 1, 2]].max() < 0.3           # starts where it is
        assert r.replan_events[0]['initial_control_fixed']                # no control jump
        assert np.allclose(new.u[0], r.u[k], atol=0.02)
        rate = np.diff(r.u, axis=0) / r.hold_period
        assert np.all(rate <= m.rate_ub + 1e-9) and np.all(rate >= m.rate_lb - 1e-9)
        sel = r.t <= r.t_end + 1e-9
        # tracks the active plan (observed 0.45 and 0.34 m; 0.88 m at p_ub when the applied
        # control could not be continued and the rate limiter absorbed the jump)
        assert np.max(np.abs(r.x - r.reference_state())[sel, 0]) < 1.0
        kf = int(np.argmin(np.abs(r.t - r.t_end)))
        assert abs(r.x[kf, 2] - 100.0) < 1.0 and abs(r.x[kf, 5] - 17.0) < 0.5
        # the re-plan is the minimum-time climb for the estimated drag: lower drag, sooner
        assert (r.t_end < plan.tf) == (p[0] < m.p0[0])


def test_the_loop_gives_the_replan_its_margin(problem, flown):
    """LoopSettings.replan_margin reaches the zero-order solve of the flown re-plan (its
    event records the solve's margin), and is refused outside [0, 0.1]."""
    m, plan = problem.model, flown[3]
    settings = LoopSettings.from_flight(problem.flight, replan=True, replan_margin=5e-5)
    r = fly_loop(plan, m, m.p_ub, settings, seed=0, ocp_settings=problem.flight_ocp)
    (ev,) = r.replan_events
    assert ev['method'] == 'zero_order' and ev['zero_order']['margin'] == 5e-5
    assert ev['zero_order']['violation'] <= 1e-6
    with pytest.raises(ConfigError, match=r'replan_margin: 0.2 is outside the allowed '
                                          r'range \[0.0, 0.1\]'):
        LoopSettings(replan=True, replan_margin=0.2)


def test_replan_continues_from_the_applied_control_next_to_a_state_bound(problem, flown):
    """0.1 s after the estimate converges the re-plan starts at t = 4.1 s, where the flown
    climb rides V = 20 m/s and gamma = 30 deg and the aircraft is just inside both. Held at
    the applied control, the rate-limited controls cannot keep the next nodes inside, so
    the re-plan widens the bounds of its first second (replan_remaining): it continues
    without a control jump, keeps Table 2's bounds after that second, and is tracked.
    Without the widening the continuation is infeasible, and the free-control fallback
    flies 5.5 m off its plan."""
    m, plan = problem.model, flown[3]
    settings = LoopSettings.from_flight(problem.flight, replan=True, replan_latency=0.1)
    r = fly_loop(plan, m, m.p_ub, settings, seed=0, ocp_settings=problem.flight_ocp)
    (ev,) = r.replan_events
    assert ev['status'] == 'Solve_Succeeded' and ev['initial_control_fixed']
    widened = ev['state_bounds_widened']
    assert widened['until_s'] == 1.0
    margin = np.array(widened['margin'])
    assert margin[m.state_names.index('V')] == pytest.approx(1.0)       # 5 % of 20 m/s
    t_go, new = r.segments[1]
    assert t_go == pytest.approx(4.1, abs=1e-9)
    k = int(round(t_go / r.hold_period))
    assert np.allclose(new.u[0], r.u[k], atol=0.02)                    # no control jump
    late = np.arange(new.N + 1) > widened['nodes']
    assert np.all(new.x[late] <= m.x_ub + 1e-6) and np.all(new.x[late] >= m.x_lb - 1e-6)
    assert np.all(new.x[~late] <= m.x_ub + margin + 1e-6)
    rate = np.diff(r.u, axis=0) / r.hold_period
    assert np.all(rate <= m.rate_ub + 1e-9) and np.all(rate >= m.rate_lb - 1e-9)
    sel = r.t <= r.t_end + 1e-9
    assert np.max(np.abs(r.x - r.reference_state())[sel, 0]) < 1.0   # observed 0.39 m
    kf = int(np.argmin(np.abs(r.t - r.t_end)))
    assert abs(r.x[kf, 2] - 100.0) < 1.0 and abs(r.x[kf, 5] - 17.0) < 0.5


def test_the_final_state_is_the_last_sample_of_the_plan(problem, flown):
    """The final state of a flight that goes on past tf (FlightResult.final_index, used by
    run_metrics, the campaign rows and the JSBSim table) is the last sample at or before
    tf, not the nearest one: that can lie after tf, where the aircraft has moved on by one
    hold period while the plan stays at x(tf)."""
    m, plan = problem.model, flown[3]
    r = fly_loop(plan, m, m.p_ub, LoopSettings.from_flight(problem.flight, extra_time=1.0),
                 seed=0)
    kf = r.final_index
    assert r.t[kf] <= plan.tf < r.t[kf + 1]
    dev = r.x[:, 0] - r.reference_state()[:, 0]
    met = run_metrics(plan, problem, r)
    assert met['x_dev_final_m'] == pytest.approx(abs(dev[kf]))
    assert met['x_dev_max_m'] >= met['x_dev_final_m']


def test_the_loop_default_is_the_problem_files(problem):
    """One default: ``LoopSettings()`` flies what a problem file's ``flight`` section flies
    when it sets nothing, and the campaign's loop the same (LoopSettings() shrank the
    estimate by its confidence while flight.estimate_weighting defaults to none)."""
    from robust_traj_ros.campaign.spec import LoopSpec
    from robust_traj_ros.core.problem import FlightSettings
    assert LoopSettings() == LoopSettings.from_flight(FlightSettings())
    assert LoopSettings().estimate_weighting == FlightSettings().estimate_weighting == 'none'
    assert LoopSettings() == LoopSettings.from_flight(problem.flight)    # the shipped file
    assert LoopSpec().loop_settings() == LoopSettings(physics_dt=LoopSpec().physics_dt)


def test_every_control_period_is_whole_physics_steps(problem, flown):
    """The flown loop's RK4 step divides the control period: 2 ms at 50 Hz, 1/600 s at
    200 Hz, 1 ms at 1 kHz; an explicit step that does not divide it is refused. (With a
    fixed 2 ms, 200 Hz periods were flown as 4 ms and 1 kHz ones as none: the aircraft did
    not move.) Flown at 50, 200 and 1000 Hz the case-3 climb ends alike."""
    assert LoopSettings().physics_step == 0.002
    assert LoopSettings(rate_hz=200).physics_step == pytest.approx(1 / 600, rel=1e-15)
    assert LoopSettings(rate_hz=1000).physics_step == pytest.approx(1e-3, rel=1e-15)
    assert LoopSettings(rate_hz=200, physics_dt=0.001).physics_step == 0.001
    with pytest.raises(ConfigError, match=r'physics_dt: the control period 1/rate_hz = '
                                          r'0.005 s is not a whole number of steps of 0.002'):
        LoopSettings(rate_hz=200, physics_dt=0.002)
    m, plan = problem.model, flown[3]
    final = {}
    for rate in (50, 200, 1000):
        r = fly_loop(plan, m, m.p0, LoopSettings(rate_hz=rate, estimator=False, noise_std={}),
                     seed=0)
        final[rate] = r.x[r.final_index]
    for rate in (200, 1000):
        assert np.abs(final[rate] - final[50])[:3].max() < 0.5, final


def test_the_flown_loop_feeds_the_cd0_estimate_to_a_model_of_three_parameters(flown):
    """np = 3 (m, Tmax, CD0; the synthetic plan of test_tracking): the law gets the EKF's
    CD0 with m and Tmax at p0. (The loop passed the EKF's one value for three, the
    controller refused it as the wrong size, and case 3 flew on p0: open loop.)"""
    from test_tracking import _plan_np3
    m3, plan = _plan_np3(flown[3], np.random.default_rng(0))
    p_true = m3.p0.copy()
    p_true[2] = m3.p_ub[2]
    r = fly_loop(plan, m3, p_true, LoopSettings(), seed=0)
    used = r.p_est[np.isfinite(r.p_est).all(axis=1)]
    assert np.all(used[:, :2] == m3.p0[:2])
    assert np.abs(used[:, 2] - m3.p0[2]).max() > 0.1 * (m3.p_ub[2] - m3.p0[2])
