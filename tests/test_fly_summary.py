"""What ``robust-traj fly`` prints is what its flight log holds: the summary
(:func:`robust_traj_ros.apps.bringup.summarize`, :func:`robust_traj_ros.apps.fly.hold_summary`,
:func:`robust_traj_ros.apps.fly.format_summary`) of a flight log written here, whose every
number is known, and the estimate figure of it."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
from plan_cache import get_plan

pytest.importorskip('rclpy')

from robust_traj_ros.apps import fly, plots  # noqa: E402
from robust_traj_ros.apps.bringup import FlightLog, summarize  # noqa: E402
from robust_traj_ros.core.estimation.drag_estimator import estimator_config  # noqa: E402
from robust_traj_ros.core.sim.vehicle import VehicleSim  # noqa: E402

START, PERIOD = 1.02, 0.02


def flight(problem, hold_time=5.0, commands=None, failure_t=None, cd0_estimate=None,
           hold_at='first'):
    """A fake finished Bringup: the plan flown exactly (tau in plan time), every period
    until the first control instant at or after tf + ``hold_time``; ``commands(tau, u)``
    changes what the controller sent (the simulator applies it saturated); ``failure_t``
    (plan time): the vehicle stopped then, its state frozen; ``hold_at``: the plan time the
    controller reports mode hold at (default: the first control instant after tf, as the
    controller; None: never)."""
    m = problem.model
    plan = get_plan(3)
    n = int(np.ceil((plan.tf + hold_time) / PERIOD - 1e-9))
    log = FlightLog()
    x_last = None
    for k in range(n + 1):
        tau = k * PERIOD
        # after tf on along the plan's final derivative (the state moves on)
        x = plan.state(min(tau, plan.tf)) + plan.xdot[-1] * max(tau - plan.tf, 0.0)
        if failure_t is not None and tau >= failure_t - 1e-9:
            x = x_last if x_last is not None else x   # frozen at the last good state
        x_last = x
        u = plan.control(min(tau, plan.tf))
        if commands is not None:
            u = commands(tau, u)
        log.t.append(START + tau)
        log.x_true.append(np.array(x))
        log.u_applied.append(np.clip(u, m.u_lb, m.u_ub))
        log.controls.append((START + tau, np.array(u)))
        log.estimates.append((START + tau, [cd0_estimate or m.p0[0]], [1e-8]))
    log.modes.append((START - PERIOD, 'waiting_for_reference: no reference received'))
    log.modes.append((START, 'predicted: update (13) with the parameter estimate'))
    if hold_at == 'first':
        hold_at = next(k * PERIOD for k in range(n + 1) if k * PERIOD > plan.tf)
    if hold_at is not None:
        log.modes.append((START + hold_at, 'hold: plan finished (test)'))
    vehicle = SimpleNamespace(failure_t=None, failure_reason=None)
    if failure_t is not None:
        vehicle.failure_t, vehicle.failure_reason = START + failure_t, 'airspeed too low'
    return SimpleNamespace(
        model=m, plan=plan, planner_plan=None, log=log, start_time=START, period=PERIOD,
        case=3, mode='predicted', true_parameters={'CD0': 0.0195},
        estimator=SimpleNamespace(config=estimator_config(m),
                                  estimator=SimpleNamespace(stats={'updates': 10})),
        planner=SimpleNamespace(get_fully_qualified_name=lambda: '/planner'),
        sim=SimpleNamespace(vehicle=vehicle), domain_id=0, foreign_nodes=[],
        wall_solve_s=0.0, wall_flight_s=0.0)


def full_summary(b):
    s = summarize(b)
    s['hold'] = fly.hold_summary(b)
    return s


def test_a_flight_flown_as_planned_reads_as_such(problem):
    b = flight(problem)
    s = full_summary(b)
    assert s['x_dev_max_m'] < 1e-9
    assert s['final_error'] == pytest.approx(      # flown - target (samples 20 ms apart)
        {st.name: b.plan.x[-1, i] - st.final for i, st in enumerate(problem.model.states)
         if st.final is not None}, abs=1e-3)
    assert s['controls_within_bounds'] and s['controls_max_bound_excess'] == 0.0
    assert s['sim_failure'] is None and s['sim_failure_t'] is None
    # the hold from its first command (the first control instant after tf) to the end
    first_hold = np.ceil(b.plan.tf / PERIOD) * PERIOD
    assert s['hold']['duration_s'] == pytest.approx(5.0)       # (not from tf: 5.01 s)
    assert s['hold']['start_s'] == pytest.approx(first_hold) and first_hold > b.plan.tf
    assert s['cd0_estimate_clamped'] is False
    text = fly.format_summary(s)
    assert 'FAILED' not in text and 'clamp' not in text
    assert b.plan.tf + 5.0 <= s['flight_time_s'] < b.plan.tf + 5.0 + PERIOD
    assert text.splitlines()[0].endswith(f", flown {s['flight_time_s']:.2f} s; plan solved")


def test_the_bounds_are_those_of_the_commands_sent(problem):
    """A command above C_L's upper bound: the simulator applies it saturated, so the
    applied controls are within the bounds whatever is sent; the check is on what the
    controller sent."""
    def over(tau, u):
        return u + np.array([1.0, 0.0, 0.0]) if abs(tau - 2.0) < 1e-9 else u
    b = flight(problem, commands=over)
    s = summarize(b)
    excess = float(b.plan.control(2.0)[0]) + 1.0 - problem.model.u_ub[0]
    assert excess > 0.1
    assert not s['controls_within_bounds']
    assert s['controls_max_bound_excess'] == pytest.approx(excess)
    assert 'controls within bounds: False' in fly.format_summary(s)


def test_the_rate_excess_is_per_control_as_a_fraction_of_its_limit(problem):
    """A step of the commands at plan time 6 s (C_L + 0.004, mu + 0.02 rad, held after):
    mu's rate exceeds its 0.52 rad/s limit by more (0.49 rad/s) than C_L's its 0.1/s limit
    (0.11/s), but by less of its limit (0.93 against 1.1); the units of the two do not
    compare (the summary's single number was mu's rad/s), the fractions do."""
    m = problem.model
    step = np.array([0.004, 0.02, 0.0])

    def jump(tau, u):
        return u + step if tau >= 6.0 - 1e-9 else u
    s = summarize(flight(problem, commands=jump))
    plan = get_plan(3)
    rate = (plan.control(6.0) + step - plan.control(6.0 - PERIOD)) / PERIOD
    ic, imu = m.control_names.index('C_L'), m.control_names.index('mu')
    assert rate[imu] - m.rate_ub[imu] > 4 * (rate[ic] - m.rate_ub[ic]) > 0.4   # rad/s, 1/s
    frac = (rate - m.rate_ub) / m.rate_ub
    assert s['controls_rate_excess']['C_L'] == pytest.approx(frac[ic], rel=1e-6)
    assert s['controls_rate_excess']['mu'] == pytest.approx(frac[imu], rel=1e-6)
    assert frac[ic] > 1.0 > frac[imu] > 0.9
    assert s['controls_rate_excess']['delta_T'] < 1e-6          # (the plan at its limits)
    assert f"(max rate excess {frac[ic]:.2g} of C_L's limit)" in fly.format_summary(s)
    s = summarize(flight(problem))                       # (round-off: set to 0)
    s['controls_rate_excess'] = dict.fromkeys(m.control_names, 0.0)
    assert 'controls within bounds: True (no rate limit exceeded)' in fly.format_summary(s)


def test_a_simulation_failure_ends_the_numbers_and_is_told_in_plan_time(problem):
    """The vehicle stops at plan time 4 s (its state frozen from then on): the deviations
    are those before it, tf is never reached (no final error, no hold), the failure's time
    is plan time as the mode history's, and the summary says so before the numbers."""
    b = flight(problem, failure_t=4.0)
    s = full_summary(b)
    assert s['sim_failure'] == 't=4.0000 s: airspeed too low'
    assert s['sim_failure_t'] == pytest.approx(4.0)
    assert s['x_dev_max_m'] < 1e-9          # the frozen state is not the aircraft's
    assert s['final_error'] is None and s['final_state'] is None and s['hold'] is None
    assert s['flight_time_s'] >= b.plan.tf + 5.0              # simulated: tf + the hold
    lines = fly.format_summary(s).splitlines()
    # the first line says how long was flown, not the time simulated
    assert (f"flown 4.00 s before the simulation failed (of {s['flight_time_s']:.2f} s "
            "simulated)") in lines[0], lines[0]
    assert lines[1].startswith('  SIMULATION FAILED: t=4.0000 s: airspeed too low') and \
        'over [0, 4.00] s' in lines[1]
    assert '  final error (flown - target at tf): none (the simulation failed before tf)' \
        in lines


