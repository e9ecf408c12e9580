"""The JSBSim aircraft through the package's loops: the flown loop (vehicle injected), the
ROS nodes (``fly --vehicle jsbsim``), ``stress --vehicle jsbsim``, the campaign's
``loop.vehicle`` and ``sitl --vehicle jsbsim``.

Skipped only where the jsbsim package cannot be imported. Independent checks: the point
mass injected as an instance flies bit for bit as the default one; the vehicle's response
does not depend on how a hold is cut into steps; the flights through the nodes meet the
targets of docs/jsbsim.md and the estimate approaches the truth; the stress table's
deviation from the aircraft's own nominal flight is the point-mass prediction S (p - p0)
for case 0 and a fraction of it for case 3; the 6-DOF level hold of sitl keeps its
altitude and a commanded bank turns it the right way.
"""
import json
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time

import numpy as np
import pytest

pytest.importorskip('jsbsim')

from plan_cache import get_plan, problem  # noqa: E402
from ros_harness import free_port, run_ros  # noqa: E402

import robust_traj_ros.jsbsim  # noqa: E402, F401  (registers the vehicle)
from robust_traj_ros.core.checks import ConfigError  # noqa: E402
from robust_traj_ros.core.evaluation.flight import (  # noqa: E402
    LoopSettings,
    fly_loop,
    vehicle_factory,
    vehicle_names,
)
from robust_traj_ros.core.sim.vehicle import VehicleSim  # noqa: E402
from robust_traj_ros.jsbsim.vehicle import JSBSimVehicle  # noqa: E402

CD0_LO, CD0_HI = 0.0105, 0.0195


@pytest.fixture(scope='module')
def model():
    return problem().model


# ------------------------------------------------------------ the flown loop
def test_vehicle_registry_names_fields_and_options():
    assert vehicle_names()[:2] == ('point_mass', 'jsbsim')
    assert vehicle_factory('point_mass') is VehicleSim
    f = vehicle_factory('jsbsim')
    assert f.func is JSBSimVehicle and f.keywords == {'aircraft': 'rtr_uav'}
    with pytest.raises(ConfigError, match=r"^loop\.vehicle: 'cart' is not a registered"):
        vehicle_factory('cart', prefix='loop.')
    with pytest.raises(ConfigError, match=r"^aircraft: 'nope' not found"):
        vehicle_factory('jsbsim', {'aircraft': 'nope'})
    with pytest.raises(ConfigError, match=r'^aircraft: the point_mass vehicle takes no'):
        vehicle_factory('point_mass', {'aircraft': 'rtr_uav'})


def test_injected_instance_flies_as_the_default_vehicle(model):
    """The point mass given as an instance (with its own seeded noise) flies bit for bit as
    the loop's default factory; a vehicle at another true parameter is refused."""
    plan = get_plan(3)
    st = LoopSettings(noise_std={'h': 0.05, 'V': 0.05})
    a = fly_loop(plan, model, [CD0_HI], st, seed=3)
    sim = VehicleSim(model, [CD0_HI], plan.x[0] + 1.0, st.physics_step, noise_std=st.noise_std,
                     seed=3)
    b = fly_loop(plan, model, [CD0_HI], st, seed=3, vehicle=sim)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    with pytest.raises(ValueError, match='true parameter'):
        fly_loop(plan, model, [CD0_LO], st, vehicle=sim)


def test_held_command_response_does_not_depend_on_how_steps_cut_it(model):
    """A staircase of commands (20 ms holds) stepped once per hold and in uneven pieces:
    the same flight (the rates fed forward come from the holds, not the calls)."""
    x0 = [0.0, 0.0, 60.0, 0.0, 0.0, 17.0]
    a = JSBSimVehicle(model, [0.015], x0, dt=0.002)
    b = JSBSimVehicle(model, [0.015], x0, dt=0.002)
    u0 = a.u_trim.copy()
    for k in range(40):
        u = u0 + np.array([0.004 * k, -0.01 * k, 0.003 * k])     # ramps, held 20 ms each
        a.step(u, 0.02)
        for piece in (0.006, 0.002, 0.012):
            b.step(u, piece)
    assert a.t == pytest.approx(b.t) and np.allclose(a.x, b.x, rtol=0, atol=1e-9)
    # the rates were fed forward: without them the ramps lag
    c = JSBSimVehicle(model, [0.015], x0, dt=0.002, feed_forward=False)
    for k in range(40):
        c.step(u0 + np.array([0.004 * k, -0.01 * k, 0.003 * k]), 0.02)
    assert np.max(np.abs(c.x - a.x)) > 1e-3


