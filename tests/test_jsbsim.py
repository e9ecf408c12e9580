"""The 6-DOF JSBSim truth: aircraft, trim, inner loops, fit, vehicle and a closed-loop flight.

Skipped only where the jsbsim package cannot be imported (the project's install brings it).
Independent checks: the trim against the force balance the point mass states (lift =
weight, thrust = drag + weight component), the drag function against the spec's polar,
the frame formulas against robust_traj_ros/mavlink/mapping.py, the inner loops against
their commands, the fit against the polar written into the aircraft file, and the flown
plans against the point-mass prediction S (p - p0).
"""
import math

import numpy as np
import pytest

pytest.importorskip('jsbsim')

from plan_cache import get_plan, problem  # noqa: E402

from robust_traj_ros.jsbsim import fdm as F  # noqa: E402
from robust_traj_ros.jsbsim.flight import deviation_table, fly_plan  # noqa: E402
from robust_traj_ros.jsbsim.trim import trim  # noqa: E402
from robust_traj_ros.jsbsim.vehicle import JSBSimVehicle, JSBSimVehicleError  # noqa: E402

SPEC = {'m': 6.0, 'S': 0.7, 'CD0': 0.015, 'k': 0.02, 'Tmax': 70.632}   # Table 1


@pytest.fixture(scope='module')
def model():
    return problem().model


@pytest.fixture(scope='module')
def vehicle(model):
    return JSBSimVehicle(model, [0.015], [0.0, 0.0, 100.0, 0.0, 0.0, 17.0], dt=0.0025)


# ------------------------------------------------------------------ aircraft
def test_own_aircraft_is_found_before_the_wheels_and_others_by_name():
    assert F.aircraft_dir('rtr_uav') == F.AIRCRAFT_DIR
    names = F.list_aircraft()
    assert names[0] == 'rtr_uav' and 'c172p' in names
    with pytest.raises(F.JSBSimError, match='not found'):
        F.aircraft_dir('no_such_aircraft')
    with pytest.raises(F.JSBSimError, match='plain aircraft name'):
        F.aircraft_dir('../rtr_uav')


def test_wheel_aircraft_open_without_their_data_logging(capfd):
    """c172x declares a CSV <output> next to JSBSim's root (the installed wheel): opened
    here it logs nothing, so no file is written there and no run_ic prints an error."""
    fdm = F.open_fdm('c172x')
    assert fdm.get_output_filename(0) == ''
    fdm['ic/vt-fps'] = 50 / F.FT
    fdm['ic/h-sl-ft'] = 500 / F.FT
    for _ in range(2):
        fdm.run_ic()
    assert 'ERROR' not in capfd.readouterr().out
    assert fdm.get_model_name() == 'c172x'


def test_aircraft_has_the_spec_mass_area_and_polar():
    fdm = F.open_fdm('rtr_uav', rho=1.225)
    fdm['ic/vt-fps'] = 17 / F.FT
    fdm['ic/h-sl-ft'] = 100 / F.FT
    fdm.run_ic()
    assert fdm['inertia/mass-slugs'] * F.SLUG == pytest.approx(SPEC['m'], rel=1e-6)
    assert fdm['metrics/Sw-sqft'] * F.FT**2 == pytest.approx(SPEC['S'], rel=1e-6)
    assert fdm['atmosphere/rho-slugs_ft3'] * F.SLUG_FT3 == pytest.approx(1.225, rel=1e-12)
    # the drag function is the spec's polar in the aerodynamic C_L, CD0 scaled at run time
    for scale in (0.7, 1.0, 1.3):
        fdm['aero/cd0-scale'] = scale
        for alpha in (0.0, 0.05, 0.1):
            fdm['ic/alpha-rad'] = alpha
            fdm.run_ic()
            qS = fdm['aero/qbar-psf'] * fdm['metrics/Sw-sqft']
            CD = fdm['forces/fwx-aero-lbs'] / qS         # JSBSim: drag and lift positive
            CL = fdm['aero/rtr/CL']
            # (1e-7: JSBSim's unit conversions)
            assert CD == pytest.approx(SPEC['CD0'] * scale + SPEC['k'] * CL**2, rel=1e-7)
            assert fdm['forces/fwz-aero-lbs'] / qS == pytest.approx(CL, rel=1e-7)
            assert F.read(fdm)['D'] / F.read(fdm)['qbar'] / SPEC['S'] == pytest.approx(
                CD, rel=1e-7)


