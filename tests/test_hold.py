"""The end of the plan: the trim-compatible final control (flight.terminal_trim) and the
terminal hold law (core/control/hold.py) after tf.

Independent checks: the trim by its own least-squares fit and by the model equations
written out, the trim's parameter sensitivity by finite differences, the hold gain's
stability on a finite-difference linearization, and the hold flown by the ROS-free loop
(VehicleSim RK4 at the true parameter, EKF, rate-limited controller)."""

import math
import os

import numpy as np
import pytest

from robust_traj_ros.core.control.hold import HoldLaw, HoldSettings
from robust_traj_ros.core.evaluation.flight import LoopSettings, fly_loop
from robust_traj_ros.core.model.trim import trim_control, trim_states
from robust_traj_ros.core.ocp.case import Case
from robust_traj_ros.core.ocp.robust_ocp import RobustOCP, start_settings
from robust_traj_ros.core.problem import load_problem

CONFIG = os.path.join(os.path.dirname(__file__), '..', 'config')
HOLD_S = 5.0


@pytest.fixture(scope='module')
def flight_plans(problem):
    """Cases 0 and 3 with the flight options (they end on a trim) and case 0 of the
    article's formulation (it does not), N = 40."""
    m = problem.model
    p0 = RobustOCP(m, problem.ocp.with_(nodes=40), Case.NOMINAL).solve()
    fl = problem.flight_ocp.with_(nodes=40)
    return {'article-0': p0, '0': RobustOCP(m, fl, Case.NOMINAL).solve(p0),
            '3': RobustOCP(m, fl, Case.PREDICTED).solve(p0)}


def _fd_linearization(model, x, u, p, eps=1e-6):
    f = lambda xx, uu: np.array(model.f(xx, uu, p)).ravel()   # noqa: E731
    A = np.column_stack([(f(x + eps * e, u) - f(x - eps * e, u)) / (2 * eps)
                         for e in np.eye(model.nx)])
    B = np.column_stack([(f(x, u + eps * e) - f(x, u - eps * e)) / (2 * eps)
                         for e in np.eye(model.nu)])
    return A, B


def test_terminal_trim_ends_on_the_trim(problem, flight_plans):
    """With flight.terminal_trim the final control is the trim of the final state (its
    own least-squares fit, and the level-flight trim written out: L = m g, mu = 0,
    T = D); the article's minimum-time plan ends in a push-over instead."""
    m = problem.model
    assert problem.flight.terminal_trim and problem.flight_ocp.terminal_trim
    assert not problem.ocp.terminal_trim
    assert [m.state_names[i] for i in trim_states(m)] == ['chi', 'gamma', 'V']
    q = 0.5 * 1.225 * 17.0 ** 2 * 0.7
    cl = 6.0 * 9.81 / q
    level = np.array([cl, 0.0, q * (0.015 + 0.02 * cl ** 2) / 70.632])
    for key in ('0', '3'):
        plan = flight_plans[key]
        assert np.allclose(plan.u[-1], trim_control(m, plan.x[-1], plan.p0), atol=1e-6)
        assert np.allclose(plan.u[-1], level, atol=1e-6), plan.u[-1]
        assert np.allclose(plan.xdot[-1][[3, 4, 5]], 0.0, atol=1e-7)
    art = flight_plans['article-0']
    assert art.u[-1][0] < 0.5 * cl and np.degrees(art.xdot[-1][4]) < -20   # gamma falling
    # ending level costs flight time (the push-over was part of the minimum-time climb)
    assert art.tf < flight_plans['0'].tf < art.tf + 1.2


def test_trim_sensitivity_matches_finite_differences(problem, flight_plans):
    m, plan = problem.model, flight_plans['3']
    hold = HoldLaw(m, plan.x[-1], plan.u[-1], plan.p0)
    d = 1e-5
    fd = (trim_control(m, plan.x[-1], plan.p0 + d) - trim_control(m, plan.x[-1], plan.p0 - d)) \
        / (2 * d)
    assert np.allclose(hold.dudp[:, 0], fd[hold.controls], rtol=1e-5, atol=1e-8), (hold.dudp, fd)
    # at the trim and the final state, the command is the trim at the given parameter
    p = np.array([0.0195])
    assert np.allclose(hold.command(plan.x[-1], p), trim_control(m, plan.x[-1], p), atol=1e-7)
    assert np.array_equal(hold.command(None), hold.u_trim)


def test_hold_gain_stabilizes_the_finite_difference_linearization(problem, flight_plans):
    m, plan = problem.model, flight_plans['3']
    hold = HoldLaw(m, plan.x[-1], plan.u[-1], plan.p0)
    assert hold.feedback
    assert [m.state_names[i] for i in hold.states] == ['h', 'chi', 'gamma', 'V']
    A, B = _fd_linearization(m, plan.x[-1], plan.u[-1], plan.p0)
    s, c = hold.states, hold.controls
    closed = A[np.ix_(s, s)] - B[np.ix_(s, c)] @ hold.K
    # stable; the slowest mode is the altitude's (h weighted by its scale of 100 m)
    assert np.max(np.linalg.eigvals(closed).real) < -0.02
    # a shorter travel time asks less of the actuators: smaller gains
    gentle = HoldLaw(m, plan.x[-1], plan.u[-1], plan.p0, HoldSettings(travel_time=0.5))
    assert np.abs(gentle.K).max() < np.abs(hold.K).max()
    with pytest.raises(ValueError, match='hold.travel_time'):
        HoldSettings(travel_time=0.0)