def test_launch_takes_the_first_command_after_holds_and_cd0_changes_in_flight(model):
    """Held on the rail with one command, the aircraft launches with the first command it
    is stepped with (as the simulator node does: trim while held, then the plan's u(0));
    a new true CD0 takes effect at the next step."""
    plan = get_plan(3)
    v = JSBSimVehicle(model, [CD0_LO], plan.x[0], dt=0.002)
    v.hold(v.u_trim, 0.02)
    v.hold(v.u_trim, 0.02)
    u0 = plan.u[0]
    v.step(u0, 0.002)
    q = v.quantities
    assert q['C_L'] == pytest.approx(u0[0], abs=0.01)
    assert q['T_x'] / v.Tmax == pytest.approx(u0[2], abs=0.01)
    assert v.fdm['aero/cd0-scale'] == pytest.approx(CD0_LO / 0.015)
    v.p_true[0] = CD0_HI
    v.step(u0, 0.02)
    assert v.fdm['aero/cd0-scale'] == pytest.approx(CD0_HI / 0.015)


# ---------------------------------------------------------------- the nodes
def body_fly_jsbsim(cd0):
    """``robust-traj fly --vehicle jsbsim --true-cd0 CD0 --json`` in this process (its
    parser, its nodes, sim time, the shipped problem)."""
    from robust_traj_ros.apps import cli
    with tempfile.TemporaryFile('w+') as out:      # the result goes to fd 1 (print_output)
        sys.stdout.flush()
        saved = os.dup(1)
        os.dup2(out.fileno(), 1)
        try:
            rc = cli.main(['fly', '--vehicle', 'jsbsim', '--true-cd0', str(cd0), '--json',
                           '--out-dir', ''])
        finally:
            sys.stdout.flush()
            os.dup2(saved, 1)
            os.close(saved)
        out.seek(0)
        return {'rc': rc, 'summary': json.loads(out.read())}


def test_fly_through_the_nodes_on_jsbsim_meets_the_target():
    """Case 3 (planner, drag EKF, controller at 50 Hz) against the 6-DOF aircraft at
    CD0 x 1.3: within 0.5 m in x of the plan, h at tf within 1 m, the estimate within 5 %
    of the truth (it absorbs the 6-DOF's lower effective induced drag)."""
    r = run_ros('test_jsbsim_loop:body_fly_jsbsim', {'cd0': CD0_HI}, timeout=300)
    assert r['rc'] == 0
    s = r['summary']
    assert (s['vehicle'], s['aircraft'], s['cd0_true']) == ('jsbsim', 'rtr_uav', CD0_HI)
    assert s['sim_failure'] is None and s['controls_within_bounds']
    assert s['x_dev_max_m'] < 0.5 and abs(s['final_error']['h']) < 1.0, s
    assert abs(s['cd0_estimate'] / CD0_HI - 1) < 0.05
    assert s['flight_time_s'] >= s['tf']
    for key in ('max_abs_deviation', 'final_state', 'watchdog_events', 'estimator_updates'):
        assert key in s


def test_fly_rejects_a_bad_vehicle_choice_before_any_node_starts():
    from robust_traj_ros.apps import cli
    with pytest.raises(SystemExit):                       # argparse: not a choice
        cli.main(['fly', '--vehicle', 'x6'])
    assert cli.main(['fly', '--aircraft', 'rtr_uav']) == 2           # point mass
    assert cli.main(['fly', '--vehicle', 'jsbsim', '--aircraft', 'nope']) == 2


