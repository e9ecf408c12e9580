"""Run a test body that uses rclpy in a fresh, isolated subprocess.

Why: Fast DDS can livelock while destroying a node when another process
discovers on the same domain (SIGTERM does not stop it), and rclpy state does
not reset cleanly between tests. So every ROS test body runs in its own
process with its own ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``,
under a hard timeout that ends in SIGKILL of the whole process group.

Usage from a test::

    from ros_harness import run_ros

    def test_something(tmp_path):
        result = run_ros('test_controller_node:body_waiting', {'plan_file': str(p)}, timeout=30)
        assert result['mode'].startswith('waiting_for_reference')

The target ``"module:function"`` must be importable in the child: the tests
directory and the repository root are put on ``sys.path``. The function is
called with the keyword arguments (JSON-serialisable) and must return a
JSON-serialisable value; it runs *without* rclpy initialised (call
``rclpy.init()`` yourself, or use :func:`ros_context`). The child prints
``RESULT:<json>`` on one line; the parent returns the decoded value (a JSON object as a
:class:`ChildResult`: a dict whose ``repr``, what a failing ``assert ..., result``
prints, adds the tail of the child's stderr).

The test fails (``pytest.fail``) with the tail of the child's stderr if the
child raises, exits without a result, or exceeds ``timeout`` seconds. Once the
result line is seen the child gets ``grace`` seconds to exit on its own, then
its process group is killed (a hang in DDS teardown does not fail the test).

How a child starts: forked from a zygote, a process of the harness that has imported
numpy, casadi, rclpy and the package (:data:`PRELOAD`, about 2.5 s that no child pays again)
and never initializes rclpy. The child is a new process all the same: its own pid, session
and process group, the parent's environment with its own ``ROS_DOMAIN_ID``, rclpy
initialized by the body, after the fork. A child given an ``env`` of its own, and every child
with ``ROS_HARNESS_ZYGOTE=0``, is a new interpreter (``python ros_harness.py TARGET KWARGS``).

Domain ids: every child gets a ROS domain id that no other run of this package on the host
holds (:class:`robust_traj_ros.ros.isolation.DomainLock`, a lock file per id, held by the
parent for the child's lifetime), so parallel test runs, flights and other engineers' suites
never share a domain.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Optional

RESULT_MARK = 'RESULT:'
TESTS_DIR = Path(__file__).resolve().parent
REPO_DIR = TESTS_DIR.parent


_next_start: Optional[int] = None


def domain_lock():
    """A :class:`~robust_traj_ros.ros.isolation.DomainLock` for one child (the caller
    releases it). The search starts after the id the previous child got, so consecutive
    children never share an id, even when the ids between are held by other runs (the
    search from a position one further could otherwise land on the id just released)."""
    global _next_start
    if str(REPO_DIR) not in sys.path:
        sys.path.insert(0, str(REPO_DIR))
    from robust_traj_ros.ros.isolation import DOMAIN_IDS, DomainLock  # noqa: PLC0415
    if _next_start is None:
        _next_start = os.getpid() * 7
    lock = DomainLock(start=_next_start)
    _next_start = DOMAIN_IDS.index(lock.domain) + 1
    return lock


class ChildResult(dict):
    """A child's JSON object, with the tail of its stderr: equal to the plain dict, and its
    ``repr`` (what an ``assert r['rc'] == 0, r`` prints) shows what the child logged, so a
    body that returns a failure (a node's exit status) says why."""

    def __init__(self, result: dict, stderr_tail: str):
        super().__init__(result)
        self.stderr_tail = stderr_tail

    def __repr__(self) -> str:
        tail = self.stderr_tail.rstrip()
        return super().__repr__() + (f"\n--- the child's stderr tail ---\n{tail}" if tail
                                     else "\n(the child wrote nothing to stderr)")


def _fail(message: str):
    import pytest  # noqa: PLC0415 - the child does not need pytest
    pytest.fail(message, pytrace=False)


def run_ros(target: str, kwargs: Optional[dict] = None, timeout: float = 30.0,
            grace: float = 3.0, env: Optional[dict] = None) -> Any:
    """Run ``module:function(**kwargs)`` in a subprocess; return its JSON result."""
    lock = domain_lock()
    try:
        return _run(lock.domain, target, kwargs, timeout, grace, env)
    finally:
        lock.release()


def _run(domain, target, kwargs, timeout, grace, env):
    child_env = dict(os.environ)
    child_env.update(env or {})
    child_env['ROS_DOMAIN_ID'] = str(domain)
    child_env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    child_env.setdefault('RCUTILS_LOGGING_BUFFERED_STREAM', '0')
    child_env['PYTHONUNBUFFERED'] = '1'
    proc = _zygote().spawn(target, kwargs or {}, child_env) if _use_zygote(env) else None
    if proc is None:
        cmd = [sys.executable, str(Path(__file__).resolve()), target, json.dumps(kwargs or {})]
        proc = subprocess.Popen(cmd, cwd=str(REPO_DIR), env=child_env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True)
    out_lines: list[str] = []
    err_lines: list[str] = []
    got_result = threading.Event()

    def read_out():
        for line in proc.stdout:
            out_lines.append(line)
            if line.startswith(RESULT_MARK):
                got_result.set()

    def read_err():
        for line in proc.stderr:
            err_lines.append(line)

    readers = [threading.Thread(target=read_out, daemon=True),
               threading.Thread(target=read_err, daemon=True)]
    for r in readers:
        r.start()
    deadline = time.monotonic() + timeout
    timed_out = False
    while proc.poll() is None and not got_result.is_set():
        if time.monotonic() > deadline:
            timed_out = True
            break
        time.sleep(0.02)
    if got_result.is_set() and proc.poll() is None:
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            pass
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    for r in readers:
        r.join(timeout=2.0)
    tail = ''.join(err_lines[-40:])
    result_lines = [ln for ln in out_lines if ln.startswith(RESULT_MARK)]
    if result_lines:
        result = json.loads(result_lines[-1][len(RESULT_MARK):])
        return ChildResult(result, tail) if isinstance(result, dict) else result
    why = (f'timed out after {timeout:g} s (process group killed)' if timed_out
           else f'exited with status {proc.returncode} without a result')
    _fail(f'ROS subprocess {target} (ROS_DOMAIN_ID={domain}) {why}.\n'
          f'--- stdout tail ---\n{"".join(out_lines[-20:])}\n--- stderr tail ---\n{tail}')


@contextlib.contextmanager
def ros_context(args=None):
    """``rclpy.init()`` ... ``rclpy.try_shutdown()`` for use inside a child body."""
    import rclpy  # noqa: PLC0415
    rclpy.init(args=args)
    try:
        yield
    finally:
        rclpy.try_shutdown()


def _child(target: str, kwargs_json: str) -> int:
    for p in (str(TESTS_DIR), str(REPO_DIR)):
        if p not in sys.path:
            sys.path.insert(0, p)
    module_name, _, func_name = target.partition(':')
    if not func_name:
        print(f'ros_harness: target {target!r} is not "module:function"', file=sys.stderr)
        return 2
    import importlib  # noqa: PLC0415
    func = getattr(importlib.import_module(module_name), func_name)
    result = func(**json.loads(kwargs_json))
    sys.stdout.write(RESULT_MARK + json.dumps(result) + '\n')
    sys.stdout.flush()
    return 0


def free_port() -> int:
    """A free UDP port on 127.0.0.1 (loopback only), for MAVLink endpoints in tests."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(('127.0.0.1', 0))
    port = s.getsockname()[1]
    s.close()
    return port


# ---------------------------------------------------------------------------- the zygote
#: ``ROS_HARNESS_ZYGOTE=0``: every child is a new interpreter (``python ros_harness.py``)
ZYGOTE_ENV = 'ROS_HARNESS_ZYGOTE'
#: what the zygote imports once, so that no child pays for it (about 2.5 s each); nothing of
#: this starts rclpy or creates a DDS participant: a child does that after the fork, on its
#: own ROS_DOMAIN_ID
PRELOAD = ('numpy', 'scipy.stats', 'casadi', 'filterpy.kalman', 'yaml', 'rclpy',
           'rclpy.executors', 'rclpy.lifecycle', 'rclpy.node', 'robust_traj_ros.apps.bringup')
_zygote_proc: Optional['_Zygote'] = None


#: what differs from child to child: what the harness sets itself (:func:`_run`) and the
#: test that pytest runs
_PER_CHILD = ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE', 'RCUTILS_LOGGING_BUFFERED_STREAM',
              'PYTHONUNBUFFERED', 'PYTEST_CURRENT_TEST')


def _use_zygote(env: Optional[dict]) -> bool:
    """Not for a child given an environment of its own (a library may read it at import,
    e.g. OpenBLAS its thread count), nor with ``ROS_HARNESS_ZYGOTE=0``."""
    return not env and os.environ.get(ZYGOTE_ENV, '1') != '0'


def _base_env() -> dict:
    return {k: v for k, v in os.environ.items() if k not in _PER_CHILD}


def _zygote() -> '_Zygote':
    """The zygote of this process's environment (a new one when the environment changed)."""
    global _zygote_proc
    if _zygote_proc is not None and (_zygote_proc.proc.poll() is not None
                                     or _zygote_proc.env != _base_env()):
        _zygote_proc.close()
        _zygote_proc = None
    if _zygote_proc is None:
        _zygote_proc = _Zygote()
    return _zygote_proc


class _Zygote:
    """A process that has imported :data:`PRELOAD` and forks the children: each child is a
    new process (its own pid, session and process group, the environment the parent gives it,
    rclpy not initialized) that runs ``_child`` as ``python ros_harness.py`` would, without
    the interpreter's start and the imports. It ends when this process does (its stdin)."""

    def __init__(self):
        import atexit  # noqa: PLC0415
        self.env = _base_env()
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(__file__).resolve()), '--zygote'], cwd=str(REPO_DIR),
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            env=dict(self.env, PYTHONUNBUFFERED='1'))
        self.address = self.proc.stdout.readline().strip()
        if not self.address.startswith('/'):
            raise RuntimeError(f'ros_harness: the zygote did not start ({self.address!r})')
        atexit.register(self.close)

    def spawn(self, target: str, kwargs: dict, env: dict) -> Optional['_Forked']:
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            conn.connect(self.address)
            msg = json.dumps({'target': target, 'kwargs': kwargs, 'env': env,
                              'cwd': str(REPO_DIR)}).encode()
            socket.send_fds(conn, [len(msg).to_bytes(8, 'big') + msg], [out_w, err_w])
            pid = int(_read_line(conn))
        except (OSError, ValueError):
            conn.close()
            for fd in (out_r, err_r):
                os.close(fd)
            return None                   # (the caller starts a new interpreter instead)
        finally:
            os.close(out_w)
            os.close(err_w)
        return _Forked(pid, conn, open(out_r, encoding='utf-8', errors='replace'),
                       open(err_r, encoding='utf-8', errors='replace'))

    def close(self):
        with contextlib.suppress(Exception):
            self.proc.stdin.close()
            self.proc.wait(timeout=5)
        if self.proc.poll() is None:
            self.proc.kill()


