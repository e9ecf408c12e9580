"""The lockstep executor (robust_traj_ros.ros.lockstep): its contract and its dependence on
rclpy private members. Every body runs in its own subprocess (tests/ros_harness.py).

* On this rclpy, every private member the lean pass relies on is there; if an update of
  rclpy removes or renames one, the first test fails and names it.
* An rclpy without one of them is refused at construction, naming it (no silent fallback).
* The lean pass runs the same callbacks in the same order as rclpy's own wait.
* A flight of the whole loop is the same bit for bit whatever the order of the executor's
  nodes (rclpy keeps them in a set, whose order differs from process to process).
"""

import pytest
from ros_harness import run_ros

pytestmark = pytest.mark.ros
pytest.importorskip('rclpy')


def body_missing():
    import rclpy
    from rclpy.context import Context

    from robust_traj_ros.ros.lockstep import LockstepExecutor, missing_internals
    ctx = Context()
    rclpy.init(context=ctx)
    ex = LockstepExecutor(context=ctx, lean=False)
    missing = missing_internals(ex)
    ex.shutdown()
    ctx.try_shutdown()
    return missing


def test_this_rclpy_has_what_the_lean_pass_relies_on():
    missing = run_ros('test_lockstep:body_missing', timeout=30)
    assert missing == [], (
        f'this rclpy lacks private members robust_traj_ros.ros.lockstep relies on: {missing}; '
        'adapt LockstepExecutor._lean_gen (see rclpy.executors.Executor.'
        '_wait_for_ready_callbacks) or run with lean=False')


def body_changed_rclpy():
    import rclpy
    import rclpy.executors
    from rclpy.context import Context

    from robust_traj_ros.ros import lockstep
    ctx = Context()
    rclpy.init(context=ctx)

    def refusal() -> str:
        try:
            lockstep.LockstepExecutor(context=ctx).shutdown()
        except lockstep.LockstepUnsupportedError as e:
            return str(e)
        return None

    out = {}
    # an rclpy whose executor lost _take_timer
    saved = rclpy.executors.Executor._take_timer
    del rclpy.executors.Executor._take_timer
    try:
        out['take_timer'] = refusal()
    finally:
        rclpy.executors.Executor._take_timer = saved
    # an rclpy whose C extension has no WaitSet
    real, lockstep._rclpy = lockstep._rclpy, object()
    try:
        out['waitset'] = refusal()
    finally:
        lockstep._rclpy = real
    ex = lockstep.LockstepExecutor(context=ctx)         # the real one still works
    out['drain_empty'] = ex.drain()
    ex.shutdown()
    ctx.try_shutdown()
    return out


def test_a_changed_rclpy_is_refused_naming_what_is_missing():
    r = run_ros('test_lockstep:body_changed_rclpy', timeout=30)
    assert r['take_timer'] is not None and 'executor methods: _take_timer' in r['take_timer']
    assert 'lean=False' in r['take_timer']
    assert r['waitset'] is not None and "'WaitSet'" in r['waitset']
    assert r['drain_empty'] == 0


