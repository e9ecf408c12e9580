"""The MAVLink bridge node against a fake vehicle, the simulated MAVLink vehicle, and in the
full loop planner -> controller -> bridge -> MAVLink/UDP -> simulated vehicle -> bridge ->
estimator/controller. Every ROS body runs in its own subprocess (tests/ros_harness.py).

Full loop (case 3, predicted law, true CD0 = 0.0195, vehicle at 1x real time, every node its
own process): compared with the in-process lockstep flight of the same case and CD0
(robust_traj_ros.apps.bringup), both with the drag estimator starting from its prior at the plan
start. Observed with a healthy loop (setpoint latency p90 8-14 ms, first plan control at the
vehicle at tau = 0-4 ms), max over [0, tf] of |MAVLink - in-process|: x 0.08-0.24 m,
y 0.07-0.15 m, h 0.11-0.17 m, chi 0.003 rad, gamma 0.004-0.006 rad, V 0.04-0.07 m/s; at tf
h -0.07..-0.11 m, V +0.03..+0.06 m/s. Tolerances: TOL_HEALTHY / TOL_LOADED below.
"""

import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
import warnings

import numpy as np
import pytest
from ros_harness import free_port, run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')
pytest.importorskip('pymavlink')

D = math.radians
CD0 = 0.0195
LIMITS_DEG = {'roll': 35.0, 'pitch_min': -40.0, 'pitch_max': 45.0}