def test_frame_formulas_match_the_mavlink_mapping():
    mapping = pytest.importorskip('robust_traj_ros.mavlink.mapping')
    for frame in (mapping.FrameConfig(), mapping.FrameConfig(37.0, 12.0, -5.0, 30.0)):
        for n, e, d in ((10.0, 3.0, -50.0), (-4.0, 20.0, -80.0)):
            assert F.ned_to_map(n, e, d, frame) == pytest.approx(
                mapping.ned_to_map(n, e, d, frame), abs=1e-12)
            x, y, h = F.ned_to_map(n, e, d, frame)
            assert F.map_to_ned(x, y, h, frame) == pytest.approx((n, e, d), abs=1e-12)
        for psi in (0.0, 0.3, -2.0):
            assert F.course_to_chi(psi, frame) == pytest.approx(
                mapping.heading_to_chi(psi, frame), abs=1e-12)
            assert F.chi_to_course(F.course_to_chi(psi, frame), frame) == pytest.approx(
                psi, abs=1e-12)


# ---------------------------------------------------------------------- trim
@pytest.mark.parametrize('V,gamma_deg,bank_deg', [(17.0, 0.0, 0.0), (17.0, 20.0, 0.0),
                                                  (15.0, 0.0, 30.0)])
def test_trim_residuals_and_force_balance(V, gamma_deg, bank_deg):
    gam, bank = math.radians(gamma_deg), math.radians(bank_deg)
    tr = trim('rtr_uav', V=V, gamma=gam, bank=bank, lat=math.radians(49.5))
    assert tr.max_residual < 1e-9, tr.residuals
    q = tr.quantities
    assert q['V'] == pytest.approx(V, abs=1e-9)
    assert q['gamma'] == pytest.approx(gam, abs=1e-6)
    assert abs(q['side']) < 1e-8 and abs(q['beta']) < math.radians(1.5)   # coordinated
    # point-mass force balance (no translational acceleration) of the non-gravity force
    # F: along the velocity T_x - D = m g sin(gamma); normal to it, F_perp at the bank mu_F
    # carries the weight, F_perp cos(mu_F) = m g cos(gamma), and turns the velocity at the
    # rate the trim was asked for, F_perp sin(mu_F) = m V cos(gamma) psi_dot (1e-3: the
    # earth's rotation)
    cw, sw = math.cos(q['phi_w']), math.sin(q['phi_w'])
    f_up = q['L_eff'] * cw - q['side'] * sw
    f_lat = q['L_eff'] * sw + q['side'] * cw
    g = f_up / (q['mass'] * math.cos(gam))
    assert g == pytest.approx(9.81, abs=0.002)     # at the vehicle's reference latitude
    assert q['T_x'] - q['D'] == pytest.approx(q['mass'] * g * math.sin(gam), abs=2e-3)
    assert f_lat / (q['mass'] * V * math.cos(gam)) == pytest.approx(tr.turn_rate, abs=1e-3)
    assert q['mu_F'] == pytest.approx(math.atan2(f_lat, f_up), abs=1e-12)
    assert q['mu_F'] == pytest.approx(bank, abs=math.radians(0.1))
    # the surfaces act as a conventional aircraft's: aileron rolls right, elevator
    # (trailing edge down) pitches down, rudder (trailing edge left) yaws left
    B = tr.effectiveness
    assert B[0, 0] > 0 and B[1, 1] < 0 and B[2, 2] < 0
    assert 4.0 < tr.lift_slope < 7.0


