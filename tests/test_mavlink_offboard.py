"""The offboard / GUIDED handshake and watchdog state machine (pure, time injected)."""

import pytest

from robust_traj_ros.mavlink.offboard import (
    ARDUPLANE_GUIDED,
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    OffboardSupervisor,
    State,
    SupervisorConfig,
    custom_mode_for,
    is_offboard_mode,
    mode_name,
    px4_custom_mode,
    px4_mode_name,
)

ARMED = 128 | 1        # SAFETY_ARMED | CUSTOM_MODE_ENABLED
DISARMED = 1
ALTCTL = px4_custom_mode(2)
POSCTL = px4_custom_mode(3)
OFFBOARD = px4_custom_mode(6)


class Rig:
    """Feeds a supervisor like the bridge would: 50 Hz telemetry/controls, 1 Hz heartbeat,
    a setpoint after every tick that streams; records every decision."""

    def __init__(self, **cfg):
        self.sup = OffboardSupervisor(SupervisorConfig(**cfg))
        self.t = 0.0
        self.mode, self.base = ALTCTL, ARMED
        self.heartbeats = self.telemetry = self.controls = True
        self.log = []
        self.last_hb = None

    def run(self, seconds, dt=0.02):
        n = int(round(seconds / dt))
        for _ in range(n):
            self.t = round(self.t + dt, 9)
            if self.heartbeats and (self.last_hb is None or self.t - self.last_hb >= 1.0 - 1e-9):
                self.sup.heartbeat(self.t, self.base, self.mode)
                self.last_hb = self.t
            if self.telemetry:
                self.sup.telemetry(self.t)
            if self.controls:
                self.sup.control(self.t)
            d = self.sup.tick(self.t)
            if d.stream:
                self.sup.setpoint_sent(self.t)
            self.log.append((self.t, d))
        return self.log[-1][1]

    def actions(self, kind=None):
        return [(t, a) for t, d in self.log for a in d.actions if kind in (None, a.kind)]


def test_px4_and_arduplane_mode_numbers():
    assert OFFBOARD == 6 << 16 == 393216
    assert px4_mode_name(OFFBOARD) == 'OFFBOARD' and px4_mode_name(ALTCTL) == 'ALTCTL'
    assert px4_mode_name(px4_custom_mode(4, 3)) == 'AUTO_LOITER'
    assert custom_mode_for('px4', 'AUTO_RTL') == (4 << 16) | (5 << 24)
    assert custom_mode_for('ardupilot', 'GUIDED') == ARDUPLANE_GUIDED == 15
    assert is_offboard_mode('px4', ARMED, OFFBOARD) and not is_offboard_mode('px4', ARMED, POSCTL)
    assert is_offboard_mode('ardupilot', ARMED, 15) and not is_offboard_mode('ardupilot', 0, 15)
    assert mode_name('ardupilot', ARMED, 5) == 'FBWA'
    with pytest.raises(ValueError):
        custom_mode_for('px4', 'NOPE')


def test_waits_for_vehicle_telemetry_and_input():
    r = Rig()
    r.heartbeats = r.telemetry = r.controls = False
    assert r.run(0.5).state is State.WAITING_FOR_VEHICLE
    r.heartbeats = True
    d = r.run(0.1)
    assert d.state is State.LINK_LOST and 'no telemetry' in d.reason and not d.stream
    r.telemetry = True
    d = r.run(0.1)
    assert d.state is State.NO_INPUT and not d.stream
    r.controls = True
    d = r.run(0.1)
    assert d.state is State.STREAMING and d.stream


def test_never_changes_mode_or_arms_unless_allowed():
    r = Rig()
    r.base = DISARMED
    d = r.run(20.0)
    assert d.state is State.STREAMING and 'not allowed' in d.reason
    assert r.actions() == []
    # the pilot engages OFFBOARD: active, but still no arming without allow_arming
    r.mode = OFFBOARD
    d = r.run(3.0)
    assert d.state is State.ACTIVE and d.stream and 'arming not allowed' in d.reason
    assert r.actions() == []


def test_px4_requests_offboard_after_the_stream_lead():
    r = Rig(allow_mode_change=True, offboard_lead=1.2)
    r.run(1.18)
    assert r.actions() == []                           # not before 1.2 s of streaming
    r.run(0.1)
    acts = r.actions('set_mode')
    assert len(acts) == 1
    t, a = acts[0]
    assert 1.2 <= t <= 1.26 and a.command == MAV_CMD_DO_SET_MODE and a.params == (1.0, 6.0, 0.0)
    r.sup.command_ack(r.t, MAV_CMD_DO_SET_MODE, 0)
    r.mode = OFFBOARD
    d = r.run(1.0)
    assert d.state is State.ACTIVE and d.stream
    assert len(r.actions('set_mode')) == 1


