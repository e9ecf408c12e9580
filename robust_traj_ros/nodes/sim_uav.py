"""Simulated UAV node: the spec's model under the received controls, and the clock source.

``SimUavNode`` ('sim_uav') wraps :class:`robust_traj_ros.core.sim.vehicle.VehicleSim`
(fixed-step RK4 of eqs. (16)-(24) at the true drag coefficient, controls held and
saturated), or with ``vehicle: jsbsim`` the 6-DOF JSBSim aircraft ``aircraft``
(:class:`robust_traj_ros.jsbsim.vehicle.JSBSimVehicle`: the same controls through its
inner loops, the same state; ``true_cd0`` sets its CD0 scale; ``rate_hz`` is JSBSim's).
It publishes

* ``/clock`` (``rosgraph_msgs/Clock``): the simulated time. The node itself runs on
  wall time (``use_sim_time`` false: it *is* the clock; ``use_sim_time`` true is refused
  at start and when set live, with the same reason); every other node of a simulated
  flight uses ``use_sim_time: true``. Simulated time starts at ``initial_time`` (default
  1 s, not 0: a ROS clock reading 0 means "no /clock received yet"), one message per
  instant (strictly increasing: a wall tick too short for a physics step publishes nothing);
* ``uav/state`` (``nav_msgs/Odometry``) every ``1 / publish_rate_hz`` of simulated time
  (rounded to whole physics steps), with optional seeded Gaussian measurement noise,
  roll = -mu of the applied bank angle;

and subscribes the controls (``robust_traj/controls``, ``sensor_msgs/JointState``),
applied from the physics step after they arrive until the next ones (zero-order hold).

Before the first control arrives the vehicle flies from the problem's initial state with
a trim command (:func:`~robust_traj_ros.core.model.trim.trim_control`: the controls that
zero the rates of chi, gamma, V, i.e. steady level flight at the initial airspeed), so it
is in a sensible steady state whenever the controller takes over (``hold_until: none``,
the default). A launch-rail start holds the vehicle at its initial state (time runs, the
state does not change) so that the flight begins exactly at the plan's initial state:

* ``hold_until: control``: until the first control arrives;
* ``hold_until: reference_start``: until the time ``header.stamp`` of the reference (the
  plan's t = 0; the sim subscribes ``robust_traj/reference`` for it), then it flies with
  the latest control (the controller holds u(0) before the plan starts; the planner's
  ``start_delay`` gives it the time to receive the plan; once released it stays released:
  a later reference, e.g. of a restarted planner, does not hold it again). For separate
  processes, where the latencies are not known, and for the lockstep bringup, where the
  controller's first tick may come one period before the plan's start. No state is published while
  held in this mode: the controller already sends u(0), and an estimator fed a motionless
  vehicle together with flight controls would learn nonsense from the energy balance.

Two drive modes:

* standalone (``ros2 run`` / ``sim_uav_node``): a wall timer advances simulated time at
  ``speed_factor`` x real time (catching up in whole physics steps after a late tick;
  more than 0.25 s of wall time behind, it advances that much and drops the rest);
* lockstep (constructor ``lockstep=True``, used by :mod:`robust_traj_ros.apps.bringup`): no
  timer; the owner calls :meth:`SimUavNode.advance` and spins the executor in between,
  so a flight runs as fast as the CPU allows and is deterministic.

Parameters (the table :func:`parameters`; one ``true_<name>`` per uncertain parameter
of the model, lower case, with its physical range: :data:`TRUE_PARAMETER_RANGES`'s, else
that of the model constant, e.g. ``true_m`` and ``true_tmax`` in (0, 1e+09]):

* ``config_file`` (string, read-only; default ''): problem YAML file, a path or a shipped
  config's name ('' = the shipped uav_climb.yaml)
* ``true_cd0`` (double; default the nominal CD0; physical range (0, 0.2]): true CD0 of
  the simulated aircraft; may change in flight
* ``rate_hz`` (double, read-only; default 500; [10, 100000]): physics (RK4) rate [Hz]
* ``publish_rate_hz`` (double, read-only; default 50; [0.1, 100000]): state publication
  rate [Hz of simulated time], <= rate_hz
* ``speed_factor`` (double; default 1; [0.01, 1000]): standalone mode: simulated seconds
  per wall second
* ``noise_std`` (double[], read-only; default [0]; 1 or 6 finite values >= 0):
  measurement noise std per state ['x', 'y', 'h', 'chi', 'gamma', 'V'] (SI units), or
  one value for all; [0.0] = noise-free
* ``seed`` (integer, read-only; default 0; [0, 4294967295]): seed of the measurement
  noise
* ``initial_time`` (double, read-only; default 1; [1e-09, 1e+09]): simulated time at
  start [s] (> 0)
* ``hold_until`` (string, read-only; default 'none'; none | control | reference_start):
  launch-rail hold of the initial state
* ``initial_state`` (double[], read-only; default the problem's initial values; 6 finite
  values within the states' bounds): initial state ['x', 'y', 'h', 'chi', 'gamma', 'V']
  (SI units, radians)
* ``vehicle`` (string, read-only; default 'point_mass'; point_mass | jsbsim): what
  flies: the point mass or a 6-DOF JSBSim aircraft
* ``aircraft`` (string, read-only; default 'rtr_uav'): vehicle jsbsim: the aircraft (the
  package's own or one of the jsbsim wheel's, by name)
* ``state_qos`` (string, read-only; default 'reliable'; reliable | sensor_data): QoS
  profile of the published state: reliable (the simulated loop) or sensor_data (best
  effort, depth 5: a radio link); the same value for every node of a loop

``initial_state`` is refused at start (naming the state and its bounds) unless every value
lies within the problem's state bounds, and when no trim command exists at it (e.g. V = 0,
where the model is singular).

If the integration fails (non-finite state, stall V <= 0.1 m/s, ground contact h <= 0) the
node logs the reason once and stops publishing the state; ``/clock`` keeps running.
"""