# ------------------------------------------------------------------- stress
def test_stress_on_jsbsim_against_the_nominal_flight_and_the_prediction(capsys):
    """The stress table on the 6-DOF (one seed, cases 0 and 3): case 0 drifts from the
    aircraft's nominal flight as the point mass predicts, case 3 cancels most of it."""
    from robust_traj_ros.apps.stress import format_stress_jsbsim, run_stress_jsbsim
    pb = problem()
    plans = {'0': get_plan(0), '3': get_plan(3)}
    s = run_stress_jsbsim(pb, seeds=(0,), plans=plans, progress=lambda m: None)
    assert (s['vehicle'], s['aircraft'], s['scales']) == ('jsbsim', 'rtr_uav', [0.7, 1.0, 1.3])
    rows = {(k, w['scale']): w for k, c in s['cases'].items() for w in c['rows']}
    assert set(rows) == {(k, sc) for k in ('0', '3') for sc in (0.7, 1.0, 1.3)}
    for (k, sc), w in rows.items():
        assert w['runs'] == 1 and not w['failures']
        assert w['p_true'] == pytest.approx(0.015 * sc)
        # the final sample lies in [0, tf] (FlightResult.final_index), so x(tf) is one of
        # the deviations whose largest is x dev
        assert abs(w['x_tf_plan_m']) <= w['x_dev_plan_m'] + 1e-12
        if sc == 1.0:
            assert w['x_dev_nominal_m'] == 0.0 and w['x_pred_m'] == 0.0
    for sc in (0.7, 1.3):
        r0, r3 = rows[('0', sc)], rows[('3', sc)]
        assert r0['x_dev_nominal_m'] == pytest.approx(r0['x_pred_m'], rel=0.25)
        assert r3['x_dev_nominal_m'] < 0.3 * r0['x_dev_nominal_m']
        assert set(r3['terminal_error']) == {'h', 'chi', 'gamma', 'V'}
    table = format_stress_jsbsim(s)
    assert 'JSBSim rtr_uav' in table and len(table.splitlines()) == 5 + 6
    from robust_traj_ros.apps import cli
    assert cli.main(['stress', '--aircraft', 'rtr_uav']) == 2         # point mass


# ----------------------------------------------------------------- campaign
def _campaign(**loop):
    from robust_traj_ros.campaign import spec_from_dict
    return spec_from_dict({
        'name': 'jsbsim_campaign', 'problem': {'config': 'uav_climb.yaml',
                                               'overrides': {'ocp.nodes': 30}},
        'cases': [3], 'dispersions': {'CD0': {'dist': 'grid', 'values': [CD0_LO, CD0_HI]}},
        'samples': 1, 'loop': loop, 'report': {'figures': False}})


@pytest.mark.parametrize('loop, message', [
    ({'vehicle': 'x6'}, r"loop\.vehicle: 'x6' is not a registered vehicle"),
    ({'aircraft': 'rtr_uav'}, r'loop\.aircraft: the point_mass vehicle takes no'),
    ({'vehicle': 'jsbsim', 'aircraft': 'nope'}, r"loop\.aircraft: 'nope' not found"),
    ({'vehicle': 'jsbsim', 'aircraft': 'c172p'}, r"loop\.aircraft: 'c172p' has no CD0 scale"),
    ({'vehicle': 'jsbsim', 'aircraft': 7}, r'loop\.aircraft: expected a non-empty string'),
    ({'vehicle': 'jsbsim', 'simulator': 'ideal', 'estimator': False},
     r'loop\.vehicle: jsbsim needs loop\.simulator: flown'),
    ({'vehicle': 'jsbsim', 'physics_dt': 0.05, 'rate_hz': 20},
     r'loop\.physics_dt: 0\.05 s is outside'),
])
def test_campaign_vehicle_field_is_validated(loop, message):
    with pytest.raises(ConfigError, match=message):
        _campaign(**loop)


def test_campaign_truth_only_dispersion_is_refused_on_jsbsim():
    from robust_traj_ros.campaign import spec_from_dict
    with pytest.raises(ConfigError, match=r'dispersions\.m: the jsbsim vehicle flies its own'):
        spec_from_dict({'problem': {'config': 'uav_climb.yaml'}, 'cases': [3],
                        'dispersions': {'m': {'dist': 'grid', 'values': [6.0, 6.3]}},
                        'loop': {'vehicle': 'jsbsim'}})