def test_a_failure_at_the_start_reads_as_nothing_flown(problem):
    """The vehicle fails at plan time 0 (a JSBSim aircraft that cannot take the first
    command: jsbsim/vehicle.py): no sample was flown, so there are no deviations (they
    were NaN, printed as 'nan m'), and the summary says that nothing was flown."""
    b = flight(problem, failure_t=0.0)
    s = full_summary(b)
    assert s['sim_failure_t'] == 0.0
    assert s['x_dev_max_m'] is None and s['max_abs_deviation'] is None
    assert s['final_error'] is None and s['hold'] is None
    json.dumps(s, allow_nan=False)                           # no NaN anywhere
    text = fly.format_summary(s)
    assert 'nan' not in text.lower(), text
    lines = text.splitlines()
    assert 'flown 0.00 s before the simulation failed' in lines[0], lines[0]
    assert lines[1] == ('  SIMULATION FAILED: t=0.0000 s: airspeed too low; nothing was '
                        'flown (the state is frozen at the start)'), lines[1]
    assert '  max |x - x_nom(t)|: none (nothing was flown)' in lines


def test_a_failure_in_the_hold_keeps_the_flight_before_it(problem):
    b = flight(problem, failure_t=get_plan(3).tf + 2.0)
    s = full_summary(b)
    assert s['final_error'] is not None and s['x_dev_max_m'] < 1e-9
    assert s['hold']['duration_s'] < 2.0


