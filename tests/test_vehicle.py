"""VehicleSim (robust_traj_ros.core.sim.vehicle): RK4 under held, saturated controls."""

import math

import numpy as np
import pytest

from robust_traj_ros.core.model.trim import trim_control
from robust_traj_ros.core.sim.simulate import Actuators, simulate
from robust_traj_ros.core.sim.vehicle import VehicleError, VehicleSim


@pytest.fixture(scope='module')
def model(problem):
    return problem.model


def x0_of(model):
    return [s.initial for s in model.states]


def test_trim_is_steady_level_flight(model):
    x0 = x0_of(model)
    u = trim_control(model, x0, model.p0)
    c = model.constants
    qS = 0.5 * c['rho'] * 17.0 ** 2 * c['S']
    assert u[0] == pytest.approx(c['m'] * c['g'] / qS, rel=1e-6)          # C_L
    assert abs(u[1]) < 1e-9                                                  # mu
    assert u[2] == pytest.approx(qS * (model.p0[0] + c['k'] * u[0] ** 2) / c['Tmax'],
                                 rel=1e-6)                                   # delta_T
    sim = VehicleSim(model, model.p0, x0, 0.002)
    x = sim.step(u, 10.0)
    assert sim.t == pytest.approx(10.0)
    assert x[0] == pytest.approx(170.0, rel=1e-9)                            # x = V t
    assert np.allclose(x[2:], x0[2:], atol=1e-9)                             # h, chi, gamma, V


def test_matches_core_simulation_with_the_same_held_controls(model):
    """Open loop with a 20 ms hold: VehicleSim = the core simulation (to RK4 accuracy)."""
    from plan_cache import get_plan
    plan = get_plan(0)
    T = 0.02
    n = int(plan.tf / T)
    sim_core = simulate(plan, model, [model.p0], law='open_loop', dt=0.001,
                        actuators=Actuators(hold_period=T), lead=0.0, t_end=n * T)
    v = VehicleSim(model, model.p0, plan.x[0], 0.001)
    for k in range(n):
        v.step(plan.control(k * T), T)
    k_core = int(round(n * T / 0.001))
    assert np.abs(v.x - sim_core.x[0, k_core]).max() < 1e-8


def test_saturation_duration_rounding_and_hold(model):
    x0 = x0_of(model)
    v = VehicleSim(model, model.p0, x0, 0.002)
    v.step([2.0, -5.0, 1.5], 0.0011)               # rounds to 1 step of 2 ms
    assert v.steps == 1
    assert v.u_applied.tolist() == pytest.approx([1.0, -math.pi / 6, 1.0])
    x = v.x.copy()
    v.hold([0.5, 0.0, 0.5], 0.1)                    # time runs, the state does not
    assert v.steps == 51 and np.array_equal(v.x, x)
    with pytest.raises(VehicleError):
        v.step([np.nan, 0, 0], 0.02)
    with pytest.raises(VehicleError):
        v.step([0.5, 0.0], 0.02)
    with pytest.raises(VehicleError):
        v.step([0.5, 0.0, 0.5], -1.0)


def test_stall_stops_the_integration(model):
    x0 = x0_of(model)
    v = VehicleSim(model, model.p0, x0, 0.002, v_min=16.0)   # "stall" below 16 m/s
    v.step([1.0, 0.0, 0.0], 20.0)                            # no thrust: decelerates
    assert v.failure is not None and 'V=' in v.failure
    assert v.t == pytest.approx(20.0)               # time still advanced
    frozen = v.x.copy()
    v.step([1.0, 0.0, 0.0], 1.0)
    assert np.array_equal(v.x, frozen)
    v.reset()
    assert v.ok and v.t == 0.0 and np.array_equal(v.x, np.asarray(x0, float))


def test_a_stall_inside_one_step_call_is_a_failure_however_the_flight_is_split(model):
    """A ballistic climb (C_L 0, no thrust) slows below v_min and speeds up again: held for
    3 s in one call the unrolled steps checked only the last state and flew on through the
    stall that 1500 calls of one step each stop at t = 0.224 s."""
    x0 = [0.0, 0.0, 30.0, 0.0, 0.5, 17.0]
    whole = VehicleSim(model, model.p0, x0, 0.002, v_min=16.0)
    whole.step([0.0, 0.0, 0.0], 3.0)
    split = VehicleSim(model, model.p0, x0, 0.002, v_min=16.0)
    for _ in range(1500):
        split.step([0.0, 0.0, 0.0], 0.002)
    assert split.failure is not None and split.failure.startswith('t=0.2240 s: airspeed'), \
        split.failure
    assert whole.failure == split.failure
    assert np.array_equal(whole.x, split.x) and whole.t == pytest.approx(split.t)


