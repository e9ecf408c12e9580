"""A figure process forked ahead of a flight's figures, so that matplotlib is imported
while the flight runs.

``robust-traj fly`` draws its figures after the flight, and drawing starts with importing
matplotlib and laying out a first figure (fonts, the Agg canvas): about half a second
that the flight can hide on its second core. :class:`FigureProcess` forks before the
nodes start, when the process has no ROS or DDS thread yet, so the child holds none of
their locks. The child imports :mod:`robust_traj_ros.apps.plots`, draws a throwaway
figure (:func:`~robust_traj_ros.apps.plots.warm_up`) and waits. After the flight,
:meth:`FigureProcess.flight_figures` sends it the figures' data, pickled, through a
pipe. The child draws them with :func:`robust_traj_ros.apps.plots.flight_figures`,
which forks the second drawing process from the child, sends back the paths and exits.

The figures are the same files, byte for byte, as those drawn in the calling process.
The rules:

* the child never writes to stdout (its fd 1 is stderr), and it leaves with
  ``os._exit``;
* it leads a process group of its own, so one kill stops it together with the worker it
  forked, and a terminal's Ctrl-C reaches only the parent, which cleans up;
* if it cannot be forked, fails, dies, or has not answered within :data:`TIMEOUT_S`,
  it is killed, the temporary files of its figures are removed, and the figures are
  drawn in the calling process (a line on stderr says why);
* it is killed the same way on an interrupt (:func:`~robust_traj_ros.core.atomic.discard`)
  and when the caller leaves without asking for the figures (an error in the flight);
* if the parent dies, the pipe closes, and the child exits without drawing.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import select
import sys
import time
from pathlib import Path
from typing import Optional

from robust_traj_ros.apps import forked
from robust_traj_ros.core import atomic

__all__ = ["FigureProcess", "TIMEOUT_S"]

#: how long the figure process may take for all the figures before they are drawn here
TIMEOUT_S = 120.0
_CHUNK = 1 << 16


def _close(*fds: Optional[int]) -> None:
    for fd in fds:
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)


def _write_all(fd: int, data: bytes, deadline: Optional[float] = None) -> bool:
    """Write ``data`` to pipe ``fd`` (before ``deadline``, if given); False if the reader
    is gone or too slow."""
    view = memoryview(data)
    while view:
        if deadline is not None:
            left = deadline - time.perf_counter()
            if left <= 0 or not select.select([], [fd], [], left)[1]:
                return False
        try:
            view = view[os.write(fd, view[:_CHUNK]):]
        except BrokenPipeError:
            return False
    return True


def _read_all(fd: int, deadline: Optional[float] = None) -> Optional[bytes]:
    """Read pipe ``fd`` to its end (the writer closed it); None past ``deadline``."""
    parts = []
    while True:
        if deadline is not None:
            left = deadline - time.perf_counter()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                return None
        chunk = os.read(fd, _CHUNK)
        if not chunk:
            return b"".join(parts)
        parts.append(chunk)


def _serve(job_fd: int, answer_fd: int) -> None:
    """The child: import and warm up the figures, wait for the job, draw it, answer."""
    os.dup2(2, 1)                         # nothing of the child's on stdout
    from robust_traj_ros.apps import plots  # noqa: PLC0415 (the import this process hides)

    plots.warm_up()
    job = _read_all(job_fd)
    if not job:                           # the parent left without figures
        return
    model, plan, fields, out_dir = pickle.loads(job)
    paths = plots.flight_figures(model, plan, plots.FlightData(**fields), Path(out_dir))
    _write_all(answer_fd, pickle.dumps([str(p) for p in paths]))


class FigureProcess:
    """The figure process for the flight figures in ``out_dir`` (see the module
    docstring); a context manager: the process is forked on entry and is gone on exit.

    >>> with FigureProcess(out_dir) as figures:
    ...     ...                                     # the flight
    ...     paths = figures.flight_figures(model, plan, fields)
    """

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.pid: Optional[int] = None
        self.note: Optional[str] = None           # why the figures were drawn here
        self._job_fd: Optional[int] = None
        self._answer_fd: Optional[int] = None
        self._stack = contextlib.ExitStack()

    def __enter__(self) -> "FigureProcess":
        self._stack.enter_context(atomic.on_discard(self.stop))
        if forked.available():
            job_r, job_w = os.pipe()
            answer_r, answer_w = os.pipe()

            def child():
                _close(job_w, answer_r)
                _serve(job_r, answer_w)
            try:
                self.pid = forked.fork(child, "the figure process", own_group=True)
            except OSError as e:
                self.note = f"no figure process could be forked ({e})"
                _close(job_r, job_w, answer_r, answer_w)
            else:
                _close(job_r, answer_w)
                self._job_fd, self._answer_fd = job_w, answer_r
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
        self._stack.close()

    def stop(self) -> None:
        """Kill the process and the worker it forked, remove their temporary files (the
        PNG files being written in :attr:`out_dir`, which the run holds); idempotent."""
        pid, self.pid = self.pid, None
        _close(self._job_fd, self._answer_fd)
        self._job_fd = self._answer_fd = None
        if pid is not None:
            forked.kill(pid, group=True)
            for tmp in atomic.temp_files_in(self.out_dir, "*.png"):
                with contextlib.suppress(OSError):
                    tmp.unlink()

    def flight_figures(self, model, plan, fields: dict) -> list[Path]:
        """The figures of :func:`robust_traj_ros.apps.plots.flight_figures` in
        :attr:`out_dir` for the :class:`~robust_traj_ros.apps.plots.FlightData` with
        ``fields`` (a dict: the caller need not import matplotlib), drawn by the figure
        process, or here if it cannot (then :attr:`note` says why)."""
        paths = self._drawn_there(model, plan, fields)
        if paths is not None:
            return paths
        self.stop()
        if self.note:
            print(f"figures: {self.note}; drawing them here", file=sys.stderr, flush=True)
        from robust_traj_ros.apps import plots  # noqa: PLC0415 (matplotlib: the fallback)

        return plots.flight_figures(model, plan, plots.FlightData(**fields), self.out_dir)

    def _drawn_there(self, model, plan, fields: dict) -> Optional[list[Path]]:
        if self.pid is None:
            return None
        try:
            job = pickle.dumps((model, plan, fields, str(self.out_dir)))
        except Exception as e:  # noqa: BLE001 (the figures are drawn here instead)
            self.note = f"the figures' data cannot be sent to the figure process ({e!r})"
            return None
        deadline = time.perf_counter() + TIMEOUT_S
        sent = _write_all(self._job_fd, job, deadline)
        _close(self._job_fd)
        self._job_fd = None
        if not sent:
            self.note = "the figure process did not take the figures' data"
            return None
        answer = _read_all(self._answer_fd, deadline)
        if answer is None:
            self.note = f"the figure process did not answer within {TIMEOUT_S:g} s"
            return None
        if not answer or not forked.reap(self.pid, deadline):
            self.note = "the figure process failed"
            return None
        self.pid = None
        _close(self._answer_fd)
        self._answer_fd = None
        return [Path(p) for p in pickle.loads(answer)]
