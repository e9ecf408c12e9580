"""A 6-DOF JSBSim aircraft as independent truth for the point-mass plans (no ROS).

* :mod:`.fdm` finds an aircraft (the package's own ``aircraft/`` first, then the jsbsim
  wheel's), opens a JSBSim instance and reads the point-mass quantities from it (effective
  lift coefficient, bank of the lift vector, the manoeuvre-frame state);
* :mod:`.trim` trims any aircraft at a speed, flight-path angle and bank, or at a state
  with given point-mass controls in effect;
* :mod:`.inner_loops` turns the point-mass controls (C_L, mu, delta_T) into surface and
  throttle commands (INDI on the surfaces, a thrust loop on the throttle);
* :mod:`.vehicle` is :class:`~.vehicle.JSBSimVehicle`, a drop-in for
  :class:`robust_traj_ros.core.sim.vehicle.VehicleSim`;
* :mod:`.flight` flies a plan on it with the sampled tracking controller and tabulates
  the deviations (against the plan, the aircraft's nominal flight, the point-mass
  prediction);
* :mod:`.fit` fits the point-mass constants (CD0, k, Tmax, C_L range) to any aircraft and
  writes a problem file.

Importing this package registers the vehicle ``jsbsim`` (option ``aircraft``, default
``rtr_uav``) with :func:`robust_traj_ros.core.sim.vehicles.register_vehicle`, so the
flown loop, the simulator node, ``robust-traj fly/stress/sitl`` and campaigns select it
by name. The ``jsbsim`` package is imported when an aircraft is opened, not at import.
See docs/jsbsim.md.
"""

from robust_traj_ros.core.sim.vehicles import VehicleKind, register_vehicle
from robust_traj_ros.jsbsim.fdm import OWN_AIRCRAFT, JSBSimError, aircraft_dir
from robust_traj_ros.jsbsim.vehicle import CD0_BASE, JSBSimVehicle

VEHICLE = "jsbsim"


def check_options(options: dict) -> None:
    """The ``aircraft`` option names an aircraft that can be opened and whose CD0 can be
    set (a known ``aero/cd0-scale``; ValueError naming the option if not)."""
    name = options["aircraft"]
    try:
        aircraft_dir(name)
    except JSBSimError as e:
        raise ValueError(str(e)) from e
    if name not in CD0_BASE:
        raise ValueError(f"aircraft: {name!r} has no CD0 scale this vehicle knows (an "
                         f"aero/cd0-scale property and the CD0 it scales), so it cannot fly "
                         f"a given CD0; aircraft that can: {sorted(CD0_BASE)}")


register_vehicle(VehicleKind(VEHICLE, JSBSimVehicle, options=(("aircraft", OWN_AIRCRAFT),),
                             check=check_options,
                             description="a 6-DOF JSBSim aircraft with its inner loops"))

__all__ = ["VEHICLE", "JSBSimVehicle", "check_options"]
