"""What the ``robust-traj`` subcommands share: the problem options of solve, compare and
stress, the checks of options and output paths, the output directory of a run
(:class:`OutDir`: locked, its files replaced as a set), the exit codes of the errors every
command can raise, the supervision of a command (signals, stdout), progress lines on stderr
(:class:`Ticker`: no silent stretch over 2 s), and the stand-alone entry
(``python -m robust_traj_ros.apps.<module>``) of an app module.

Exit codes: 0 success, 2 configuration error (the message names the field and the allowed
range), 3 the solver failed, 130 interrupted by SIGINT (Ctrl-C), 143 terminated by
SIGTERM; a command may add its own (see its module).

Supervision (:func:`run_command` on the main thread). The command runs on a worker thread;
the main thread only waits for it and takes SIGINT and SIGTERM. On a signal the process
ends at once (within 0.1 s plus the clean-up), whatever the command is doing -- IPOPT does
not look at Python's signals, the main thread does not need to: the temporary files of
unfinished outputs are removed and the clean-up hooks run
(:func:`robust_traj_ros.core.atomic.discard`), one line on stderr names the signal, and
the process exits with 130 / 143 without the interpreter's teardown (no traceback, no
half-written file: every output is written to a temporary name and renamed). A command
that can end cleanly by itself (``sitl``: it writes its log) sets ``stop_grace`` in its
parser defaults: it sees :data:`STOP` set and has that many seconds to return.

With ``--json`` the command's file descriptor 1 goes to stderr while it runs (output of
C libraries, IPOPT's ``print_level`` included); :func:`print_json` writes the one JSON
object to the real stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from robust_traj_ros.core import atomic
from robust_traj_ros.core.checks import MAX_SEED, ConfigError, check_int, check_number
from robust_traj_ros.core.jsonio import json_safe
from robust_traj_ros.core.ocp.options import flush_c_stdio
from robust_traj_ros.core.ocp.settings import METHODS
from robust_traj_ros.core.ocp.solve import SolveError
from robust_traj_ros.core.problem import Problem, load_problem

EXIT_OK, EXIT_CONFIG, EXIT_SOLVE, EXIT_INTERRUPTED, EXIT_TERMINATED = 0, 2, 3, 130, 143
#: an output could not be written (or an input read) by the operating system: a full
#: disk, a directory turned read-only (the OS's reason and the file on stderr)
EXIT_OUTPUT = 6
#: the exit code of each signal the supervisor takes
EXIT_ON_SIGNAL = {signal.SIGINT: EXIT_INTERRUPTED, signal.SIGTERM: EXIT_TERMINATED}
#: the largest N the command line accepts (--nodes): the shipped problem has 100; the
#: NLP's size and IPOPT's memory grow linearly, its time faster
MAX_NODES = 2000
# the largest seed: MAX_SEED (robust_traj_ros.core.checks, 2**32 - 1), the range of the
# sim_uav node's seed as well
#: what each OCP case is, in the --case help of solve and fly and in their messages
CASE_NAMES = {0: "minimum time", 1: "robust open loop", 2: "state feedback (8)",
              3: "predicted feedback (13)"}
#: the cases as the --case help lists them
CASE_HELP = "OCP case: " + ", ".join(f"{c} {n}" for c, n in CASE_NAMES.items())
#: the exit codes every command has (the --help epilogue), and its own before them
EXIT_CODES_TEXT = ("exit codes: 0 success, 2 configuration error (names the field and its "
                   "range), {own}6 a file could not be written (the system's reason), 130 / "
                   "143 interrupted by SIGINT / SIGTERM")

#: seconds between the progress lines of a long step (never silent for more than 2 s)
TICK_S = 1.5


def stderr(msg: str) -> None:
    """A progress line on stderr (stdout stays the command's output)."""
    print(msg, file=sys.stderr, flush=True)


class Ticker:
    """A line ``<what> ... <n> s wall`` on ``say`` every ``every`` seconds while the block
    runs, so that a long step (a build, an IPOPT solve, a validation, a flight) is never
    silent; the line at the step's start is the caller's. The clock counts wall time from
    the block's start (``wall``: a flight's progress is not its simulated time).

    >>> with Ticker(stderr, "case 3: IPOPT"):
    ...     plan = ocp.solve()
    """

    def __init__(self, say: Callable[[str], None], what: str, every: float = TICK_S):
        self.say, self.what, self.every = say, what, every
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.t0 = 0.0

    def __enter__(self) -> "Ticker":
        self.t0 = time.perf_counter()
        self._thread = threading.Thread(target=self._run, name="progress", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.every):
            self.say(f"{self.what} ... {time.perf_counter() - self.t0:.0f} s wall")

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


def exit_codes(own: str = "3 solver failure, ") -> str:
    """The ``--help`` epilogue listing a command's exit codes (``own``: its own, each
    followed by ', ')."""
    return EXIT_CODES_TEXT.format(own=own)


#: set when the supervisor received a signal (commands with ``stop_grace`` look at it)
STOP = threading.Event()

_POLL_S = 0.05
_stdout_fd: Optional[int] = None      # the real stdout while fd 1 goes to stderr


# ------------------------------------------------------------------ options
#: the --config help of every command (core.problem.load_problem resolves the name)
CONFIG_HELP = ("problem file, a path or a shipped config's name such as uav_climb_np3.yaml "
               "(default: the shipped uav_climb.yaml)")


def add_problem_options(p: argparse.ArgumentParser) -> None:
    """``--config``, ``--nodes``, ``--method`` and ``--json`` (solve, compare, stress)."""
    p.add_argument("--config", default=None, metavar="FILE", help=CONFIG_HELP)
    p.add_argument("--nodes", type=int, default=None, metavar="N",
                   help=f"number of collocation intervals N, 2..{MAX_NODES} (default: "
                        "ocp.nodes of the problem file, 100 for the shipped one)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="transcription of every case (default: ocp.method_by_case, else "
                        "ocp.method of the problem file)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object on stdout (progress stays on stderr)")


def problem_from_args(args: argparse.Namespace) -> Problem:
    """The problem file of ``--config`` with ``--nodes`` and ``--method`` applied."""
    overrides = {}
    if getattr(args, "nodes", None) is not None:
        overrides["nodes"] = check_int("--nodes", args.nodes, 2, MAX_NODES)
    problem = load_problem(args.config)
    if getattr(args, "method", None) is not None:
        overrides["method"] = args.method
        overrides["method_by_case"] = {}
    return problem.with_ocp(**overrides) if overrides else problem


def check_seed(option: str, seed) -> int:
    """A noise seed: an integer in [0, :data:`MAX_SEED`]."""
    return check_int(option, seed, 0, MAX_SEED)


def check_positive(option: str, value, hi: float, lo: float = 0.0) -> float:
    """A finite number in (lo, hi] (``lo`` itself excluded)."""
    rng = f"({lo:g}, {hi:g}]"
    try:
        v = check_number(option, value, lo, hi)
    except ConfigError:
        raise ConfigError(f"{option}: {value!r} is outside the allowed range {rng}") from None
    if v <= lo:
        raise ConfigError(f"{option}: {v:g} is outside the allowed range {rng}")
    return v


def _writable_dir(option: str, d: Path, what: str) -> None:
    name = f"{what} {str(d)!r}" if what else repr(str(d))
    if not d.is_dir():
        raise ConfigError(f"{option}: {name} is not a directory")
    why = atomic.cannot_create_in(d)       # (not os.access: root passes it on /proc)
    if why is not None:
        raise ConfigError(f"{option}: {name} is not writable (a file cannot be created "
                          f"there: {why.strerror or why})")


def check_output_file(option: str, path) -> Path:
    """A file the command will write: not a directory, in an existing writable directory,
    writable if it exists (it is replaced)."""
    p = Path(path)
    if str(path) == "" or p.name in ("", ".", ".."):
        raise ConfigError(f"{option}: {str(path)!r} is not a file name")
    if p.is_dir():
        raise ConfigError(f"{option}: {str(p)!r} is a directory, expected a file")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.exists():
        raise ConfigError(f"{option}: the directory {str(parent)!r} of {str(p)!r} does not "
                          f"exist")
    _writable_dir(option, parent, "the directory")
    if p.exists() and not os.access(p, os.W_OK):
        raise ConfigError(f"{option}: {str(p)!r} exists and is not writable")
    return p


def check_vehicle(args) -> dict:
    """The vehicle options of ``--vehicle`` / ``--aircraft`` (``fly``, ``stress``, ``sitl``),
    checked before any work: ConfigError naming the option (``--aircraft`` only with
    ``--vehicle jsbsim``; an aircraft that cannot be opened or cannot fly a given CD0)."""
    if args.vehicle != "jsbsim":
        if args.aircraft is not None:
            raise ConfigError("--aircraft: only with --vehicle jsbsim")
        return {}
    import robust_traj_ros.jsbsim  # noqa: F401, PLC0415 (registers the vehicle)
    from robust_traj_ros.core.sim.vehicles import vehicle_options  # noqa: PLC0415

    return vehicle_options("jsbsim", {"aircraft": args.aircraft}, prefix="--")


def check_output_dir(option: str, path) -> Path:
    """A directory the command will write into (created with its parents if missing): not
    a file, and writable (or its nearest existing ancestor is a writable directory)."""
    p = Path(path)
    if str(path) == "":
        raise ConfigError(f"{option}: an empty path is not a directory")
    if p.exists():
        _writable_dir(option, p, "")
        return p
    anc = p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError(f"{option}: {str(p)!r} cannot be created: {str(anc)!r} is not a "
                          f"directory")
    _writable_dir(option, anc, f"{str(p)!r} cannot be created: its ancestor")
    return p


class OutDir(atomic.FileSet):
    """The ``--out-dir`` of a run (``fly``, ``compare``), from the lock to its files in place.

    It is locked for the run (:class:`~robust_traj_ros.ros.isolation.DirectoryLock`,
    ``<dir>/.robust_traj.lock``, the directory created if missing;
    :class:`~robust_traj_ros.ros.isolation.DirectoryInUseError`, naming the lock file and
    its holder, if another run holds it: take it before any work). The run writes its
    files into :attr:`staging` (a temporary directory inside it, ``.figures.tmp-<pid>-<n>``)
    and moves them into place together (:meth:`commit`): an interrupt sees all of them
    replaced or none (:class:`~robust_traj_ros.core.atomic.FileSet`). :meth:`close` (at the
    end, and on an interrupt: entered as a context manager, it is a hook of
    :func:`~robust_traj_ros.core.atomic.discard`, which runs the hooks of the steps inside
    it first) removes the staging directory and the lock file, and the directory itself if
    this run created it and left nothing in it. So a run leaves the directory with the
    files of one whole run, its own or the ones that were there (an earlier run's figures
    that the new set does not replace are removed with the commit), and no lock file; a run
    killed by SIGKILL leaves its lock file (unlocked) and staging directory, which the next
    run into the directory takes over and removes.

    >>> with OutDir(path) as out:
    ...     paths = out.commit(draw_figures(out.staging))
    """

    def __init__(self, path, what: str = "--out-dir"):
        from robust_traj_ros.ros.isolation import DirectoryLock  # noqa: PLC0415 (its commands)

        self.lock = DirectoryLock(path, what)
        super().__init__(path)          # (after the lock: no other run writes there now)
        self.created = self.lock.created

    @property
    def path(self) -> Path:
        """The directory."""
        return self.directory

    def close(self) -> None:
        """Remove the staging directory, then the lock file, and the directory if this run
        created it and it is empty (idempotent)."""
        shutil.rmtree(self.staging, ignore_errors=True)
        self.lock.release()
        super().close()


# ------------------------------------------------------------------- output
def print_output(text: str) -> None:
    """The command's result (one block of text, a newline added) on the real stdout, in
    one piece (an interrupt sees it whole or not at all)."""
    sys.stdout.flush()
    atomic.emit(sys.stdout if _stdout_fd is None else _stdout_fd, text + "\n")


def print_json(obj) -> None:
    """The ``--json`` result: one JSON object on the real stdout (see :func:`print_output`)."""
    print_output(json.dumps(json_safe(obj), indent=2))


@contextlib.contextmanager
def stdout_to_stderr():
    """Send fd 1 (C libraries included) to stderr while the block runs; :func:`print_output`
    still writes to the real stdout."""
    global _stdout_fd
    if _stdout_fd is not None:            # nested: already redirected
        yield
        return
    sys.stdout.flush()
    flush_c_stdio()
    saved = os.dup(1)
    _stdout_fd = saved
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        flush_c_stdio()                    # IPOPT's printf output goes to stderr too
        os.dup2(saved, 1)
        _stdout_fd = None
        os.close(saved)


# --------------------------------------------------------------- supervision
def _call(args: argparse.Namespace) -> int:
    """Call the subcommand's ``func`` and map the errors every command can raise to their
    exit codes (the message on stderr)."""
    try:
        ctx = stdout_to_stderr() if getattr(args, "json", False) else contextlib.nullcontext()
        with ctx:
            return args.func(args)
    except ConfigError as e:
        print(f"robust-traj: configuration error: {e}", file=sys.stderr)
        return EXIT_CONFIG
    except SolveError as e:
        print(f"robust-traj: solver failed: {e}", file=sys.stderr)
        return EXIT_SOLVE
    except OSError as e:        # the system refused a file (outputs are complete or absent)
        where = f" {e.filename}" if getattr(e, "filename", None) else ""
        print(f"robust-traj: cannot write{where}: {e.strerror or e}; outputs are complete or "
              "absent", file=sys.stderr)
        return EXIT_OUTPUT
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED


def _end_on_signal(signum: int) -> None:
    """Discard unfinished outputs and end the process now with the signal's exit code."""
    atomic.discard()
    name = signal.Signals(signum).name
    try:
        sys.stderr.flush()
        os.write(2, f"robust-traj: interrupted by {name}; unfinished outputs removed\n"
                    .encode())
    except (OSError, ValueError):
        pass
    os._exit(EXIT_ON_SIGNAL[signum])


def run_command(args: argparse.Namespace) -> int:
    """Run the subcommand (``args.func``) and return its exit code; on the main thread
    supervised (see the module docstring): SIGINT / SIGTERM end the process with 130 / 143.
    Exceptions other than the mapped ones propagate."""
    if threading.current_thread() is not threading.main_thread():
        return _call(args)
    result: dict = {}
    received: list[int] = []

    def work():
        try:
            result["rc"] = _call(args)
        except BaseException as e:  # noqa: BLE001 - re-raised on the main thread
            result["exc"] = e

    def on_signal(signum, frame):
        received.append(signum)
        STOP.set()

    STOP.clear()
    old = {s: signal.signal(s, on_signal) for s in EXIT_ON_SIGNAL}
    try:
        worker = threading.Thread(target=work, name="robust-traj-command", daemon=True)
        worker.start()
        while worker.is_alive() and not received:
            worker.join(_POLL_S)
        if received:
            grace = float(getattr(args, "stop_grace", 0.0) or 0.0)
            worker.join(grace)
            _end_on_signal(received[0])
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if received:                           # (a signal between the loop and the restore)
        _end_on_signal(received[0])
    if "exc" in result:
        raise result["exc"]
    return result["rc"]


def exit_now(rc: int) -> None:
    """End the process without the interpreter's teardown, once the output is flushed:
    freeing every module, CasADi's NLPs and solvers, the middleware's libraries takes
    ~0.4 s after a ``fly``, and JSBSim's native objects freed at finalization can crash
    the interpreter after the work is done (SIGSEGV). Only when nothing else needs the
    exit: no other live non-daemon thread and no coverage measurement (which writes its
    data at exit). Commands ask for it with ``set_defaults(exit_now=True)``."""
    if "coverage" in sys.modules or any(
            t is not threading.main_thread() and t.is_alive() and not t.daemon
            for t in threading.enumerate()):
        return
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def standalone(register: Callable[..., argparse.ArgumentParser], command: str,
               argv: Optional[Sequence[str]] = None) -> int:
    """``python -m robust_traj_ros.apps.<module> ARGS``: the same as ``robust-traj
    <command> ARGS``, with only that subcommand registered."""
    ap = argparse.ArgumentParser(prog="robust-traj")
    register(ap.add_subparsers(dest="command", required=True))
    args = ap.parse_args([command, *(sys.argv[1:] if argv is None else argv)])
    rc = run_command(args)
    if argv is None and getattr(args, "exit_now", False):
        exit_now(rc)        # the process's own command line only
    return rc