def test_arduplane_requests_guided_without_lead():
    r = Rig(autopilot='ardupilot', allow_mode_change=True)
    r.mode = 7                                          # CRUISE
    r.run(0.04)
    (_, a), = r.actions('set_mode')
    assert a.params == (1.0, 15.0, 0.0)


def test_denial_reports_the_result_and_retries_then_gives_up():
    r = Rig(allow_mode_change=True, offboard_lead=0.2, retry_interval=1.0, max_mode_attempts=3)
    for attempt in range(3):
        r.run(1.5 if attempt else 0.3)
        assert len(r.actions('set_mode')) == attempt + 1
        r.sup.command_ack(r.t, MAV_CMD_DO_SET_MODE, 1)     # TEMPORARILY_REJECTED
        d = r.run(0.02)
        assert d.state is State.MODE_DENIED and 'MAV_RESULT_TEMPORARILY_REJECTED' in d.reason
        assert d.stream                                  # a pilot may still engage
    d = r.run(10.0)
    assert len(r.actions('set_mode')) == 3 and 'no further requests' in d.reason
    r.sup.engage(r.t)
    r.run(0.5)
    assert len(r.actions('set_mode')) == 4


def test_ack_timeout_counts_as_failure():
    r = Rig(allow_mode_change=True, offboard_lead=0.1, command_timeout=0.5, retry_interval=1.0)
    r.run(0.2)
    assert len(r.actions('set_mode')) == 1
    d = r.run(0.4)
    assert d.state is State.MODE_REQUESTED and 'waiting for COMMAND_ACK' in d.reason
    d = r.run(0.2)
    assert d.state is State.MODE_DENIED and 'no COMMAND_ACK' in d.reason


def _inactive(r, seconds):
    """The bridge deactivated for ``seconds``: inputs keep arriving, nothing ticks."""
    r.t = round(r.t + seconds, 9)
    r.sup.heartbeat(r.t, r.base, r.mode)
    r.last_hb = r.t
    r.sup.telemetry(r.t)
    r.sup.control(r.t)


def test_engage_forgets_requests_left_unanswered():
    # a DO_SET_MODE without COMMAND_ACK at deactivation is not a failed attempt of the next
    # engagement: with a single attempt allowed, the handshake still starts afresh
    r = Rig(allow_mode_change=True, offboard_lead=0.2, command_timeout=1.0,
            max_mode_attempts=1)
    r.run(0.3)
    assert len(r.actions('set_mode')) == 1 and r.log[-1][1].state is State.MODE_REQUESTED
    _inactive(r, 3.0)                                    # (the ACK was lost)
    r.sup.engage(r.t)
    d = r.run(0.02)
    assert d.state is State.STREAMING and 'before requesting OFFBOARD' in d.reason, d.text
    r.run(0.3)
    assert len(r.actions('set_mode')) == 2
    assert r.log[-1][1].state is State.MODE_REQUESTED
    # the same for an arming request: sent again at once on re-engagement
    r = Rig(allow_arming=True, command_timeout=1.0, retry_interval=2.0)
    r.base, r.mode = DISARMED, OFFBOARD
    r.run(0.1)
    assert len(r.actions('arm')) == 1                    # no ACK
    _inactive(r, 0.3)
    r.sup.engage(r.t)
    r.run(0.02)
    assert len(r.actions('arm')) == 2
    assert not any('no COMMAND_ACK' in text for _, text in r.sup.events)


def test_arming_only_when_allowed_and_only_once_per_engagement():
    r = Rig(allow_arming=True)
    r.base, r.mode = DISARMED, OFFBOARD
    r.run(0.1)
    (t, a), = r.actions('arm')
    assert a.command == MAV_CMD_COMPONENT_ARM_DISARM and a.params == (1.0, 0.0)
    r.sup.command_ack(r.t, MAV_CMD_COMPONENT_ARM_DISARM, 0)
    r.base = ARMED
    r.run(2.0)
    r.base = DISARMED                                    # the pilot disarms
    d = r.run(5.0)
    assert len(r.actions('arm')) == 1 and 'not re-arming' in d.reason


