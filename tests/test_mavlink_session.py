"""The MAVLink bridge's session (robust_traj_ros.mavlink.session) without ROS and without
sockets: a fake link, a fake wall clock, vehicle messages encoded and parsed by pymavlink.

Expected values are computed here from the definitions (NED -> manoeuvre frame, roll =
-mu, pitch = gamma + (C_L - C_L0) / C_La, ZYX Euler quaternion), not by the mapping code.
"""

import math

import numpy as np
import pytest

pytest.importorskip('pymavlink')

from robust_traj_ros.core.problem import load_problem  # noqa: E402
from robust_traj_ros.mavlink.link import mavlink  # noqa: E402
from robust_traj_ros.mavlink.mapping import quaternion_to_euler  # noqa: E402
from robust_traj_ros.mavlink.offboard import SupervisorConfig, custom_mode_for  # noqa: E402
from robust_traj_ros.mavlink.session import (  # noqa: E402
    BridgeSession,
    SessionConfig,
    SessionOutputs,
)

ML = mavlink()
MODEL = load_problem().model
VEHICLE = ML.MAVLink(None, srcSystem=1, srcComponent=1)


def from_vehicle(msg):
    """``msg`` as the bridge receives it: packed by the vehicle (sysid 1, compid 1), parsed."""
    parser = ML.MAVLink(None)
    return parser.parse_char(msg.pack(VEHICLE))


class FakeLink:
    def __init__(self):
        self.mav = ML.MAVLink(None, srcSystem=1, srcComponent=191)
        self.sent, self.inbox = [], []
        self.counters, self.last_bad_reason = {}, None

    def send(self, msg) -> bool:
        self.sent.append(msg)
        return True

    def poll(self, timeout=0.0):
        msgs, self.inbox = self.inbox, []
        return msgs

    def setpoints(self):
        return [m for m in self.sent if m.get_type() == 'SET_ATTITUDE_TARGET']


class Recorder(SessionOutputs):
    """The host: its ROS clock runs with the wall clock ``wall`` from 100 s."""

    def __init__(self, wall=lambda: 0.0):
        self.states, self.clocks, self.applied, self.link_states = [], [], [], []
        self.logs = []
        self.timer = None
        self.ros_t = 100.0
        self.wall = wall

    def ros_time(self):
        return self.ros_t + self.wall()

    def publish_state(self, stamp, x, mu):
        self.states.append((stamp, np.array(x), mu))
        return True

    def publish_clock(self, t):
        self.clocks.append(t)

    def publish_applied(self, stamp, u):
        self.applied.append((stamp, np.array(u)))

    def publish_link_state(self, text):
        self.link_states.append(text)

    def set_release_timer(self, wait):
        self.timer = wait

    def log(self, level, text, key=None, throttle=None):
        self.logs.append((level, text, key, throttle))


class Rig:
    def __init__(self, **config):
        self.t = 0.0
        self.link, self.out = FakeLink(), Recorder(lambda: self.t)
        cfg = SessionConfig(tuple(MODEL.control_names), tuple(MODEL.u_lb), tuple(MODEL.u_ub),
                            **config)
        self.s = BridgeSession(cfg, self.link, self.out, clock=lambda: self.t)

    def deliver(self, *msgs):
        self.link.inbox.extend(from_vehicle(m) for m in msgs)
        self.s.receive()

    def heartbeat(self, mode='POSCTL'):
        self.deliver(VEHICLE.heartbeat_encode(ML.MAV_TYPE_FIXED_WING, ML.MAV_AUTOPILOT_PX4,
                                              129, custom_mode_for('px4', mode), 4))

    def position(self, boot_ms, n=0.0, e=0.0, d=-30.0, vn=17.0, ve=0.0, vd=0.0):
        self.deliver(VEHICLE.local_position_ned_encode(boot_ms, n, e, d, vn, ve, vd))

    def stamp(self):
        """What a controller on the bridge's clock stamps its control with now: the last
        /clock published (use_sim_time) with publish_clock, else the host's clock."""
        if self.s.config.publish_clock:
            return self.out.clocks[-1]
        return self.out.ros_time()


