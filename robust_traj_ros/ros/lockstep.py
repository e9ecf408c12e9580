"""Lockstep execution of a ROS graph on simulated time: run every ready callback, then stop.

:class:`LockstepExecutor` is a :class:`~rclpy.executors.SingleThreadedExecutor` with one
contract on top: :meth:`~LockstepExecutor.drain` runs every callback that is ready, and
every callback those make ready, until none is left, and never waits. A lockstep owner
(:class:`robust_traj_ros.apps.bringup.Bringup`) advances simulated time, drains, and
repeats: each control period then runs the same chain of callbacks in the same order,
whatever the CPU load.

Why a subclass. rclpy's executor yields the entities of one wait and then, with a zero
timeout, raises TimeoutException even if it yielded work, and every wait includes every
entity of every node (each node's six parameter services, the QoS event handlers of every
publisher and subscription), which costs more than the callbacks of a control period.
The *lean pass* waits on subscriptions, timers and guard conditions only, the entities
the lockstep chain consists of, and builds the handlers with the executor's own
``_make_handler``; a full wait then confirms that nothing at all is left, so services and
events are served too. The lean pass uses rclpy private members (:data:`REQUIRED`); an
rclpy without them is refused at construction with :class:`LockstepUnsupportedError`
naming what is missing (``lean=False`` runs on rclpy's public wait alone, several times
slower per drain), and ``tests/test_lockstep.py`` fails with the same message.

Order. rclpy keeps an executor's nodes in a set, so "the executor's order" of nodes
follows their addresses and differs from one process to the next. A lockstep flight does
not depend on it: each period's chain is a sequence of passes, and no callback reads what
another callback of its own pass writes (``tests/test_lockstep.py`` flies the whole loop
with the nodes in their order of creation and in the reverse, and gets the same flight bit
for bit).
"""

from __future__ import annotations

import inspect

from rclpy.exceptions import InvalidHandle
from rclpy.executors import ShutdownException, SingleThreadedExecutor, TimeoutException
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

__all__ = ["LockstepExecutor", "LockstepUnsupportedError", "missing_internals", "REQUIRED"]

#: The rclpy private members the lean pass relies on (as of rclpy 7.1, Jazzy).
REQUIRED = {
    "executor methods": ("_make_handler", "_take_timer", "_take_subscription",
                         "_take_guard_condition", "can_execute"),
    "executor attributes": ("_tasks", "_tasks_lock", "_guard", "_sigint_gc", "_context",
                            "_is_shutdown"),
    "WaitSet methods": ("clear_entities", "add_subscription", "add_timer",
                        "add_guard_condition", "wait", "get_ready_entities"),
    "GuardCondition attributes": ("_executor_triggered",),
}
#: ``_make_handler``'s parameters after ``self``
_MAKE_HANDLER_PARAMETERS = ("entity", "node", "take_from_wait_list")


class LockstepUnsupportedError(RuntimeError):
    """This rclpy lacks private members the lean pass relies on."""


def _rclpy_version() -> str:
    try:
        from importlib.metadata import version  # noqa: PLC0415 (only for this message)
        return version("ros-rclpy")
    except Exception:  # noqa: BLE001 - the version is only part of a message
        return "(unknown version)"


def missing_internals(executor: SingleThreadedExecutor) -> list[str]:
    """The members of :data:`REQUIRED` this rclpy lacks (``"group: member"``), checked on
    ``executor`` (a live one: some are instance attributes) and a guard condition of its
    context; empty if the lean pass can run."""
    missing = [f"executor methods: {n}" for n in REQUIRED["executor methods"]
               if not callable(getattr(executor, n, None))]
    missing += [f"executor attributes: {n}" for n in REQUIRED["executor attributes"]
                if not hasattr(executor, n)]
    make = getattr(executor, "_make_handler", None)
    if callable(make):
        names = tuple(inspect.signature(make).parameters)
        if names != _MAKE_HANDLER_PARAMETERS:
            missing.append(f"executor methods: _make_handler{_MAKE_HANDLER_PARAMETERS} "
                           f"(found {names})")
    ws = getattr(_rclpy, "WaitSet", None)
    if ws is None:
        missing.append("WaitSet")
    else:
        missing += [f"WaitSet methods: {n}" for n in REQUIRED["WaitSet methods"]
                    if not hasattr(ws, n)]
    context = getattr(executor, "_context", None)
    if context is not None:
        gc = GuardCondition(None, None, context=context)
        try:
            missing += [f"GuardCondition attributes: {n}"
                        for n in REQUIRED["GuardCondition attributes"] if not hasattr(gc, n)]
        finally:
            gc.destroy()
    return missing


