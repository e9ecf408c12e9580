"""A validated MAVLink link: what comes in is checked and counted, what goes out is bounded.

:class:`MavlinkLink` wraps one pymavlink connection (``udpin:``, ``udpout:``,
``tcp:``, serial ...) and is used by both sides of this package: the bridge
node (filtering for one vehicle) and the simulated vehicle (accepting any GCS
or companion). Incoming traffic goes through, in order:

1. the parser (pymavlink, ``robust_parsing``): bad CRC, bad prefix, bad length,
   unknown incompatibility flags become ``BAD_DATA`` -> counter ``bad_data``;
   a failed or missing signature while signing is on -> ``bad_signature``
   (unsigned traffic is then refused: pymavlink gets no ``allow_unsigned_callback``;
   a packet's signature is verified before its timestamp is recorded, so a forged packet
   cannot move a stream's replay clock ahead and lock the real sender out, see
   :func:`_check_signature`);
2. UDP datagram framing: bytes of an incomplete packet left at the end of a
   datagram are discarded (a MAVLink packet never spans datagrams) ->
   ``truncated``;
3. message ids the dialect does not know -> ``unknown_message``;
4. the source filter (on by default for the bridge): only (sysid, compid)
   pairs in ``allowed_sources`` pass -> else ``unexpected_source``;
5. the finiteness check: every float field this package reads
   (:data:`FINITE_FIELDS`) must be finite -> else ``non_finite``;
6. the peer binding (UDP, on by default with a source filter): a link for one vehicle
   binds to one address -- the configured ``peer``, the ``udpout`` destination, or else
   the address of the first datagram that delivered an accepted message -- and a message
   with the vehicle's ids from any other address is dropped and counted as
   ``conflicting_sender`` (a spoofer, or a second vehicle with the same ids); the addresses
   are kept (:attr:`MavlinkLink.conflicting_senders`, at most 16, and the time of the
   last);

what survives is counted as ``accepted`` and returned by :meth:`MavlinkLink.poll`. The
reason of each kind's last refusal (the message and the field) is kept in
:attr:`MavlinkLink.last_reasons`, and the (sysid, compid) of what the source filter dropped
in :attr:`MavlinkLink.unexpected_sources` (at most 16), for the bridge's logs.

Stream links (``tcp:``, ``tcpin:``, ``uds:``) are read from their socket directly, not
through pymavlink's ``recv`` (which prints a line on every read after the peer has gone).
The end of the stream (the peer closed the connection: the socket is readable and gives no
bytes) or a reset is counted once as ``closed`` (``last_bad_reason`` says which) and puts
the link in the :attr:`MavlinkLink.closed` state: a ``tcp:`` / ``uds:`` link is not read
or written again (:meth:`MavlinkLink.wait` sleeps instead of waiting on a socket that
stays readable, :meth:`MavlinkLink.send` refuses, ``send_errors``); a ``tcpin:`` link
drops the connection and accepts the next one, which ends the closed state.
Reading is bounded (at most ``max_datagrams`` per poll); memory is bounded
(no per-message history is kept: pymavlink's ``recv_msg``/``post_message``
bookkeeping -- a dict of every PARAM_VALUE name ever seen, for example -- is
bypassed; the signing replay table is pruned).

A bound UDP link sends only to its peer, for the life of the link: no other sender on the
port receives our setpoints or redirects them, whatever ids it claims (a vehicle that
comes back from another address needs a new link: restart the bridge). Unbound UDP server
links (no source filter: the simulated vehicle, which serves any GCS) send to the peers
that delivered at least one accepted message (at most 4, most recent first). Binding
stops a sender that cannot see the vehicle's traffic; MAVLink2 signing (below) is the
defence against one that can.

:func:`load_signing_key` reads a 32-byte MAVLink2 signing key (raw binary, or
64 hex digits with optional whitespace). The key is never logged or put into
an exception text.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import ipaddress
import math
import os
import socket
import stat
import time
import types
from pathlib import Path
from typing import Iterable, Optional

__all__ = ['mavutil', 'mavlink', 'MavlinkLink', 'LinkError', 'load_signing_key',
           'SigningKeyError', 'non_finite_fields', 'FINITE_FIELDS', 'COUNTER_KEYS',
           'network_host', 'non_loopback_reason']

#: Float fields that must be finite, per message type this package reads.
FINITE_FIELDS = {
    'ATTITUDE': ('roll', 'pitch', 'yaw', 'rollspeed', 'pitchspeed', 'yawspeed'),
    'LOCAL_POSITION_NED': ('x', 'y', 'z', 'vx', 'vy', 'vz'),
    'VFR_HUD': ('airspeed', 'groundspeed', 'alt', 'climb'),
    'ATTITUDE_QUATERNION': ('q1', 'q2', 'q3', 'q4', 'rollspeed', 'pitchspeed', 'yawspeed'),
    'SET_ATTITUDE_TARGET': ('q', 'body_roll_rate', 'body_pitch_rate', 'body_yaw_rate', 'thrust'),
    'ATTITUDE_TARGET': ('q', 'body_roll_rate', 'body_pitch_rate', 'body_yaw_rate', 'thrust'),
}

COUNTER_KEYS = ('datagrams', 'bytes', 'parsed', 'accepted', 'bad_data', 'bad_signature',
                'truncated', 'unknown_message', 'unexpected_source', 'conflicting_sender',
                'non_finite', 'read_errors', 'closed', 'sent', 'send_errors')

_MAX_TRUSTED_PEERS = 4
_MAX_CONFLICTING = 16
_MAX_SIGNING_STREAMS = 256


def mavutil():
    """pymavlink's ``mavutil``, imported with MAVLink 2 selected (``MAVLINK20=1``)."""
    os.environ.setdefault('MAVLINK20', '1')
    from pymavlink import mavutil as _mavutil  # noqa: PLC0415
    return _mavutil