def quaternion(roll, pitch, yaw):
    """ZYX (yaw, pitch, roll) Euler angles -> [w, x, y, z]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


def test_telemetry_becomes_the_model_state():
    r = Rig()
    r.deliver(VEHICLE.attitude_encode(500, 0.1, 0.05, 0.3, 0, 0, 0),
              VEHICLE.vfr_hud_encode(17.5, 17.0, 0, 40, 518.0, 0.0))
    r.position(520, n=10.0, e=5.0, d=-30.0, vn=17.0, ve=0.0, vd=-1.0)
    (stamp, x, mu), = r.out.states
    assert stamp == 100.0                      # the host's clock without publish_clock
    # manoeuvre frame, course origin north: x = north, y = west (left), h = -down
    assert x[:3] == pytest.approx([10.0, -5.0, 30.0], abs=1e-5)
    assert x[3] == pytest.approx(0.0, abs=1e-7)                  # course along x
    assert x[4] == pytest.approx(math.atan2(1.0, 17.0), abs=1e-6)  # climbing 1 m/s
    assert x[5] == pytest.approx(17.5, abs=1e-6)                 # VFR_HUD airspeed, fresh
    assert mu == pytest.approx(-0.1, abs=1e-6)                   # bank = -roll
    # stale VFR_HUD (older than the telemetry timeout): V = |v|
    r.t = 1.0
    r.position(1520, vn=17.0, vd=-1.0)
    assert r.out.states[-1][1][5] == pytest.approx(math.hypot(17.0, 1.0), abs=1e-5)


def test_vehicle_clock_published_monotone_and_extrapolated():
    r = Rig(publish_clock=True, clock_offset_s=1.0)
    for k in range(12):                          # vehicle runs at 2x wall time
        r.t = 0.05 * k
        r.position(1000 + 100 * k)
    assert r.out.clocks == pytest.approx([1.0 + (1000 + 100 * k) / 1000 for k in range(12)])
    assert r.s.vehicle_time_rate() == pytest.approx(2.0)
    # the tightest lower bound: last sample + rate x its age
    assert r.s.vehicle_time(0.55 + 0.02) == pytest.approx(2.1 + 2 * 0.02)
    stamp = r.out.states[-1][0]
    assert stamp == pytest.approx(1.0 + 2.1)       # state stamps are vehicle time + offset
    # a reboot (time_boot_ms back to 0.2 s): ROS time stays monotone, continuing from the
    # old clock extrapolated to the first message after the reboot (2.1 + 2 x 0.05 s)
    r.t = 0.6
    r.position(200)
    r.t = 0.65
    r.position(300)
    assert r.s.counters['vehicle_time_jumps'] == 1
    assert all(b > a for a, b in zip(r.out.clocks, r.out.clocks[1:]))
    assert r.out.clocks[-1] == pytest.approx(1.0 + 2.2 + 0.1)
    assert r.s.vehicle_time_rate() == pytest.approx(2.0)


def test_a_vehicle_reboot_keeps_state_and_applied_stamps_on_the_clock():
    # the vehicle has been up 600 s; 50 Hz telemetry at 1x, controls streaming
    r = Rig(publish_clock=True, clock_offset_s=1.0)

    def fly(t0, t1, boot0):
        for k in range(int(round((t1 - t0) / 0.02))):
            r.t = t0 + 0.02 * k
            if k % 50 == 0:
                r.heartbeat()
            r.position(boot0 + 20 * k)
            r.s.controls(r.stamp(), [0.5, 0.0, 0.5])

    fly(0.0, 1.0, 600_000)                       # vehicle time 600 + wall
    n_applied = len(r.out.applied)
    assert n_applied > 40
    # 1 s without telemetry, then the vehicle is back with time_boot_ms = 0.1 s
    fly(2.0, 4.0, 100)
    assert r.s.counters['vehicle_time_jumps'] == 1
    after = r.out.applied[n_applied:]
    assert len(after) > 50
    # every applied-controls stamp is the vehicle time of sending, right after the state
    # just received (not the pre-reboot uptime ahead of it), and they advance with the clock
    state_stamps = np.array([st[0] for st in r.out.states])
    applied = np.array([stamp for stamp, _ in after])
    latest = state_stamps[np.searchsorted(state_stamps, applied, side='right') - 1]
    assert np.all(applied - latest >= 0.0) and np.all(applied - latest < 1e-3)
    steps = np.diff(applied)
    assert np.all(steps > 0) and np.all(steps < 0.05)
    assert r.s.vehicle_time_rate() == pytest.approx(1.0, abs=1e-6)
    # the clock continues where the old one, extrapolated, had got to: vehicle time
    # 600 + wall, as if it had kept running
    assert r.out.clocks[-1] == pytest.approx(1.0 + 600.0 + 3.98, abs=1e-6)
    assert r.out.states[-1][0] == pytest.approx(1.0 + 600.0 + 3.98, abs=1e-6)


def _streaming(r, u):
    r.heartbeat()
    r.position(1000)
    r.s.controls(100.0, u)


def test_controls_become_attitude_setpoints():
    r = Rig()
    r.deliver(VEHICLE.attitude_encode(990, 0.0, 0.0, 0.25, 0, 0, 0))
    u = np.array([0.5, 0.2, 0.4])                # C_L, mu, delta_T
    _streaming(r, u)
    (sp,) = r.link.setpoints()
    gamma = 0.0
    roll, pitch, yaw = -0.2, gamma + (0.5 - 0.3) / 5.0, 0.25
    assert list(sp.q) == pytest.approx(quaternion(roll, pitch, yaw), abs=1e-6)
    assert sp.thrust == pytest.approx(0.4)
    assert sp.type_mask == 0b111                 # body rates ignored
    (stamp, ua), = r.out.applied
    assert ua == pytest.approx(u) and stamp == 100.0
    # keep-alive: nothing new before 0.9 of the period (20 Hz), then the same setpoint
    r.t = 0.04
    r.s.tick()
    assert len(r.link.setpoints()) == 1
    r.t = 0.046
    r.s.tick()
    assert len(r.link.setpoints()) == 2 and r.link.setpoints()[1].thrust == sp.thrust


def test_gamma_is_predicted_to_the_send_time():
    r = Rig()
    r.heartbeat()
    r.position(1000, vn=17.0, vd=0.0)
    r.t = 0.02
    r.position(1020, vn=17.0, vd=-17.0 * math.tan(0.01))       # gamma 0 -> 0.01 in 20 ms
    r.t = 0.07                                   # 50 ms after the last sample
    r.s.controls(100.0, [0.3, 0.0, 0.5])         # C_L = C_L0: alpha = 0
    (sp,) = r.link.setpoints()
    rate = 0.01 / 0.02
    pitch = 0.01 + rate * 0.05
    yaw = 0.0                                    # no ATTITUDE: the course
    assert list(sp.q) == pytest.approx(quaternion(0.0, pitch, yaw), abs=1e-6)


def test_the_gamma_rate_is_not_taken_over_a_burst_of_positions():
    """Two positions 1 ms apart whose gamma differs by velocity noise (0.005 rad) read as a
    rate of 5 rad/s: the prediction added 0.25 rad (14 deg) of pitch over a 50 ms sample
    age. The rate is taken over at least 15 ms: the burst's keeps the last one (20 ms)."""
    r = Rig()
    r.heartbeat()
    r.position(1000, vn=17.0, vd=0.0)
    r.t = 0.02
    r.position(1020, vn=17.0, vd=-17.0 * math.tan(0.01))       # gamma 0 -> 0.01 in 20 ms
    r.t = 0.021
    r.position(1021, vn=17.0, vd=-17.0 * math.tan(0.015))      # +0.005 noise in 1 ms
    r.t = 0.071                                  # 50 ms after the last sample
    r.s.controls(100.0, [0.3, 0.0, 0.5])         # C_L = C_L0: alpha = 0
    (sp,) = r.link.setpoints()
    pitch = 0.015 + (0.01 / 0.02) * 0.05         # the last gamma + the 20 ms rate x age
    assert list(sp.q) == pytest.approx(quaternion(0.0, pitch, 0.0), abs=1e-6)
    r.t = 0.036                                  # 16 ms after the base at 1020 ms: taken
    r.position(1036, vn=17.0, vd=-17.0 * math.tan(0.018))
    assert r.s._gamma[4] == pytest.approx((0.018 - 0.01) / 0.016)