class LockstepExecutor(SingleThreadedExecutor):
    """A :class:`~rclpy.executors.SingleThreadedExecutor` whose :meth:`drain` runs the
    ready callbacks to exhaustion (see the module docstring).

    ``lean=True`` (default): :meth:`drain` uses the lean pass; an rclpy without its private
    members raises :class:`LockstepUnsupportedError`. ``lean=False``: rclpy's public wait
    only (the same callbacks in the same order, slower).
    """

    def __init__(self, *args, lean: bool = True, **kwargs):
        super().__init__(*args, **kwargs)
        self.lean = bool(lean)
        if self.lean:
            missing = missing_internals(self)
            if missing:
                self.shutdown()
                raise LockstepUnsupportedError(
                    f"rclpy {_rclpy_version()} lacks private members the lockstep executor's "
                    f"lean pass relies on: {missing}. Update robust_traj_ros.ros.lockstep for "
                    "this rclpy, or create the executor with lean=False (rclpy's public "
                    "wait only, several times slower per drain).")

    # ------------------------------------------------------------ contract
    def drain(self, max_callbacks: int = 100000, confirm: bool = True) -> int:
        """Execute ready callbacks until none is left; return how many ran. Never waits.

        A pass that ran anything is followed by another (callbacks made ready by that
        work: a timer made due by a /clock message, a message published by a callback),
        until one finds nothing. With ``lean``, the passes wait on subscriptions, timers
        and guard conditions only; when such a pass finds nothing, a full wait confirms
        that nothing at all is left, so services and events are served in every drain (in
        its last pass instead of its first). ``confirm=False`` leaves that full wait out:
        services and events then wait for the next drain that confirms. An exception
        raised by a callback propagates.
        """
        n = 0
        ran_in_pass = 0
        full = not self.lean
        while n < max_callbacks:
            if not full:
                passed = self._lean_pass()
                if passed is not None:
                    ran = 0
                    try:
                        for handler in passed:
                            _run(handler)
                            n += 1
                            ran += 1
                            if n >= max_callbacks:
                                break
                    except ShutdownException:
                        break
                    if ran == 0:
                        if not confirm:
                            break
                        full = True            # confirm with a wait on everything
                    continue
                full = True                    # not applicable now (tasks in progress)
            try:
                handler, _, _ = self.wait_for_ready_callbacks(timeout_sec=0.0)
            except TimeoutException:
                if ran_in_pass == 0:
                    break
                ran_in_pass = 0
                full = not self.lean
                continue
            except ShutdownException:
                break
            _run(handler)
            n += 1
            ran_in_pass += 1
        return n

    def wait_and_drain(self, timeout_sec: float) -> int:
        """Block until something is ready (at most ``timeout_sec``), run it, then
        :meth:`drain`; for waiting on wall time (a solve on another thread)."""
        self.spin_once(timeout_sec=timeout_sec)
        return self.drain()

    # ----------------------------------------------------------- lean pass
    def _lean_pass(self):
        """A generator of the handlers ready now, or None while coroutine tasks are in
        progress (the full path resumes them)."""
        if self._is_shutdown:
            return None
        with self._tasks_lock:
            if self._tasks:
                # forget the finished tasks (as rclpy's wait does)
                self._tasks = [t for t in self._tasks if not (t[0].done() or t[0].cancelled())]
                if self._tasks:
                    return None
        return self._lean_gen()

    def _lean_gen(self):
        """One zero-timeout wait restricted to subscriptions, timers and guard conditions:
        the same handlers in the same order as rclpy's wait (per node in the executor's
        order: timers, subscriptions, guard conditions), made by ``_make_handler``."""
        nodes = self.get_nodes()
        can = self.can_execute
        subs, timers, guards = [], [], []
        for node in nodes:
            subs.extend(filter(can, node.subscriptions))
            timers.extend(filter(can, node.timers))
            for gc in filter(can, node.guards):
                if gc._executor_triggered:      # triggered but not handled: re-trigger
                    gc.trigger()
                guards.append(gc)
        guards.append(self._guard)
        guards.append(self._sigint_gc)
        entered = []
        try:
            sub_h, tmr_h, gc_h = [], [], []
            for ents, handles in ((subs, sub_h), (timers, tmr_h), (guards, gc_h)):
                for ent in ents:
                    h = ent.handle
                    try:
                        h.__enter__()
                    except InvalidHandle:
                        continue
                    entered.append(h)
                    handles.append(h)
            ctx = self._context.handle
            ctx.__enter__()
            entered.append(ctx)
            ws = _rclpy.WaitSet(len(sub_h), len(gc_h), len(tmr_h), 0, 0, 0, ctx)
            ws.clear_entities()
            for h in sub_h:
                ws.add_subscription(h)
            for h in tmr_h:
                ws.add_timer(h)
            for h in gc_h:
                ws.add_guard_condition(h)
            ws.wait(0)
            if self._is_shutdown:
                raise ShutdownException()
            subs_ready = ws.get_ready_entities("subscription")
            guards_ready = ws.get_ready_entities("guard_condition")
            timers_ready = ws.get_ready_entities("timer")
            for gc in guards:
                if gc.handle.pointer in guards_ready:
                    gc._executor_triggered = True
        finally:
            for h in reversed(entered):
                h.__exit__(None, None, None)
        for node in nodes:
            for tmr in node.timers:
                if tmr.handle.pointer in timers_ready and tmr.handle.is_timer_ready() \
                        and tmr.callback_group.can_execute(tmr):
                    yield self._make_handler(tmr, node, self._take_timer)
            for sub in node.subscriptions:
                if sub.handle.pointer in subs_ready and sub.callback_group.can_execute(sub):
                    yield self._make_handler(sub, node, self._take_subscription)
            for gc in node.guards:
                if gc._executor_triggered and gc.callback_group.can_execute(gc):
                    yield self._make_handler(gc, node, self._take_guard_condition)


def _run(handler) -> None:
    handler()
    exc = handler.exception()
    if exc is not None:
        raise exc