# ===================================================================== helpers (child side)
class Spinner:
    def __init__(self, *nodes):
        from rclpy.executors import SingleThreadedExecutor
        self.ex = SingleThreadedExecutor()
        for n in nodes:
            self.ex.add_node(n)

    def add(self, node):
        self.ex.add_node(node)

    def spin(self, seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
            if until is not None and until():
                return True
        return until() if until is not None else True


def make_bridge(port, **params):
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.mavlink_bridge import MavlinkBridgeNode
    over = dict(connection=f'udpin:127.0.0.1:{port}', autostart=True)   # configure + activate
    over.update(params)
    return MavlinkBridgeNode(parameter_overrides=[Parameter(k, value=v) for k, v in over.items()])


class ControlsSource:
    """Publishes controls on /robust_traj/controls at 50 Hz (wall) while ``on``."""

    def __init__(self, u=(0.475, 0.0, 0.04)):
        import rclpy
        from sensor_msgs.msg import JointState

        from robust_traj_ros.ros import topics as tp
        self.node = rclpy.create_node('controls_source')
        self.pub = self.node.create_publisher(JointState, tp.CONTROLS_TOPIC, tp.CONTROLS_QOS)
        self.u = list(u)
        self.on = True
        self.node.create_timer(0.02, self._tick)

    def _tick(self):
        if self.on:
            self.publish(self.u)

    def now(self) -> float:
        return self.node.get_clock().now().nanoseconds * 1e-9

    def publish(self, u, names=('C_L', 'mu', 'delta_T'), stamp=None):
        """Publish ``u`` stamped now, or ``stamp`` [s] (0: unset)."""
        from sensor_msgs.msg import JointState

        from robust_traj_ros.ros.conversions import to_time_msg
        msg = JointState()
        msg.header.stamp = self.node.get_clock().now().to_msg() if stamp is None \
            else to_time_msg(stamp)
        msg.name = list(names)
        msg.position = [float(v) for v in u]
        self.pub.publish(msg)


class LinkStates:
    """Records /mavlink_bridge/link_state (latched) with wall times."""

    def __init__(self, node):
        from std_msgs.msg import String

        from robust_traj_ros.ros import topics as tp
        qos = tp.LINK_STATE_QOS
        self.t0 = time.monotonic()
        self.log = []
        node.create_subscription(String, '/mavlink_bridge/link_state',
                                 lambda m: self.log.append((time.monotonic() - self.t0, m.data)),
                                 qos)

    def last(self):
        return self.log[-1][1] if self.log else ''

    def has(self, prefix):
        return lambda: self.last().startswith(prefix)

    def says(self, word):
        """The last state mentions ``word`` (a yield deactivates the bridge at once: its
        last state is then ``inactive: ...; yielded: ...``)."""
        return lambda: word in self.last()


def setpoint_ok(m) -> tuple[bool, str]:
    from robust_traj_ros.mavlink.mapping import quaternion_to_euler
    vals = list(m.q) + [m.thrust]
    if not all(math.isfinite(v) for v in vals):
        return False, f'non-finite {vals}'
    roll, pitch, _ = quaternion_to_euler(m.q)
    ok = (abs(math.degrees(roll)) <= LIMITS_DEG['roll'] + 1e-6 and
          LIMITS_DEG['pitch_min'] - 1e-6 <= math.degrees(pitch) <= LIMITS_DEG['pitch_max'] + 1e-6
          and 0.0 <= m.thrust <= 1.0 and abs(sum(c * c for c in m.q) - 1.0) < 1e-5)
    return ok, f'roll {math.degrees(roll):.3f} pitch {math.degrees(pitch):.3f} thrust {m.thrust}'


# ============================================================================ bad traffic
def body_bad_traffic():
    import rclpy
    from nav_msgs.msg import Odometry

    from robust_traj_ros.mavlink.link import MavlinkLink, mavlink
    from robust_traj_ros.mavlink.offboard import custom_mode_for
    from robust_traj_ros.ros import topics as tp

    ml = mavlink()
    port = free_port()
    rclpy.init()
    bridge = make_bridge(port)
    src = ControlsSource()
    obs = rclpy.create_node('observer')
    states = []
    obs.create_subscription(Odometry, tp.STATE_TOPIC, lambda m: states.append(time.monotonic()),
                            tp.STATE_QOS)
    spinner = Spinner(bridge, src.node, obs)
    # ---- a fake vehicle in OFFBOARD; it records every SET_ATTITUDE_TARGET it gets
    veh = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    got, stop = [], threading.Event()
    climb = {'vz': 0.0}

    def vehicle():
        k = 0
        while not stop.is_set():
            tb = 20 * k
            if k % 50 == 0:
                veh.send(veh.mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4,
                                                  129, custom_mode_for('px4', 'OFFBOARD'), 4))
            veh.send(veh.mav.attitude_encode(tb, 0.0, 0.03, 0.0, 0, 0, 0))
            veh.send(veh.mav.vfr_hud_encode(17.0, 17.0, 0, 40, 518.0, 0.0))
            veh.send(veh.mav.local_position_ned_encode(tb, 0.34 * k, 0.0, -30.0, 17.0, 0.0,
                                                       climb['vz']))
            got.extend(m for m in veh.poll(0.0) if m.get_type() == 'SET_ATTITUDE_TARGET')
            k += 1
            time.sleep(0.02)

    th = threading.Thread(target=vehicle, daemon=True)
    th.start()
    ls = LinkStates(obs)
    out = {'active_before': spinner.spin(5.0, ls.has('active'))}
    n_before = len(got)
    spinner.spin(0.5)
    # ---- attacks, all from other sockets on loopback
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    addr = ('127.0.0.1', port)
    good = veh.mav.attitude_encode(1, 0.0, 0.0, 0.0, 0, 0, 0).pack(veh.mav)
    rng = np.random.default_rng(1)
    for i in range(300):
        raw.sendto(rng.bytes(int(rng.integers(1, 280))), addr)            # random bytes
        raw.sendto(good[:int(rng.integers(1, len(good) - 1))], addr)      # truncated
        bad = bytearray(good)
        bad[-2] ^= 0x5A
        raw.sendto(bytes(bad), addr)                                       # bad CRC
        if i % 30 == 0:
            spinner.spin(0.01)
    spoof = MavlinkLink(f'udpout:127.0.0.1:{port}', 2, 1)                 # another system
    spoof_c = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 42)              # another component
    nanv = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)                  # NaN from the vehicle id
    for i in range(100):
        for s in (spoof, spoof_c):
            s.send(s.mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4, 129,
                                          custom_mode_for('px4', 'POSCTL'), 4))
            s.send(s.mav.local_position_ned_encode(0, 0, 0, -30, 1.0, 0, -20.0))  # gamma 87 deg
        nanv.send(nanv.mav.local_position_ned_encode(5, 0, 0, -30, 17.0, 0, math.nan))
        nanv.send(nanv.mav.attitude_encode(5, math.inf, 0, 0, 0, 0, 0))
        nanv.send(nanv.mav.vfr_hud_encode(math.nan, 17, 0, 40, 518, 0))
        if i % 10 == 0:
            spinner.spin(0.01)
    # ---- out-of-bounds and non-finite controls on ROS
    for u in ((1.5, 0.0, 0.4), (0.5, D(40), 0.4), (0.5, 0.0, -0.1), (0.5, math.nan, 0.4),
              (math.inf, 0.0, 0.4)):
        src.publish(u)
        spinner.spin(0.02)
    src.publish((0.5, 0.0), names=('C_L', 'mu'))                              # missing name
    spinner.spin(0.3)
    # ---- controls by their stamps (the source paused; the rest is the source's u): one
    # fresh, then thrust 0.9 stamped 2 s old, 0.1 s before the fresh one, 1e6 s ahead:
    # refused; then one with an unset stamp (0): taken at its receipt
    src.on = False
    bad = (src.u[0], src.u[1], 0.9)
    c = bridge.counters
    # the source's last periodic controls, published but not yet taken, are taken before
    # the count starts (under load one was counted as the first step's: [3, 1, 1, 1])
    end, last = time.monotonic() + 3.0, None
    while time.monotonic() < end and c['controls'] != last:
        last = c['controls']
        spinner.spin(0.15)
    kinds = ('controls', 'controls_stale', 'controls_out_of_order', 'controls_future')
    before = {k: c[k] for k in kinds}
    fresh = src.now()
    steps = [(src.u, fresh, 'controls'), (bad, src.now() - 2.0, 'controls_stale'),
             (bad, fresh - 0.1, 'controls_out_of_order'),
             (bad, src.now() + 1e6, 'controls_future'), (src.u, 0.0, 'controls')]
    for u, stamp, counter in steps:
        n = c[counter]
        src.publish(u, stamp=stamp)
        spinner.spin(2.0, lambda: c[counter] > n)
    src.on = True
    out['stamp_counts'] = [c[k] - before[k] for k in kinds]
    out['stamp_refusal'] = bridge.diagnostics_values().get('last_control_refusal', '')
    spinner.spin(0.3)
    # ---- a finite but extreme climb (gamma 60 deg): pitch = gamma + alpha > 45 deg -> not sent
    climb['vz'] = -17.0 * math.tan(D(60))
    spinner.spin(0.4)
    sent_during_climb = bridge.counters['setpoints_sent']
    spinner.spin(0.3)
    out['sent_during_climb'] = bridge.counters['setpoints_sent'] - sent_during_climb
    climb['vz'] = 0.0
    # ---- a flood: 20000 datagrams of garbage as fast as the socket takes them (bounded)
    t_flood = time.monotonic()
    for i in range(20000):
        raw.sendto(b'\xfd' + rng.bytes(40), addr)
        if i % 2000 == 0:
            spinner.spin(0.001)
    out['flood_s'] = time.monotonic() - t_flood
    states_before = len(states)
    spinner.spin(1.5)
    out['states_after_flood'] = len(states) - states_before
    out['rx_alive'] = bridge._rx_thread is not None and bridge._rx_thread.is_alive()
    out['link_state'] = ls.last()
    out['states'] = ls.log
    out['vehicle_mode_seen'] = bridge.supervisor.vehicle_mode
    out['counters'] = {k: v for k, v in bridge.diagnostics_values().items()
                       if isinstance(v, (int, float, bool, str))}
    out['peers'] = len(bridge.link.conn.clients)
    stop.set()
    th.join(2)
    checks = [setpoint_ok(m) for m in got]
    out['setpoints_received'] = len(got)
    out['setpoints_before_attack'] = n_before
    out['bad_setpoints'] = [why for ok, why in checks if not ok][:5]
    out['thrusts'] = sorted({round(m.thrust, 6) for m in got})
    out['max_pitch_deg'] = max(float(why.split()[3]) for _, why in checks) if checks else None
    for n in (bridge, src.node, obs):
        n.destroy_node()
    rclpy.try_shutdown()
    return out