def test_trim_refuses_an_impossible_state():
    with pytest.raises(F.JSBSimError, match='failed'):
        trim('rtr_uav', V=20.0, gamma=math.radians(-8.0))   # steeper than the glide angle


# --------------------------------------------------------------- inner loops
def _settling_time(t, y, target, band):
    out = np.where(np.abs(np.asarray(y) - target) > band)[0]
    return 0.0 if out.size == 0 else t[min(out[-1] + 1, len(t) - 1)]


@pytest.mark.parametrize('dCL', [0.1, -0.1])
def test_lift_coefficient_step_settles_within_a_second(vehicle, dCL):
    vehicle.reset()
    u = vehicle.u_trim + np.array([dCL, 0.0, 0.0])
    t, CL, mu = [], [], []
    for _ in range(300):
        vehicle.step(u, 0.005)
        t.append(vehicle.t)
        CL.append(vehicle.quantities['C_L'])
        mu.append(vehicle.quantities['mu_F'])
    assert _settling_time(np.array(t), CL, u[0], 0.02 * abs(dCL)) < 1.0
    assert abs(CL[-1] - u[0]) < 0.001
    assert max(np.abs(mu)) < math.radians(0.5)


def test_bank_step_settles_within_a_second_with_little_sideslip(vehicle):
    vehicle.reset()
    u = vehicle.u_trim + np.array([0.0, math.radians(30.0), 0.0])
    t, mu, beta = [], [], []
    for _ in range(300):
        vehicle.step(u, 0.005)
        t.append(vehicle.t)
        mu.append(-vehicle.quantities['mu_F'])      # manoeuvre frame: mu > 0 toward +y
        beta.append(vehicle.quantities['beta'])
    assert _settling_time(np.array(t), mu, u[1], math.radians(0.6)) < 1.0
    assert max(np.abs(beta)) < math.radians(1.0)
    # a left turn in the manoeuvre frame: chi grows, y grows
    assert vehicle.x[3] > 0.05 and vehicle.x[1] > 0.0


# ------------------------------------------------------------------- vehicle
def test_vehicle_interface_is_the_point_mass_simulators(vehicle, model):
    vehicle.reset()
    x0 = vehicle.x.copy()
    # (chi: the course is 2e-5 rad off the heading, the bank that holds the propeller's
    # torque against the aileron's side force)
    assert x0 == pytest.approx([0.0, 0.0, 100.0, 0.0, 0.0, 17.0], abs=1e-4)
    assert vehicle.saturate([2.0, 1.0, -1.0]) == pytest.approx(
        np.clip([2.0, 1.0, -1.0], model.u_lb, model.u_ub))
    with pytest.raises(JSBSimVehicleError, match='finite'):
        vehicle.saturate([np.nan, 0.0, 0.0])
    u = vehicle.u_trim
    a = [vehicle.step(u, 0.02) for _ in range(25)]
    assert vehicle.t == pytest.approx(0.5) and vehicle.ok
    assert vehicle.x[0] == pytest.approx(17.0 * 0.5, rel=1e-3)    # trimmed: straight on
    assert abs(vehicle.x[2] - 100.0) < 0.01
    vehicle.reset()                      # JSBSim is deterministic: the same run (to the
    b = [vehicle.step(u, 0.02) for _ in range(25)]   # round-off of the re-trim's spin-up)
    assert np.allclose(np.array(a), np.array(b), rtol=0, atol=1e-9)
    vehicle.hold(u, 0.1)
    assert vehicle.t == pytest.approx(0.6)
    assert np.array_equal(vehicle.x, b[-1])