def test_out_of_bounds_and_extreme_setpoints_are_not_sent():
    r = Rig()
    _streaming(r, [1.5, 0.0, 0.4])               # C_L above its bound of 1
    assert r.s.counters['controls_out_of_bounds'] == 1 and r.link.setpoints() == []
    r.s.controls(100.0, [np.nan, 0.0, 0.4])
    assert r.s.counters['controls_out_of_bounds'] == 2
    # a valid control while the vehicle climbs at 60 deg: pitch > 45 deg, refused
    r.position(1020, vn=17.0, vd=-17.0 * math.tan(math.radians(60)))
    r.s.controls(100.0, [0.5, 0.0, 0.4])
    # (refused controls count as refused setpoints too)
    assert r.link.setpoints() == [] and r.s.counters['setpoints_rejected'] == 3
    assert 'pitch' in r.s.diagnostics_values()['last_setpoint_rejection']


def test_hold_controls_until_the_plan_starts_on_the_vehicle_clock():
    hold = (0.47, 0.0, 0.04)
    r = Rig(hold_controls=hold, publish_clock=True, clock_offset_s=1.0)
    r.heartbeat()
    r.position(1000)                             # vehicle time 1.0 s = ROS time 2.0 s
    r.s.tick()
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.04)    # the hold setpoint
    start = 2.5                                  # ROS time of the plan's t = 0
    r.s.plan_start(start)
    assert r.out.timer == pytest.approx(0.02)    # look again in min(0.5 s, 20 ms)
    r.s.controls(2.1, [0.6, 0.0, 0.3])           # the controller's hold before the start
    assert r.s.counters['controls_before_plan_start'] == 1
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.04)    # still the hold
    for k in range(1, 40):                       # vehicle time runs with the wall clock
        r.t = 0.02 * k
        r.position(1000 + 20 * k)
        if r.s.counters['released_at_plan_start']:
            break
    assert r.s.counters['released_at_plan_start'] == 1
    assert r.t == pytest.approx(0.5)             # released when vehicle time reached 1.5 s
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.3)     # the controller's output
    r.s.controls(2.52, [0.6, 0.0, 0.31])         # after the start: forwarded at once
    assert r.link.setpoints()[-1].thrust == pytest.approx(0.31)