def test_a_vehicle_armed_before_offboard_and_disarmed_is_not_re_armed():
    """Armed while the bridge only streams (the vehicle in POSCTL), disarmed by the pilot,
    then switched to OFFBOARD: it was armed during this engagement, so it is not re-armed
    (the supervisor saw it armed outside OFFBOARD, too)."""
    r = Rig(allow_arming=True)
    r.base, r.mode = ARMED, POSCTL
    assert r.run(1.5).state is State.STREAMING
    r.base = DISARMED                                    # the pilot disarms
    r.run(1.0)
    r.mode = OFFBOARD                                    # ... and engages OFFBOARD
    d = r.run(3.0)
    assert d.state is State.ACTIVE and 'not re-arming' in d.reason
    assert r.actions('arm') == []
    r.sup.engage(r.t)                                    # a new engagement may arm it
    r.run(0.1)
    assert len(r.actions('arm')) == 1


def test_pilot_mode_change_yields_until_engage():
    r = Rig(allow_mode_change=True, offboard_lead=0.1)
    r.mode = OFFBOARD
    assert r.run(1.0).state is State.ACTIVE
    r.mode = POSCTL                                      # pilot switches away
    d = r.run(1.1)
    assert d.state is State.YIELDED and not d.stream and 'POSCTL' in d.reason
    r.mode = OFFBOARD                                    # back in OFFBOARD: still yielded
    d = r.run(2.0)
    assert d.state is State.YIELDED and not d.stream
    assert r.actions('set_mode') == []
    r.sup.engage(r.t)
    assert r.run(0.1).state is State.ACTIVE


def test_a_mode_change_while_offboard_is_requested_is_the_pilots_and_yields():
    """OFFBOARD refused from ALTCTL, then the pilot switches to POSCTL before the retry: the
    bridge asked again 1 s later, overriding the pilot's choice. Now it yields, as after
    leaving OFFBOARD, until engage."""
    r = Rig(allow_mode_change=True, offboard_lead=0.2, retry_interval=1.0, max_mode_attempts=3)
    r.run(0.3)
    assert len(r.actions('set_mode')) == 1
    r.sup.command_ack(r.t, MAV_CMD_DO_SET_MODE, 1)         # TEMPORARILY_REJECTED
    assert r.run(0.02).state is State.MODE_DENIED
    r.mode = POSCTL                                        # the pilot's choice
    d = r.run(3.0)
    assert d.state is State.YIELDED and not d.stream
    assert 'from ALTCTL to POSCTL while OFFBOARD was requested' in d.reason, d.reason
    assert len(r.actions('set_mode')) == 1                 # no retry over the pilot
    r.sup.engage(r.t)                                      # the operator asks again
    r.run(0.5)
    assert len(r.actions('set_mode')) == 2
    r.mode = OFFBOARD                                      # granted: commanding
    assert r.run(1.1).state is State.ACTIVE


def test_link_and_input_watchdogs_stop_commanding():
    r = Rig(heartbeat_timeout=3.0, telemetry_timeout=0.5, control_timeout=0.5)
    r.mode = OFFBOARD
    assert r.run(1.0).stream
    r.controls = False                                   # stale controller input
    d = r.run(0.48)
    assert d.stream
    d = r.run(0.06)
    assert d.state is State.NO_INPUT and not d.stream and 'stale' in d.reason
    r.controls = True
    assert r.run(0.1).state is State.ACTIVE
    r.telemetry = False                                  # stale telemetry
    d = r.run(0.6)
    assert d.state is State.LINK_LOST and not d.stream and 'telemetry stale' in d.reason
    r.telemetry = True
    assert r.run(0.1).state is State.ACTIVE
    r.heartbeats = False                                 # heartbeat lost
    first_lost = None
    for _ in range(250):
        d = r.run(0.02)
        if d.state is State.LINK_LOST:
            first_lost = r.t
            break
    assert first_lost is not None and 'HEARTBEAT lost' in d.reason
    assert 3.0 < first_lost - r.last_hb <= 3.03
    # the failsafe changed the mode while the link was down: on recovery the bridge yields
    r.mode = POSCTL
    r.heartbeats = True
    d = r.run(1.1)
    assert d.state is State.YIELDED and not d.stream


def test_events_and_changes_are_bounded():
    r = Rig()
    r.run(30.0)
    changes = sum(d.changed for _, d in r.log)
    assert changes <= 3                                  # reasons are stable while states are
    assert len(r.sup.events) <= 50