def test_wings_level_hold_leaves_the_course_out():
    """With the bank angle fixed no control reaches the course: the hold regulates h,
    gamma and V with C_L and delta_T."""
    pb = load_problem(os.path.join(CONFIG, 'uav_climb_wings_level.yaml'))
    m = pb.model
    x = np.array([150.0, 0.0, 100.0, 0.0, 0.0, 17.0])
    hold = HoldLaw(m, x, trim_control(m, x, m.p0), m.p0)
    assert [m.state_names[i] for i in hold.states] == ['h', 'gamma', 'V']
    assert [m.control_names[j] for j in hold.controls] == ['C_L', 'delta_T']
    assert hold.feedback and hold.command(x + 1.0)[1] == 0.0
    assert 'holding h = 100 m, gamma = 0 deg, V = 17 m/s' in hold.describe()


def _hold_numbers(plan, r):
    sel = (r.t > plan.tf + 1e-9) & (r.t <= plan.tf + HOLD_S + 1e-9)
    h_tf = np.interp(plan.tf, r.t, r.x[:, 2])
    return (float(np.max(np.abs(r.x[sel, 2] - h_tf))),
            float(np.degrees(np.max(np.abs(r.x[sel, 4])))),
            float(np.max(np.abs(r.x[sel, 5] - 17.0))), float(r.t[sel][-1] - plan.tf))


@pytest.mark.parametrize('bound', ['p_lb', 'p_ub'])
def test_handover_holds_altitude_and_level_flight(problem, flight_plans, bound):
    """The targets of the end of the plan: for 5 s after tf, h within 0.5 m of h(tf) and
    |gamma| < 3 deg, at both ends of P, flown with the EKF, noise and rate limits."""
    m, plan = problem.model, flight_plans['3']
    p = getattr(m, bound)
    settings = LoopSettings.from_flight(problem.flight, extra_time=HOLD_S + 0.5)
    r = fly_loop(plan, m, p, settings, seed=0)
    assert r.failure is None
    dh, gamma, dV, dur = _hold_numbers(plan, r)
    assert dur >= HOLD_S - 0.02
    assert dh < 0.5 and gamma < 3.0 and dV < 0.5, (dh, gamma, dV)
    assert set(r.modes[int(math.ceil(plan.tf / r.hold_period)) + 1:]) == {'hold'}
    rate = np.diff(r.u, axis=0) / r.hold_period
    assert np.all(rate <= m.rate_ub + 1e-9) and np.all(rate >= m.rate_lb - 1e-9)


def test_without_the_terminal_trim_no_hold_can_save_the_push_over(problem, flight_plans):
    """Why the plan must end on a trim: after the article's minimum-time plan C_L has to
    climb from 0.12 to 0.475 at 0.1/s, and the aircraft dives whatever the hold does."""
    m, plan = problem.model, flight_plans['article-0']
    settings = LoopSettings.from_flight(problem.flight, extra_time=HOLD_S + 0.5)
    dh, gamma, _, _ = _hold_numbers(plan, fly_loop(plan, m, m.p0, settings, seed=0))
    assert dh > 3.0 and gamma > 10.0, (dh, gamma)


def test_default_starts_follow_the_trim_end(problem):
    """Without a guess, a trim-ending robust case (3) starts from the trim-ending case-0
    plan, which starts from the case-0 plan without the trim end; case 2 (never
    trim-ending) from the latter. Each default solve is the solve from that plan, the same
    iterations and the same plan to the last bit; and the trim-ending case 0 is itself a
    trim (its final rates of the acted-on states are zero). Both case-0 plans are solved
    with the start's solver options (start_settings)."""
    m = problem.model
    fl = problem.flight_ocp.with_(nodes=30)
    first = start_settings(fl)
    assert first is not fl                  # the shipped start.mu_init
    free = RobustOCP(m, first.with_(terminal_trim=False), Case.NOMINAL).solve()
    trim0 = RobustOCP(m, first, Case.NOMINAL).solve(free)
    acted = trim_states(m)
    rates = np.array(m.f(trim0.x[-1], trim0.u[-1], m.p0)).ravel()[acted]
    assert np.abs(rates).max() < 1e-6
    for case, start in ((Case.PREDICTED, trim0), (Case.CLOSED_LOOP, free)):
        default = RobustOCP(m, fl, case).solve()
        given = RobustOCP(m, fl, case).solve(start)
        assert default.stats.iterations == given.stats.iterations
        assert default.tf == given.tf
        np.testing.assert_array_equal(default.K, given.K)
        np.testing.assert_array_equal(default.u, given.u)
