"""``robust-traj sitl``: the simulated UAV as a MAVLink vehicle
(:class:`robust_traj_ros.mavlink.vehicle.SimVehicle`; also ``python -m
robust_traj_ros.apps.sitl``). ``--vehicle jsbsim [--aircraft NAME]``: the 6-DOF JSBSim
aircraft behind the same endpoint (docs/jsbsim.md).

The subcommand registers without pymavlink (extra ``mavlink``), which the vehicle imports
when it opens its links. Every option is checked before a link is opened: a connection
that is not loopback-only (a non-loopback address, ``0.0.0.0``, a bare ``host:port``
that pymavlink opens on all interfaces, broadcast, multicast) is refused unless
``--allow-remote``. Exit codes: 0 the duration was reached, 1 a link could not be opened,
2 invalid arguments, 130 / 143 ended by SIGINT (Ctrl-C) / SIGTERM: the vehicle stops, the
``--log`` is written (atomically; absent if the process had to end before it was
complete) and the summary printed.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from robust_traj_ros.apps.common import (
    CONFIG_HELP,
    STOP,
    check_output_file,
    check_positive,
    check_vehicle,
    exit_codes,
    print_json,
    print_output,
    standalone,
)
from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import ConfigError, check_int, check_number
from robust_traj_ros.core.problem import load_problem
from robust_traj_ros.mavlink.link import (
    LinkError,
    SigningKeyError,
    load_signing_key,
    non_loopback_reason,
    port_problem,
)
from robust_traj_ros.mavlink.mapping import FrameConfig
from robust_traj_ros.mavlink.vehicle import DEFAULT_CONNECT, DEFAULT_HOME, SimVehicle, SitlConfig

#: the longest --duration [s of vehicle time]: about 115 days
MAX_DURATION_S = 1e7
#: how long a signal gives the vehicle to stop, write its log and print its summary [s]
STOP_GRACE_S = 0.7


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``sitl`` to the ``robust-traj`` subcommands."""
    p = subparsers.add_parser(
        'sitl',
        epilog=exit_codes('1 a link could not be opened, '),
        description='The spec model behind a MAVLink 2 endpoint: HEARTBEAT, telemetry, '
                    'COMMAND_LONG, SET_ATTITUDE_TARGET in OFFBOARD/GUIDED.')
    p.add_argument('--connect', action='append', default=None, metavar='STRING',
                   help=f'pymavlink connection, repeatable (default {DEFAULT_CONNECT}: where '
                        'MAVSDK / the bridge listen); loopback addresses only, unless '
                        '--allow-remote')
    p.add_argument('--allow-remote', action='store_true',
                   help='accept connections that reach beyond this host (other addresses, '
                        '0.0.0.0, broadcast); the vehicle then answers anyone who can reach it')
    p.add_argument('--true-cd0', type=float, default=None,
                   help='true CD0 of the simulated aircraft, in (0, 0.2] (default: nominal)')
    p.add_argument('--vehicle', choices=('point_mass', 'jsbsim'), default='point_mass',
                   help='what flies: the point mass (default) or the 6-DOF JSBSim aircraft')
    p.add_argument('--aircraft', default=None, metavar='NAME',
                   help="with --vehicle jsbsim: the aircraft (default rtr_uav, the package's "
                        "own)")
    p.add_argument('--speed', type=float, default=1.0, metavar='FACTOR',
                   help='vehicle seconds per wall second, in [0.01, 100] (default 1)')
    p.add_argument('--config', default=None, metavar='FILE', help=CONFIG_HELP)
    p.add_argument('--duration', type=float, default=None, metavar='S',
                   help=f'stop after S seconds of vehicle time, in (0, {MAX_DURATION_S:g}] '
                        '(default: run until Ctrl-C)')
    p.add_argument('--autopilot', choices=('px4', 'ardupilot'), default='px4',
                   help='which autopilot the vehicle mimics (modes, heartbeat) (default px4)')
    p.add_argument('--sysid', type=int, default=1,
                   help='MAVLink system id of the vehicle, in [1, 255] (default 1)')
    p.add_argument('--home', type=float, nargs=3, default=list(DEFAULT_HOME),
                   metavar=('LAT', 'LON', 'ALT'),
                   help='home position [deg, deg, m] (default: %(default)s)')
    p.add_argument('--course-origin-deg', type=float, default=0.0,
                   help='heading of the manoeuvre x axis [deg from north]; the bridge\'s '
                        'course_origin_deg must be the same')
    p.add_argument('--signing-key', default=None, metavar='FILE',
                   help='MAVLink2 signing key file (32 bytes or 64 hex digits)')
    p.add_argument('--attitude-hold', choices=('alpha', 'pitch'), default='alpha',
                   help='between setpoints hold the angle of attack (alpha, an ideal inner '
                        'loop) or the pitch attitude (pitch) (default alpha)')
    p.add_argument('--log', default=None, metavar='FILE',
                   help='at the end, write the state history and every received setpoint '
                        '(JSON; the directory must exist)')
    p.add_argument('--json', action='store_true', help='print one JSON summary at the end')
    # exit_now: no interpreter teardown (JSBSim's objects freed there can crash it)
    p.set_defaults(func=run, stop_grace=STOP_GRACE_S, exit_now=True)
    return p