def test_vehicle_noise_is_seeded_and_arguments_are_checked(model):
    with pytest.raises(JSBSimVehicleError, match='dt'):
        JSBSimVehicle(model, [0.015], [0, 0, 100, 0, 0, 17], dt=0.5)
    with pytest.raises(JSBSimVehicleError, match='noise_std'):
        JSBSimVehicle(model, [0.015], [0, 0, 100, 0, 0, 17], noise_std={'q': 1.0})
    v = JSBSimVehicle(model, [0.0195], [0, 0, 100, 0, 0, 17], noise_std={'h': 0.05},
                      seed=3)
    assert v.cd0_scale == pytest.approx(1.3)
    a = [v.measure() for _ in range(3)]
    v.reset()
    b = [v.measure() for _ in range(3)]
    assert np.allclose(np.array(a), np.array(b), rtol=0, atol=1e-12)
    assert np.std(np.array(a)[:, 2]) > 0 and np.all(np.array(a)[:, 0] == v.x[0])


def test_vehicle_reports_what_it_cannot_fly_as_the_point_mass_simulators_do(vehicle, model):
    """A first command no attitude gives (C_L 1 at 28.6 deg bank: the elevator at its stop)
    is a failure (the state frozen, time advancing), not an exception out of step; an
    initial state it cannot trim, a negative CD0 and a bad cd0_base are argument errors
    naming the argument."""
    vehicle.reset()
    x0 = vehicle.x.copy()
    vehicle.step([1.0, 0.5, 1.0], 0.02)
    assert not vehicle.ok and 'first command cannot be flown' in vehicle.failure
    assert 'np.float64' not in vehicle.failure
    assert np.array_equal(vehicle.step([1.0, 0.5, 1.0], 0.02), x0)
    assert vehicle.t == pytest.approx(0.04)
    vehicle.reset()
    assert vehicle.ok
    x = [0, 0, 100, 0, 0, 17]
    with pytest.raises(JSBSimVehicleError, match='^x0: trim .*V'):
        JSBSimVehicle(model, [0.015], [0, 0, 100, 0, 0, 0.5])
    with pytest.raises(JSBSimVehicleError, match='^x0: '):
        vehicle.reset([0, 0, 100, 0, 0, 0.5])
    vehicle.reset()                      # from the previous initial state, not the refused
    assert vehicle.ok and vehicle.x == pytest.approx(x0, abs=1e-9)
    with pytest.raises(JSBSimVehicleError, match='^p_true: CD0 must be finite and >= 0'):
        JSBSimVehicle(model, [-0.001], x)
    with pytest.raises(JSBSimVehicleError, match='^cd0_base: '):
        JSBSimVehicle(model, [0.015], x, cd0_base=0.0)


# ----------------------------------------------------------------------- fit
def test_fit_recovers_the_aircraft_polar_and_writes_a_problem(tmp_path):
    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.jsbsim.fit import fit_aircraft, write_problem
    fit = fit_aircraft('rtr_uav', speeds=(14.0, 17.0, 20.0), gammas_deg=(0.0, 12.0, 25.0))
    assert fit.CD0 == pytest.approx(SPEC['CD0'], rel=0.02)
    assert fit.k == pytest.approx(SPEC['k'], rel=0.05)
    assert fit.Tmax >= SPEC['Tmax']               # the motor is sized above the spec's Tmax
    assert fit.mass == pytest.approx(SPEC['m'], rel=1e-6) and fit.S == pytest.approx(SPEC['S'])
    assert fit.max_trim_residual < 1e-9
    assert fit.max_residual < 0.05 * fit.CD0
    out = write_problem(fit, tmp_path / 'fitted.yaml')
    pb = load_problem(out)
    c = pb.model.constants
    assert c['CD0'] == pytest.approx(fit.CD0, rel=1e-5) and c['k'] == pytest.approx(fit.k,
                                                                                     rel=1e-5)
    assert c['Tmax'] == pytest.approx(fit.Tmax, rel=1e-5)
    q = pb.model.parameters[0]
    assert (q.lower, q.upper) == pytest.approx((0.7 * fit.CD0, 1.3 * fit.CD0), rel=1e-5)
    assert 'C_D residuals' in out.read_text()