def test_bad_traffic_is_dropped_counted_and_never_reaches_the_vehicle():
    r = run_ros('test_mavlink_bridge:body_bad_traffic', timeout=90)
    c = r['counters']
    assert r['active_before'], r['states']
    assert r['rx_alive'] and r['states_after_flood'] > 40        # still publishing at 50 Hz
    assert r['link_state'].startswith('active'), r['states'][-5:]
    assert r['vehicle_mode_seen'] == 'OFFBOARD'                  # spoofed POSCTL ignored
    # (sent: 300 random + 300 bad-CRC + 300 truncated before the flood, 400 from wrong ids,
    # 300 non-finite; a loaded kernel may drop some datagrams, hence the margins)
    assert c['link_bad_data'] >= 450 and c['link_truncated'] >= 150
    assert c['link_unexpected_source'] >= 300
    assert c['link_non_finite'] >= 200
    assert c['controls_out_of_bounds'] == 3 and c['controls_invalid'] == 3
    # by their stamps: the stale, out-of-order and future ones refused, the fresh and the
    # unset one taken; nothing but the source's thrust ever flown
    assert r['thrusts'] == [0.04]
    assert r['stamp_counts'] == [2, 1, 1, 1]      # taken, stale, out of order, future
    assert 'ahead of the bridge' in r['stamp_refusal'] and '(limit 0.25 s)' in r['stamp_refusal']
    assert c['setpoints_rejected'] >= 10 and 'pitch' in c['last_setpoint_rejection']
    assert r['sent_during_climb'] == 0                           # nothing sent while extreme
    assert r['setpoints_received'] > r['setpoints_before_attack'] + 100
    assert r['bad_setpoints'] == []                              # every received one in bounds
    assert r['max_pitch_deg'] <= 45.0
    assert r['peers'] == 1                                       # replies only to the vehicle


# ===================================================================== parameters
def body_invalid_params(tmp):
    import rclpy
    from rclpy.parameter import Parameter

    from robust_traj_ros.nodes.mavlink_bridge import BridgeConfigError, MavlinkBridgeNode

    short = os.path.join(tmp, 'short.key')
    with open(short, 'wb') as fh:
        fh.write(b'\x01' * 31)
    rclpy.init()
    out = {}
    cases = {
        'autopilot': [('autopilot', 'inav')],
        'connection': [('connection', 'udpin:127.0.0.1:notaport')],
        'alpha': [('alpha_min_deg', 10.0), ('alpha_max_deg', 5.0)],
        'pitch': [('min_pitch_deg', 30.0), ('max_pitch_deg', 20.0)],
        'hold_controls': [('hold_controls', [1.5, 0.0, 0.5])],
        'hold_len': [('hold_controls', [0.5, 0.0])],
        'clock': [('publish_clock', True), ('use_sim_time', True)],
        'key_missing': [('signing_key_file', os.path.join(tmp, 'nope.key'))],
        'key_short': [('signing_key_file', short)],
        'rate': [('setpoint_rate_hz', 1.0)],
        'address': [('vehicle_address', 'garbage')],
        'address_port': [('vehicle_address', '127.0.0.1:99999')],
    }
    for name, params in cases.items():
        over = [Parameter('connection', value=f'udpin:127.0.0.1:{free_port()}'),
                Parameter('autostart', value=True)]     # (a missing key fails configure)
        over += [Parameter(k, value=v) for k, v in params]
        try:
            node = MavlinkBridgeNode(parameter_overrides=over)
        except BridgeConfigError as e:
            out[name] = ['BridgeConfigError', str(e)]
        except Exception as e:  # noqa: BLE001 - the descriptor range check of rclpy
            out[name] = [type(e).__name__, str(e)]
        else:
            out[name] = None
            node.destroy_node()
    node = MavlinkBridgeNode(parameter_overrides=[
        Parameter('connection', value=f'udpin:127.0.0.1:{free_port()}'),
        Parameter('autostart', value=True)])
    out['live_allow'] = node.set_parameters([Parameter('allow_mode_change', value=True)])[0] \
        .successful and node.supervisor.config.allow_mode_change
    out['live_ro'] = node.set_parameters([Parameter('max_roll_deg', value=60.0)])[0].successful
    node.destroy_node()
    rclpy.try_shutdown()
    p = subprocess.run([sys.executable, '-m', 'robust_traj_ros.nodes.mavlink_bridge', '--ros-args',
                        '-p', 'autopilot:=inav'], capture_output=True, text=True, timeout=60)
    out['main_rc'] = p.returncode
    out['main_err'] = p.stderr[-300:]
    return out


def test_invalid_parameters_are_refused(tmp_path):
    r = run_ros('test_mavlink_bridge:body_invalid_params', {'tmp': str(tmp_path)}, timeout=90)
    for name in ('autopilot', 'connection', 'alpha', 'pitch', 'hold_controls', 'hold_len',
                 'clock', 'key_missing', 'key_short', 'rate', 'address', 'address_port'):
        assert r[name] is not None, f'{name}: accepted'
    assert "'inav' is not one of" in r['autopilot'][1]
    # each refusal names the parameters, at construction (not 'autostart: ...' at configure)
    assert 'connection: ' in r['connection'][1] and 'autostart' not in r['connection'][1]
    assert 'alpha_min_deg = 10 must be below alpha_max_deg = 5' in r['alpha'][1]
    assert 'min_pitch_deg = 30 must be below max_pitch_deg = 20' in r['pitch'][1]
    for name in ('address', 'address_port'):
        assert 'vehicle_address: ' in r[name][1] and 'autostart' not in r[name][1]
    assert 'C_L = 1.5 outside' in r['hold_controls'][1]
    assert 'use_sim_time' in r['clock'][1]
    assert 'cannot read' in r['key_missing'][1] and '32 raw bytes' in r['key_short'][1]
    assert '0101' not in r['key_short'][1]
    assert r['live_allow'] is True and r['live_ro'] is False
    assert r['main_rc'] == 1 and 'inav' in r['main_err']


