"""ROS 2 nodes of robust_traj_ros: thin adapters over :mod:`robust_traj_ros.core`.

When this package is imported by a node executable (``controller_node``, ...; or
``python -m robust_traj_ros.nodes.<node>``), SIGINT and SIGTERM end the process at once with
130 / 143 while the node's module is still being imported (rclpy, CasADi, scipy: up to a
second or two), where the interpreter would print a ``KeyboardInterrupt`` traceback;
:func:`robust_traj_ros.nodes.runner.run_node` takes the signals over when it starts."""

import os as _os
import signal as _signal
import sys as _sys
import threading as _threading


def _exit_on_signal(signum, frame):                      # pragma: no cover - the process ends
    name = _os.path.basename(_sys.argv[0]) if _sys.argv else "node"
    _os.write(2, f"{name}: interrupted by {_signal.Signals(signum).name} while starting\n"
                 .encode())
    _os._exit(128 + signum)


def _is_a_node_executable() -> bool:
    argv0 = _sys.argv[0] if _sys.argv else ""
    return _os.path.basename(argv0).endswith("_node") or argv0 == "-m" or \
        _os.path.dirname(_os.path.abspath(argv0)) == _os.path.dirname(_os.path.abspath(__file__))


if _is_a_node_executable() and _threading.current_thread() is _threading.main_thread():
    for _s in (_signal.SIGINT, _signal.SIGTERM):
        _signal.signal(_s, _exit_on_signal)