# ----------------------------------------------------------- closed-loop flight
def test_closed_loop_flight_of_the_shipped_plans_stays_near_them(model):
    pb = problem()
    p0, p3 = get_plan(0), get_plan(3)
    rows = {}
    for plan in (p0, p3):
        nominal = fly_plan(plan, model, model.p0)
        up = fly_plan(plan, model, model.p_ub)
        assert nominal.failure is None and up.failure is None
        # the commands are flown: effective C_L, bank and thrust follow the held commands
        # (the bank of the lift vector leaves the command by up to ~5 deg while the aileron
        # reverses the roll: its own side force)
        err = np.abs(nominal.achieved[1:] - nominal.u[:-1])
        assert np.max(err[:, 0]) < 0.02 and np.max(err[:, 2]) < 0.02
        assert np.max(err[:, 1]) < math.radians(8.0)
        assert np.sqrt(np.mean(err[:, 1] ** 2)) < math.radians(2.0)
        rows[plan.case] = {r['label']: r for r in deviation_table(
            plan, pb, {'nominal': nominal, 'ub': up}, nominal)}
    for case in (0, 3):     # the nominal 6-DOF flight stays near the point-mass plan
        assert rows[case]['nominal']['x_dev_plan_m'] < 1.0
        assert rows[case]['nominal']['h_dev_plan_m'] < 1.0
    # CD0 x 1.3: case 0 drifts as the point mass predicts (within 25 %); case 3's
    # predicted update cancels most of it, as on the point mass
    r0, r3 = rows[0]['ub'], rows[3]['ub']
    assert r0['x_dev_nominal_m'] == pytest.approx(r0['x_pred_m'], rel=0.25)
    assert r3['x_dev_nominal_m'] < 0.3 * r0['x_dev_nominal_m']
    assert r3['x_dev_plan_m'] < 1.0


def test_fit_subcommand_writes_a_loadable_problem(tmp_path, capsys):
    """robust-traj jsbsim fit, through the command line's table."""
    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.core.problem import load_problem
    out = tmp_path / 'rtr.yaml'
    assert main(['jsbsim', 'fit', '--aircraft', 'rtr_uav', '--out', str(out), '--speeds',
                 '15', '19', '--gammas', '0', '20']) == 0
    assert 'CD0' in capsys.readouterr().out
    assert load_problem(out).model.constants['k'] == pytest.approx(SPEC['k'], rel=0.06)
    assert main(['jsbsim', 'fit', '--aircraft', 'no_such_aircraft', '--out',
                 str(tmp_path / 'x.yaml')]) == 2


def test_vehicle_in_a_rotated_manoeuvre_frame_flies_along_its_x_axis(model):
    mapping = pytest.importorskip('robust_traj_ros.mavlink.mapping')
    frame = mapping.FrameConfig(course_origin_deg=90.0, origin_north_m=5.0, h_offset_m=10.0)
    v = JSBSimVehicle(model, [0.015], [0.0, 0.0, 100.0, 0.0, 0.0, 17.0], frame=frame)
    assert v.x == pytest.approx([0.0, 0.0, 100.0, 0.0, 0.0, 17.0], abs=1e-4)
    for _ in range(25):
        v.step(v.u_trim, 0.02)
    q = v.quantities
    assert math.degrees(q['course']) == pytest.approx(90.0, abs=0.01)   # x = east
    assert q['alt'] == pytest.approx(90.0, abs=0.02)                     # h = alt + 10 m
    assert v.x[0] == pytest.approx(8.5, rel=2e-3) and abs(v.x[1]) < 0.01


