"""Commands of the ``robust-traj`` command line that a test module starts in the background.

A test that only reads the output of a long, CPU-bound command (a compare, a stress run)
does not need to start it itself: the module's fixture starts the commands of its selected
tests at once, at most two at a time in all (the machine has two cores: one at a time in
each of ``./run-tests``' two pytest-xdist workers), and each test waits for its own. The
commands then run on the other core while this process solves or waits for another. Only
commands that start no ROS node and that no wall-time check depends on belong here.

Output goes to files (a pipe that nobody reads could fill and stall the command). A command
still running when the module ends is killed; one past its ``timeout`` is killed and its
test fails with :class:`subprocess.TimeoutExpired`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, '-m', 'robust_traj_ros.apps.cli']


def selected(request, *names: str) -> bool:
    """Is a test function of ``request``'s module named one of ``names`` selected in this
    session (``-k``, node ids and deselection considered)?"""
    module = request.module.__name__
    return any(item.module.__name__ == module and item.originalname in names
               for item in request.session.items if hasattr(item, 'originalname'))


class Commands:
    """``start(key, args, timeout)`` a ``robust-traj`` command; ``result(key)`` waits for it
    and gives its :class:`subprocess.CompletedProcess` (text stdout and stderr)."""

    def __init__(self, max_running: int | None = None, env: dict | None = None):
        if max_running is None:    # two in all: one per worker of ./run-tests' two
            max_running = max(1, 2 // int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
        self._pool = ThreadPoolExecutor(max_running, thread_name_prefix='background')
        self._env = dict(os.environ, MPLBACKEND='Agg', **(env or {}))
        self._futures: dict[str, Future] = {}
        self._procs: list[subprocess.Popen] = []
        self._lock = threading.Lock()
        self._closed = False

    def start(self, key: str, args, timeout: float) -> None:
        assert key not in self._futures, key
        self._futures[key] = self._pool.submit(self._run, [str(a) for a in args], timeout)

    def result(self, key: str) -> subprocess.CompletedProcess:
        return self._futures[key].result()

    def _run(self, args: list[str], timeout: float) -> subprocess.CompletedProcess:
        with tempfile.TemporaryFile('w+') as out, tempfile.TemporaryFile('w+') as err:
            with self._lock:
                if self._closed:
                    raise RuntimeError('the module ended before this command started')
                p = subprocess.Popen(CLI + args, stdout=out, stderr=err, text=True,
                                     cwd=str(REPO), env=self._env)
                self._procs.append(p)
            try:
                rc = p.wait(timeout)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
                raise
            out.seek(0)
            err.seek(0)
            return subprocess.CompletedProcess(p.args, rc, out.read(), err.read())

    def close(self) -> None:
        with self._lock:
            self._closed = True
        for f in self._futures.values():
            f.cancel()
        for p in self._procs:
            if p.poll() is None:
                p.kill()
        self._pool.shutdown(wait=True)

    def __enter__(self) -> Commands:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
