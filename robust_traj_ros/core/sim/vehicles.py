"""The vehicle registry: vehicles selectable by name.

A name in a node parameter (``sim_uav``'s ``vehicle``), a command-line option
(``--vehicle``) or a campaign spec (``loop.vehicle``) selects a registered vehicle:
``point_mass`` is :class:`~robust_traj_ros.core.sim.vehicle.VehicleSim`; a package above
the core registers its own (``robust_traj_ros.jsbsim`` registers ``jsbsim`` when it is
imported), the core imports none of them. A registered vehicle is a factory, the options
it takes and a check of their values (:class:`VehicleKind`); :func:`vehicle_factory`
binds checked options, errors name the field.

Apart from the flown loop (:mod:`robust_traj_ros.core.evaluation.flight`, which takes
any factory) so that what only selects a vehicle (the simulator node, ``fly``'s option
check) does not import the controller and the estimator with it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, Optional

from robust_traj_ros.core.checks import ConfigError
from robust_traj_ros.core.sim.vehicle import VehicleSim

__all__ = ["VehicleFactory", "VehicleKind", "register_vehicle", "vehicle_names",
           "vehicle_kind", "vehicle_options", "vehicle_factory"]

#: what a vehicle factory is called with: ``factory(model, p_true, x0, dt,
#: noise_std=..., seed=..., t0=..., **options)``; the vehicle it returns has VehicleSim's
#: interface (``x``, ``t``, ``steps``, ``dt``, ``p_true``, ``u_applied``, ``failure``,
#: ``ok``, ``step(u, duration)``, ``hold(u, duration)``, ``measure()``, ``reset(x0)``,
#: ``steps_for(duration)``, ``saturate(u)``)
VehicleFactory = Callable[..., Any]


@dataclass(frozen=True)
class VehicleKind:
    """A registered vehicle: its factory, the options it takes ((name, default), ...) and
    an optional check of their values (raises ``ValueError`` whose message starts with the
    option's name, e.g. ``"aircraft: 'x' not found"``)."""

    name: str
    factory: VehicleFactory
    options: tuple = ()
    check: Optional[Callable[[dict], None]] = None
    description: str = ""


_VEHICLES: dict[str, VehicleKind] = {
    "point_mass": VehicleKind("point_mass", VehicleSim,
                              description="the planner's point mass (RK4 at the true "
                                          "parameter)")}


def register_vehicle(kind: VehicleKind) -> None:
    """Make ``kind`` selectable by its name (a second registration replaces the first)."""
    if not kind.name or not kind.name.replace("_", "").isalnum():
        raise ValueError(f"vehicle name: expected a plain identifier, got {kind.name!r}")
    _VEHICLES[kind.name] = kind


def vehicle_names() -> tuple[str, ...]:
    """The registered vehicles (``point_mass`` first)."""
    return tuple(_VEHICLES)


def vehicle_kind(name: str, prefix: str = "") -> VehicleKind:
    """The registered vehicle ``name``; else a :class:`ConfigError` naming the field
    ``<prefix>vehicle`` and the registered names."""
    kind = _VEHICLES.get(name)
    if kind is None:
        hint = (" (robust_traj_ros.jsbsim registers 'jsbsim' when it is imported)"
                if name == "jsbsim" else "")
        raise ConfigError(f"{prefix}vehicle: {name!r} is not a registered vehicle; "
                          f"registered {list(_VEHICLES)}{hint}")
    return kind


def vehicle_options(name: str, options: Optional[dict] = None, prefix: str = "") -> dict:
    """``options`` (None values: the default) completed with the vehicle's defaults and
    checked; errors are :class:`ConfigError` naming the field ``<prefix><option>``."""
    kind = vehicle_kind(name, prefix)
    allowed = dict(kind.options)
    given = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: the {name} vehicle takes no such option"
                          + (f" (it takes {sorted(allowed)})" if allowed else " (it takes "
                             "none)"))
    values = {**allowed, **given}
    if kind.check is not None:
        try:
            kind.check(values)
        except ValueError as e:
            raise ConfigError(f"{prefix}{e}") from e
    return values


def vehicle_factory(name: str = "point_mass", options: Optional[dict] = None,
                    prefix: str = "") -> VehicleFactory:
    """The factory of the registered vehicle ``name`` with its checked ``options`` bound
    (:func:`vehicle_options`): ``factory(model, p_true, x0, dt, noise_std=, seed=)``."""
    kind = vehicle_kind(name, prefix)
    values = vehicle_options(name, options, prefix)
    return functools.partial(kind.factory, **values) if values else kind.factory