from __future__ import annotations

import math
import time
from typing import Optional

import numpy as np
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

import robust_traj_ros.jsbsim  # noqa: F401  (registers the jsbsim vehicle)
from robust_traj_ros.core.checks import MAX_SEED, ConfigError
from robust_traj_ros.core.model.trim import trim_control
from robust_traj_ros.core.model.uav import CONSTANT_NAMES
from robust_traj_ros.core.problem import Problem, constant_range, load_problem
from robust_traj_ros.core.sim.vehicles import vehicle_factory
from robust_traj_ros.jsbsim.fdm import OWN_AIRCRAFT
from robust_traj_ros.nodes.runner import run_node
from robust_traj_ros.ros import conversions, topics
from robust_traj_ros.ros.conversions import MessageError
from robust_traj_ros.ros.params import (
    CONFIG_FILE,
    Param,
    declare_config_file,
    declare_parameters,
    state_qos_param,
)

#: Physical range of the true value of an uncertain parameter, by model name (the lower
#: end excluded): a drag coefficient is > 0, and above 0.2 it is no aircraft of this kind.
#: Another model constant keeps its range (:func:`~robust_traj_ros.core.problem.constant_range`:
#: m, Tmax, ... in (0, 1e9], k in [0, 1e9]).
TRUE_PARAMETER_RANGES = {"CD0": (0.0, 0.2)}
_LOG_THROTTLE_S = 5.0
HOLD_MODES = ("none", "control", "reference_start")
VEHICLES = ("point_mass", "jsbsim")
#: why ``use_sim_time`` true is refused, at start and live
SIM_TIME_REFUSED = ("use_sim_time: the simulator is the clock source; it must run with "
                    "use_sim_time false")


class SimConfigError(ConfigError):
    """Invalid simulator parameters at start-up."""


def true_parameter_name(name: str) -> str:
    """The ROS parameter of the true value of the model parameter ``name``: ``true_cd0``."""
    return f"true_{name.lower()}"


def true_parameter_range(name: str) -> tuple[Optional[tuple[float, float]], bool]:
    """The physical range of the true value of the model parameter ``name`` and whether its
    lower end is excluded (:data:`TRUE_PARAMETER_RANGES`, else the model constant's; None:
    any finite value)."""
    if name in TRUE_PARAMETER_RANGES:
        return TRUE_PARAMETER_RANGES[name], True
    if name in CONSTANT_NAMES:
        lo, hi, open_low = constant_range(name)
        return (lo, hi), open_low
    return None, False