def test_hold_controls_are_checked_against_the_model():
    with pytest.raises(ValueError, match='hold_controls: C_L = 1.5 outside'):
        SessionConfig(tuple(MODEL.control_names), tuple(MODEL.u_lb), tuple(MODEL.u_ub),
                      hold_controls=(1.5, 0.0, 0.5))
    with pytest.raises(ValueError, match=r'expected \[C_L, mu, delta_T\]'):
        SessionConfig(tuple(MODEL.control_names), tuple(MODEL.u_lb), tuple(MODEL.u_ub),
                      hold_controls=(0.5, 0.0))


def test_messages_from_another_system_are_ignored():
    r = Rig(supervisor=SupervisorConfig())
    other = ML.MAVLink(None, srcSystem=2, srcComponent=1)
    r.link.inbox.append(ML.MAVLink(None).parse_char(
        VEHICLE.local_position_ned_encode(10, 0, 0, -30, 17, 0, 0).pack(other)))
    r.s.receive()
    assert r.out.states == [] and r.s.counters['ignored_other_source'] == 1


def test_a_stale_attitude_gives_no_bank_angle():
    r = Rig()                                    # telemetry timeout 0.5 s
    r.deliver(VEHICLE.attitude_encode(10, 0.4, 0.05, 1.0, 0, 0, 0))
    r.t = 0.4
    r.position(410)
    assert r.out.states[-1][2] == pytest.approx(-0.4, abs=1e-6)
    r.t = 1.0                                    # the ATTITUDE stream stopped 1 s ago
    r.position(1010)
    assert r.out.states[-1][2] is None           # no bank angle (nor yaw) from it


def test_an_impossible_local_position_is_refused():
    """LOCAL_POSITION_NED with a position of 3e38 m or a speed of 1e5 m/s (finite: the link
    passes it) is refused and counted: no state is published from it."""
    r = Rig()
    r.position(1000)
    n = len(r.out.states)
    r.position(1020, n=3e38)
    r.position(1040, vn=1e5)
    assert len(r.out.states) == n
    assert r.s.counters['position_out_of_range'] == 2
    assert '|(vx, vy, vz)| = 100000' in r.s.diagnostics_values()['last_telemetry_refusal']
    # the bounds are on the norms: components of 900 m/s, 9e5 m each are beyond them
    r.position(1060, vn=900.0, ve=900.0, vd=-900.0)
    r.position(1080, n=9e5, e=9e5)
    assert len(r.out.states) == n and r.s.counters['position_out_of_range'] == 4
    r.position(1060, n=2000.0)
    assert len(r.out.states) == n + 1


def test_impossible_attitude_and_airspeed_are_refused():
    r = Rig()
    # finite but impossible values are refused, counted, and change nothing
    r.deliver(VEHICLE.attitude_encode(1020, 0.2, 0.05, 1.0, 0, 0, 0),
              VEHICLE.vfr_hud_encode(18.0, 17.0, 0, 40, 518.0, 0.0))
    r.deliver(VEHICLE.attitude_encode(1030, 100.0, 0.05, 1.0, 0, 0, 0),     # roll 100 rad
              VEHICLE.attitude_encode(1030, 0.1, 2.0, 1.0, 0, 0, 0),       # pitch > pi / 2
              VEHICLE.vfr_hud_encode(3e38, 17.0, 0, 40, 518.0, 0.0),
              VEHICLE.vfr_hud_encode(-5.0, 17.0, 0, 40, 518.0, 0.0))
    r.position(1040)
    _, x, mu = r.out.states[-1]
    assert mu == pytest.approx(-0.2, abs=1e-6) and x[5] == pytest.approx(18.0, abs=1e-5)
    c = r.s.counters
    assert c['attitude_out_of_range'] == 2 and c['airspeed_out_of_range'] == 2
    assert 'airspeed = -5 outside [0, 1000]' in \
        r.s.diagnostics_values()['last_telemetry_refusal']
    # the limits themselves (float32 pi, pi / 2, airspeed 0) are accepted
    r.deliver(VEHICLE.attitude_encode(1050, math.pi, -math.pi / 2, -math.pi, 0, 0, 0),
              VEHICLE.vfr_hud_encode(0.0, 17.0, 0, 40, 518.0, 0.0))
    r.position(1060)
    assert r.out.states[-1][2] == pytest.approx(-math.pi, abs=1e-6)
    assert c['attitude_out_of_range'] == 2 and c['airspeed_out_of_range'] == 2