def test_vehicle_drops_into_the_flown_loop_with_the_ekf(model):
    """core.evaluation.flight.fly_loop (50 Hz, EKF, noise) with the JSBSim vehicle injected
    in place of VehicleSim: same constructor, same calls."""
    from robust_traj_ros.core.evaluation import flight
    pb = problem()
    p3 = get_plan(3)
    r = flight.fly_loop(p3, model, model.p_ub, flight.LoopSettings.from_flight(pb.flight),
                        vehicle=JSBSimVehicle)
    assert r.failure is None
    dev = r.x - p3.state(r.t)
    assert np.max(np.abs(dev[:, 0])) < 1.0 and abs(dev[-1, 2]) < 1.5
    used = r.p_est[np.isfinite(r.p_est[:, 0]), 0]
    assert abs(used[-1] - model.p_ub[0]) < 0.15 * model.p_ub[0]   # the EKF converges


def test_fit_out_is_checked_before_the_fit(tmp_path, monkeypatch, capsys):
    """``jsbsim fit --out``: a directory, or a file in a missing directory, is a
    configuration error (exit 2) before the seconds of the fit, and no directory is made."""
    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.jsbsim import fit as fit_module

    def no_fit(*a, **k):
        raise AssertionError('the fit ran before --out was checked')
    monkeypatch.setattr(fit_module, 'fit_aircraft', no_fit)
    assert main(['jsbsim', 'fit', '--out', str(tmp_path)]) == 2
    assert '--out: ' in capsys.readouterr().err
    missing = tmp_path / 'no' / 'such' / 'x.yaml'
    assert main(['jsbsim', 'fit', '--out', str(missing)]) == 2
    err = capsys.readouterr().err
    assert '--out: ' in err and 'does not exist' in err
    assert not (tmp_path / 'no').exists()


def test_fit_aircraft_is_checked_before_the_fit(monkeypatch, capsys):
    """An unknown ``--aircraft`` is a configuration error naming the option and the
    aircraft that exist, before the fit (and before its name makes the default --out)."""
    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.jsbsim import fit as fit_module

    def no_fit(*a, **k):
        raise AssertionError('the fit ran before --aircraft was checked')
    monkeypatch.setattr(fit_module, 'fit_aircraft', no_fit)
    for name, says in (('no_such_aircraft', 'available: rtr_uav, '),
                       ('../rtr_uav', 'plain aircraft name')):
        assert main(['jsbsim', 'fit', '--aircraft', name]) == 2
        err = capsys.readouterr().err
        assert 'configuration error: --aircraft: ' in err and says in err


def test_fit_refuses_speeds_below_the_aircrafts_stall_before_the_fit(tmp_path, monkeypatch,
                                                                    capsys):
    """The default speeds are the UAV's: on c172p (stall 22.6 m/s) every trim would fail,
    minutes each; a configuration error naming --speeds and the range instead, in a
    second, nothing written (and naming --aircraft for a glider, which has no thrust to
    fit). The UAV's own defaults pass the check."""
    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.jsbsim import fit as fit_module

    def no_fit(*a, **k):
        raise AssertionError('the fit ran over speeds the aircraft cannot trim at')
    monkeypatch.setattr(fit_module, 'fit_aircraft', no_fit)
    out = tmp_path / 'c172p.yaml'
    assert main(['jsbsim', 'fit', '--aircraft', 'c172p', '--out', str(out)]) == 2
    err = capsys.readouterr().err
    assert 'configuration error: --speeds: 14, 15.5, 17, 18.5, 20 m/s below' in err
    assert 'stall speed' in err and "default speeds are the package's UAV's" in err
    assert not out.exists()
    assert main(['jsbsim', 'fit', '--aircraft', 'SGS', '--out', str(out)]) == 2   # a glider
    assert "configuration error: --aircraft: 'SGS' has no engine" in capsys.readouterr().err
    v_min, v_stall, clmax = fit_module.lowest_speed('rtr_uav', (0.0, 25.0), V=14.0)
    assert v_min < v_stall < 14.0 and clmax > 1.0
    from robust_traj_ros.jsbsim.fdm import JSBSimError

    def not_installed(*a, **k):       # an error not about the aircraft keeps its words
        raise JSBSimError('the jsbsim package is not installed (pip install jsbsim)')
    monkeypatch.setattr(fit_module, 'lowest_speed', not_installed)
    assert main(['jsbsim', 'fit', '--aircraft', 'c172p', '--out', str(out)]) == 2
    assert ('configuration error: the jsbsim package is not installed'
            in capsys.readouterr().err)          # (before: "--the jsbsim package ...")