def check_arguments(args) -> list:
    """Every option before anything is opened; returns the connection strings.
    ConfigError names the option and its allowed range (exit status 2)."""
    conns = args.connect or [DEFAULT_CONNECT]
    for c in conns:
        if not isinstance(c, str) or not c.strip():
            raise ConfigError('--connect: an empty connection string')
        why = port_problem(c)
        if why:
            raise ConfigError(f'--connect: {why}')
        why = non_loopback_reason(c)
        if why and not args.allow_remote:
            raise ConfigError(f'--connect: {why}; only loopback (127.0.0.0/8, ::1, localhost) '
                              'is accepted without --allow-remote')
    if args.true_cd0 is not None:       # (0, 0.2]: the simulated vehicle's own range
        check_positive('--true-cd0', args.true_cd0, 0.2)
    if args.duration is not None:
        check_positive('--duration', args.duration, MAX_DURATION_S)
    check_number('--speed', args.speed, 0.01, 100.0)
    check_int('--sysid', args.sysid, 1, 255)
    lat, lon, alt = args.home
    check_number('--home LAT', lat, -90.0, 90.0)
    check_number('--home LON', lon, -180.0, 180.0)
    check_number('--home ALT', alt, -1000.0, 1e5)
    check_number('--course-origin-deg', args.course_origin_deg, -360.0, 360.0)
    if args.log:
        check_output_file('--log', args.log)
    check_vehicle(args)
    return conns


def run(args) -> int:
    """``robust-traj sitl``: 0 at the end of ``--duration``, 2 invalid arguments, 1 link
    failure; a signal stops the vehicle (the supervisor then exits with 130 / 143)."""
    conns = check_arguments(args)
    try:
        problem = load_problem(args.config)
        key = None
        if args.signing_key:
            key, warnings = load_signing_key(args.signing_key)
            for w in warnings:
                print(f'robust-traj sitl: warning: {w}', file=sys.stderr)
        cfg = SitlConfig(autopilot=args.autopilot, system_id=args.sysid, speed=args.speed,
                         home=tuple(args.home), attitude_hold=args.attitude_hold,
                         frame=FrameConfig(course_origin_deg=args.course_origin_deg))
        options = {'aircraft': args.aircraft} if args.vehicle == 'jsbsim' else {}
        sim = SimVehicle(conns, problem=problem, true_cd0=args.true_cd0, config=cfg,
                         signing_key=key, vehicle=args.vehicle, vehicle_options=options)
    except ConfigError:
        raise
    except (SigningKeyError, ValueError) as e:
        print(f'robust-traj sitl: invalid arguments: {e}', file=sys.stderr)
        return 2
    except LinkError as e:
        print(f'robust-traj sitl: {e}', file=sys.stderr)
        return 1
    print(f'robust-traj sitl: {cfg.autopilot} fixed wing sysid {cfg.system_id}'
          + (f' (JSBSim {sim.vehicle.aircraft})' if args.vehicle == 'jsbsim' else '')
          + f', CD0 = '
          f'{sim.summary()["true_cd0"]:g}, speed x{cfg.speed:g}, trim '
          f'{np.round(sim.trim, 5).tolist()}, links {conns}'
          + (', signed' if key else ''), file=sys.stderr, flush=True)
    try:
        sim.run(duration=args.duration, stop=STOP)
    finally:
        summary = sim.summary()
        data = sim.log_json() if args.log else None
        sim.close()
    if data is not None:
        atomic.write_text(args.log, data)
    if args.json:
        print_json(summary)
    else:
        st = summary['state']
        print_output(f'sitl: t = {summary["t"]:.2f} s, mode {summary["mode"]}, armed '
                     f'{summary["armed"]}, x = {st["x"]:.1f} m, h = {st["h"]:.2f} m, V = '
                     f'{st["V"]:.2f} m/s, setpoints {summary["counters"].get("setpoints", 0)}')
    return 0


def main(argv=None) -> int:
    """``python -m robust_traj_ros.apps.sitl ...`` (= ``robust-traj sitl``)."""
    return standalone(register, "sitl", argv)


if __name__ == '__main__':
    raise SystemExit(main())