def test_ground_contact_stops_the_integration_and_x0_below_the_ground_is_refused(model):
    """A dive from 2 m (gamma -20 deg at 17 m/s: 5.8 m/s down) reaches h = 0 after ~0.35 s;
    before, the point mass flew on underground to h = -40 m without a failure. The same
    failure whether the flight is one call or one call per step."""
    x0 = [0.0, 0.0, 2.0, 0.0, math.radians(-20.0), 17.0]
    u = trim_control(model, x0_of(model), model.p0)
    whole = VehicleSim(model, model.p0, x0, 0.002)
    whole.step(u, 8.0)
    split = VehicleSim(model, model.p0, x0, 0.002)
    for _ in range(4000):
        split.step(u, 0.002)
    assert whole.failure is not None and 'ground contact' in whole.failure, whole.failure
    assert whole.failure == split.failure and np.array_equal(whole.x, split.x)
    assert 0.0 < whole.x[2] < 0.02 and 0.3 < whole.failure_t < 0.4   # the last state above
    with pytest.raises(VehicleError, match=r'x0: h=-1 m is below the ground'):
        VehicleSim(model, model.p0, [0.0, 0.0, -1.0, 0.0, 0.0, 17.0], 0.002)
    with pytest.raises(VehicleError, match=r'x0: h=-1 m'):
        whole.reset([0.0, 0.0, -1.0, 0.0, 0.0, 17.0])
    assert whole.x0[2] == 2.0                                       # the old x0 kept


def test_rk4_matches_an_independent_fine_integration(model):
    """VehicleSim's RK4 at 2 ms against scipy's DOP853 at 1e-11 tolerance over 3 s of held
    controls (one beyond its bounds: both fly the saturated command)."""
    from scipy.integrate import solve_ivp
    x0 = np.asarray(x0_of(model), float)
    p = np.array([0.0195])
    commands = ([0.55, 0.3, 0.6], [0.4, -0.4, 0.2], [0.6, 0.0, 1.5])
    v = VehicleSim(model, p, x0, 0.002)
    x = x0.copy()
    for u in commands:
        v.step(u, 1.0)
        ua = np.clip(u, model.u_lb, model.u_ub)
        x = solve_ivp(lambda t, y, ua=ua: np.array(model.f(y, ua, p), float).ravel(),
                      (0.0, 1.0), x, method='DOP853', rtol=1e-11, atol=1e-11).y[:, -1]
    assert v.ok and v.t == pytest.approx(3.0)
    assert np.abs(v.x - x).max() < 1e-8, v.x - x     # (4e-11)


def test_measurement_noise_is_seeded(model):
    x0 = x0_of(model)
    noise = {'h': 0.05, 'V': 0.05}
    a = VehicleSim(model, model.p0, x0, 0.002, noise_std=noise, seed=3)
    b = VehicleSim(model, model.p0, x0, 0.002, noise_std=noise, seed=3)
    c = VehicleSim(model, model.p0, x0, 0.002, noise_std=noise, seed=4)
    ya = np.array([a.measure() for _ in range(200)])
    yb = np.array([b.measure() for _ in range(200)])
    yc = np.array([c.measure() for _ in range(200)])
    assert np.array_equal(ya, yb) and not np.array_equal(ya, yc)
    names = model.state_names
    assert np.all(ya[:, names.index('x')] == 0.0)   # noise only where asked
    assert np.std(ya[:, names.index('h')] - 30.0) == pytest.approx(0.05, rel=0.2)
    assert np.array_equal(VehicleSim(model, model.p0, x0, 0.002).measure(), np.asarray(x0, float))
    with pytest.raises(VehicleError):
        VehicleSim(model, model.p0, x0, 0.002, noise_std={'altitude': 1.0})
    with pytest.raises(VehicleError):
        VehicleSim(model, model.p0, x0, 0.0)
    with pytest.raises(VehicleError):
        VehicleSim(model, [0.01, 0.02], x0, 0.002)
