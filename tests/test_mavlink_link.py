"""Incoming-traffic validation and signing of robust_traj_ros/mavlink/link.py, over UDP loopback.

Each test opens a receiving link (``udpin:127.0.0.1:<free port>``, source filter for the
vehicle 1/1) and raw sockets or sending links on loopback, and checks what is accepted and
how every dropped datagram is counted.
"""

import math
import os
import socket
import struct
import time

import pytest

pytest.importorskip('pymavlink')

from ros_harness import free_port  # noqa: E402

from robust_traj_ros.mavlink.link import MavlinkLink, SigningKeyError, load_signing_key, mavlink  # noqa: E402

KEY = bytes(range(32))


def drain(link, want=None, timeout=1.0):
    """Poll until ``want(msgs)`` or the timeout; return every accepted message."""
    out = []
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out += link.poll(0.02)
        if want is not None and want(out):
            break
    return out


@pytest.fixture
def pair():
    port = free_port()
    rx = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)])
    vehicle = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    yield rx, vehicle, raw, ('127.0.0.1', port)
    raw.close()
    rx.close()
    vehicle.close()


def heartbeat(link):
    ml = mavlink()
    return link.mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4, 1, 0, 4)


def packed(link, msg) -> bytes:
    return msg.pack(link.mav)


def test_valid_traffic_is_accepted(pair):
    rx, vehicle, _, _ = pair
    vehicle.send(heartbeat(vehicle))
    vehicle.send(vehicle.mav.attitude_encode(10, 0.1, 0.2, 0.3, 0, 0, 0))
    msgs = drain(rx, lambda m: len(m) >= 2)
    assert [m.get_type() for m in msgs] == ['HEARTBEAT', 'ATTITUDE']
    assert rx.counters['accepted'] == 2 and rx.counters['bad_data'] == 0


def test_bad_traffic_is_dropped_and_counted(pair):
    rx, vehicle, raw, addr = pair
    good = packed(vehicle, vehicle.mav.attitude_encode(10, 0.1, 0.2, 0.3, 0, 0, 0))
    # random bytes without a MAVLink start byte
    raw.sendto(bytes([0x11, 0x22, 0x33] * 20), addr)
    # bad CRC: flip the last CRC byte of a valid packet
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    raw.sendto(bytes(bad_crc), addr)
    # truncated packet: the first 15 bytes only; the next valid datagram must still parse
    raw.sendto(good[:15], addr)
    vehicle.conn.port.sendto(good, addr)           # (from the vehicle's own address)
    # wrong source (sysid 7) and wrong component (1/200)
    for s, c in ((7, 1), (1, 200)):
        other = MavlinkLink(f'udpout:127.0.0.1:{addr[1]}', s, c)
        other.send(heartbeat(other))
        other.close()
    # NaN and inf in fields that are used
    vehicle.send(vehicle.mav.attitude_encode(11, math.nan, 0.0, 0.0, 0, 0, 0))
    vehicle.send(vehicle.mav.local_position_ned_encode(11, 0.0, math.inf, -30.0, 17.0, 0, 0))
    # a message id the dialect does not know (MAVLink 2 header, msgid 0x00EEEE)
    unknown = struct.pack('<BBBBBBBBBB', 0xFD, 1, 0, 0, 0, 1, 1, 0xEE, 0xEE, 0x00) + b'\x00' * 3
    raw.sendto(unknown, addr)
    msgs = drain(rx, timeout=1.0)
    c = rx.counters
    assert [m.get_type() for m in msgs] == ['ATTITUDE']          # only the intact packet
    assert msgs[0].time_boot_ms == 10
    assert c['bad_data'] >= 2                                     # random bytes + bad CRC
    assert c['truncated'] == 1
    assert c['unexpected_source'] == 2
    assert c['non_finite'] == 2
    assert c['unknown_message'] == 1
    assert c['datagrams'] == 9
    # the reason of each kind of refusal is kept, naming the message and the field, and
    # the sources the filter dropped
    r = rx.last_reasons
    assert r['non_finite'] == "LOCAL_POSITION_NED: non-finite ['y']"
    assert r['truncated'] == 'incomplete packet at the end of a datagram'
    assert r['bad_data'].startswith('invalid MAVLink CRC in msgID 30')
    assert r['unexpected_source'] == 'HEARTBEAT from system/component 1/200'
    assert rx.unexpected_sources == {(7, 1): 1, (1, 200): 1}


