"""The MAVLink bridge against a hijack and against an actuator-breaking controller.

* Spoofing: five sockets send heartbeats with the vehicle's ids (1/1) to the bridge's port
  at 250 Hz each, claiming POSCTL, while the real vehicle flies OFFBOARD: every setpoint the
  bridge sends reaches the real vehicle, none reaches a spoofer, the bridge stays
  ``active`` (the spoofed mode change is not taken), and the link state reports the
  conflicting senders. Real UDP sockets on loopback, the bridge's ROS-free session.
* Rate limits: a controller bang-banging mu between -30 and +30 deg at 50 Hz reaches the
  vehicle as a small oscillation near its first value: each setpoint's roll moves at most
  ``rate_limit_factor`` x the mu rate limit of the problem file (30 deg/s, read from the
  YAML here) x the time since the previous setpoint (1.2 deg per 20 ms), not 60 deg; the
  plan's first control after the hold is only bounded.
"""

import math
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip('pymavlink')

from ros_harness import free_port  # noqa: E402
from test_mavlink_session import VEHICLE, Rig, from_vehicle  # noqa: E402

from robust_traj_ros.core.problem import load_problem  # noqa: E402
from robust_traj_ros.mavlink.link import MavlinkLink, mavlink  # noqa: E402
from robust_traj_ros.mavlink.offboard import SupervisorConfig, custom_mode_for  # noqa: E402
from robust_traj_ros.mavlink.session import (  # noqa: E402
    BridgeSession,
    SessionConfig,
    SessionOutputs,
)

ML = mavlink()
MODEL = load_problem().model
CONFIG = yaml.safe_load((Path(__file__).resolve().parents[1] / 'config' / 'uav_climb.yaml')
                        .read_text())
MU_RATE = math.radians(CONFIG['controls']['mu']['rate'][1])        # 30 deg/s in the file


class Outputs(SessionOutputs):
    def __init__(self):
        self.link_states = []

    def ros_time(self):
        return time.monotonic()             # the host's clock, the controller's too

    def publish_link_state(self, text):
        self.link_states.append(text)


def _heartbeat(mav, mode):
    return mav.heartbeat_encode(ML.MAV_TYPE_FIXED_WING, ML.MAV_AUTOPILOT_PX4, 129,
                                custom_mode_for('px4', mode), 4)


def test_spoofed_heartbeats_neither_steal_nor_redirect_setpoints():
    port = free_port()
    bridge_link = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)])
    vehicle = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    spoofers = []
    for _ in range(5):
        sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sk.bind(('127.0.0.1', 0))
        sk.setblocking(False)
        spoofers.append(sk)
    spoof_mav = ML.MAVLink(None, srcSystem=1, srcComponent=1)     # the vehicle's ids
    out = Outputs()
    cfg = SessionConfig(tuple(MODEL.control_names), tuple(MODEL.u_lb), tuple(MODEL.u_ub),
                        supervisor=SupervisorConfig(), rate_lower=tuple(MODEL.rate_lb),
                        rate_upper=tuple(MODEL.rate_ub))
    session = BridgeSession(cfg, bridge_link, out)
    received = 0                       # SET_ATTITUDE_TARGETs at the real vehicle
    spoof_rx = [0] * len(spoofers)
    states = set()
    try:
        t_start = time.monotonic()
        next_tel = next_ctl = next_spoof = next_hb = t_start
        boot_ms = 1000
        spoofing_from = t_start + 0.5  # the vehicle is found first, then the spoofing starts
        sent_spoofs = 0
        while time.monotonic() - t_start < 3.0:
            now = time.monotonic()
            if now >= next_hb:
                vehicle.send(_heartbeat(vehicle.mav, 'OFFBOARD'))
                next_hb = now + 0.5
            if now >= next_tel:
                boot_ms += 20
                vehicle.send(vehicle.mav.local_position_ned_encode(boot_ms, 0.0, 0.0, -30.0,
                                                                   17.0, 0.0, 0.0))
                next_tel = now + 0.02
            if now >= spoofing_from:
                next_spoof = max(next_spoof, spoofing_from)
                while next_spoof <= now:                        # 250 Hz per socket
                    pkt = _heartbeat(spoof_mav, 'POSCTL').pack(spoof_mav)
                    for sk in spoofers:
                        sk.sendto(pkt, ('127.0.0.1', port))
                    sent_spoofs += len(spoofers)
                    next_spoof += 0.004
            session.receive()
            if now >= next_ctl:
                session.controls(time.monotonic(), [0.5, 0.1 * math.sin(now), 0.5])
                next_ctl = now + 0.02
            session.tick()
            for m in vehicle.poll(0.0):
                received += m.get_type() == 'SET_ATTITUDE_TARGET'
            for i, sk in enumerate(spoofers):
                try:
                    while True:
                        sk.recvfrom(4096)
                        spoof_rx[i] += 1
                except BlockingIOError:
                    pass
            if session.decision is not None:
                states.add(session.decision.state.value)
            time.sleep(0.001)
        time.sleep(0.05)
        for m in vehicle.poll(0.1):
            received += m.get_type() == 'SET_ATTITUDE_TARGET'
        diag = session.diagnostics_values()
        sent = session.counters['setpoints_sent']
        assert sent_spoofs >= 5 * 250 * 2               # the spoofing ran (2.5 s at 250 Hz)
        assert sent > 50 and received == sent           # every setpoint reached the vehicle
        assert spoof_rx == [0] * 5                      # none reached a spoofer
        assert bridge_link.peers == [('127.0.0.1', vehicle.conn.port.getsockname()[1])]
        assert diag['link_conflicting_sender'] >= sent_spoofs * 0.5   # (all, unless dropped)
        assert len(bridge_link.conflicting_senders) == 5
        assert states == {'active'} or states <= {'streaming', 'active', 'no_input'}
        assert 'yielded' not in states                  # the spoofed POSCTL was not taken
        assert session.decision.state.value == 'active'
        note = [s for s in out.link_states if 'other sender' in s]
        assert note and note[-1].startswith('active: ')
        assert "ignoring messages with the vehicle's ids from 5 other sender(s)" in \
            session.link_state
        assert diag['vehicle_address'].endswith(f':{vehicle.conn.port.getsockname()[1]}')
    finally:
        for sk in spoofers:
            sk.close()
        bridge_link.close()
        vehicle.close()