def parameters(problem: Problem) -> tuple[Param, ...]:
    """The simulator's parameter table (see :mod:`robust_traj_ros.ros.params`)."""
    m = problem.model
    true = tuple(
        Param(true_parameter_name(q.name), float(q.nominal),
              f"true {q.name} of the simulated aircraft; may change in flight",
              range=rng, open_low=open_low, range_label="physical range",
              doc_default=f"the nominal {q.name}")
        for q in m.parameters for rng, open_low in [true_parameter_range(q.name)])

    def noise_ok(v) -> Optional[str]:
        noise = [float(x) for x in v]
        if any((not math.isfinite(x)) or x < 0 for x in noise):
            return f"values must be finite and >= 0, got {noise}"
        if len(noise) not in (1, m.nx):
            return f"expected 1 or {m.nx} values, got {len(noise)}"
        return None

    def x0_ok(v) -> Optional[str]:
        x0 = [float(x) for x in v]
        if len(x0) != m.nx or not all(math.isfinite(x) for x in x0):
            return f"expected {m.nx} finite values {m.state_names}, got {x0}"
        for s, x in zip(m.states, x0):
            if not s.lower <= x <= s.upper:
                return (f"{s.name} = {x:g} {s.unit} is outside the state's bounds "
                        f"[{s.lower:g}, {s.upper:g}] {s.unit} of the problem")
        return None

    x0_default = [float(s.initial if s.initial is not None else min(max(0.0, s.lower), s.upper))
                  for s in m.states]
    return (CONFIG_FILE,) + true + (
        Param("rate_hz", 500.0, "physics (RK4) rate [Hz]", range=(10.0, 100000.0),
              read_only=True),
        Param("publish_rate_hz", 50.0, "state publication rate [Hz of simulated time], "
              "<= rate_hz", range=(0.1, 100000.0), read_only=True),
        Param("speed_factor", 1.0, "standalone mode: simulated seconds per wall second",
              range=(0.01, 1000.0)),
        Param("noise_std", [0.0], f"measurement noise std per state {m.state_names} (SI "
              "units), or one value for all; [0.0] = noise-free", check=noise_ok,
              constraint=f"1 or {m.nx} finite values >= 0", read_only=True),
        Param("seed", 0, "seed of the measurement noise", range=(0, MAX_SEED), read_only=True),
        Param("initial_time", 1.0, "simulated time at start [s] (> 0)", range=(1e-9, 1e9),
              read_only=True),
        Param("hold_until", "none", "launch-rail hold of the initial state", choices=HOLD_MODES,
              read_only=True),
        Param("initial_state", x0_default, f"initial state {m.state_names} (SI units, "
              "radians)", check=x0_ok,
              constraint=f"{m.nx} finite values within the states' bounds", read_only=True,
              doc_default="the problem's initial values"),
        Param("vehicle", "point_mass", "what flies: the point mass or a 6-DOF JSBSim "
              "aircraft", choices=VEHICLES, read_only=True),
        Param("aircraft", OWN_AIRCRAFT, "vehicle jsbsim: the aircraft (the package's own or "
              "one of the jsbsim wheel's, by name)", read_only=True),
        state_qos_param("published"),
    )


def _rates_ok(values: dict) -> Optional[str]:
    if values["publish_rate_hz"] > values["rate_hz"]:
        return (f"publish_rate_hz ({values['publish_rate_hz']}) must be <= rate_hz "
                f"({values['rate_hz']})")
    return None


def _trim(model, x0, p_true) -> np.ndarray:
    """The trim command at ``x0`` (:func:`trim_control`); ConfigError naming
    ``initial_state`` if there is none (e.g. at V = 0, where the model is singular)."""
    try:
        u = trim_control(model, x0, p_true)
    except Exception as e:  # noqa: BLE001 - scipy's and CasADi's errors, reported by name
        raise ConfigError(f"initial_state: no trim control at {list(map(float, x0))} "
                          f"{model.state_names}: {e}") from e
    if not np.all(np.isfinite(u)):
        raise ConfigError(f"initial_state: no finite trim control at "
                          f"{list(map(float, x0))} {model.state_names}")
    return u