def test_fit_writes_the_problem_file_atomically_after_validating_it(tmp_path, monkeypatch):
    from robust_traj_ros.core import atomic
    from robust_traj_ros.core.checks import ConfigError
    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.jsbsim import fit as fit_module
    fit = fit_module.fit_aircraft('rtr_uav', speeds=(15.0, 19.0), gammas_deg=(0.0, 20.0))
    out = tmp_path / 'fitted.yaml'
    out.write_text('previous\n')
    written = []
    real = atomic.write_text
    monkeypatch.setattr(atomic, 'write_text', lambda p, text, **k: written.append(p) or
                        real(p, text, **k))
    fit_module.write_problem(fit, out)
    assert written == [out] and load_problem(out).model.constants['CD0'] == pytest.approx(
        fit.CD0, rel=1e-5)
    assert not atomic.temp_files_in(tmp_path)
    # a fitted problem that does not validate is not written: the old file stays
    good = out.read_text()
    bad = fit_module.problem_dict(fit, 'uav_climb.yaml')
    bad['ocp'] = {'nodes': -1}
    monkeypatch.setattr(fit_module, 'problem_dict', lambda *a: bad)
    with pytest.raises(ConfigError, match='not written.*ocp.nodes'):
        fit_module.write_problem(fit, out)
    assert out.read_text() == good and not atomic.temp_files_in(tmp_path)
    monkeypatch.undo()
    # the directory must exist (the command line checks --out before the fit)
    with pytest.raises(FileNotFoundError):
        fit_module.write_problem(fit, tmp_path / 'missing' / 'f.yaml')


def test_a_fit_that_fails_after_its_trims_exits_3(tmp_path, monkeypatch, capsys):
    """A fit whose arguments passed but that fails itself (too few trims succeed; fitted
    constants that make no valid problem) is exit 3, the code of a failed solve, not 2,
    which says the arguments were wrong (it was 2); nothing is written. ``--template`` is
    loaded before the fit (with --standard-atmosphere it was first read after it)."""
    from robust_traj_ros.apps.cli import main
    from robust_traj_ros.jsbsim import fit as fit_module
    out = tmp_path / 'f.yaml'

    def too_few_trims(aircraft, **kw):       # what fit_aircraft raises then
        raise F.JSBSimError(f'fit of {aircraft}: only 2 of 30 trims succeeded: [...]')
    monkeypatch.setattr(fit_module, 'fit_aircraft', too_few_trims)
    assert main(['jsbsim', 'fit', '--out', str(out)]) == 3
    err = capsys.readouterr().err
    assert 'the fit failed: fit of rtr_uav: only 2 of 30 trims succeeded' in err, err
    assert 'configuration error' not in err and not out.exists()

    def no_fit(*a, **k):
        raise AssertionError('the fit ran before --template was checked')
    monkeypatch.setattr(fit_module, 'fit_aircraft', no_fit)
    assert main(['jsbsim', 'fit', '--standard-atmosphere', '--template', 'nosuch.yaml',
                 '--out', str(out)]) == 2
    assert "configuration error: --template: config file 'nosuch.yaml' not found" in \
        capsys.readouterr().err
    monkeypatch.undo()
    # fitted constants that do not validate as a problem (here: made so)
    fit = fit_module.fit_aircraft('rtr_uav', speeds=(15.0, 19.0), gammas_deg=(0.0, 20.0))
    monkeypatch.setattr(fit_module, 'fit_aircraft', lambda *a, **k: fit)
    real = fit_module.problem_dict

    def negative_cd0(f, template):
        raw = real(f, template)
        raw['constants']['CD0'] = -0.01
        return raw
    monkeypatch.setattr(fit_module, 'problem_dict', negative_cd0)
    assert main(['jsbsim', 'fit', '--out', str(out), '--speeds', '15', '19', '--gammas',
                 '0', '20']) == 3
    err = capsys.readouterr().err
    assert 'the fit failed: ' in err and 'not written' in err and 'CD0' in err, err
    assert not out.exists()


