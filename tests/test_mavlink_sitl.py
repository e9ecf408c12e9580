"""The simulated UAV as a MAVLink vehicle (robust_traj_ros/mavlink/vehicle.py, robust-traj sitl),
checked with pymavlink and with two clients this project did not write: MAVSDK (4.x, its
bundled libcmavsdk) and MAVProxy (non-interactive, commands on stdin). UDP loopback only.

Tolerances (MAVSDK):
* position: MAVSDK's latitude/longitude equal a GLOBAL_POSITION_INT the simulator sent in
  the last 0.5 s to 1e-9 deg (they are the same 1e-7 deg integers); that message encodes the
  simulator's state of its instant to the int rounding (1e-7 deg = 1.1 cm); relative
  altitude 30 m to 1 mm;
* attitude: roll/pitch/yaw equal a sent ATTITUDE to 1e-3 deg (float32); with the bridge-free
  companion banking +20 deg (right wing down) MAVSDK reports roll +20 +- 0.01 deg, flight mode
  OFFBOARD, and a yaw that increases (a right turn) while the model's chi decreases;
* airspeed 17 m/s to 1e-3 m/s (float32), armed/in-air/flight mode exact.
"""

import math
import os
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip('pymavlink')

from ros_harness import free_port, run_ros  # noqa: E402

from robust_traj_ros.mavlink.link import MavlinkLink, mavlink  # noqa: E402
from robust_traj_ros.mavlink.mapping import euler_to_quaternion  # noqa: E402
from robust_traj_ros.mavlink.offboard import custom_mode_for  # noqa: E402
from robust_traj_ros.mavlink.vehicle import SimVehicle, SitlConfig  # noqa: E402

D = math.radians