def _roll_steps(r, k0, k1, boot0, inject=None):
    """50 Hz telemetry at 1x and a controller bang-banging mu +-30 deg, vehicle in OFFBOARD,
    from tick k0 to k1; ``inject(k)`` may deliver a message after tick k's position. The
    largest roll step between consecutive setpoints [deg]."""
    n0 = len(r.link.setpoints())
    for k in range(k0, k1):
        r.t = 0.02 * k
        if k % 50 == 0:
            r.heartbeat('OFFBOARD')
        r.position(boot0 + 20 * k)
        if inject is not None:
            inject(k)
        r.s.controls(r.stamp(), [0.475, math.radians(30 if k % 2 else -30), 0.04])
    rolls = np.degrees([quaternion_to_euler(m.q)[0] for m in r.link.setpoints()[n0:]])
    return float(np.abs(np.diff(rolls)).max())


@pytest.mark.parametrize('offset_ms', [100_000, -1500])
def test_one_message_with_a_wrong_time_is_dropped(offset_ms):
    """One ATTITUDE stamped 100 s ahead, or 1.5 s behind (late, out of order, or a reboot
    that the next message does not confirm), among 50 Hz telemetry: it is dropped. The
    clock goes on as before, its rate stays 1, and the setpoints' rate limit holds (mu
    1.2 deg per 20 ms; it was 60 deg steps for 1.3 s, the clock 100 s ahead for good)."""
    r = Rig(publish_clock=True, clock_offset_s=1.0, rate_lower=tuple(MODEL.rate_lb),
            rate_upper=tuple(MODEL.rate_ub))
    boot0 = 600_000
    limit = math.degrees(math.radians(30) * 0.02) * 2 + 1e-6    # one step, and the jitter
    assert _roll_steps(r, 0, 100, boot0) <= limit

    def inject(k):
        if k == 100:
            r.deliver(VEHICLE.attitude_encode(boot0 + 20 * k + offset_ms, 0, 0, 0, 0, 0, 0))
    assert _roll_steps(r, 100, 200, boot0, inject) <= limit
    assert r.s.counters['vehicle_time_refused'] == 1 and r.s.counters['vehicle_time_jumps'] == 0
    assert r.out.clocks[-1] == pytest.approx(1.0 + (boot0 + 20 * 199) / 1000, abs=1e-9)
    assert all(b > a for a, b in zip(r.out.clocks, r.out.clocks[1:]))
    assert r.s.vehicle_time_rate() == pytest.approx(1.0, abs=1e-6)


def test_a_vehicle_clock_that_stays_ahead_is_taken():
    """The vehicle clock jumps 30 s ahead and stays there (the next message confirms it):
    it is taken as it is, once, and the rate is measured afresh (so never from the jump)."""
    r = Rig(publish_clock=True, clock_offset_s=1.0)
    boot0 = 600_000
    for k in range(60):
        r.t = 0.02 * k
        r.position(boot0 + 20 * k + (30_000 if k >= 40 else 0))
    assert r.s.counters['vehicle_time_jumps'] == 1 and r.s.counters['vehicle_time_refused'] == 0
    assert r.out.clocks[-1] == pytest.approx(1.0 + (boot0 + 20 * 59 + 30_000) / 1000)
    assert r.s.vehicle_time_rate() == pytest.approx(1.0, abs=1e-6)
    assert r.s.counters['vehicle_time_held'] == 1          # the first message ahead


def test_a_position_not_newer_than_the_last_is_no_state():
    """A LOCAL_POSITION_NED older than the last (late) or with the same time_boot_ms
    (repeated, a frozen vehicle clock) is not published and does not feed the telemetry
    watchdog: state stamps only advance."""
    r = Rig(publish_clock=True)
    for boot in (1000, 1020, 1040):
        r.position(boot)
    r.position(980)                                # 60 ms older than the last
    r.position(1040)                               # repeated
    stamps = [st[0] for st in r.out.states]
    assert len(stamps) == 3 and all(b > a for a, b in zip(stamps, stamps[1:]))
    assert r.s.counters['position_not_newer'] == 2