def test_flood_is_bounded_and_survived(pair):
    rx, vehicle, raw, addr = pair
    rx.max_datagrams = 200
    junk = os.urandom(64)
    n = 3000
    for i in range(n):
        raw.sendto(junk if i % 3 else b'\xfd' + os.urandom(30), addr)
    first = rx.poll(0.2)
    assert first == [] and rx.counters['datagrams'] <= 200       # bounded per poll
    total = drain(rx, timeout=2.0)
    vehicle.send(heartbeat(vehicle))
    after = drain(rx, lambda m: any(x.get_type() == 'HEARTBEAT' for x in m), timeout=2.0)
    assert total == [] and any(x.get_type() == 'HEARTBEAT' for x in after)
    assert rx.counters['accepted'] == 1
    # the kernel drops what overflows the socket buffer; what arrived was parsed and dropped
    assert 200 < rx.counters['datagrams'] <= n + 1
    assert rx.counters['bad_data'] + rx.counters['truncated'] >= rx.counters['datagrams'] - 1
    assert rx.mav.buf_len() == 0                                  # no partial data kept


def test_udp_server_replies_only_to_trusted_peers(pair):
    rx, vehicle, raw, addr = pair
    raw.bind(('127.0.0.1', 0))
    raw.settimeout(0.3)
    raw.sendto(b'garbage that is no MAVLink', addr)        # a stray sender
    vehicle.send(heartbeat(vehicle))
    drain(rx, lambda m: len(m) >= 1)
    rx.send(rx.mav.heartbeat_encode(18, 8, 0, 0, 4))
    got = drain(vehicle, lambda m: len(m) >= 1)
    assert [m.get_type() for m in got] == ['HEARTBEAT']       # the vehicle gets our packets
    with pytest.raises(socket.timeout):
        raw.recvfrom(2048)                                     # the stray sender does not
    assert [p[1] for p in rx.peers] == [vehicle.conn.port.getsockname()[1]]


def _vehicle_bytes(*msgs) -> bytes:
    """``msgs`` (encoders of a MAVLink object) packed as vehicle 1/1 sends them."""
    mav = mavlink().MAVLink(None, srcSystem=1, srcComponent=1)
    return b''.join(m(mav).pack(mav) for m in msgs)


def _hb(mav):
    ml = mavlink()
    return mav.heartbeat_encode(ml.MAV_TYPE_FIXED_WING, ml.MAV_AUTOPILOT_PX4, 1, 0, 4)


def test_a_tcp_peer_closing_the_connection_is_reported_and_not_busy_polled(capfd):
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(('127.0.0.1', 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    link = MavlinkLink(f'tcp:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)])
    try:
        conn, _ = srv.accept()
        conn.sendall(_vehicle_bytes(_hb))
        assert [m.get_type() for m in drain(link, lambda m: m)] == ['HEARTBEAT']
        conn.close()                                   # the vehicle goes away
        polls, t0, cpu0 = 0, time.monotonic(), time.process_time()
        while time.monotonic() - t0 < 0.5:             # the bridge's receive loop
            link.poll(0.05)
            polls += 1
        cpu = time.process_time() - cpu0
        assert polls <= 15 and cpu < 0.2, (polls, cpu)               # ~10 x 50 ms, no spin
        assert 'EOF' not in capfd.readouterr().out    # pymavlink printed nothing
        assert link.counters['closed'] == 1 and link.closed           # counted once
        assert 'connection closed by the peer' in link.last_bad_reason
        assert link.fileno() is None                  # nothing to wait on any more
        assert not link.send(_hb(link.mav)) and link.counters['send_errors'] == 1
        assert capfd.readouterr().out == ''
    finally:
        link.close()
        srv.close()


def test_a_tcpin_link_accepts_the_next_peer_after_one_closed():
    port = free_port()
    link = MavlinkLink(f'tcpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)])
    try:
        for k in range(2):
            peer = socket.create_connection(('127.0.0.1', port), timeout=1.0)
            peer.sendall(_vehicle_bytes(_hb))
            assert [m.get_type() for m in drain(link, lambda m: m)] == ['HEARTBEAT']
            assert not getattr(link, 'closed', False)
            peer.close()
            polls, t0 = 0, time.monotonic()
            while time.monotonic() - t0 < 0.3:
                link.poll(0.05)
                polls += 1
            assert polls <= 10, polls                  # waits for the next connection
            assert link.counters['closed'] == k + 1 and link.closed
        assert link.counters['accepted'] == 2
    finally:
        link.close()


def test_signing_refuses_unsigned_and_wrong_key():
    port = free_port()
    rx = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)], signing_key=KEY)
    unsigned = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1)
    wrong = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1, signing_key=bytes(32))
    right = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1, signing_key=KEY)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        unsigned.send(heartbeat(unsigned))
        wrong.send(heartbeat(wrong))
        assert drain(rx, timeout=0.5) == []
        assert rx.counters['bad_signature'] == 2 and rx.counters['accepted'] == 0
        msg = heartbeat(right)
        buf = msg.pack(right.mav)
        right.conn.write(buf)
        got = drain(rx, lambda m: len(m) >= 1)
        assert [m.get_type() for m in got] == ['HEARTBEAT']
        # a replayed signed packet (same timestamp) is refused
        raw.sendto(bytes(buf), ('127.0.0.1', port))
        assert drain(rx, timeout=0.4) == [] and rx.counters['bad_signature'] == 3
        # our own outgoing packets are signed
        assert right.mav.signing.sign_outgoing and rx.mav.signing.sign_outgoing
    finally:
        for ln in (rx, unsigned, wrong, right):
            ln.close()
        raw.close()