class Gcs:
    """A pymavlink ground station on udpin:127.0.0.1:<port> (sysid 255)."""

    def __init__(self, port, **kw):
        self.link = MavlinkLink(f'udpin:127.0.0.1:{port}', 255, 190, allowed_sources=[(1, 1)],
                                **kw)
        self.ml = mavlink()
        self.msgs = []
        self.cursor = 0

    def collect(self, seconds):
        end = time.monotonic() + seconds
        got = []
        while time.monotonic() < end:
            got += self.link.poll(0.01)
        self.msgs += got
        self.cursor = len(self.msgs)
        return got

    def wait(self, mtype, cond=lambda m: True, timeout=3.0):
        """The first matching message after the cursor (already received ones included)."""
        end = time.monotonic() + timeout
        while True:
            for i in range(self.cursor, len(self.msgs)):
                m = self.msgs[i]
                if m.get_type() == mtype and cond(m):
                    self.cursor = i + 1
                    return m
            self.cursor = len(self.msgs)
            if time.monotonic() > end:
                raise AssertionError(f'no {mtype} within {timeout} s')
            self.msgs += self.link.poll(0.01)

    def command(self, cmd, *params, timeout=2.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.cursor = len(self.msgs)
        self.link.send(self.link.mav.command_long_encode(1, 1, cmd, 0, *p))
        return self.wait('COMMAND_ACK', lambda m: m.command == cmd, timeout)

    def setpoint(self, roll, pitch, thrust, yaw=0.0, mask=7):
        q = euler_to_quaternion(roll, pitch, yaw)
        self.link.send(self.link.mav.set_attitude_target_encode(0, 1, 1, mask, q, 0, 0, 0,
                                                                thrust))

    def close(self):
        self.link.close()


@pytest.fixture
def vehicle():
    """A PX4-like simulated vehicle in a thread (speed 1) and a pymavlink GCS."""
    made = []

    def make(**cfg):
        port = free_port()
        gcs = Gcs(port)
        sim = SimVehicle([f'udpout:127.0.0.1:{port}'], config=SitlConfig(**cfg))
        sim.start()
        made.append((sim, gcs))
        return sim, gcs
    yield make
    for sim, gcs in made:
        sim.close()
        gcs.close()


def test_trim_hold_keeps_the_initial_state():
    sim = SimVehicle([f'udpout:127.0.0.1:{free_port()}'], true_cd0=0.0195)
    try:
        x0 = sim.x
        sim.advance_steps(int(20.0 / sim.dt))               # 20 s, not commanded
        x = sim.x
        assert sim.t == pytest.approx(20.0)
        assert x[0] == pytest.approx(17.0 * 20.0, abs=1e-6)   # flies along x at 17 m/s
        assert np.allclose(x[1:], x0[1:], atol=1e-9)          # y, h, chi, gamma, V constant
        m = sim.model
        # the trim is the model's steady state at the true CD0 (not the nominal one)
        xd = np.array(m.f(x0, sim.trim, [0.0195])).ravel()
        assert np.max(np.abs(xd[3:])) < 1e-9
        assert sim.trim[2] == pytest.approx(0.0421257, abs=1e-6)
    finally:
        sim.close()


def test_px4_commands_setpoints_and_failsafe(vehicle):
    sim, gcs = vehicle()
    ml = gcs.ml
    hb = gcs.wait('HEARTBEAT')
    assert hb.type == ml.MAV_TYPE_FIXED_WING and hb.autopilot == ml.MAV_AUTOPILOT_PX4
    assert hb.base_mode & 128 and hb.custom_mode == custom_mode_for('px4', 'ALTCTL')
    # message intervals: 100 Hz, off, default (30 Hz)
    lpn = ml.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    assert gcs.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 1e4).result == 0
    gcs.collect(0.1)
    n100 = sum(m.get_type() == 'LOCAL_POSITION_NED' for m in gcs.collect(0.5))
    assert 35 <= n100 <= 65, n100
    assert gcs.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, -1).result == 0
    gcs.collect(0.05)
    assert not any(m.get_type() == 'LOCAL_POSITION_NED' for m in gcs.collect(0.3))
    assert gcs.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, lpn, 0).result == 0
    n30 = sum(m.get_type() == 'LOCAL_POSITION_NED' for m in gcs.collect(0.5))
    assert 10 <= n30 <= 20, n30
    assert gcs.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, 99999, 1e5).result == \
        ml.MAV_RESULT_DENIED
    # REQUEST_MESSAGE, an unsupported command
    assert gcs.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_AUTOPILOT_VERSION).result == 0
    av = gcs.wait('AUTOPILOT_VERSION')
    assert av.capabilities & ml.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.command(ml.MAV_CMD_REQUEST_MESSAGE, ml.MAVLINK_MSG_ID_HOME_POSITION).result == 0
    home = gcs.wait('HOME_POSITION')
    assert home.latitude == int(round(47.397742e7))
    assert gcs.command(ml.MAV_CMD_NAV_TAKEOFF).result == ml.MAV_RESULT_UNSUPPORTED
    # OFFBOARD without a setpoint stream: refused, with a STATUSTEXT
    ack = gcs.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert ack.result == ml.MAV_RESULT_TEMPORARILY_REJECTED
    texts = [m.text for m in gcs.msgs[-20:] if m.get_type() == 'STATUSTEXT']
    assert any('Offboard' in t for t in texts), texts        # sent just before the ACK
    # invalid setpoints are refused by the vehicle
    gcs.setpoint(0.0, 0.0, 1.5)
    q_bad = [math.nan, 0.0, 0.0, 0.0]
    gcs.link.send(gcs.link.mav.set_attitude_target_encode(0, 1, 1, 7, q_bad, 0, 0, 0, 0.5))
    # stream a right bank: roll +20 deg (right wing down), trim alpha, trim thrust
    alpha = (sim.trim[0] - 0.3) / 5.0
    t_end = time.monotonic() + 1.3
    while time.monotonic() < t_end:
        gcs.setpoint(D(20), alpha, sim.trim[2])
        gcs.collect(0.05)
    assert sim.counters['setpoints_rejected'] == 1            # the NaN one (not finite)
    ack = gcs.command(ml.MAV_CMD_DO_SET_MODE, 1, 6, 0)
    assert ack.result == ml.MAV_RESULT_ACCEPTED
    gcs.wait('HEARTBEAT', lambda m: m.custom_mode == custom_mode_for('px4', 'OFFBOARD'))
    chi0 = sim.x[3]
    t_end = time.monotonic() + 1.0
    while time.monotonic() < t_end:
        gcs.setpoint(D(20), alpha, sim.trim[2])
        gcs.collect(0.05)
    att = [m for m in gcs.msgs if m.get_type() == 'ATTITUDE'][-1]
    assert att.roll == pytest.approx(D(20), abs=1e-6)          # the vehicle banks right
    assert sim.x[3] < chi0 - 0.05                               # chi decreases: right turn
    lp = [m for m in gcs.msgs if m.get_type() == 'LOCAL_POSITION_NED'][-1]
    assert lp.vy > 0.5                                          # moving east of north
    # stop streaming: PX4's offboard-loss failsafe (1 s) switches to POSCTL
    t_last = sim.setpoint['t']
    hb = gcs.wait('HEARTBEAT', lambda m: m.custom_mode == custom_mode_for('px4', 'POSCTL'),
                  timeout=3.0)
    t_fs = [t for t, name, _ in sim._mode_log if name == 'POSCTL'][-1]
    assert 1.0 < t_fs - t_last <= 1.05
    assert sim.counters['offboard_loss'] == 1
    # disarming in the air: refused unless forced; arming
    assert gcs.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0).result == ml.MAV_RESULT_DENIED
    assert gcs.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196).result == 0
    gcs.wait('HEARTBEAT', lambda m: not m.base_mode & 128)
    assert gcs.command(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1).result == 0
    gcs.wait('HEARTBEAT', lambda m: m.base_mode & 128)