def test_a_latitude_that_is_not_one_is_refused_naming_it(model):
    """``latitude_deg`` of the fit, the stall check and the vehicle: NaN, inf or beyond the
    poles is refused naming the argument and the range (NaN went into JSBSim's initial
    conditions: 'rtr_uav makes no lift' from the stall check, a scipy error from the fit;
    95 deg was taken)."""
    from robust_traj_ros.jsbsim import fit as fit_module
    why = r'^latitude_deg: expected a finite latitude in \(-90, 90\) deg, got '
    for bad in (float('nan'), float('inf'), 95.0, -90.0):
        with pytest.raises(F.JSBSimError, match=why):
            fit_module.fit_aircraft('rtr_uav', speeds=(15.0, 19.0), gammas_deg=(0.0, 20.0),
                                    latitude_deg=bad)
        with pytest.raises(F.JSBSimError, match=why):
            fit_module.lowest_speed('rtr_uav', latitude_deg=bad)
        with pytest.raises(JSBSimVehicleError, match=why):
            JSBSimVehicle(model, [0.015], [0, 0, 100, 0, 0, 17], latitude_deg=bad)
    assert fit_module.lowest_speed('rtr_uav', latitude_deg=-45)[0] > 0


def test_fly_plan_refuses_a_rate_whose_period_is_not_whole_steps(model):
    """JSBSim steps at 2.5 ms by default: 300 Hz (3.33 ms) would be flown as 2.5 ms periods
    (the aircraft 25 % behind the controller's clock); refused, naming the rate. 200 Hz
    (two steps) flies."""
    plan = get_plan(0)
    with pytest.raises(ValueError, match=r'rate_hz: the control period 1/rate_hz = '
                                         r'0.00333333 s is not a whole number of JSBSim'):
        fly_plan(plan, model, model.p0, rate_hz=300.0)
    r = fly_plan(plan, model, model.p0, rate_hz=200.0)
    assert r.failure is None


def test_a_fitted_problem_moves_every_uncertain_constant_with_its_fit():
    """With a template whose m and Tmax are uncertain (uav_climb_np3.yaml), the fitted
    problem's intervals of m and Tmax are the template's fractions of the fitted values
    (they kept the template's 6 kg and 70.6 N, a problem whose constants and nominals
    disagree, which the loader refuses)."""
    from types import SimpleNamespace

    from robust_traj_ros.core.problem import problem_from_dict
    from robust_traj_ros.jsbsim.fit import problem_dict
    fit = SimpleNamespace(mass=2.5, rho=1.2, Tmax=30.0, S=0.5, CD0=0.03, k=0.05,
                          C_L_max=1.2, aircraft='toy')
    raw = problem_dict(fit, 'uav_climb_np3.yaml')
    pb = problem_from_dict(raw)
    q = {p.name: p for p in pb.model.parameters}
    assert (q['m'].nominal, q['m'].lower, q['m'].upper) == pytest.approx((2.5, 2.375, 2.625))
    assert (q['Tmax'].nominal, q['Tmax'].lower) == pytest.approx((30.0, 30.0 * 67.1 / 70.632))
    assert q['CD0'].nominal == 0.03 and pb.model.constants['m'] == 2.5
