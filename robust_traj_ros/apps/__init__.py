"""Applications: the ``robust-traj`` command line and its jobs (compare, stress, fly, ...).

Each subcommand's module exports ``register(subparsers)`` (its parser, ``func`` set to its
``run(args)``); :data:`robust_traj_ros.apps.cli.COMMANDS` lists them with their summary
lines, and a command line imports only its own command's module. Every module here may
import any library layer; nothing imports an app but another app.

When this package is imported by the ``robust-traj`` command itself (the console script,
or ``python -m robust_traj_ros.apps.<module>``), SIGINT and SIGTERM end the process at once
with 130 / 143 from here on -- while the heavy imports run, nothing is written yet -- until
:func:`robust_traj_ros.apps.common.run_command` takes them over for the command."""

import os as _os
import signal as _signal
import sys as _sys
import threading as _threading


def _exit_on_signal(signum, frame):                      # pragma: no cover - the process ends
    _os.write(2, f"robust-traj: interrupted by {_signal.Signals(signum).name}\n".encode())
    _os._exit(128 + signum)


def _is_the_command() -> bool:
    argv0 = _sys.argv[0] if _sys.argv else ""
    return _os.path.basename(argv0) == "robust-traj" or argv0 == "-m" or \
        _os.path.dirname(_os.path.abspath(argv0)) == _os.path.dirname(_os.path.abspath(__file__))


if _is_the_command() and _threading.current_thread() is _threading.main_thread():
    for _s in (_signal.SIGINT, _signal.SIGTERM):
        _signal.signal(_s, _exit_on_signal)