def test_arduplane_guided(vehicle):
    sim, gcs = vehicle(autopilot='ardupilot', offboard_loss_timeout_s=0.5)
    ml = gcs.ml
    hb = gcs.wait('HEARTBEAT')
    assert hb.autopilot == ml.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.custom_mode == 7   # CRUISE
    # GUIDED needs no stream first
    assert gcs.command(ml.MAV_CMD_DO_SET_MODE, 1, 15).result == 0
    gcs.wait('HEARTBEAT', lambda m: m.custom_mode == 15)
    for _ in range(10):
        gcs.setpoint(D(-15), 0.05, 0.3)                         # left bank
        gcs.collect(0.05)
    assert sim.commanded and sim.vehicle.u_applied[1] == pytest.approx(D(15))
    gcs.collect(0.8)                                            # guided timeout (0.5 s here)
    assert sim.mode == 'GUIDED' and not sim.commanded           # stays GUIDED, flies level
    assert sim.vehicle.u_applied[1] == 0.0


# ------------------------------------------------------------------ MAVSDK
def body_mavsdk():
    """MAVSDK 4.x (its bundled libcmavsdk, in-process) connects to the simulator; a pymavlink
    companion banks the vehicle right in OFFBOARD; every MAVSDK reading is compared with
    what the simulator sent and with its state."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    out = {}
    port, cport = free_port(), free_port()
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    out['mavsdk_version'] = m.version()
    out['connection_result'] = int(m.add_any_connection(f'udpin://127.0.0.1:{port}'))
    sim = SimVehicle([f'udpout:127.0.0.1:{port}', f'udpin:127.0.0.1:{cport}'],
                     initial_state=[0.0, 0.0, 30.0, D(30.0), 0.0, 17.0])
    sim.start()
    comp = MavlinkLink(f'udpout:127.0.0.1:{cport}', 1, 191, allowed_sources=[(1, 1)])
    try:
        system = m.first_autopilot(10.0)
        out['found'] = system is not None
        tel = Telemetry(system)
        time.sleep(1.5)

        def read():
            pos, att, fw = tel.position(), tel.attitude_euler(), tel.fixedwing_metrics()
            snap = sim.snapshot()
            gpi = list(sim.sent['GLOBAL_POSITION_INT'])
            atts = list(sim.sent['ATTITUDE'])
            r = {'t_sim': snap['t'], 'armed': tel.armed(), 'flight_mode': int(tel.flight_mode()),
                 'in_air': tel.in_air(), 'airspeed': fw.airspeed_m_s,
                 'throttle': fw.throttle_percentage, 'lat': pos.latitude_deg,
                 'lon': pos.longitude_deg, 'rel_alt': pos.relative_altitude_m,
                 'abs_alt': pos.absolute_altitude_m, 'roll': att.roll_deg,
                 'pitch': att.pitch_deg, 'yaw': att.yaw_deg, 'x': snap['x'], 'u': snap['u']}
            # which sent GLOBAL_POSITION_INT is it, and how old
            best = min(reversed(gpi), key=lambda g: abs(g[2] * 1e-7 - pos.latitude_deg) +
                       abs(g[3] * 1e-7 - pos.longitude_deg))
            r['gpi_lat_err'] = abs(best[2] * 1e-7 - pos.latitude_deg)
            r['gpi_lon_err'] = abs(best[3] * 1e-7 - pos.longitude_deg)
            r['gpi_age'] = snap['t'] - best[0]
            r['gpi_rel_alt'] = best[5] / 1000.0
            # the state of that instant -> lat/lon by the documented flat-earth formula
            hist = list(sim.history)
            ht = np.array([h[0] for h in hist])
            if len(hist) > 1 and ht[0] <= best[0]:
                X = np.array([h[1] for h in hist])
                k = min(max(int(np.searchsorted(ht, best[0])), 1), len(ht) - 1)
                w = (best[0] - ht[k - 1]) / (ht[k] - ht[k - 1])      # (extrapolates <= 1 step)
                x = X[k - 1] + w * (X[k] - X[k - 1])
                from robust_traj_ros.mavlink.mapping import state_to_ned
                (n, e, _), _ = state_to_ned(x, sim.config.frame)
                lat0, lon0, _ = sim.config.home
                lat = lat0 + math.degrees(n / 6378137.0)
                lon = lon0 + math.degrees(e / (6378137.0 * math.cos(math.radians(lat0))))
                r['state_lat_err_m'] = abs(lat - best[2] * 1e-7) * 111e3
                r['state_lon_err_m'] = abs(lon - best[3] * 1e-7) * 111e3 * math.cos(D(lat0))
            besta = min(reversed(atts), key=lambda a: abs(math.degrees(a[2]) - att.roll_deg) +
                        abs(math.degrees(a[3]) - att.pitch_deg) +
                        abs(math.degrees(a[4]) - att.yaw_deg))
            r['att_err_deg'] = max(abs(math.degrees(besta[2]) - att.roll_deg),
                                   abs(math.degrees(besta[3]) - att.pitch_deg),
                                   abs(math.degrees(besta[4]) - att.yaw_deg))
            r['att_age'] = snap['t'] - besta[0]
            return r

        out['trim'] = read()
        out['flight_mode_names'] = {'ALTCTL': int(FlightMode.ALTCTL),
                                    'OFFBOARD': int(FlightMode.OFFBOARD),
                                    'POSCTL': int(FlightMode.POSCTL)}
        # a companion banks right (+20 deg roll) in OFFBOARD
        alpha = (sim.trim[0] - 0.3) / 5.0
        q = euler_to_quaternion(D(20), alpha, 0.0)
        stop = threading.Event()

        def stream():
            while not stop.is_set():
                comp.send(comp.mav.set_attitude_target_encode(0, 1, 1, 7, q, 0, 0, 0,
                                                              float(sim.trim[2])))
                comp.poll(0.05)
        th = threading.Thread(target=stream, daemon=True)
        th.start()
        time.sleep(1.3)
        comp.send(comp.mav.command_long_encode(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0))
        time.sleep(1.0)
        out['turn1'] = read()
        time.sleep(0.5)
        out['turn2'] = read()
        stop.set()
        th.join(2)
        sim.set_mode('POSCTL')                    # the pilot takes over
        time.sleep(1.5)
        out['pilot'] = read()
    finally:
        sim.close()
        comp.close()
        m.destroy()
    return out


def test_mavsdk_sees_the_simulated_vehicle():
    pytest.importorskip('mavsdk')
    r = run_ros('test_mavlink_sitl:body_mavsdk', timeout=60)
    assert r['found'] and r['connection_result'] == 0 and r['mavsdk_version'].startswith('v4')
    fm = r['flight_mode_names']
    trim = r['trim']
    assert trim['armed'] is True and trim['in_air'] is True
    assert trim['flight_mode'] == fm['ALTCTL']
    assert trim['gpi_lat_err'] < 1e-9 and trim['gpi_lon_err'] < 1e-9 and trim['gpi_age'] < 0.5
    assert trim['state_lat_err_m'] < 0.012 and trim['state_lon_err_m'] < 0.012
    assert trim['rel_alt'] == pytest.approx(30.0, abs=1e-3)
    assert trim['abs_alt'] == pytest.approx(518.0, abs=1e-3)
    assert trim['att_err_deg'] < 1e-3 and trim['att_age'] < 0.5
    assert trim['roll'] == pytest.approx(0.0, abs=1e-3)
    assert trim['yaw'] == pytest.approx(-30.0, abs=1e-3)          # heading 330 deg = chi 30 deg
    assert trim['airspeed'] == pytest.approx(17.0, abs=1e-3)
    t1, t2 = r['turn1'], r['turn2']
    for t in (t1, t2):
        assert t['flight_mode'] == fm['OFFBOARD']
        assert t['roll'] == pytest.approx(20.0, abs=0.01)           # right wing down, positive
        assert t['att_err_deg'] < 1e-3 and t['gpi_lat_err'] < 1e-9
    assert t2['yaw'] > t1['yaw'] + 2.0                              # heading increases: right
    assert t2['x'][3] < t1['x'][3] - 0.03                           # and chi decreases
    assert r['pilot']['flight_mode'] == fm['POSCTL']


# ---------------------------------------------------------------- MAVProxy
def _mavproxy():
    exe = shutil.which('mavproxy.py') or os.path.join(os.path.dirname(sys.executable),
                                                      'mavproxy.py')
    return exe if os.path.exists(exe) else None


def test_mavproxy_commands_the_simulated_vehicle(tmp_path):
    exe = _mavproxy()
    if exe is None:
        pytest.skip('MAVProxy not installed (pip install --no-deps MAVProxy pyserial)')
    port = free_port()
    sim = SimVehicle([f'udpout:127.0.0.1:{port}'])
    sim.start()
    env = dict(os.environ, HOME=str(tmp_path))
    proc = subprocess.Popen(
        [sys.executable, exe, f'--master=udpin:127.0.0.1:{port}', '--no-state',
         '--default-modules=mode,arm,cmdlong', '--target-system=1', '--target-component=1'],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=env, bufsize=1, start_new_session=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()

    def wait_for(text, timeout=8.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(text in ln for ln in list(lines)):
                return True
            time.sleep(0.05)
        return False

    def send(cmd):
        proc.stdin.write(cmd + '\n')
        proc.stdin.flush()

    try:
        assert wait_for('Detected vehicle 1:1'), ''.join(lines)
        assert wait_for('Mode ALTCTL')
        send('long DO_SET_MODE 1 3 0')                    # PX4 main mode 3 = POSCTL
        assert wait_for('Mode POSCTL'), ''.join(lines)
        assert sim.mode == 'POSCTL'
        send('disarm')                                    # in the air: refused
        assert wait_for('COMPONENT_ARM_DISARM: DENIED'), ''.join(lines)
        assert sim.armed
        send('disarm force')
        assert wait_for('DISARMED'), ''.join(lines)
        assert not sim.armed
        send('arm throttle')
        end = time.monotonic() + 5
        while not sim.armed and time.monotonic() < end:
            time.sleep(0.05)
        assert sim.armed
    finally:
        try:
            os.killpg(proc.pid, 15)
            proc.wait(5)
        except Exception:  # noqa: BLE001
            os.killpg(proc.pid, 9)
        sim.close()
    assert sim.counters['rx_COMMAND_LONG'] >= 4


# --------------------------------------------------------------------- CLI
def test_sitl_cli(tmp_path):
    port = free_port()
    gcs = Gcs(port)
    log = tmp_path / 'sim.json'
    try:
        p = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.sitl', '--connect',
                            f'udpout:127.0.0.1:{port}', '--duration', '2', '--speed', '4',
                            '--true-cd0', '0.0195', '--json', '--log', str(log)],
                           capture_output=True, text=True, timeout=60)
        got = gcs.collect(0.2)
    finally:
        gcs.close()
    assert p.returncode == 0, p.stderr
    import json
    s = json.loads(p.stdout)
    assert s['t'] >= 2.0 and s['mode'] == 'ALTCTL' and s['true_cd0'] == 0.0195
    assert s['state']['h'] == pytest.approx(30.0, abs=1e-9)
    data = json.loads(log.read_text())
    assert len(data['history']) >= 55 and data['setpoints'] == []
    assert any(m.get_type() == 'HEARTBEAT' for m in gcs.msgs + got)
    bad = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.sitl', '--connect',
                          'udpout:192.0.2.1:14540', '--duration', '1'],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and 'loopback' in bad.stderr
    bad = subprocess.run([sys.executable, '-m', 'robust_traj_ros.apps.sitl', '--true-cd0',
                          '0.5', '--duration', '1'], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and '--true-cd0: 0.5 is outside' in bad.stderr


def test_sitl_subcommand_options():
    import argparse

    from robust_traj_ros.apps import sitl
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest='command')
    sitl.register(sub)
    a = ap.parse_args(['sitl', '--connect', 'udpout:127.0.0.1:1', '--connect',
                       'udpin:127.0.0.1:2', '--true-cd0', '0.0195', '--speed', '3',
                       '--duration', '9'])
    assert a.func is sitl.run and a.connect == ['udpout:127.0.0.1:1', 'udpin:127.0.0.1:2']
    assert (a.true_cd0, a.speed, a.duration, a.autopilot) == (0.0195, 3.0, 9.0, 'px4')