def test_the_hold_is_measured_from_the_controllers_first_hold_command(problem):
    """The hold's window starts where the controller reports mode hold (here 1 s after
    tf), and the text says from when; a controller that never held: no hold."""
    tf = get_plan(3).tf
    s = full_summary(flight(problem, hold_at=tf + 1.0))
    assert s['hold']['start_s'] == pytest.approx(tf + 1.0)
    assert s['hold']['duration_s'] == pytest.approx(s['flight_time_s'] - tf - 1.0)
    assert (f"  hold after tf, from t = {tf + 1.0:.2f} s ({s['hold']['duration_s']:.2f} s): "
            "h within ") in fly.format_summary(s)
    assert full_summary(flight(problem, hold_at=None))['hold'] is None


def test_the_figures_hold_starts_where_the_summarys_does(problem):
    """The fly figures' hold band starts at the hold's first command, as the summary's
    hold (it started at tf); a flight that never held has none."""
    tf = get_plan(3).tf
    for hold_at, start in ((tf + 1.0, tf + 1.0), (None, None)):
        b = flight(problem, hold_at=hold_at)
        b.controller = SimpleNamespace(core=SimpleNamespace(recorded=[]))
        d = plots.FlightData(**fly.flight_data(b))
        assert d.hold_start == (pytest.approx(start) if start else None)
        hold = full_summary(b)['hold']
        assert (hold and hold['start_s']) == d.hold_start


def test_no_hold_is_reported_when_none_was_flown(problem):
    """--hold-time 0: the flight ends at the first control instant after tf, the hold's
    first command; no sample shows the hold law at work, and none is reported."""
    s = full_summary(flight(problem, hold_time=0.0))
    assert s['hold'] is None
    assert 'hold after tf' not in fly.format_summary(s)
    assert full_summary(flight(problem, hold_time=PERIOD))['hold'] is not None


def test_an_estimate_at_the_clamp_says_so(problem):
    """--true-cd0 0.03 (outside P and the estimator's clamp range [0.0015, 0.0285]): the
    estimate sits at the clamp; its sigma is not the distance to the truth."""
    cd0_max = estimator_config(problem.model).cd0_max
    s = full_summary(flight(problem, cd0_estimate=cd0_max))
    assert s['cd0_estimate_clamped'] is True
    assert ("cd0: true 0.0195, estimate 0.0285 +- 0.0001 (at the end of the estimator's "
            "clamp range: the true value may lie beyond)") in fly.format_summary(s)


def test_the_estimate_figure_shows_a_true_value_outside_p(problem, tmp_path, monkeypatch):
    plan = get_plan(3)
    t = np.arange(0.0, plan.tf, PERIOD)
    d = plots.FlightData(
        t=t, x=plan.state(t), ctl_t=t, u_law=plan.control(t), u=plan.control(t),
        saturated=np.zeros((len(t), 3), bool), rate_limited=np.zeros((len(t), 3), bool),
        est_t=t, est_p=np.full((len(t), 1), 0.0285), est_var=np.full((len(t), 1), 1e-8),
        p_true=np.array([0.2]), title='case 3, test', period=PERIOD)
    figs = {}
    monkeypatch.setattr(plots, 'save', lambda fig, path: figs.setdefault('fig', fig))
    plots._fly_estimate(problem.model, plan, d, tmp_path / 'estimate.png')
    lo, hi = figs['fig'].axes[0].get_ylim()
    assert lo < 0.2 < hi


def test_the_vehicle_records_the_time_and_reason_of_a_failure(problem):
    m = problem.model
    plan = get_plan(3)
    v = VehicleSim(m, m.p0, plan.x[0], dt=0.002, v_min=float(plan.x[0, 5]) + 1.0, t0=1.0)
    v.step(plan.u[0], 0.02)
    assert v.failure_t == pytest.approx(1.002) and 'v_min' in v.failure_reason
    assert v.failure == f't=1.0020 s: {v.failure_reason}'


def test_the_rate_excess_of_limit_is_taken_against_the_limit_exceeded():
    """Above the upper limit as a fraction of it, below the lower one of its magnitude;
    within both 0 (also for a limit of 0, or none); a zero limit exceeded: inf."""
    from robust_traj_ros.core.evaluation.metrics import rate_excess_of_limit
    m = SimpleNamespace(rate_lb=np.array([-0.5, 0.0, -np.inf]),
                        rate_ub=np.array([0.1, 0.0, np.inf]))
    got = rate_excess_of_limit(m, [[0.15, 0.0, 1e9], [-1.0, -1e-3, -1e9], [0.1, 0.0, 0.0]])
    assert got.tolist() == [[pytest.approx(0.5), 0.0, 0.0], [1.0, np.inf, 0.0],
                            [0.0, 0.0, 0.0]]