def mavlink():
    """The MAVLink 2 dialect module (constants ``MAV_*`` and message classes)."""
    return mavutil().mavlink


class LinkError(RuntimeError):
    """A connection could not be opened."""


class SigningKeyError(ValueError):
    """The signing key file is missing or malformed (the text never contains key bytes)."""


def load_signing_key(path: os.PathLike | str) -> tuple[bytes, list[str]]:
    """Read a MAVLink2 signing key: 32 raw bytes, or 64 hex digits (whitespace ignored).

    Returns ``(key, warnings)``; a warning is given when the file is readable by
    group or others. Raises :class:`SigningKeyError` (without any key material).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
        mode = p.stat().st_mode
    except OSError as e:
        raise SigningKeyError(f'signing key file {str(p)!r}: cannot read ({e.strerror})') from None
    warnings = []
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        warnings.append(f'signing key file {str(p)!r} is accessible by group/others '
                        f'(mode {stat.S_IMODE(mode):o}); use chmod 600')
    if len(data) == 32:
        return bytes(data), warnings
    try:
        text = ''.join(data.decode('ascii').split())
    except UnicodeDecodeError:
        text = None
    if text is not None and len(text) == 64:
        try:
            return bytes.fromhex(text), warnings
        except ValueError:
            pass
    raise SigningKeyError(f'signing key file {str(p)!r}: expected 32 raw bytes or 64 hex '
                          f'digits, got {len(data)} bytes of another form')


#: pymavlink's connection prefixes that open a network socket (mavutil.mavlink_connection)
NETWORK_PREFIXES = ('tcp:', 'tcpin:', 'udpin:', 'udpout:', 'udpbcast:', 'udp:', 'mcast:',
                    'wsserver:', 'ws:', 'wss:')
#: prefixes that can never be loopback-only (broadcast, multicast, websockets to anywhere)
_NEVER_LOOPBACK = ('udpbcast:', 'mcast:', 'ws:', 'wss:')
_LOG_SUFFIXES = ('mavlink', 'log', 'raw', 'tlog')


def network_host(connection: str) -> Optional[str]:
    """The host a pymavlink connection string binds or connects to, as pymavlink reads it
    (``udpin:H:P``, ``tcp:H:P``, ..., and a bare ``H:P``, which pymavlink opens as
    ``udpin``), or None if it opens no network socket (serial device, Unix socket, file)."""
    for prefix in NETWORK_PREFIXES:
        if connection.startswith(prefix):
            return connection[len(prefix):].rsplit(':', 1)[0]
    if connection.startswith(('uds:', 'unix:', 'csv:')):
        return None
    if ':' in connection and connection.split('.')[-1].lower() not in _LOG_SUFFIXES:
        return connection.rsplit(':', 1)[0]           # bare host:port = udpin
    return None


def port_problem(connection: str) -> Optional[str]:
    """Why the port of the network connection string ``connection`` is none (not a number
    in [1, 65535]), or None (a good port, or no network socket)."""
    if network_host(connection) is None:
        return None
    rest = next((connection[len(p):] for p in NETWORK_PREFIXES if connection.startswith(p)),
                connection)
    if ':' not in rest:
        return None                    # (mcast: with its default group and port)
    port = rest.rsplit(':', 1)[1]
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        return f'{connection!r}: the port {port!r} is not a number in [1, 65535]'
    return None


def non_loopback_reason(connection: str) -> Optional[str]:
    """Why ``connection`` would reach beyond this host (a non-loopback, wildcard, broadcast
    or multicast address), or None if it stays on loopback or opens no network socket."""
    host = network_host(connection)
    if host is None:
        return None
    if not connection.startswith(_NEVER_LOOPBACK):
        h = host.strip('[]')
        if h == 'localhost':
            return None
        try:
            if ipaddress.ip_address(h).is_loopback:
                return None
        except ValueError:
            pass
    what = 'all interfaces' if host.strip('[]') in ('0.0.0.0', '::', '') else repr(host)
    return f'{connection!r} is not loopback-only (it reaches {what})'


def udp_address(address) -> tuple:
    """``"host:port"`` or ``(host, port)`` as the (IPv4 address, port) ``recvfrom``
    reports; LinkError if it is not one."""
    try:
        if isinstance(address, str):
            host, port = address.rsplit(':', 1)
        else:
            host, port = address
        port = int(port)
        if not 1 <= port <= 65535:
            raise ValueError(f'port {port} outside [1, 65535]')
        return socket.gethostbyname(host.strip('[]')), port
    except (ValueError, TypeError, OSError) as e:
        raise LinkError(f'peer address {address!r}: expected host:port ({e})') from None


def non_finite_fields(msg) -> list[str]:
    """Names of the :data:`FINITE_FIELDS` of ``msg`` that are NaN or infinite."""
    bad = []
    for name in FINITE_FIELDS.get(msg.get_type(), ()):
        v = getattr(msg, name, None)
        vals = v if isinstance(v, (list, tuple)) else (v,)
        for x in vals:
            if isinstance(x, float) and not math.isfinite(x):
                bad.append(name)
                break
    return bad


def _check_signature(mav, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
    """MAVLink2 signature check of one incoming packet, installed on the link's parser in
    place of pymavlink's ``MAVLink.check_signature``.

    The same acceptance as pymavlink's: the 48-bit SHA-256 signature of the packet under
    the key; a timestamp newer than the last accepted one of its stream (link id, system,
    component), or, for a new stream, at most one minute behind our own. pymavlink records
    a packet's timestamp as the stream's before it verifies the signature, so one forged
    packet with the vehicle's ids and a timestamp near 2^48 -- which needs neither the key
    nor the vehicle's address -- makes every genuine packet after it "old" and cuts the
    link. Here the timestamp is recorded only for a packet whose signature is right.
    """
    signing = mav.signing
    if signing.secret_key is None:
        return False
    digest = hashlib.sha256(signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
    if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
        return False
    tlow, thigh = mav.mav_sign_unpacker.unpack(bytes(msgbuf[-12:-6]))
    timestamp = tlow + (thigh << 32)
    stream = (msgbuf[-13], src_system, src_component)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False                      # a replay, or older than the stream
    elif timestamp + 6000 * 1000 < signing.timestamp:
        return False                          # a new stream more than a minute behind
    signing.stream_timestamps[stream] = timestamp
    signing.timestamp = max(signing.timestamp, timestamp)
    return True


class MavlinkLink:
    """One validated MAVLink connection (see the module docstring).

    ``allowed_sources``: iterable of (sysid, compid) pairs (compid None = any
    component of that system); None = accept any source. ``signing_key``: 32
    bytes; outgoing packets are signed and unsigned or badly signed incoming
    packets refused. ``bind_peer`` (UDP): bind to one address (default: with
    ``allowed_sources`` or a ``peer``); ``peer``: that address (``"host:port"``), else the
    ``udpout`` destination or the first sender of an accepted message.
    """

    def __init__(self, connection: str, source_system: int = 255, source_component: int = 0,
                 allowed_sources: Optional[Iterable] = None,
                 signing_key: Optional[bytes] = None, max_datagrams: int = 500,
                 signing_link_id: int = 0, bind_peer: Optional[bool] = None,
                 peer=None):
        if not isinstance(connection, str) or not connection:
            raise LinkError(f'connection: expected a pymavlink connection string, got '
                            f'{connection!r}')
        for name, v in (('source_system', source_system), ('source_component', source_component)):
            if not (isinstance(v, int) and 0 <= v <= 255):
                raise LinkError(f'{name}: expected an integer 0..255, got {v!r}')
        if source_system == 0:
            raise LinkError('source_system: 0 is the broadcast id, not a valid sender')
        why = port_problem(connection)
        if why:
            raise LinkError(f'connection: {why}')
        mu = mavutil()
        self._mavlink = mu.mavlink
        try:
            self.conn = mu.mavlink_connection(connection, source_system=source_system,
                                              source_component=source_component,
                                              robust_parsing=True, autoreconnect=False)
        except Exception as e:  # noqa: BLE001 - socket/serial errors of many kinds
            raise LinkError(f'cannot open MAVLink connection {connection!r}: {e}') from e
        self.connection = connection
        self.mav = self.conn.mav
        self.mav.robust_parsing = True
        self._udp = isinstance(getattr(self.conn, 'port', None), socket.socket) and \
            getattr(self.conn.port, 'type', None) == socket.SOCK_DGRAM
        self._udp_server = self._udp and bool(getattr(self.conn, 'udp_server', False))
        port = getattr(self.conn, 'port', None)
        self._listen = getattr(self.conn, 'listen', None)     # tcpin: the listening socket
        if not isinstance(self._listen, socket.socket):
            self._listen = None
        #: a stream socket link (tcp, tcpin, uds): read directly, end of stream detected
        self._stream = not self._udp and (self._listen is not None or (
            isinstance(port, socket.socket) and port.type == socket.SOCK_STREAM))
        self._closed = False
        if self._udp_server:
            self.conn.clients.clear()
        self._trusted: collections.OrderedDict = collections.OrderedDict()
        self.allowed_sources = None if allowed_sources is None else {
            (int(s), None if c is None else int(c)) for s, c in allowed_sources}
        # bind with a source filter or a configured peer, unless told otherwise
        self._bind = self._udp and (bool(bind_peer) if bind_peer is not None else
                                    allowed_sources is not None or peer is not None)
        self.peer: Optional[tuple] = None            # the bound address (UDP)
        self.peer_configured = peer is not None
        #: senders of messages with an allowed source from another address than the peer:
        #: address -> count (the first _MAX_CONFLICTING addresses)
        self.conflicting_senders: dict = {}
        self.last_conflict_t: Optional[float] = None    # time.monotonic() of the last
        if self._bind:
            if peer is not None:
                self.peer = udp_address(peer)
            elif not self._udp_server:
                self.peer = udp_address(self.conn.destination_addr)
            if self._udp_server and self.peer is not None:
                self.conn.clients.add(self.peer)
                self.conn.clients_last_alive[self.peer] = time.time()
        self.max_datagrams = int(max_datagrams)
        self.counters = collections.Counter({k: 0 for k in COUNTER_KEYS})
        self.last_bad_reason: Optional[str] = None
        #: counter -> the reason of its last refusal (names the message and the field)
        self.last_reasons: dict = {}
        #: (sysid, compid) -> count of the messages dropped by the source filter (the first
        #: _MAX_CONFLICTING sources)
        self.unexpected_sources: dict = {}
        self.signing = signing_key is not None
        if signing_key is not None:
            if not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != 32:
                raise LinkError('signing key: expected exactly 32 bytes')
            self.conn.setup_signing(bytes(signing_key), sign_outgoing=True,
                                    allow_unsigned_callback=None, link_id=int(signing_link_id))
            self.mav.check_signature = types.MethodType(_check_signature, self.mav)

    # ------------------------------------------------------------ receiving
    def fileno(self) -> Optional[int]:
        """The descriptor to wait on for input; None if there is none (also for a closed
        ``tcp:`` / ``uds:`` link, whose socket stays readable for ever)."""
        if self._closed and self._listen is None:
            return None
        fd = getattr(self.conn, 'fd', None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    @property
    def closed(self) -> bool:
        """A stream link whose peer closed (or reset) the connection (see the module
        docstring); a ``tcpin:`` link leaves this state when the next peer connects."""
        return self._closed

    def wait(self, timeout: float) -> None:
        """Wait up to ``timeout`` s for input; sleep ``timeout`` s if there is nothing to
        wait on (a closed link)."""
        if timeout <= 0:
            return
        if self.fileno() is None:
            time.sleep(timeout)
            return
        try:
            self.conn.select(timeout)
        except (OSError, ValueError):
            time.sleep(timeout)

    def _source_ok(self, msg) -> bool:
        if self.allowed_sources is None:
            return True
        s, c = msg.get_srcSystem(), msg.get_srcComponent()
        return (s, c) in self.allowed_sources or (s, None) in self.allowed_sources

    def _read(self):
        """One chunk of input: (bytes, peer address or None); (b'', None) if nothing."""
        if self._stream:
            return self._read_stream(), None
        if self._udp:
            try:
                data, addr = self.conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return b'', None
            except OSError as e:
                self._refuse('read_errors', f'read error: {e.strerror or type(e).__name__}',
                             record=False)       # e.g. ICMP port unreachable
                return None, None
            return data, addr
        try:
            data = self.conn.recv(4096)
        except Exception as e:  # noqa: BLE001 - serial/tcp read errors
            self._refuse('read_errors', f'read error: {type(e).__name__}: {e}'[:120],
                         record=False)
            return b'', None
        if isinstance(data, str):
            data = data.encode('latin-1')
        return bytes(data or b''), None

    def _read_stream(self) -> bytes:
        """One chunk from a stream socket (accepting a connection first on ``tcpin:``);
        b'' if nothing now, or at the end of the stream (:meth:`_stream_closed`)."""
        conn = self.conn
        sock = getattr(conn, 'port', None)
        if sock is None:
            if self._listen is None:
                return b''
            try:
                sock, _ = self._listen.accept()
            except (BlockingIOError, InterruptedError):
                return b''                           # nobody connecting
            except OSError as e:
                self._refuse('read_errors', f'accept error: {e.strerror or type(e).__name__}',
                             record=False)
                return b''
            sock.setblocking(False)
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            except OSError:
                pass
            conn.port, conn.fd = sock, sock.fileno()
            self._closed = False
            self._reset_parser()
        try:
            data = sock.recv(4096)
        except (BlockingIOError, InterruptedError):
            return b''
        except OSError as e:                         # reset, broken pipe, ...
            self._stream_closed(f'connection closed: {e.strerror or type(e).__name__}')
            return b''
        if not data:
            self._stream_closed('connection closed by the peer (end of stream)')
        return data

    def _stream_closed(self, reason: str) -> None:
        """The peer of a stream link has gone: counted once, the link is closed (``tcpin:``:
        the connection is dropped and the next one accepted)."""
        self.counters['closed'] += 1
        self.last_bad_reason = reason
        self._closed = True
        self._reset_parser()
        if self._listen is not None:
            conn = self.conn
            try:
                conn.port.close()
            except OSError:
                pass
            conn.port, conn.fd = None, self._listen.fileno()

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = self._mavlink.HEADER_LEN_V1 + 2

    def poll(self, timeout: float = 0.0) -> list:
        """Read what is available (waiting up to ``timeout`` s for the first data);
        return the accepted messages in arrival order."""
        out = []
        self.wait(timeout)
        if self._closed and self._listen is None:
            return out                              # nothing more will come
        for _ in range(self.max_datagrams):
            data, addr = self._read()
            if data is None:
                continue
            if not data:
                break
            self.counters['datagrams'] += 1
            self.counters['bytes'] += len(data)
            try:
                msgs = self.mav.parse_buffer(data) or []
            except Exception as e:  # noqa: BLE001 - pymavlink must never take us down
                msgs = []
                self._refuse('bad_data', f'parser error: {type(e).__name__}')
                self._reset_parser()
            if self._udp and self.mav.buf_len() > 0:
                self._refuse('truncated', 'incomplete packet at the end of a datagram')
                self._reset_parser()
            accepted_from_peer = False
            for m in msgs:
                self.counters['parsed'] += 1
                t = m.get_type()
                if t == 'BAD_DATA':
                    reason = str(getattr(m, 'reason', ''))
                    self._refuse('bad_signature' if 'signature' in reason.lower() else
                                 'bad_data', reason[:120])
                    continue
                if t.startswith('UNKNOWN'):
                    self.counters['unknown_message'] += 1
                    continue
                if not self._source_ok(m):
                    self._unexpected_source(m)
                    continue
                bad = non_finite_fields(m)
                if bad:
                    self._refuse('non_finite', f'{t}: non-finite {bad}')
                    continue
                if self._bind and addr is not None and self.peer is not None and \
                        addr != self.peer:
                    self._conflict(addr)
                    continue
                self.counters['accepted'] += 1
                accepted_from_peer = True
                out.append(m)
            if self._udp_server and addr is not None and accepted_from_peer:
                if self._bind:
                    if self.peer is None:
                        self._bind_to(addr)
                else:
                    self._trust(addr)
        if self.signing:
            streams = self.mav.signing.stream_timestamps
            if len(streams) > _MAX_SIGNING_STREAMS:
                keep = {k: v for k, v in streams.items() if self.allowed_sources is None or
                        (k[1], k[2]) in self.allowed_sources or (k[1], None) in
                        self.allowed_sources}
                streams.clear()
                streams.update(list(keep.items())[-_MAX_SIGNING_STREAMS:])
        return out

    def _refuse(self, counter: str, reason: str, record: bool = True) -> None:
        """Count a refusal and keep its reason (``record``: also as ``last_bad_reason``)."""
        self.counters[counter] += 1
        self.last_reasons[counter] = reason
        if record:
            self.last_bad_reason = reason

    def _unexpected_source(self, msg) -> None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self.counters['unexpected_source'] += 1
        self.last_reasons['unexpected_source'] = (f'{msg.get_type()} from system/component '
                                                  f'{src[0]}/{src[1]}')
        if src in self.unexpected_sources or len(self.unexpected_sources) < _MAX_CONFLICTING:
            self.unexpected_sources[src] = self.unexpected_sources.get(src, 0) + 1

    def _bind_to(self, addr) -> None:
        self.peer = addr
        self.conn.clients.clear()
        self.conn.clients.add(addr)
        self.conn.clients_last_alive.clear()
        self.conn.clients_last_alive[addr] = time.time()

    def _conflict(self, addr) -> None:
        self.counters['conflicting_sender'] += 1
        self.last_conflict_t = time.monotonic()
        if addr in self.conflicting_senders or len(self.conflicting_senders) < \
                _MAX_CONFLICTING:
            self.conflicting_senders[addr] = self.conflicting_senders.get(addr, 0) + 1
        self.last_bad_reason = (f'message with an allowed source from {addr[0]}:{addr[1]}, '
                                f'not the bound peer {self.peer[0]}:{self.peer[1]}')

    def _trust(self, addr) -> None:
        self._trusted[addr] = time.monotonic()
        self._trusted.move_to_end(addr)
        while len(self._trusted) > _MAX_TRUSTED_PEERS:
            self._trusted.popitem(last=False)
        self.conn.clients.clear()
        self.conn.clients.update(self._trusted)
        for a in list(self.conn.clients_last_alive):
            if a not in self._trusted:
                self.conn.clients_last_alive.pop(a, None)
        for a in self._trusted:
            self.conn.clients_last_alive[a] = time.time()

    @property
    def peers(self) -> list:
        """Addresses a UDP link sends to (the bound peer, or the trusted peers)."""
        if self._bind:
            return [] if self.peer is None else [self.peer]
        return list(self._trusted)

    # --------------------------------------------------------------- sending
    def send(self, msg) -> bool:
        """Pack (and sign) ``msg`` and send it; False if the transport failed (or the
        link is :attr:`closed`)."""
        if self._closed:
            self.counters['send_errors'] += 1
            return False
        try:
            self.mav.send(msg)
        except Exception:  # noqa: BLE001 - socket errors, closed ports
            self.counters['send_errors'] += 1
            return False
        self.counters['sent'] += 1
        return True

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001
            pass