class SimUavNode(Node):
    """Simulated UAV (see module docstring). ``problem``: the parsed problem (a bringup that
    composes nodes parses it once); None: load ``config_file``."""

    def __init__(self, lockstep: bool = False, problem: Optional[Problem] = None, **kwargs):
        super().__init__("sim_uav", **kwargs)
        try:
            self._setup(lockstep, problem)
        except ValueError as e:          # ConfigError, VehicleError
            self.destroy_node()
            raise SimConfigError(f"sim_uav: invalid configuration: {e}") from e

    def _setup(self, lockstep: bool, problem: Optional[Problem]) -> None:
        if self.get_parameter("use_sim_time").value:
            raise SimConfigError(SIM_TIME_REFUSED)
        # registered after rclpy's TimeSource, so called before it: a refused use_sim_time
        # never reaches the clock
        self.add_on_set_parameters_callback(self._refuse_sim_time)
        self.lockstep = bool(lockstep)
        cfg = declare_config_file(self)
        self.problem = problem if problem is not None else load_problem(cfg or None)
        m = self.model = self.problem.model
        g, _ = declare_parameters(self, parameters(self.problem), _rates_ok)
        self._true_names = {true_parameter_name(n): i for i, n in enumerate(m.parameter_names)}
        rate, pub_rate = float(g["rate_hz"]), float(g["publish_rate_hz"])
        self.dt = 1.0 / rate
        self.publish_every = max(1, int(round(rate / pub_rate)))   # physics steps
        noise = [float(v) for v in g["noise_std"]]
        noise_std = None if not any(noise) else (noise * m.nx if len(noise) == 1 else noise)
        x0 = [float(v) for v in g["initial_state"]]
        p_true = np.array([float(g[n]) for n in self._true_names])
        self.vehicle_kind = str(g["vehicle"])
        options = {"aircraft": str(g["aircraft"])} if self.vehicle_kind == "jsbsim" else {}
        make = vehicle_factory(self.vehicle_kind, options)
        self.vehicle = make(m, p_true, x0, self.dt, noise_std=noise_std,
                            seed=int(g["seed"]), t0=float(g["initial_time"]))
        self.hold_until = str(g["hold_until"])
        self.release_time: Optional[float] = None   # hold_until reference_start
        self.trim = _trim(m, self.vehicle.x0, p_true)
        self.u_cmd = self.trim.copy()
        self.controls_received = 0
        self.rejected_controls = 0
        self.states_published = 0
        self._failure_logged = False

        self.add_post_set_parameters_callback(self._apply_parameters)
        self._clock_pub = self.create_publisher(Clock, topics.CLOCK_TOPIC, topics.CLOCK_QOS)
        self._state_pub = self.create_publisher(Odometry, topics.STATE_TOPIC,
                                                topics.state_qos(g["state_qos"]))
        self.create_subscription(JointState, topics.CONTROLS_TOPIC, self._on_controls,
                                 topics.CONTROLS_QOS)
        if self.hold_until == "reference_start":
            self.create_subscription(JointTrajectory, topics.REFERENCE_TOPIC,
                                     self._on_reference, topics.REFERENCE_QOS, raw=True)
        truth = ", ".join(f"{n} = {v:.6g}" for n, v in zip(m.parameter_names, p_true))
        self.get_logger().info(
            f"sim UAV ({self.vehicle_kind}"
            + (f" {g['aircraft']}" if self.vehicle_kind == "jsbsim" else "")
            + f"): {truth}, physics {rate:g} Hz, state "
            f"{rate / self.publish_every:g} Hz, trim {np.round(self.trim, 5).tolist()}, "
            + ("lockstep" if self.lockstep else f"speed x{float(g['speed_factor']):g}"))
        # initial clock and state
        self._publish_clock()
        self._publish_state()
        self._wall_timer = None
        if not self.lockstep:
            self._start_wall_timer(float(g["speed_factor"]))

    def _start_wall_timer(self, speed: float) -> None:
        """The standalone mode's wall timer: one state period of simulated time per tick at
        ``speed`` (within [2, 50] ms of wall time), from the current time on."""
        if self._wall_timer is not None:
            self.destroy_timer(self._wall_timer)
        self._anchor()
        period = min(max(self.publish_every * self.dt / speed, 0.002), 0.05)
        self._wall_timer = self.create_timer(period, self._on_wall_timer)

    # ------------------------------------------------------------ parameters
    def _refuse_sim_time(self, params) -> SetParametersResult:
        if any(p.name == "use_sim_time" and p.value is True for p in params):
            self.get_logger().warning(f"parameter change refused: {SIM_TIME_REFUSED}")
            return SetParametersResult(successful=False, reason=SIM_TIME_REFUSED)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params) -> None:
        for p in params:
            i = self._true_names.get(p.name)
            if i is not None:
                self.vehicle.p_true[i] = float(p.value)
                self.get_logger().info(f"true {self.model.parameter_names[i]} set to "
                                       f"{float(p.value):.6g}")
            elif p.name == "speed_factor" and not self.lockstep:
                self._start_wall_timer(float(p.value))   # (its period follows the speed)

    # ------------------------------------------------------------------ I/O
    @property
    def t(self) -> float:
        return self.vehicle.t

    def _on_controls(self, msg: JointState) -> None:
        try:
            _, u = conversions.joint_state_to_controls(msg, self.model.control_names)
        except MessageError as e:
            self.rejected_controls += 1
            self.get_logger().warning(f"controls rejected ({self.rejected_controls} so far): {e}",
                                      throttle_duration_sec=_LOG_THROTTLE_S)
            return
        self.u_cmd = u
        self.controls_received += 1

    def _on_reference(self, data: bytes) -> None:
        # (serialized: only the header is read, a large plan costs nothing here)
        try:
            t0 = conversions.stamp_of_serialized(data)
        except MessageError as e:
            self.get_logger().warning(f"reference stamp rejected: {e}")
            return
        if self.release_time is not None and not self.held():
            return    # off the rail for good: a later plan's start does not hold it again
        if self.release_time is None:
            self.get_logger().info(f"holding the initial state until the plan starts at "
                                   f"t = {t0:.3f} s (now {self.vehicle.t:.3f} s)")
        self.release_time = t0

    def held(self) -> bool:
        """Is the vehicle still on the launch rail (see ``hold_until``)?"""
        if self.hold_until == "control":
            return self.controls_received == 0
        if self.hold_until == "reference_start":
            return self.release_time is None or self.vehicle.t < self.release_time - 1e-9
        return False

    def _publish_clock(self) -> None:
        msg = Clock()
        msg.clock = conversions.to_time_msg(self.vehicle.t)
        self._clock_pub.publish(msg)

    def _publish_state(self) -> None:
        v = self.vehicle
        if self.hold_until == "reference_start" and self.held():
            return
        if not v.ok:
            if not self._failure_logged:
                self._failure_logged = True
                self.get_logger().error(f"simulation stopped: {v.failure}; no more state "
                                        "messages")
            return
        ua = v.u_applied if np.all(np.isfinite(v.u_applied)) else self.u_cmd
        mu = float(ua[self.model.control_names.index("mu")]) \
            if "mu" in self.model.control_names else None
        self._state_pub.publish(conversions.state_to_odometry(v.t, v.measure(), mu=mu))
        self.states_published += 1

    # ---------------------------------------------------------------- drive
    def advance(self, duration: float) -> float:
        """Advance simulated time by ``duration`` (whole physics steps); publish the state at
        every publication instant passed and the clock at the end (once: not again when the
        end is a publication instant). A duration that rounds to no step publishes nothing
        (the clock has not moved: one /clock message per instant). Returns the new time."""
        v = self.vehicle
        n = v.steps_for(duration)
        if n == 0:
            return v.t
        clock_at = None
        while n > 0:
            to_pub = self.publish_every - (v.steps % self.publish_every)
            k = min(n, to_pub)
            if self.hold_until == "reference_start" and self.release_time is not None \
                    and v.t < self.release_time - 1e-9:
                k = max(1, min(k, v.steps_for(self.release_time - v.t)))  # release on time
            if self.held():
                v.hold(self.u_cmd, k * v.dt)    # on the rail: time runs, the state does not
            else:
                v.step(self.u_cmd, k * v.dt)
            n -= k
            if v.steps % self.publish_every == 0:
                self._publish_clock()
                self._publish_state()
                clock_at = v.t
        if clock_at != v.t:
            self._publish_clock()
        return v.t

    def _anchor(self) -> None:
        self._wall0 = time.monotonic()
        self._sim0 = self.vehicle.t

    def _on_wall_timer(self) -> None:
        speed = float(self.get_parameter("speed_factor").value)
        target = self._sim0 + (time.monotonic() - self._wall0) * speed
        lag = target - self.vehicle.t
        if lag <= 0:
            return
        max_step = 0.25 * speed           # never more than 0.25 wall-s worth in one tick
        if lag > max_step:                # too far behind (CPU starved): slip, don't spiral
            self.advance(max_step)
            self._anchor()                # real time again from here, not max_step ahead
            return
        self.advance(lag)


def main(args=None) -> int:
    """Entry point ``sim_uav_node``; takes ``--ros-args`` (-p, --params-file)."""
    return run_node(SimUavNode, "sim_uav", args=args)


if __name__ == "__main__":
    raise SystemExit(main())