def test_a_configured_vehicle_address_is_the_only_one_trusted():
    port = free_port()
    vehicle = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    other = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)         # same ids, first to speak
    vaddr = vehicle.conn.port.getsockname()
    try:
        vehicle.send(_heartbeat(vehicle.mav, 'OFFBOARD'))           # (binds its socket)
        vaddr = vehicle.conn.port.getsockname()
        rx = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)],
                         peer=f'127.0.0.1:{vaddr[1]}')
        try:
            other.send(_heartbeat(other.mav, 'POSCTL'))
            vehicle.send(_heartbeat(vehicle.mav, 'OFFBOARD'))
            got = []
            end = time.monotonic() + 1.0
            while len(got) < 1 and time.monotonic() < end:
                got += rx.poll(0.05)
            assert [m.custom_mode for m in got] == [custom_mode_for('px4', 'OFFBOARD')]
            assert rx.counters['conflicting_sender'] == 1
            assert rx.peers == [('127.0.0.1', vaddr[1])]
            rx.send(rx.mav.heartbeat_encode(18, 8, 0, 0, 4))
            assert any(m.get_type() == 'HEARTBEAT' for m in vehicle.poll(0.5))
            assert other.poll(0.2) == []
        finally:
            rx.close()
    finally:
        vehicle.close()
        other.close()


def _bang_bang(factor, n=40):
    r = Rig(supervisor=SupervisorConfig(), rate_lower=tuple(MODEL.rate_lb),
            rate_upper=tuple(MODEL.rate_ub), rate_limit_factor=factor)
    r.heartbeat('OFFBOARD')
    r.position(1000)
    mu = math.radians(30.0)
    for k in range(n):
        r.t = 0.02 * k
        r.position(1000 + 20 * k)
        r.s.controls(100.0 + 0.02 * k, [0.5, mu if k % 2 == 0 else -mu, 0.5])
    return r


def _rolls(r):
    out = []
    for sp in r.link.setpoints():
        w, x, y, z = sp.q
        out.append(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))
    return np.array(out)


def test_bang_bang_controls_reach_the_vehicle_as_a_ramp():
    factor = 2.0
    r = _bang_bang(factor)
    roll = _rolls(r)
    assert len(roll) >= 40
    assert roll[0] == pytest.approx(-math.radians(30.0), abs=1e-6)  # the first: only bounded
    steps = np.abs(np.diff(roll))
    limit = factor * MU_RATE * 0.02                                  # 1.2 deg per 20 ms
    assert steps.max() <= limit + 1e-6
    assert steps.max() >= 0.99 * limit                               # and it is used
    assert r.s.counters['setpoints_rate_limited'] >= 19         # every step towards -30
    # what the vehicle flies is published as applied: the limited mu, not the command
    mus = np.array([u[MODEL.control_names.index('mu')] for _, u in r.out.applied])
    assert np.abs(np.diff(mus)).max() <= limit + 1e-9
    assert mus.min() >= math.radians(30.0) - limit - 1e-9       # it never swings to -30
    # the same controller without the limit: 60-deg steps (what the test guards against)
    raw = np.abs(np.diff(_rolls(_bang_bang(0.0))))
    assert raw.max() == pytest.approx(math.radians(60.0), abs=1e-6)


def test_the_first_plan_control_after_the_hold_is_only_bounded():
    hold = (0.47, 0.0, 0.04)
    r = Rig(supervisor=SupervisorConfig(), hold_controls=hold, hold_until_plan_start=False,
            rate_lower=tuple(MODEL.rate_lb), rate_upper=tuple(MODEL.rate_ub))
    r.heartbeat('OFFBOARD')
    r.position(1000)
    r.s.tick()
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.04)
    r.t = 0.02
    r.position(1020)
    r.s.controls(100.0, [0.6, 0.0, 0.7])              # the plan's first: a big thrust step
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.7)
    r.t = 0.04
    r.position(1040)
    r.s.controls(100.02, [0.6, 0.0, 0.1])             # then limited: 0.1/s x 2 x 20 ms
    thrust_rate = CONFIG['controls']['delta_T']['rate'][1]
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.7 - 2 * thrust_rate * 0.02)


def test_the_session_reports_no_conflict_without_one():
    r = Rig(supervisor=SupervisorConfig())
    r.heartbeat('OFFBOARD')
    r.position(1000)
    r.s.controls(100.0, [0.5, 0.0, 0.5])
    assert 'other sender' not in (r.s.link_state or '')
    r.link.inbox.append(from_vehicle(VEHICLE.heartbeat_encode(
        ML.MAV_TYPE_FIXED_WING, ML.MAV_AUTOPILOT_PX4, 129, custom_mode_for('px4', 'OFFBOARD'),
        4)))
    r.s.receive()
    assert r.s.diagnostics_values()['conflicting_senders'] == ''