def _read_line(conn) -> str:
    data = b''
    while not data.endswith(b'\n'):
        chunk = conn.recv(64)
        if not chunk:
            raise OSError('closed')
        data += chunk
    return data.decode()


class _Forked:
    """The part of :class:`subprocess.Popen` that :func:`_run` uses, for a child of the
    zygote: the zygote reaps it and sends its exit status on ``conn``."""

    def __init__(self, pid, conn, stdout, stderr):
        self.pid, self.stdout, self.stderr = pid, stdout, stderr
        self._conn = conn
        self.returncode = None

    def poll(self):
        if self.returncode is None:
            import select  # noqa: PLC0415
            if select.select([self._conn], [], [], 0)[0]:
                try:
                    self.returncode = int(_read_line(self._conn))
                except (OSError, ValueError):
                    self.returncode = -1
                self._conn.close()
        return self.returncode

    def wait(self, timeout=None):
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() > end:
                raise subprocess.TimeoutExpired(f'ros_harness child {self.pid}', timeout)
            time.sleep(0.01)
        return self.returncode


def _zygote_main() -> int:
    import importlib  # noqa: PLC0415
    import selectors  # noqa: PLC0415
    import tempfile  # noqa: PLC0415
    import traceback  # noqa: PLC0415

    signal.signal(signal.SIGINT, signal.SIG_IGN)        # Ctrl-C is for the test run
    for p in (str(TESTS_DIR), str(REPO_DIR)):
        if p not in sys.path:
            sys.path.insert(0, p)
    for name in PRELOAD:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    address = os.path.join(tempfile.mkdtemp(prefix='ros_harness-'), 'zygote')
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(address)
    server.listen(16)
    sel = selectors.DefaultSelector()
    sel.register(server, selectors.EVENT_READ, 'accept')
    sel.register(sys.stdin, selectors.EVENT_READ, 'parent')
    children: dict[int, socket.socket] = {}
    print(address, flush=True)
    try:
        while True:
            for key, _ in sel.select(timeout=0.05):
                if key.data == 'parent':            # the test run ended: so does the zygote
                    return 0
                conn, _ = server.accept()
                try:
                    head, fds, _, _ = socket.recv_fds(conn, 8, 2)
                    n = int.from_bytes(head, 'big')
                    body = b''
                    while len(body) < n:
                        chunk = conn.recv(n - len(body))
                        if not chunk:
                            raise OSError('closed')
                        body += chunk
                    req = json.loads(body)
                except (OSError, ValueError):
                    conn.close()
                    continue
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:                        # the child
                    try:
                        os.setsid()
                        signal.signal(signal.SIGINT, signal.default_int_handler)
                        os.dup2(fds[0], 1)
                        os.dup2(fds[1], 2)
                        for fd in fds:
                            os.close(fd)
                        devnull = os.open(os.devnull, os.O_RDONLY)
                        os.dup2(devnull, 0)
                        os.close(devnull)
                        sel.close()
                        server.close()
                        for c in (conn, *children.values()):
                            c.close()
                        os.environ.clear()
                        os.environ.update(req['env'])
                        os.chdir(req['cwd'])
                        sys.argv = [str(Path(__file__).resolve()), req['target'],
                                    json.dumps(req['kwargs'])]
                        rc = _child(req['target'], json.dumps(req['kwargs']))
                    except SystemExit as e:
                        rc = e.code if isinstance(e.code, int) else (e.code is not None)
                    except BaseException:  # noqa: BLE001 - reported as python would
                        traceback.print_exc()
                        rc = 1
                    sys.stdout.flush()
                    sys.stderr.flush()
                    os._exit(rc)
                for fd in fds:
                    os.close(fd)
                conn.sendall(f'{pid}\n'.encode())
                children[pid] = conn
            while children:
                pid, status = os.waitpid(-1, os.WNOHANG)
                if pid == 0:
                    break
                conn = children.pop(pid, None)
                if conn is not None:
                    with contextlib.suppress(OSError):
                        conn.sendall(f'{os.waitstatus_to_exitcode(status)}\n'.encode())
                    conn.close()
    finally:
        with contextlib.suppress(OSError):
            os.unlink(address)
            os.rmdir(os.path.dirname(address))


if __name__ == '__main__' and sys.argv[1:] == ['--zygote']:
    sys.exit(_zygote_main())
elif __name__ == '__main__':
    rc = _child(sys.argv[1], sys.argv[2])
    sys.stdout.flush()
    sys.stderr.flush()
    # skip interpreter teardown: DDS/rclpy finalizers can hang after the result is out
    os._exit(rc)

