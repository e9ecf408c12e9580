"""Forked helper processes: start one that runs a function, wait for it with a deadline,
kill it.

The figures of ``robust-traj`` are drawn by forked copies of the process
(:func:`robust_traj_ros.apps.plots.render`, and
:class:`robust_traj_ros.apps.figure_process.FigureProcess` ahead of a flight's figures): a
copy already holds the data, the style and the imports. This module has what they
share and imports nothing heavy (no matplotlib), so a process can be forked before the
figures' imports.

A child runs its function with the default actions of SIGINT and SIGTERM (the parent
cleans up after it) and leaves with ``os._exit``, past every handler and buffer of the
parent: status 0 if the function returned, 1 if it raised (the traceback on stderr).
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
import traceback
import warnings
from typing import Callable

__all__ = ["fork", "reap", "kill", "available"]


def available() -> bool:
    """Can this platform fork (``os.fork``)?"""
    return hasattr(os, "fork")


def fork(body: Callable[[], None], what: str, own_group: bool = False) -> int:
    """Fork a child that runs ``body()`` and exits (see the module docstring); return its
    process id. ``what``: how a failure names the child's work on stderr.
    ``own_group``: the child leads a process group of its own (its id = the child's), so
    that :func:`kill` with ``group=True`` stops it with every process it forks, and a
    terminal's Ctrl-C reaches only the parent, which cleans up. Raises ``OSError`` if no
    process can be forked."""
    sys.stdout.flush()
    sys.stderr.flush()
    with warnings.catch_warnings():           # Python >= 3.12 warns of fork with threads
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid:
        if own_group:
            with contextlib.suppress(OSError):  # (the child may have set it already)
                os.setpgid(pid, pid)
        return pid
    status = 1
    try:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        if own_group:
            os.setpgid(0, 0)
        body()
        status = 0
    except OSError as e:                        # the system's refusal (a full disk): its
        print(f"process {os.getpid()}: {what} failed: {e}", file=sys.stderr,  # reason only
              flush=True)
    except BaseException:                       # noqa: BLE001 (reported; the parent acts)
        print(f"process {os.getpid()}: {what} failed:\n{traceback.format_exc()}",
              file=sys.stderr, flush=True)
    finally:
        os._exit(status)


def reap(pid: int, deadline: float) -> bool:
    """Wait for child ``pid`` until ``deadline`` (``time.perf_counter``); kill it then.
    True if it exited with status 0."""
    while True:
        try:
            done, status = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:               # reaped already (by a kill)
            return False
        if done:
            return os.waitstatus_to_exitcode(status) == 0
        if time.perf_counter() > deadline:
            kill(pid)
            return False
        time.sleep(0.005)


def kill(pid: int, group: bool = False) -> None:
    """SIGKILL child ``pid`` (``group``: its whole process group, see :func:`fork`) and
    reap it; nothing if it is gone already."""
    with contextlib.suppress(ProcessLookupError, PermissionError):
        if group:
            os.killpg(pid, signal.SIGKILL)
        else:
            os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(ChildProcessError):
        os.waitpid(pid, 0)
