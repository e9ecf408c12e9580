"""The one ``main()`` every node shares (in the style of ros2/demos ``demo_nodes_py``).

Exit status of a node process: 0 after an external shutdown (``rclpy.shutdown`` from
another thread, a lifecycle ``shutdown`` of a managed node), 1 when it refuses its
parameters or config, or when it is finalized after an error processing whose teardown
raised (:func:`on_error`), 130 after SIGINT and 143 after SIGTERM (128 + the signal, the shell's
convention, which ``ros2 launch`` reports as such). A signal ends the node within a
fraction of a second (rclpy's signal handler shuts the context down, which wakes the
executor), with no traceback: what the shutdown interrupts (a wait set, a publisher of a
timer callback that is still running) is part of the requested end.

The end after a signal is bounded. A teardown that has not finished :data:`TEARDOWN_S`
seconds after the signal (a DDS participant that does not close while another process
discovers on the same domain, a solve the planner's worker cannot leave) is cut short: the
process logs why, dumps every thread's stack to stderr and exits at once with the signal's
status. That needs the GIL; if a C call holds it, faulthandler's own thread, which does
not, dumps the stacks and exits with status 1 two seconds later. The bound holds until the
process exits (a caller of :func:`run_node` is ending the process after a signal).
"""

from __future__ import annotations

import faulthandler
import functools
import os
import signal
import sys
import threading
import traceback
from typing import Callable, Optional

import rclpy
import rclpy.exceptions
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node

from robust_traj_ros.core.checks import ConfigError

__all__ = ["run_node", "autostart", "destroy_entities", "finished", "logged_transition",
           "on_error", "SIGNAL_EXIT_STATUS", "TEARDOWN_S"]

#: The exit status after each handled signal.
SIGNAL_EXIT_STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}

#: Seconds a node's teardown may take after a signal before the process exits regardless
#: (module docstring); ``ros2 launch`` escalates to SIGKILL after 5 s.
TEARDOWN_S = 3.0
#: faulthandler's exit (status 1), for a teardown stuck in a C call holding the GIL
LAST_RESORT_S = TEARDOWN_S + 2.0


#: the attribute a managed node sets when it is finalized (:func:`finished`): the exit
#: status its process ends with
FINISHED = "lifecycle_finished"
#: seconds between two checks of it when nothing else wakes the executor (a shutdown
#: triggered from another thread; one through the node's ``change_state`` service ends the
#: spin at once)
FINISHED_POLL_S = 0.5


def finished(node, status: int = 0) -> None:
    """Mark a managed ``node`` finalized (its ``on_shutdown``: status 0; :func:`on_error`
    when the teardown raised: status 1): :func:`run_node` then stops spinning it and the
    process exits with ``status`` (module docstring)."""
    setattr(node, FINISHED, int(status))


def autostart(node, enabled: bool, error: type = ConfigError) -> None:
    """With ``enabled``: configure and activate the managed ``node`` now; a failed
    transition destroys the node and raises ``error`` with the node's reason
    (``configure_error``). The node executables' ``autostart`` parameter, and the bringup's
    controller (:mod:`robust_traj_ros.apps.bringup`)."""
    if not enabled:
        return
    from rclpy.lifecycle import TransitionCallbackReturn  # noqa: PLC0415 (managed nodes only)

    for step in ("configure", "activate"):
        if getattr(node, f"trigger_{step}")() != TransitionCallbackReturn.SUCCESS:
            why = getattr(node, "configure_error", None) or f"{step} failed"
            node.destroy_node()
            raise error(f"autostart: {why}")


def logged_transition(callback):
    """Decorate a managed node's transition callback (``on_configure``, ``on_activate``,
    ...): an exception it raises is logged with its traceback and kept as the node's
    ``configure_error`` (the reason :func:`autostart` gives), then raised on. rclpy turns
    it into the ERROR return without a word and runs ``on_error`` (:func:`on_error`)."""
    step = callback.__name__.removeprefix("on_")

    @functools.wraps(callback)
    def run(node, state):
        try:
            return callback(node, state)
        except Exception as e:
            node.configure_error = f"{node.get_name()}: {step} raised {type(e).__name__}: {e}"
            node.get_logger().error(f"{node.configure_error}\n{traceback.format_exc()}")
            raise
    return run


def on_error(node, teardown: Callable[[], None]):
    """A managed node's ``on_error`` (ErrorProcessing, after a transition callback raised):
    undo its configure with ``teardown`` (nothing subscribed, published, commanded or open
    stays behind) and return SUCCESS, so the node is unconfigured and may be configured
    again. A teardown that raises too is logged as fatal and returns ERROR: rcl then
    finalizes the node, and its process ends (:func:`finished`, status 1: a failure, not
    a requested shutdown)."""
    from rclpy.lifecycle import TransitionCallbackReturn  # noqa: PLC0415 (managed nodes only)

    try:
        teardown()
    except Exception as e:  # noqa: BLE001 - reported; rcl finalizes the node
        node.get_logger().fatal(f"{node.get_name()}: error processing: the teardown raised "
                                f"{type(e).__name__}: {e}; the node is finalized and its "
                                "process ends")
        finished(node, status=1)
        return TransitionCallbackReturn.ERROR
    node.get_logger().error(f"{node.get_name()}: error processing: torn down, unconfigured "
                            "(configure again to resume)")
    return TransitionCallbackReturn.SUCCESS