def test_a_command_ack_to_another_component_is_not_our_answer():
    """With ``allow_mode_change`` our DO_SET_MODE (from 1/191) waits for its COMMAND_ACK; an
    ACK to another component of our system (1/192, a second companion) answers that
    component's command, not ours (it sent the bridge to mode_denied); ours (1/191) is."""
    r = Rig(supervisor=SupervisorConfig(allow_mode_change=True, max_mode_attempts=1))
    k = 0
    while r.s.decision is None or r.s.decision.state.value != 'mode_requested':
        r.t = 0.02 * k
        if k % 50 == 0:
            r.heartbeat('POSCTL')
        r.position(1000 + 20 * k)
        r.s.controls(r.stamp(), [0.475, 0.0, 0.04])
        k += 1
        assert k < 200, 'no mode request'
    r.deliver(VEHICLE.command_ack_encode(176, 2, 0, 0, 1, 192))    # DENIED, for 1/192
    r.t += 0.02
    r.s.tick()
    assert r.s.decision.state.value == 'mode_requested', r.s.decision.text
    r.deliver(VEHICLE.command_ack_encode(176, 2, 0, 0, 1, 191))    # DENIED, for us
    r.t += 0.02
    r.s.tick()
    assert r.s.decision.state.value == 'mode_denied', r.s.decision.text


# ------------------------------------------------------------------- control stamps
U = [0.475, 0.0, 0.04]                         # the controller's stream
BAD = [0.6, 0.1, 0.9]                          # what a refused control carries


def _stream(r, k0, k1, boot0=1000, controls=True, mode='OFFBOARD'):
    """50 Hz of telemetry at 1x (wall t = 0.02 k) and, with ``controls``, the controller's
    U stamped as a controller on the bridge's clock stamps it."""
    for k in range(k0, k1):
        r.t = 0.02 * k
        if k % 25 == 0:
            r.heartbeat(mode)
        r.position(boot0 + 20 * k)
        if controls:
            r.s.controls(r.stamp(), U)


def _thrusts(r, n0=0):
    return [round(sp.thrust, 6) for sp in r.link.setpoints()[n0:]]


def _refusals(r):
    return [text for level, text, key, throttle in r.out.logs
            if key == 'control_refused' and level == 'warning' and throttle == 2.0]


def test_a_control_not_newer_than_the_last_accepted_is_refused():
    """Out of order (a replayed bag, a second publisher): a control stamped 0.1 s before the
    last accepted one (fresh enough by itself), or with its very stamp, is not sent, not
    held, counted, named in diagnostics and logged; the stream goes on."""
    r = Rig()
    _stream(r, 0, 10)
    last, n = r.stamp(), len(r.link.setpoints())           # the last accepted stamp
    assert r.s.counters['controls'] == 10 and n >= 10
    r.s.controls(last - 0.1, BAD)
    r.s.controls(last, BAD)
    r.s.tick()
    assert 0.9 not in _thrusts(r) and r.s.counters['controls'] == 10
    assert r.s.counters['controls_out_of_order'] == 2
    d = r.s.diagnostics_values()
    assert d['controls_out_of_order'] == 2
    assert d['last_control_refusal'] == \
        "stamp 100.180000 s is not after the last accepted control's 100.180000 s"
    assert _refusals(r)[0] == ("control refused (controls_out_of_order): stamp 100.080000 s "
                               "is not after the last accepted control's 100.180000 s")
    _stream(r, 10, 20)                                      # the normal stream: forwarded
    assert r.s.counters['controls'] == 20 and r.s.decision.state.value == 'active'
    assert set(_thrusts(r)) == {0.04} and len(r.link.setpoints()) >= n + 10


def test_a_control_older_than_the_control_timeout_on_arrival_is_refused():
    """Delayed transport: a control whose stamp is older than control_timeout_s (0.5 s) when
    it arrives is refused. Its age is ROS time (the vehicle's clock here) in wall seconds at
    the vehicle's time rate: at 2x, 1.1 s of vehicle time is 0.55 s (refused), 0.9 s is
    0.45 s (accepted). An accepted control is input from its stamp on: the stream stops
    0.5 s after it, not after its arrival."""
    r = Rig(publish_clock=True, clock_offset_s=1.0)
    for k in range(81):                          # vehicle at 2x; controls until t = 0.05
        r.t = 0.01 * k
        if k % 50 == 0:
            r.heartbeat('OFFBOARD')
        r.position(1000 + 20 * k)
        if k <= 5:
            r.s.controls(r.stamp(), U)
    clock = r.out.clocks[-1]
    assert clock == pytest.approx(1.0 + 2.6) and r.s.vehicle_time_rate() == pytest.approx(2.0)
    r.s.controls(clock - 1.1, BAD)
    assert r.s.counters['controls_stale'] == 1 and 0.9 not in _thrusts(r)
    assert r.s.diagnostics_values()['last_control_refusal'] == \
        "stamp 2.500000 s is 0.55 s old at the bridge's clock 3.600000 s (limit " \
        "control_timeout_s = 0.5 s)"
    late = [0.5, 0.0, 0.3]
    r.s.controls(clock - 0.9, late)              # 0.45 s old: flown
    assert r.s.counters['controls'] == 7 and _thrusts(r)[-1] == 0.3
    r.t = 0.84
    r.position(2680)
    r.s.tick()
    assert r.s.decision.state.value == 'active'
    r.t = 0.86                                   # 0.51 s after its stamp, 0.06 s after arrival
    r.position(2720)
    r.s.tick()
    assert r.s.decision.state.value == 'no_input'