def test_a_forged_packet_does_not_lock_the_signed_vehicle_out():
    """A packet with the vehicle's ids, a wrong signature and a timestamp near 2^48 (no key
    needed, from any address) is refused and leaves the stream's replay clock where it was:
    the vehicle's next signed packets are still accepted. (pymavlink's own check records
    the timestamp before it verifies the signature: after such a packet every genuine one
    was refused as old.)"""
    port = free_port()
    rx = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=[(1, 1)], signing_key=KEY)
    vehicle = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1, signing_key=KEY, signing_link_id=0)
    forger = MavlinkLink(f'udpout:127.0.0.1:{port}', 1, 1, signing_key=bytes(32),
                         signing_link_id=0)
    try:
        vehicle.send(heartbeat(vehicle))
        assert [m.get_type() for m in drain(rx, lambda m: len(m) >= 1)] == ['HEARTBEAT']
        forger.mav.signing.timestamp = (1 << 48) - 2
        forger.send(heartbeat(forger))
        assert drain(rx, timeout=0.4) == [] and rx.counters['bad_signature'] == 1
        streams = rx.mav.signing.stream_timestamps
        assert max(streams.values()) < (1 << 47)        # the forged timestamp was not kept
        for _ in range(3):
            vehicle.send(heartbeat(vehicle))
        got = drain(rx, lambda m: len(m) >= 3)
        assert [m.get_type() for m in got] == ['HEARTBEAT'] * 3
        assert rx.counters['bad_signature'] == 1
    finally:
        for ln in (rx, vehicle, forger):
            ln.close()


def test_load_signing_key(tmp_path):
    raw = tmp_path / 'key.bin'
    raw.write_bytes(KEY)
    raw.chmod(0o600)
    assert load_signing_key(raw) == (KEY, [])
    hexf = tmp_path / 'key.hex'
    hexf.write_text(KEY.hex().upper()[:32] + '\n  ' + KEY.hex()[32:] + '\n')
    hexf.chmod(0o644)
    key, warnings = load_signing_key(hexf)
    assert key == KEY and warnings and 'chmod 600' in warnings[0]
    for bad in (b'\x01' * 31, b'zz' * 32, b'\x01' * 33):
        p = tmp_path / 'bad'
        p.write_bytes(bad)
        with pytest.raises(SigningKeyError) as ei:
            load_signing_key(p)
        assert bad.hex() not in str(ei.value) and '0101' not in str(ei.value)
    with pytest.raises(SigningKeyError, match='cannot read'):
        load_signing_key(tmp_path / 'missing')


def test_a_configured_peer_binds_without_the_source_filter():
    """``peer`` (the bridge's ``vehicle_address``) binds the link with or without a source
    filter (``filter_source:=false``): messages from another address are dropped and
    counted as a conflicting sender, and nothing is sent to it."""
    port = free_port()
    vehicle, other = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for sock in (vehicle, other):
        sock.bind(('127.0.0.1', 0))
        sock.settimeout(0.3)
    v_addr = vehicle.getsockname()
    rx = MavlinkLink(f'udpin:127.0.0.1:{port}', 1, 191, allowed_sources=None,
                     peer=f'{v_addr[0]}:{v_addr[1]}')
    try:
        vehicle.sendto(_vehicle_bytes(_hb), ('127.0.0.1', port))
        other.sendto(_vehicle_bytes(_hb), ('127.0.0.1', port))
        got = drain(rx, lambda m: rx.counters['conflicting_sender'] >= 1 and len(m) >= 1)
        assert len(got) == 1 and rx.counters['conflicting_sender'] == 1
        assert rx.peers == [v_addr]
        rx.send(rx.mav.heartbeat_encode(18, 8, 0, 0, 4))
        assert vehicle.recvfrom(2048)[0]               # the vehicle gets our packets
        with pytest.raises(socket.timeout):
            other.recvfrom(2048)                       # the other sender does not
    finally:
        rx.close()
        vehicle.close()
        other.close()


@pytest.mark.parametrize('connection', ['udpout:127.0.0.1:99999', 'tcp:127.0.0.1:0',
                                        'udpin:127.0.0.1:abc'])
def test_a_connection_without_a_valid_port_is_refused_by_name(connection):
    from robust_traj_ros.mavlink.link import LinkError  # noqa: PLC0415
    with pytest.raises(LinkError, match=r"connection: .*the port .* not a number in \[1, 65535\]"):
        MavlinkLink(connection, 1, 191)