def destroy_entities(node, entities) -> None:
    """Destroy what a managed node created in ``configure`` (its ``cleanup`` and
    ``shutdown``): lifecycle publishers, publishers, subscriptions and timers."""
    for e in entities:
        if e in node.publishers and hasattr(e, "on_activate"):
            node.destroy_lifecycle_publisher(e)
        elif e in node.publishers:
            node.destroy_publisher(e)
        elif e in node.subscriptions:
            node.destroy_subscription(e)
        elif e in node.timers:
            node.destroy_timer(e)


class _Signals:
    """Python handlers for SIGINT and SIGTERM, installed before ``rclpy.init`` so that
    rclpy's own handler (which shuts the context down) chains to them: they only record
    which signal came."""

    def __init__(self, name: str):
        self.name = name
        self.received: Optional[int] = None
        self._saved = {}
        for sig in SIGNAL_EXIT_STATUS:
            try:
                self._saved[sig] = signal.signal(sig, self._handle)
            except ValueError:            # not the main thread: rclpy's handlers alone
                pass

    def _handle(self, signum, frame) -> None:
        if self.received is None:
            self.received = signum
            watchdog = threading.Timer(TEARDOWN_S, self._cut_short)
            watchdog.daemon = True
            watchdog.start()
            faulthandler.dump_traceback_later(LAST_RESORT_S, exit=True)

    def status(self) -> int:
        """The exit status after the signal received (128 + its number if unlisted)."""
        return SIGNAL_EXIT_STATUS.get(self.received, 128 + int(self.received))

    def _cut_short(self) -> None:
        """The teardown overran :data:`TEARDOWN_S`: say so, show where it is, exit."""
        status = self.status()
        # straight to fd 2: the logger may be what is stuck
        os.write(2, (f"[FATAL] [{self.name}]: teardown did not finish {TEARDOWN_S:g} s after "
                     f"{signal.Signals(self.received).name}; exiting with status {status}. "
                     f"Where each thread was:\n").encode())
        faulthandler.dump_traceback(all_threads=True)
        os._exit(status)

    def restore(self) -> None:
        """The previous handlers back. The bound on the end, once a signal started it,
        stays until the process exits: the interpreter's own finalization (non-daemon
        threads, atexit, rclpy's context) is part of the teardown."""
        for sig, old in self._saved.items():
            try:
                signal.signal(sig, old)
            except (ValueError, TypeError):
                pass


def run_node(make_node: Callable[[], Node], name: str, args=None) -> int:
    """Init rclpy, build the node, spin it on a SingleThreadedExecutor until a signal or an
    external shutdown, then clean up. Returns the process exit status (module docstring):
    1 when the node refuses its parameters or config (:class:`ConfigError`, which every
    node's own error type is, or an rclpy parameter exception) or rcl its arguments (a
    ``--params-file`` that is missing or lacks ``ros__parameters``; the reason is logged as
    fatal, without a traceback), 130 / 143 after SIGINT / SIGTERM, else 0."""
    signals = _Signals(name)
    try:
        rclpy.init(args=args)
    except Exception as e:  # noqa: BLE001 - rcl refuses its arguments (a --params-file)
        signals.restore()
        get_logger(name).fatal(f"invalid arguments: {_rcl_reason(e, args)}")
        return 1
    except BaseException:
        signals.restore()
        raise
    node = None
    try:
        try:
            node = make_node()
        except (ConfigError, rclpy.exceptions.ParameterException) as e:
            get_logger(name).fatal(f"invalid parameters: {e}")
            return 1
        except (KeyboardInterrupt, ExternalShutdownException):
            return SIGNAL_EXIT_STATUS.get(signals.received, 130)
        except Exception:
            if rclpy.ok() and signals.received is None:
                raise
            return SIGNAL_EXIT_STATUS.get(signals.received, 143)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            # until a signal, an external shutdown, or a lifecycle shutdown of a managed
            # node (its on_shutdown calls finished(): the change_state answer is sent in
            # the spin_once that ran it, then the process ends with 0)
            while executor.context.ok() and getattr(node, FINISHED, None) is None:
                executor.spin_once(timeout_sec=FINISHED_POLL_S)
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            if rclpy.ok() and signals.received is None:
                raise
            # a signal shut the context down under the executor: rcl may then report an
            # invalid context from the wait set or a callback; that is the requested end
        finally:
            try:
                executor.shutdown(timeout_sec=0.5)
            except Exception:  # noqa: BLE001 - the context is already gone (shutdown)
                if rclpy.ok() and signals.received is None:
                    raise
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - tearing down after a shutdown; nothing to save
                if rclpy.ok() and signals.received is None:
                    raise
        rclpy.try_shutdown()
        signals.restore()
    if signals.received is not None:
        return signals.status()
    return getattr(node, FINISHED, None) or 0


def _rcl_reason(e: Exception, args) -> str:
    """rcl's refusal as one readable line: the missing params file named, rcl's own
    source locations dropped."""
    argv = list(sys.argv if args is None else args)
    for i, a in enumerate(argv[:-1]):
        if a == "--params-file" and not os.path.isfile(argv[i + 1]):
            return f"--params-file {argv[i + 1]}: no such file"
    text = str(e).split(", at /")[0]
    return text.replace("failed to initialize rcl: ", "")