def test_refused_controls_are_no_controller_input():
    """A stream of stale controls (a delayed link, a replayed bag) does not keep the bridge
    streaming: it stops control_timeout_s after the last accepted control, as without any
    input, and sends none of them."""
    r = Rig()
    _stream(r, 0, 10)
    n = len(r.link.setpoints())
    for k in range(10, 60):                      # 1 s of controls, each 0.8 s old
        r.t = 0.02 * k
        r.position(1000 + 20 * k)
        r.s.controls(r.stamp() - 0.8, BAD)
        r.s.tick()
    assert r.s.counters['controls_stale'] == 50 and r.s.counters['controls'] == 10
    assert r.s.decision.state.value == 'no_input'
    assert 0.9 not in _thrusts(r, n)
    assert len(_refusals(r)) == 50               # (the host throttles them: 2 s per key)


def test_a_control_stamped_far_ahead_is_refused_and_poisons_nothing():
    """A control stamped 1e6 s ahead of the bridge's clock (another clock domain) is refused;
    the stream after it is forwarded as if it had never come (taken as the last accepted
    stamp, it would make every later control out of order). Within the tolerance (0.25 s,
    the controller's for its inputs) a stamp ahead is accepted."""
    r = Rig()
    _stream(r, 0, 10)
    r.s.controls(r.stamp() + 1e6, BAD)
    assert r.s.counters['controls_future'] == 1 and 0.9 not in _thrusts(r)
    assert r.s.diagnostics_values()['last_control_refusal'] == \
        "stamp 1000100.180000 s is 1e+06 s ahead of the bridge's clock 100.180000 s " \
        "(limit 0.25 s)"
    _stream(r, 10, 20)
    assert r.s.counters['controls'] == 20 and set(_thrusts(r)) == {0.04}
    r.s.controls(r.stamp() + 0.2, [0.5, 0.0, 0.3])
    assert r.s.counters['controls'] == 21 and _thrusts(r)[-1] == 0.3


def test_no_control_is_taken_before_the_bridge_has_a_clock():
    """With publish_clock the controller stamps vehicle time: before the first vehicle time
    there is nothing to judge a stamp by, and the control is refused
    (``controls_without_clock``); once the vehicle's clock runs it is taken."""
    r = Rig(publish_clock=True, clock_offset_s=1.0)
    r.heartbeat('OFFBOARD')                      # (a HEARTBEAT has no time_boot_ms)
    r.s.controls(1.5, U)
    assert r.s.counters['controls_without_clock'] == 1 and r.s.counters['controls'] == 0
    assert 'publish_clock and no vehicle time yet' in \
        r.s.diagnostics_values()['last_control_refusal']
    assert r.s.ros_time() is None
    r.position(1000)
    assert r.s.ros_time() == pytest.approx(2.0)
    r.s.controls(r.stamp(), U)
    assert r.s.counters['controls'] == 1 and _thrusts(r) == [0.04]


def test_a_control_held_for_the_plan_start_is_not_released_stale():
    """The controller's pre-start output is held until the plan start; if the controller
    went quiet and that output is older than control_timeout_s when the start comes, it is
    not released: the hold setpoint flies on, and the next control is forwarded."""
    hold = (0.47, 0.0, 0.04)
    r = Rig(hold_controls=hold, publish_clock=True, clock_offset_s=1.0)
    r.heartbeat()
    r.position(1000)                             # ROS time 2.0 s
    r.s.plan_start(2.6)
    r.s.controls(r.stamp(), [0.6, 0.0, 0.3])     # held; then the controller is quiet
    assert r.s.counters['controls_before_plan_start'] == 1
    for k in range(1, 31):
        r.t = 0.02 * k
        r.position(1000 + 20 * k)
        r.s.tick()
    assert r.out.clocks[-1] == pytest.approx(2.6)
    assert r.s.counters['released_at_plan_start'] == 0 and r.s.counters['controls_stale'] == 1
    assert r.s.diagnostics_values()['last_control_refusal'] == \
        "held for the plan start, stamp 2.000000 s is 0.6 s old at the bridge's clock " \
        "2.600000 s (limit control_timeout_s = 0.5 s)"
    assert set(_thrusts(r)) == {0.04}            # the hold throughout
    r.t = 0.62
    r.position(1620)
    r.s.controls(r.stamp(), [0.6, 0.0, 0.31])    # after the start: forwarded at once
    assert _thrusts(r)[-1] == 0.31 and r.s.counters['controls'] == 1