# ========================================================== watchdogs with the simulator
def body_watchdogs():
    import rclpy
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState

    from robust_traj_ros.mavlink.vehicle import SimVehicle

    port = free_port()
    sim = SimVehicle([f'udpout:127.0.0.1:{port}'])
    sim.start()
    rclpy.init()
    bridge = make_bridge(port, allow_mode_change=True, offboard_lead_s=0.3, retry_interval_s=0.5,
                         control_timeout_s=0.3, telemetry_timeout_s=0.3, heartbeat_timeout_s=1.5,
                         max_mode_attempts=5)
    src = ControlsSource(u=[float(v) for v in sim.trim])
    obs = rclpy.create_node('observer')
    ls = LinkStates(obs)
    change = obs.create_client(ChangeState, '/mavlink_bridge/change_state')
    sp = Spinner(bridge, src.node, obs)
    out = {}

    def n_sp():
        return sim.counters['setpoints']

    def transition(tid):
        fut = change.call_async(ChangeState.Request(transition=Transition(id=tid)))
        sp.spin(3.0, fut.done)
        return fut.done() and fut.result().success

    def call_engage():
        """Engage = activate (as `ros2 lifecycle set /mavlink_bridge activate`); an active
        bridge is deactivated first, so the handshake starts afresh."""
        if bridge._state_machine.current_state[1] == 'active':
            transition(Transition.TRANSITION_DEACTIVATE)
        return transition(Transition.TRANSITION_ACTIVATE)

    # a) handshake: the first request comes after 0.3 s of stream, the vehicle wants 1 s
    out['a_active'] = sp.spin(8.0, ls.has('active'))
    out['a_log'] = [s for _, s in ls.log]
    out['a_acks'] = sim.counters.get('ack_1', 0)
    # b) stale controller input: streaming stops, the vehicle's own failsafe acts
    src.on = False
    t_off = time.monotonic()
    out['b_no_input'] = sp.spin(2.0, ls.has('no_input'))
    out['b_no_input_after_s'] = time.monotonic() - t_off
    n0 = n_sp()
    sp.spin(1.5, lambda: sim.mode == 'POSCTL')
    out['b_sim_mode'] = sim.mode
    out['b_setpoints_after_stop'] = n_sp() - n0
    # c) input resumes: the vehicle left OFFBOARD meanwhile -> yielded, nothing streamed
    src.on = True
    out['c_yielded'] = sp.spin(2.0, ls.says('yielded'))
    out['c_state'] = bridge._state_machine.current_state[1]
    sp.spin(0.2)                                     # a setpoint already on its way may land
    n0 = n_sp()
    sp.spin(1.0)
    out['c_setpoints_while_yielded'] = n_sp() - n0
    # d) engage -> handshake again -> active
    out['d_engage'] = call_engage()
    out['d_active'] = sp.spin(8.0, ls.has('active'))
    # e) pilot mode change -> yield
    sim.set_mode('ALTCTL')
    out['e_yielded'] = sp.spin(3.0, ls.says('yielded'))
    out['e_reason'] = ls.last()
    sp.spin(0.2)
    n0 = n_sp()
    sp.spin(1.0)
    out['e_setpoints_while_yielded'] = n_sp() - n0
    # f) heartbeat loss (telemetry continues) -> link_lost, nothing sent
    call_engage()
    out['f_active'] = sp.spin(8.0, ls.has('active'))
    with sim._lock:
        sim._set_rate('HEARTBEAT', 0.0)
    t_hb = time.monotonic()
    out['f_lost'] = sp.spin(4.0, ls.has('link_lost'))
    out['f_lost_after_s'] = time.monotonic() - t_hb
    out['f_reason'] = ls.last()
    s0 = bridge.counters['setpoints_sent']
    sp.spin(0.5)
    out['f_sent_while_lost'] = bridge.counters['setpoints_sent'] - s0
    with sim._lock:
        sim._set_rate('HEARTBEAT', 1.0)
    # g) the whole link goes silent -> link_lost on stale telemetry within the timeout
    call_engage()
    out['g_active'] = sp.spin(10.0, ls.has('active'))
    sim.stop()
    t_stop = time.monotonic()
    out['g_lost'] = sp.spin(2.0, ls.has('link_lost'))
    out['g_lost_after_s'] = time.monotonic() - t_stop
    out['g_reason'] = ls.last()
    s0 = bridge.counters['setpoints_sent']
    sp.spin(0.5)
    out['g_sent_while_lost'] = bridge.counters['setpoints_sent'] - s0
    out['log'] = ls.log
    out['diag'] = {k: v for k, v in bridge.diagnostics_values().items()
                   if isinstance(v, (int, float, bool, str))}
    for n in (bridge, src.node, obs):
        n.destroy_node()
    rclpy.try_shutdown()
    sim.close()
    return out


def test_watchdogs_handshake_and_yield():
    r = run_ros('test_mavlink_bridge:body_watchdogs', timeout=120)
    log = r['a_log']
    assert r['a_active'], log
    # a) the first OFFBOARD request was refused (stream too short) and the reason reported
    assert r['a_acks'] >= 1
    assert any('MAV_RESULT_TEMPORARILY_REJECTED' in s for s in log), log
    assert log[-1].startswith('active')
    # b) stale controller input -> no streaming, the vehicle's failsafe switched to POSCTL
    assert r['b_no_input'] and 0.25 <= r['b_no_input_after_s'] <= 0.8
    assert r['b_setpoints_after_stop'] <= 1 and r['b_sim_mode'] == 'POSCTL'
    # c) the bridge yields to the mode change: no setpoints
    assert r['c_yielded'] and r['c_setpoints_while_yielded'] == 0
    assert r['c_state'] == 'inactive'                # the yield deactivated the bridge
    # d) activate (the former engage service) restarts the handshake
    assert r['d_engage'] and r['d_active']
    # e) pilot mode change -> yielded, reason names the new mode, nothing streamed
    assert r['e_yielded'] and 'ALTCTL' in r['e_reason']
    assert r['e_setpoints_while_yielded'] == 0
    # f) heartbeat lost (1.5 s) -> link_lost, not commanding
    assert r['f_active'] and r['f_lost'] and 'HEARTBEAT lost' in r['f_reason']
    assert 1.0 <= r['f_lost_after_s'] <= 3.0 and r['f_sent_while_lost'] == 0
    # g) everything silent -> telemetry stale (0.3 s) -> link_lost
    assert r['g_active'] and r['g_lost'] and 'telemetry stale' in r['g_reason']
    assert r['g_lost_after_s'] <= 1.0 and r['g_sent_while_lost'] == 0