def test_campaign_flies_jsbsim_and_its_workers_get_the_vehicle():
    """The vehicle field changes the hash (a point-mass spec keeps the hash it had without
    the field); a batch flies on JSBSim; the run context unpickled in a fresh interpreter
    (a Dask worker) brings the jsbsim vehicle with it."""
    from robust_traj_ros.campaign.runner import batch_job, plan_jobs, run_context
    from robust_traj_ros.campaign.worker import run_batch, solve_plan
    pm, pm2, js = _campaign(), _campaign(vehicle='point_mass'), _campaign(vehicle='jsbsim')
    assert pm.hash == pm2.hash != js.hash
    assert 'vehicle' not in pm.fingerprint()['loop']
    assert js.loop.vehicle == 'jsbsim' and js.loop.aircraft == 'rtr_uav'
    ctx = run_context(js)
    assert ctx.vehicle.func is JSBSimVehicle and run_context(pm).vehicle is None
    jobs, job_of = plan_jobs(js)
    guess = solve_plan(jobs[jobs[job_of[(0, 3)]].guess])
    plan = solve_plan(jobs[job_of[(0, 3)]], guess)
    assert plan['ok']
    res = run_batch(ctx, batch_job(js, js.batches()[0]), plan)
    rows = res['rows']
    assert [r['true_CD0'] for r in rows] == [CD0_LO, CD0_HI]
    for r in rows:
        assert r['ok'], r['error']
        assert r['x_dev_max_m'] < 0.5 and abs(r['final_dev_h']) < 1.0, r
        assert abs(r['final_dev_x']) <= r['x_dev_max_m'] + 1e-12, r     # final_index
    code = ('import pickle, sys; ctx = pickle.loads(sys.stdin.buffer.read()); '
            'print(ctx.vehicle.func.__module__, "robust_traj_ros.jsbsim" in sys.modules)')
    out = subprocess.run([sys.executable, '-c', code], input=pickle.dumps(ctx),
                         capture_output=True, timeout=120)
    assert out.returncode == 0, out.stderr.decode()
    assert out.stdout.decode().split() == ['robust_traj_ros.jsbsim.vehicle', 'True']


# --------------------------------------------------------------------- sitl
def test_sitl_on_jsbsim_holds_level_and_turns_on_a_bank_setpoint():
    """The MAVLink vehicle on the 6-DOF: not commanded it holds level flight (its hold law
    on the point mass's trim), and an OFFBOARD stream of roll +20 deg (right wing down)
    turns it right; ATTITUDE reports the airframe's own roll."""
    from test_mavlink_sitl import Gcs

    from robust_traj_ros.mavlink.vehicle import SimVehicle
    port = free_port()
    gcs = Gcs(port)
    sim = SimVehicle([f'udpout:127.0.0.1:{port}'], true_cd0=CD0_HI, vehicle='jsbsim')
    try:
        assert sim.summary()['vehicle'] == 'jsbsim' and sim.summary()['aircraft'] == 'rtr_uav'
        x0 = sim.x
        sim.advance_steps(int(3.0 / sim.dt))
        assert sim.x[2] == pytest.approx(x0[2], abs=0.1) and sim.x[5] == pytest.approx(17.0,
                                                                                  abs=0.1)
        sim.start()
        ml = gcs.ml
        gcs.wait('HEARTBEAT', timeout=5.0)
        alpha = (sim.trim[0] - 0.3) / 5.0
        t_end = time.monotonic() + 1.3
        while time.monotonic() < t_end:
            gcs.setpoint(math.radians(20), alpha, sim.trim[2])
            gcs.collect(0.05)
        assert gcs.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0).result == ml.MAV_RESULT_ACCEPTED
        chi0 = sim.x[3]
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            gcs.setpoint(math.radians(20), alpha, sim.trim[2])
            gcs.collect(0.05)
        assert sim.x[3] < chi0 - 0.05                       # chi decreases: a right turn
        att = [m for m in gcs.msgs if m.get_type() == 'ATTITUDE'][-1]
        assert att.roll == pytest.approx(math.radians(20), abs=math.radians(3))
        assert sim.vehicle.failure is None
    finally:
        sim.close()
        gcs.close()


def test_sitl_cli_on_jsbsim(tmp_path):
    """Three at once (a loaded machine): each ends with 0, none crashes after its output
    (JSBSim's objects freed in the interpreter's teardown did, SIGSEGV)."""
    procs = [subprocess.Popen([sys.executable, '-m', 'robust_traj_ros.apps.sitl', '--connect',
                               f'udpout:127.0.0.1:{free_port()}', '--duration', '2', '--speed',
                               '2', '--vehicle', 'jsbsim', '--true-cd0', '0.0195', '--json'],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(3)]
    outs = [p.communicate(timeout=120) for p in procs]
    for p, (_, err) in zip(procs, outs):
        assert p.returncode == 0, err
    s = json.loads(outs[0][0])
    assert (s['vehicle'], s['aircraft'], s['true_cd0']) == ('jsbsim', 'rtr_uav', 0.0195)
    assert s['t'] >= 2.0 and s['failure'] is None
    assert s['state']['h'] == pytest.approx(30.0, abs=0.1)
    for args in (['--aircraft', 'rtr_uav'], ['--vehicle', 'jsbsim', '--aircraft', 'nope']):
        bad = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.sitl', '--duration',
                              '1', *args], capture_output=True, text=True, timeout=120)
        assert bad.returncode == 2 and 'aircraft' in bad.stderr, bad.stderr