def test_the_order_of_controls_starts_afresh_when_the_clock_goes_back():
    """The host's clock goes back 60 s (a simulation restarted): the last accepted stamp
    is of the old run and no longer the one to follow (``controls_stamp_resets``); the new
    run's controls are taken, a replay of the old run's is refused as ahead of the clock."""
    r = Rig()
    _stream(r, 0, 10)
    old = r.stamp()
    r.out.ros_t -= 60.0
    _stream(r, 10, 15)
    assert r.s.counters['controls'] == 15 and r.s.counters['controls_stamp_resets'] == 1
    r.s.controls(old + 0.1, BAD)
    assert r.s.counters['controls_future'] == 1 and 0.9 not in _thrusts(r)


def test_refused_link_input_is_logged_throttled_naming_the_field():
    r = Rig()
    link = r.link
    link.counters = {'non_finite': 0, 'unexpected_source': 0}
    link.last_reasons, link.unexpected_sources = {}, {}

    def refused(n, t):
        r.t = t
        link.counters['non_finite'] += n
        link.last_reasons['non_finite'] = "VFR_HUD: non-finite ['airspeed']"
        r.s.receive()

    def warnings():
        return [text for level, text, _, _ in r.out.logs
                if level == 'warning' and 'MAVLink input refused' in text]

    refused(3, 0.0)
    assert warnings() == ["MAVLink input refused (non_finite, 3 since the last report): "
                          "VFR_HUD: non-finite ['airspeed']"]
    refused(5, 1.0)                              # within 2 s: counted, not logged
    refused(0, 1.9)
    assert len(warnings()) == 1
    refused(1, 2.1)                              # the next report has every one since
    assert warnings()[1].startswith('MAVLink input refused (non_finite, 6 since')
    refused(0, 5.0)                              # nothing new: nothing logged
    assert len(warnings()) == 2
    # a source the filter drops (a wrong target_system, a GCS on the link) is named once
    link.unexpected_sources[(2, 1)] = 4
    r.s.receive()
    r.s.receive()
    infos = [text for level, text, _, _ in r.out.logs if 'ignoring messages' in text]
    assert infos == ['ignoring messages from system/component 2/1: not the vehicle '
                     '(target_system/target_component 1/1)']


def test_a_refused_position_is_logged_naming_the_time():
    r = Rig()
    r.position(1000)
    r.position(1000)                             # repeated: not newer
    (text,) = [t for level, t, _, _ in r.out.logs if 'not newer' in t]
    assert 'time_boot_ms 1000 ms' in text
    r2 = Rig(altitude_source='relative')
    r2.position(1000)                            # no GLOBAL_POSITION_INT: no altitude
    assert r2.out.states == []
    assert any('GLOBAL_POSITION_INT' in t for _, t, _, _ in r2.out.logs)


def test_a_rebooted_vehicle_is_asked_for_its_telemetry_intervals_again():
    r = Rig(publish_clock=True)

    def fly(t0, t1, boot0):
        for k in range(int(round((t1 - t0) / 0.02))):
            r.t = t0 + 0.02 * k
            if k % 50 == 0:
                r.heartbeat()
                r.s.heartbeat()                  # (the bridge's own 1 Hz heartbeat)
            r.position(boot0 + 20 * k)

    def interval_requests():
        return [m for m in r.link.sent if m.get_type() == 'COMMAND_LONG' and
                m.command == ML.MAV_CMD_SET_MESSAGE_INTERVAL]

    fly(0.0, 2.0, 600_000)
    assert len(interval_requests()) == 4         # LPN, ATTITUDE, VFR_HUD, GPI
    # back within 1 s (the heartbeat never timed out) with time_boot_ms from 0.3 s: it
    # rebooted and forgot the intervals
    fly(3.0, 5.0, 300)
    assert r.s.counters['vehicle_time_jumps'] == 1
    assert len(interval_requests()) == 8
    assert [m.param1 for m in interval_requests()[4:]] == \
        [m.param1 for m in interval_requests()[:4]]