# ======================================================================= closed TCP link
def body_tcp_closed():
    import contextlib
    import io

    import rclpy

    from robust_traj_ros.mavlink.link import mavlink
    from robust_traj_ros.mavlink.offboard import custom_mode_for

    ml = mavlink()
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)     # the vehicle (TCP server)
    srv.bind(('127.0.0.1', 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    rclpy.init()
    bridge = make_bridge(port, connection=f'tcp:127.0.0.1:{port}')
    obs = rclpy.create_node('observer')
    ls = LinkStates(obs)
    sp = Spinner(bridge, obs)
    conn, _ = srv.accept()
    mav = ml.MAVLink(None, srcSystem=1, srcComponent=1)
    for k in range(25):                                          # 0.5 s of telemetry
        msgs = [mav.local_position_ned_encode(20 * k, 0.34 * k, 0.0, -30.0, 17.0, 0.0, 0.0)]
        if k % 10 == 0:
            msgs.append(mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4, 129,
                                             custom_mode_for('px4', 'POSCTL'), 4))
        conn.sendall(b''.join(m.pack(mav) for m in msgs))
        sp.spin(0.02)
    out = {'states_before': bridge.session.state_count}
    session = bridge.session
    calls = [0]
    receive = session.receive

    def counting_receive():
        calls[0] += 1
        return receive()

    session.receive = counting_receive                  # (the receive thread's loop body)
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        conn.close()                                     # the vehicle goes away
        out['reported'] = sp.spin(2.0, ls.says('connection closed'))
        n0, t0 = calls[0], time.monotonic()
        sp.spin(1.0)
        out['receives_per_s'] = (calls[0] - n0) / (time.monotonic() - t0)
    out['printed_lines'] = len(printed.getvalue().splitlines())
    out['link_state'] = ls.last()
    out['states'] = [text for _, text in ls.log]
    diag = bridge.diagnostics_values()
    out['diag'] = {k: diag.get(k) for k in ('connection_closed', 'link_closed',
                                            'link_read_errors', 'link_last_bad')}
    out['rx_alive'] = bridge._rx_thread is not None and bridge._rx_thread.is_alive()
    for n in (bridge, obs):
        n.destroy_node()
    rclpy.try_shutdown()
    srv.close()
    return out


def test_a_tcp_vehicle_closing_the_connection_is_reported_without_a_busy_loop():
    r = run_ros('test_mavlink_bridge:body_tcp_closed', timeout=60)
    assert r['states_before'] > 10                       # telemetry flowed over TCP
    # the receive thread backs off (it waited 50 ms per loop before; ~1e5/s spinning)
    assert r['receives_per_s'] < 50, r['receives_per_s']
    assert r['printed_lines'] == 0                       # no 'EOF on TCP socket' flood
    assert r['reported'], r['states']
    # (the vehicle left our heartbeats unread: its close is a reset, else an end of stream)
    closed = r['diag']['connection_closed']
    assert closed in ('connection closed by the peer (end of stream)',
                      'connection closed: Connection reset by peer'), r['diag']
    assert r['link_state'].endswith(f'; {closed}'), r['link_state']
    assert r['diag']['link_closed'] == 1 and r['rx_alive']


# ================================================================================ signing
def body_signing(key_dir):
    import rclpy
    from nav_msgs.msg import Odometry

    from robust_traj_ros.mavlink.vehicle import SimVehicle
    from robust_traj_ros.ros import topics as tp

    key = bytes((7 * i + 3) % 256 for i in range(32))
    key_file = os.path.join(key_dir, 'signing.key')
    with open(key_file, 'w') as fh:
        fh.write(key.hex() + '\n')
    os.chmod(key_file, 0o600)
    rclpy.init()
    out = {}
    for name, sim_key, bridge_key in (('both', key, key_file),
                                      ('vehicle_unsigned', None, key_file),
                                      ('bridge_unsigned', key, '')):
        port = free_port()
        sim = SimVehicle([f'udpout:127.0.0.1:{port}'], signing_key=sim_key)
        sim.start()
        bridge = make_bridge(port, signing_key_file=bridge_key, allow_mode_change=True,
                             hold_controls=[float(v) for v in sim.trim])
        obs = rclpy.create_node('observer')
        states = []
        obs.create_subscription(Odometry, tp.STATE_TOPIC, states.append, tp.STATE_QOS)
        ls = LinkStates(obs)
        sp = Spinner(bridge, obs)
        sp.spin(3.5 if name == 'both' else 2.0, ls.has('active'))
        sp.spin(0.3)
        out[name] = {'states': len(states), 'link_state': ls.last(),
                     'bridge_bad_signature': bridge.link.counters['bad_signature'],
                     'bridge_accepted': bridge.link.counters['accepted'],
                     'sim_bad_signature': sim.link_counters()[0]['bad_signature'],
                     'sim_setpoints': sim.counters['setpoints'], 'sim_mode': sim.mode,
                     'diag': json.dumps({k: str(v) for k, v in
                                         bridge.diagnostics_values().items()})}
        bridge.destroy_node()
        obs.destroy_node()
        sim.close()
    rclpy.try_shutdown()
    # the key must not appear in any ROS log file
    logs = ''
    for root, _, files in os.walk(os.environ['ROS_LOG_DIR']):
        for f in files:
            with open(os.path.join(root, f), 'rb') as fh:
                logs += fh.read().decode('latin-1')
    out['log_chars'] = len(logs)
    out['key_in_logs'] = key.hex() in logs.lower() or key.decode('latin-1') in logs
    out['key_in_diag'] = any(key.hex() in v['diag'] for v in out.values() if isinstance(v, dict))
    return out


def test_signing_refuses_unsigned_traffic(tmp_path):
    logdir = tmp_path / 'roslog'
    r = run_ros('test_mavlink_bridge:body_signing', {'key_dir': str(tmp_path)}, timeout=90,
                env={'ROS_LOG_DIR': str(logdir)})
    both, vu, bu = r['both'], r['vehicle_unsigned'], r['bridge_unsigned']
    # same key on both sides: telemetry flows, the handshake completes, setpoints arrive
    assert both['states'] > 50 and both['link_state'].startswith('active'), both
    assert both['sim_setpoints'] > 20 and both['sim_mode'] == 'OFFBOARD'
    assert both['bridge_bad_signature'] == 0 and both['sim_bad_signature'] == 0
    # the vehicle does not sign: the bridge refuses everything it sends
    assert vu['states'] == 0 and vu['bridge_accepted'] == 0 and vu['bridge_bad_signature'] > 50
    assert vu['link_state'].startswith('waiting_for_vehicle')
    # the bridge does not sign: the (signing) vehicle refuses its heartbeats and setpoints
    assert bu['sim_bad_signature'] > 5 and bu['sim_setpoints'] == 0 and bu['sim_mode'] == 'ALTCTL'
    assert r['log_chars'] > 0 and not r['key_in_logs'] and not r['key_in_diag']


# ============================================================================== full loop
def body_full_loop(out_dir, speed=1.0, cd0=CD0, margin=0.3):
    """Every node its own process, as deployed: simulated vehicle <-MAVLink/UDP-> bridge
    <-DDS-> controller, drag estimator, planner; /clock from the vehicle's time; this process
    only observes."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from robust_traj_ros.core.model.trim import trim_control
    from robust_traj_ros.core.problem import load_problem
    from robust_traj_ros.ros import conversions, topics as tp

    m = load_problem().model
    trim = [float(v) for v in trim_control(m, [s.initial for s in m.states], [cd0])]
    port = free_port()
    sim_log = os.path.join(out_dir, 'sim_log.json')
    procs = []

    def launch(args, **kw):
        p = subprocess.Popen([sys.executable] + args, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, **kw)
        procs.append(p)
        return p

    # procs keeps them (and their order: res[0] is the vehicle's, res[1] the bridge's below)
    launch(['-m', 'robust_traj_ros.apps.sitl', '--connect', f'udpout:127.0.0.1:{port}',
            '--speed', str(speed), '--true-cd0', str(cd0), '--duration', '200', '--json',
            '--log', sim_log])
    launch(['-m', 'robust_traj_ros.nodes.mavlink_bridge', '--ros-args',
            '-p', f'connection:=udpin:127.0.0.1:{port}', '-p', 'allow_mode_change:=true',
            '-p', f'hold_controls:=[{trim[0]!r},{trim[1]!r},{trim[2]!r}]',
            '-p', 'publish_clock:=true', '-p', 'autostart:=true'])
    # the planner solves meanwhile; it publishes once it has 3 reference subscribers: the
    # controller, the bridge (hold until the plan starts) and the observer's 'go' below
    launch(['-m', 'robust_traj_ros.nodes.planner', '--ros-args', '-p',
            'use_sim_time:=true', '-p', 'case:=3', '-p', 'start_delay:=1.0', '-p',
            'min_subscribers:=3'])
    launch(['-m', 'robust_traj_ros.nodes.controller', '--ros-args', '-p', 'use_sim_time:=true',
            '-p', 'mode:=predicted', '-p', 'autostart:=true'])
    # the estimator sees the controls the vehicle actually flies (the bridge's)
    launch(['-m', 'robust_traj_ros.nodes.drag_estimator', '--ros-args', '-p',
            'use_sim_time:=true', '-r', f'{tp.CONTROLS_TOPIC}:=/mavlink_bridge/applied_controls'])
    out = {}
    try:
        rclpy.init()
        st = [Parameter('use_sim_time', value=True)]
        obs = rclpy.create_node('observer', parameter_overrides=st)
        sp = Spinner(obs)
        est_diag = []
        obs.create_subscription(DiagnosticArray, tp.DIAGNOSTICS_TOPIC, lambda msg: est_diag.extend(
            {kv.key: kv.value for kv in s_.values} for s_ in msg.status
            if s_.name.startswith('/drag_estimator:')), tp.DIAGNOSTICS_QOS)
        states, controls, ests, refs = [], [], [], []
        obs.create_subscription(Odometry, tp.STATE_TOPIC,
                                lambda msg: states.append(conversions.odometry_to_state(msg)),
                                tp.STATE_QOS)
        obs.create_subscription(JointState, tp.CONTROLS_TOPIC, lambda msg: controls.append(
            conversions.joint_state_to_controls(msg, m.control_names)), tp.CONTROLS_QOS)
        obs.create_subscription(JointState, tp.ESTIMATE_TOPIC, lambda msg: ests.append(
            conversions.joint_state_to_estimate(msg, ['CD0'])), tp.ESTIMATE_QOS)
        ls = LinkStates(obs)
        w0 = time.monotonic()
        out['engaged'] = sp.spin(40.0, ls.has('active'))
        out['engaged_wall_s'] = time.monotonic() - w0
        out['link_log'] = ls.log
        # go: the third subscriber releases the plan
        obs.create_subscription(JointTrajectory, tp.REFERENCE_TOPIC, refs.append,
                                tp.REFERENCE_QOS)
        assert sp.spin(90.0, lambda: refs), 'no reference'
        plan, t0 = conversions.trajectory_to_plan(refs[0])
        out['plan_wall_s'] = time.monotonic() - w0
        now = lambda: obs.get_clock().now().nanoseconds * 1e-9  # noqa: E731
        out['ref_lead_s'] = t0 - now()
        # the estimator starts from its prior at the plan start, as in the in-process flight
        # (asked 0.1 s early: the call takes a few ms; samples before t0 are trimmed flight
        # paired with the hold controls the vehicle really flew)
        reset = obs.create_client(Trigger, '/drag_estimator/reset')
        reset.wait_for_service(timeout_sec=5.0)
        sp.spin(5.0, lambda: now() >= t0 - 0.1)
        fut = reset.call_async(Trigger.Request())
        sp.spin(2.0, fut.done)
        out['reset_at_tau'] = now() - t0
        sp.spin(60.0, lambda: states and states[-1][0] > t0 + plan.tf + margin)
        out['flight_wall_s'] = time.monotonic() - w0
        out['estimator_diag'] = est_diag[-1] if est_diag else None
        obs.destroy_node()
        rclpy.try_shutdown()
    finally:
        out['alive_at_end'] = [p.poll() is None for p in procs]
        for p in procs[::-1]:
            p.terminate()
        res = []
        for p in procs:
            try:
                res.append(p.communicate(timeout=20))
            except subprocess.TimeoutExpired:       # (a node cuts its own end at 3 s)
                p.kill()
                o_, e_ = p.communicate(timeout=20)
                res.append((o_, e_ + '\n[test] SIGKILLed: still running 20 s after SIGTERM'))
    out['exit'] = [p.returncode for p in procs]         # sim, bridge, planner, controller, est.
    out['stderr_tails'] = [r_[1][-600:] for r_ in res]
    # a teardown that nodes/runner.py had to cut short says so; with where it hung
    out['cut_short'] = [[i, r_[1][r_[1].find('[FATAL]'):][-3000:]] for i, r_ in enumerate(res)
                        if 'teardown did not finish' in r_[1] or '[test] SIGKILLed' in r_[1]]
    out['sim_summary'] = json.loads(res[0][0]) if res[0][0].strip() else res[0][1][-2000:]
    out['tf'], out['t0'] = plan.tf, t0
    out['bridge_stderr_tail'] = res[1][1][-1500:]
    # ---- the bridge's states (ROS time = vehicle time + 1 s)
    T = np.array([s[0] for s in states])
    X = np.array([s[1] for s in states])
    tau = T - t0
    off = [float(np.interp(0.0, tau, X[:, i])) for i in (0, 1)]
    out['tau'] = tau.tolist()
    out['x'] = (X - np.array(off + [0, 0, 0, 0])).tolist()
    out['cd0_estimate'] = float(ests[-1][1][0]) if ests else None
    out['estimates'] = [[e[0] - t0, float(e[1][0])] for e in ests]
    out['controls'] = [[c[0] - t0] + list(map(float, c[1])) for c in controls]
    # ---- the vehicle's truth and the setpoints it received
    log = json.load(open(sim_log))
    H = log['history']
    ht = np.array([h[0] for h in H]) + 1.0 - t0
    HX = np.array([h[1] for h in H])
    out['truth_tau'] = ht.tolist()
    out['truth_x'] = (HX - np.array(off + [0, 0, 0, 0])).tolist()
    spl = np.array([r[:6] for r in log['setpoints']])
    out['setpoints'] = spl[:, 1:4].tolist()
    out['setpoint_log'] = (np.column_stack([spl[:, 0] + 1.0 - t0, spl[:, 1:]])).tolist()
    out['truth_u'] = [h[2] for h in H]
    # latency: controller stamp -> arrival at the vehicle, matched by thrust value
    arr = spl[:, 0] + 1.0 - t0
    lat = []
    for c in out['controls']:
        if 0.0 <= c[0] <= plan.tf:
            k = np.flatnonzero((np.abs(spl[:, 3] - c[3]) < 1e-6) & (arr >= c[0] - 1e-6))
            if len(k):
                lat.append(float(arr[k[0]] - c[0]))
    out['latency'] = lat
    # when the vehicle got the plan's first control (the hold setpoint before)
    first = [a for a, thr in zip(arr, spl[:, 3]) if a >= -0.05 and abs(thr - trim[2]) > 1e-6]
    out['first_control_arrival_tau'] = float(first[0]) if first else None
    return out


def body_inprocess(cd0=CD0):
    from robust_traj_ros.apps.bringup import Bringup
    with Bringup(case=3, true_parameters={'CD0': cd0}) as b:
        b.wait_for_plan()
        b.fly()
        s = b.summary()
        tau = (np.asarray(b.log.t) - b.start_time).tolist()
        return {'summary': s, 'tau': tau, 'x': np.asarray(b.log.x_true).tolist(),
                'tf': float(b.plan.tf),
                'controls': [[t - b.start_time] + [float(v) for v in u]
                             for t, u in b.log.controls],
                'estimates': [[t - b.start_time, float(p[0])] for t, p, _ in b.log.estimates]}


@pytest.fixture(scope='module')
def full_loop(tmp_path_factory):
    ref = run_ros('test_mavlink_bridge:body_inprocess', timeout=120)
    runs = []
    for attempt in range(2):
        d = tmp_path_factory.mktemp('mavloop')
        mav = run_ros('test_mavlink_bridge:body_full_loop', {'out_dir': str(d)}, timeout=180)
        runs.append(mav)
        start = mav.get('first_control_arrival_tau')
        # A wall-clock loop on a machine stalled by other work can miss the synchronized
        # start (the reference reaching the bridge after t0); that run says nothing about
        # the flight, so it is repeated once (and both are reported).
        if mav.get('engaged') and start is not None and abs(start) <= 0.05:
            break
        print(f'full loop attempt {attempt + 1}: start not synchronized (first control at the '
              f'vehicle at tau = {start}); repeating once')
    mav['attempts'] = len(runs)
    return ref, mav


def _timing_ok(r) -> tuple[bool, str]:
    """Was the wall-clock loop healthy? (It is not on a machine saturated by other work.)"""
    lat = np.array(r['latency'])
    states = [s for _, s in r['link_log']]
    first_active = next((i for i, s in enumerate(states) if s.startswith('active')), len(states))
    flight_log = [s for s in states[first_active:] if s.startswith('link_lost')]
    ok = (np.percentile(lat, 90) <= 0.015 and lat.max() <= 0.06 and
          r['first_control_arrival_tau'] is not None and
          abs(r['first_control_arrival_tau']) <= 0.008)
    return ok, (f'setpoint latency p50 {np.median(lat) * 1e3:.0f} ms, p90 '
                f'{np.percentile(lat, 90) * 1e3:.0f} ms, max {lat.max() * 1e3:.0f} ms; first '
                f'control at the vehicle at tau = {r["first_control_arrival_tau"]}; link_lost '
                f'events in flight {len(flight_log)}')


#: max |mavlink - in-process| over [0, tf] for x, y, h [m], chi, gamma [rad], V [m/s], and at tf
#: for h, V. Healthy loop: observed <= 0.24, 0.15, 0.17, 0.003, 0.006, 0.07. A machine
#: saturated by other work (load average 5-7 on 2 cores) stretches the latency tail (p90
#: 12-30 ms, max 40-100 ms): observed 0.49, 0.25, 0.45, 0.004, 0.011, 0.19, and up to 1.25,
#: 1.5, 2.0, 0.02, 0.043, 0.75 when the start was also 10 ms late.
TOL_HEALTHY = {'dev': (0.6, 0.6, 0.75, 0.025, 0.025, 0.3), 'final_h': 0.75, 'final_V': 0.3}
TOL_LOADED = {'dev': (1.5, 2.0, 2.5, 0.05, 0.06, 1.0), 'final_h': 2.5, 'final_V': 1.0}


@pytest.mark.realtime           # the vehicle and the bridge run on the wall clock: run alone
def test_full_loop_over_mavlink_matches_the_inprocess_flight(full_loop):
    ref, r = full_loop
    assert r['engaged'], r['link_log']
    assert all(r['alive_at_end']), (r['exit'], r['stderr_tails'])       # nothing crashed
    # sim, bridge end cleanly on SIGTERM, both with 143 = 128 + SIGTERM (robust-traj's
    # commands: apps/common.py; a node: nodes/runner.py), no traceback
    assert r['exit'][:2] == [143, 143], r['stderr_tails'][:2]
    assert not any('Traceback' in t for t in r['stderr_tails'][:2]), r['stderr_tails'][:2]
    assert not [i for i, _ in r['cut_short'] if i < 2], r['cut_short']
    for _, text in r['cut_short']:  # the planner, controller or estimator: the run stands
        warnings.warn(f'a node of the full loop did not end by itself on SIGTERM:\n{text}')
    assert abs(r['tf'] - ref['tf']) < 1e-6                  # the same plan
    assert r['ref_lead_s'] > 0.05                            # the reference came before t0
    # the vehicle held the plan's initial state (trimmed, x offset removed) until the plan's
    # first control reached it: its own state at its last sample before that arrival (or
    # before the plan's start, if the control came late). The plan's first thrust is 0.41
    # above the trim's, so from the arrival on V grows at ~4 m/s^2: a control that a stalled
    # vehicle process gets 2.5 ms early has V 0.01 off at tau = 0 -- a timing matter, which
    # _timing_ok and the tolerances below judge, not the hold's.
    arrival = r['first_control_arrival_tau']
    assert arrival is not None, 'no control of the plan reached the vehicle'
    tt, tx = np.array(r['truth_tau']), np.array(r['truth_x'])
    before = np.flatnonzero(tt <= min(0.0, arrival) + 1e-9)
    assert len(before) and tt[before[-1]] > min(0.0, arrival) - 0.05, tt[:3]
    s0 = tx[before[-1]]
    assert s0[2] == pytest.approx(30.0, abs=1e-3) and s0[5] == pytest.approx(17.0, abs=1e-3), s0
    assert abs(s0[3]) < 1e-6 and abs(s0[4]) < 1e-6, s0
    healthy, timing = _timing_ok(r)
    tol = TOL_HEALTHY if healthy else TOL_LOADED
    # compare the vehicle's true states with the in-process flight over [0, tf]
    rt, rx = np.array(ref['tau']), np.array(ref['x'])
    mt, mx = np.array(r['truth_tau']), np.array(r['truth_x'])
    tf = r['tf']
    tq = np.arange(0.0, tf, 0.02)
    A = np.array([np.interp(tq, rt, rx[:, i]) for i in range(6)]).T
    B = np.array([np.interp(tq, mt, mx[:, i]) for i in range(6)]).T
    diff = np.abs(A - B).max(axis=0)
    fa = [np.interp(tf, rt, rx[:, i]) for i in range(6)]
    fb = [np.interp(tf, mt, mx[:, i]) for i in range(6)]
    msg = (f'{"healthy" if healthy else "LOADED"} loop ({timing}); max |diff| x y h chi gamma V = '
           f'{np.round(diff, 4).tolist()}, final dh {fb[2] - fa[2]:+.3f} m, '
           f'dV {fb[5] - fa[5]:+.3f}')
    print(msg)
    assert np.all(diff <= np.array(tol['dev'])), msg
    assert abs(fa[2] - fb[2]) <= tol['final_h'] and abs(fa[5] - fb[5]) <= tol['final_V'], msg
    # the drag estimate (estimator fed the applied controls)
    assert abs(r['cd0_estimate'] - CD0) < 0.03 * CD0, r['cd0_estimate']
    # the bridge's /uav/state equals the vehicle's truth (float32, same instants)
    bt, bx = np.array(r['tau']), np.array(r['x'])
    sel = (bt >= 0) & (bt <= tf)
    Bs = np.array([np.interp(bt[sel], mt, mx[:, i]) for i in range(6)]).T
    e = np.abs(bx[sel] - Bs).max(axis=0)
    assert e[0] < 0.01 and e[1] < 0.01 and e[2] < 0.01 and e[5] < 1e-3 and max(e[3:5]) < 1e-4, e
    # every setpoint the vehicle got was finite and within the bridge's limits
    spt = np.array(r['setpoints'])
    assert np.all(np.isfinite(spt))
    assert np.all(np.abs(np.degrees(spt[:, 0])) <= 35.0 + 1e-6)
    assert np.all((np.degrees(spt[:, 1]) >= -40 - 1e-6) & (np.degrees(spt[:, 1]) <= 45 + 1e-6))
    assert np.all((spt[:, 2] >= 0) & (spt[:, 2] <= 1))
    assert len(r['latency']) > 300