def body_order(lean):
    """Two nodes; a one-shot timer starts a chain of guard conditions (ready in a known
    order) and a chain of messages (delivered by DDS); returns the callbacks in the order
    one drain ran them, and what the next drain found."""
    import time

    import rclpy
    from rclpy.context import Context
    from std_msgs.msg import Int32

    from robust_traj_ros.ros.lockstep import LockstepExecutor
    ctx = Context()
    rclpy.init(context=ctx)
    ex = LockstepExecutor(context=ctx, lean=lean)
    a = rclpy.create_node('a', context=ctx)
    b = rclpy.create_node('b', context=ctx)
    log, msgs = [], []
    pub_ping = a.create_publisher(Int32, '/ping', 10)
    pub_pong = b.create_publisher(Int32, '/pong', 10)

    def on_timer():
        log.append('a.timer')
        timer.cancel()
        gb1.trigger()
        ga.trigger()
        pub_ping.publish(Int32(data=1))

    def guard(name, *then):
        def cb():
            log.append(name)
            for g in then:
                g.trigger()
        return cb

    def on_ping(msg):
        msgs.append(f'b.ping{msg.data}')
        pub_pong.publish(Int32(data=10 * msg.data))

    def on_pong(msg):
        msgs.append(f'a.pong{msg.data}')
        if msg.data < 30:
            pub_ping.publish(Int32(data=msg.data // 10 + 1))

    timer = a.create_timer(0.01, on_timer)
    b.create_subscription(Int32, '/ping', on_ping, 10)
    a.create_subscription(Int32, '/pong', on_pong, 10)
    gb2 = b.create_guard_condition(guard('b.guard2'))
    ga2 = a.create_guard_condition(guard('a.guard2'))
    ga = a.create_guard_condition(guard('a.guard1', gb2))
    gb1 = b.create_guard_condition(guard('b.guard1', ga2))
    for n in (a, b):
        ex.add_node(n)
    order = [n.get_name() for n in ex.get_nodes()]    # (a set in rclpy: per process)
    time.sleep(0.05)                     # the timer is due
    runs = [ex.drain(), ex.drain()]
    for n in (a, b):
        n.destroy_node()
    ex.shutdown()
    ctx.try_shutdown()
    return {'log': log, 'msgs': msgs, 'runs': runs, 'order': order}


def test_lean_and_full_drains_run_the_same_callbacks_in_the_same_order():
    lean = run_ros('test_lockstep:body_order', {'lean': True}, timeout=30)
    full = run_ros('test_lockstep:body_order', {'lean': False}, timeout=30)
    # guard conditions: the executor's order (per node in the executor's order: timers,
    # subscriptions, guard conditions), one wait after another
    for r in (lean, full):
        first, second = r['order']
        want = ['a.timer', f'{first}.guard1', f'{second}.guard1', f'{first}.guard2',
                f'{second}.guard2']
        assert r['log'] == want, r
    # messages (their arrival is DDS's): every reply within the same drain
    for r in (lean, full):
        assert sorted(r['msgs']) == ['a.pong10', 'a.pong20', 'a.pong30', 'b.ping1', 'b.ping2',
                                     'b.ping3'], r
        assert r['runs'] == [len(r['log']) + len(r['msgs']), 0], r


def body_flight_in_node_orders(orders):
    """The same short flight of the whole loop, once per order of the executor's nodes
    (rclpy keeps them in a set: its order follows the nodes' addresses and differs from
    process to process); the logs' hashes per order."""
    import hashlib

    import numpy as np

    from robust_traj_ros.apps.bringup import Bringup
    from robust_traj_ros.ros import lockstep

    insertion: list = []
    real_add, real_get = lockstep.LockstepExecutor.add_node, lockstep.LockstepExecutor.get_nodes
    out = {}
    for order in orders:
        def add_node(self, node, _ins=insertion):
            if node not in _ins:        # (rclpy's node.executor setter adds it again)
                _ins.append(node)
            return real_add(self, node)

        def get_nodes(self, _ins=insertion, _order=order):
            present = set(real_get(self))
            nodes = [n for n in _ins if n in present]
            return nodes[::-1] if _order == 'reversed' else nodes
        lockstep.LockstepExecutor.add_node, lockstep.LockstepExecutor.get_nodes = \
            add_node, get_nodes
        try:
            with Bringup(case=3, true_parameters={'CD0': 0.0195},
                         planner_params={'nodes': 12}) as b:
                b.wait_for_plan()
                b.fly(until=1.5)
                log = b.log
                data = (np.asarray(log.x_true).tobytes() + np.asarray(log.u_applied).tobytes()
                        + repr(log.controls).encode() + repr(log.estimates).encode())
                out[order] = {'hash': hashlib.sha256(data).hexdigest(),
                              'periods': len(log.t), 'controls': len(log.controls),
                              'nodes': [n.get_name() for n in b.executor.get_nodes()]}
        finally:
            lockstep.LockstepExecutor.add_node, lockstep.LockstepExecutor.get_nodes = \
                real_add, real_get
            insertion.clear()
    return out


def test_a_flight_does_not_depend_on_the_order_of_the_executors_nodes():
    """Each period's chain (clock, state, timer, controls, estimate) is one pass after
    another, and no callback reads what another of its pass writes: so the flight is the
    same, bit for bit, with the nodes in their order of creation and in the reverse."""
    r = run_ros('test_lockstep:body_flight_in_node_orders',
                {'orders': ['created', 'reversed']}, timeout=120)
    a, b = r['created'], r['reversed']
    assert a['nodes'] == b['nodes'][::-1] and len(a['nodes']) == 5, r
    assert a['periods'] > 50 and a['controls'] > 50, r
    assert a['hash'] == b['hash'], r
