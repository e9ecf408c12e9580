"""One table per node, one way to declare it: descriptors, ranges, validation, docs.

Every node lists its parameters as a table of :class:`Param` (name, default, description,
type, range or choices, read-only) and declares them with :func:`declare_parameters`:

* each parameter gets a ``ParameterDescriptor`` with its type, description, read-only flag
  and range (``IntegerRange`` / ``FloatingPointRange``; choices go to
  ``additional_constraints``), so ``ros2 param describe`` shows what is allowed and rclpy
  enforces type, range and read-only itself;
* one on-set callback checks what a descriptor cannot express (choices, an open lower
  bound, finiteness, per-value checks such as array lengths, and the node's cross checks
  between parameters) for the overrides given at start (rclpy runs it while declaring)
  and for every live change (``SetParametersResult(successful=False, reason=...)``); every
  reason names the parameter and what is allowed;
* a value refused at start raises :class:`~robust_traj_ros.core.checks.ConfigError`
  naming the parameter and the allowed range.

The same table renders the parameter list of a node's docstring (:func:`doc_list`; the
tests compare the two) and is what a params YAML is generated from (:func:`yaml_defaults`).

A default may depend on the problem (the table is built by a function of the
:class:`~robust_traj_ros.core.problem.Problem`) or on parameters declared before it in the
table (a callable of the values so far, with ``doc_default`` saying what it is).
"""

from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping, Optional, Sequence

import yaml
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.exceptions import ParameterException

from robust_traj_ros.core.checks import ConfigError

__all__ = ["Param", "CONFIG_FILE", "AUTOSTART", "state_qos_param", "declare_config_file",
           "declare_parameters", "doc_list", "yaml_defaults", "params_file_text", "ParameterSet"]

_TYPE_NAMES = {
    ParameterType.PARAMETER_BOOL: "bool",
    ParameterType.PARAMETER_INTEGER: "integer",
    ParameterType.PARAMETER_DOUBLE: "double",
    ParameterType.PARAMETER_STRING: "string",
    ParameterType.PARAMETER_DOUBLE_ARRAY: "double[]",
    ParameterType.PARAMETER_INTEGER_ARRAY: "integer[]",
    ParameterType.PARAMETER_STRING_ARRAY: "string[]",
}


def _type_of(value) -> int:
    if isinstance(value, bool):
        return ParameterType.PARAMETER_BOOL
    if isinstance(value, int):
        return ParameterType.PARAMETER_INTEGER
    if isinstance(value, float):
        return ParameterType.PARAMETER_DOUBLE
    if isinstance(value, str):
        return ParameterType.PARAMETER_STRING
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
        return ParameterType.PARAMETER_STRING_ARRAY
    if isinstance(value, (list, tuple)) and value and all(
            isinstance(v, int) and not isinstance(v, bool) for v in value):
        return ParameterType.PARAMETER_INTEGER_ARRAY
    if isinstance(value, (list, tuple)):
        return ParameterType.PARAMETER_DOUBLE_ARRAY
    raise TypeError(f"no ROS parameter type for {value!r}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, str):
        return repr(v)
    return str(v).lower() if isinstance(v, bool) else str(v)


@dataclass(frozen=True)
class Param:
    """One parameter of a node's table.

    ``default``: the value, or a callable of the values declared before it in the table
    (``doc_default`` then says what it is). ``range``: closed interval (lo, hi) for an
    integer or double (``open_low``: lo itself is refused); ``range_label`` names it in
    reasons ("allowed range", "physical range"). ``choices``: the allowed strings.
    ``check``: value -> reason (without the name) or None, for what a range cannot say.
    ``constraint``: the text of ``additional_constraints`` for such a check.
    """

    name: str
    default: Any
    description: str
    range: Optional[tuple[float, float]] = None
    choices: Optional[tuple[str, ...]] = None
    read_only: bool = False
    open_low: bool = False
    range_label: str = "allowed range"
    check: Optional[Callable[[Any], Optional[str]]] = None
    constraint: Optional[str] = None
    doc_default: Optional[str] = None

    # ------------------------------------------------------------- derived
    def resolve_default(self, values: Mapping[str, Any]):
        d = self.default(values) if callable(self.default) else self.default
        return list(d) if isinstance(d, tuple) else d

    def ptype(self, default) -> int:
        return _type_of(default)

    def interval(self) -> str:
        lo, hi = self.range
        return f"{'(' if self.open_low else '['}{_fmt(lo)}, {_fmt(hi)}]"

    def allowed(self) -> str:
        """What is allowed, in words (for reasons and the docs)."""
        parts = []
        if self.range is not None:
            label = "in" if self.range_label == "allowed range" else self.range_label
            parts.append(f"{label} {self.interval()}")
        if self.choices is not None:
            parts.append("one of " + ", ".join(self.choices))
        if self.constraint:
            parts.append(self.constraint)
        return "; ".join(parts)

    def descriptor(self, default) -> ParameterDescriptor:
        t = self.ptype(default)
        d = ParameterDescriptor(type=t, description=self.description, read_only=self.read_only)
        if self.range is not None:
            lo, hi = self.range
            if t == ParameterType.PARAMETER_INTEGER:
                d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
            elif t == ParameterType.PARAMETER_DOUBLE:
                d.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                             to_value=float(hi), step=0.0)]
            else:
                raise TypeError(f"{self.name}: a range needs an integer or double parameter")
        constraints = []
        if self.open_low:
            constraints.append(f"{self.range_label} {self.interval()}")
        if self.choices is not None:
            constraints.append("one of " + ", ".join(self.choices))
        if self.constraint:
            constraints.append(self.constraint)
        d.additional_constraints = "; ".join(constraints)
        return d

    def problem(self, value) -> Optional[str]:
        """Why ``value`` is refused (naming the parameter and what is allowed), or None.

        Type, closed range and read-only are rclpy's (the descriptor); this adds choices,
        an open lower bound, finiteness of doubles and ``check``."""
        if self.choices is not None and value not in self.choices:
            return f"{self.name}: {value!r} is not one of {list(self.choices)}"
        if isinstance(value, float) and not math.isfinite(value):
            what = f"in the {self.range_label} {self.interval()}" if self.range else "finite"
            return f"{self.name}: {value} is not {what}"
        if self.open_low and isinstance(value, (int, float)) and value <= self.range[0]:
            # (the closed range is the descriptor's, checked by rclpy before this)
            return f"{self.name}: {value} is outside the {self.range_label} {self.interval()}"
        if self.check is not None:
            why = self.check(value)
            if why:
                return f"{self.name}: {why}"
        return None


#: ``config_file``, the first parameter of every node that reads the problem file.
CONFIG_FILE = Param("config_file", "", "problem YAML file, a path or a shipped config's name "
                    "('' = the shipped uav_climb.yaml)",
                    read_only=True)


#: ``autostart``, a parameter of the managed (lifecycle) nodes.
AUTOSTART = Param("autostart", False, "configure and activate at start, without a lifecycle "
                  "manager (ros2 lifecycle, a launch file or the bringup drive the "
                  "transitions otherwise)", read_only=True)

#: The choices of ``state_qos`` (:data:`robust_traj_ros.ros.topics.STATE_QOS_CHOICES`).
_STATE_QOS_CHOICES = ("reliable", "sensor_data")


def state_qos_param(role: str) -> Param:
    """``state_qos``, the QoS of the state topic a node ``role`` ('published' or
    'subscribed'): reliable for the deterministic simulated loop, sensor_data for a radio
    link (one value for the whole loop: a reliable subscriber gets nothing from a best-effort
    publisher)."""
    return Param("state_qos", "reliable", f"QoS profile of the {role} state: reliable "
                 "(the simulated loop) or sensor_data (best effort, depth 5: a radio link); "
                 "the same value for every node of a loop", choices=_STATE_QOS_CHOICES,
                 read_only=True)


class ParameterSet:
    """The declared parameters of one node: ``values`` at start, the table, the checks."""

    def __init__(self, node, table: Sequence[Param],
                 cross_check: Optional[Callable[[dict], Optional[str]]] = None):
        self.node = node
        self.table = {p.name: p for p in table}
        if len(self.table) != len(table):
            raise ValueError("duplicate parameter names in the table")
        self.cross_check = cross_check
        self._declared = False

    def current(self, changes: Optional[Mapping[str, Any]] = None) -> dict:
        vals = {n: self.node.get_parameter(n).value for n in self.table}
        vals.update(changes or {})
        return vals

    def validate(self, params) -> SetParametersResult:
        """The on-set callback: per-parameter checks, then the cross check (once declared)."""
        reason = self._reason(params)
        if reason is None:
            return SetParametersResult(successful=True)
        if self._declared:                 # (at start the refusal raises ConfigError)
            self.node.get_logger().warning(f"parameter change refused: {reason}")
        return SetParametersResult(successful=False, reason=reason)

    def _reason(self, params) -> Optional[str]:
        changes = {}
        for p in params:
            entry = self.table.get(p.name)
            if entry is None:
                continue
            reason = entry.problem(p.value)
            if reason:
                return reason
            changes[p.name] = p.value
        if changes and self._declared and self.cross_check is not None:
            return self.cross_check(self.current(changes))
        return None

    def declare(self) -> dict:
        values: dict = {}
        for entry in self.table.values():
            if self.node.has_parameter(entry.name):    # declared before (config_file)
                values[entry.name] = self.node.get_parameter(entry.name).value
                continue
            default = entry.resolve_default(values)
            try:
                values[entry.name] = self.node.declare_parameter(
                    entry.name, default, entry.descriptor(default)).value
            except ParameterException as e:
                raise ConfigError(_start_reason(entry, e)) from e
        self._declared = True
        if self.cross_check is not None:
            reason = self.cross_check(dict(values))
            if reason:
                raise ConfigError(reason)
        return values


def _start_reason(entry: Param, e: Exception) -> str:
    """The reason of a refusal at start: ours as it is (it names the parameter and what is
    allowed), rclpy's (type, range) prefixed with the name and followed by what is allowed."""
    text = str(e).split("Reason: ", 1)[-1].removesuffix(f": {entry.name}")
    if text.startswith(f"{entry.name}: "):
        return text
    allowed = entry.allowed()
    return f"{entry.name}: {text}" + (f" (allowed: {allowed})" if allowed else "")


def declare_parameters(node, table: Sequence[Param],
                       cross_check: Optional[Callable[[dict], Optional[str]]] = None
                       ) -> tuple[dict, ParameterSet]:
    """Declare ``table`` on ``node`` with one validating on-set callback (see the module
    docstring); return the values at start and the :class:`ParameterSet`. Parameters of the
    table declared before (:func:`declare_config_file`) are taken as they are.

    ``cross_check(values) -> reason or None`` checks the parameters together (all of them,
    the proposed change applied): at start once every parameter is declared, and live.
    Raises :class:`~robust_traj_ros.core.checks.ConfigError` for a value refused at start.
    """
    ps = ParameterSet(node, table, cross_check)
    node.add_on_set_parameters_callback(ps.validate)
    return ps.declare(), ps


def declare_config_file(node) -> str:
    """Declare :data:`CONFIG_FILE` (before the rest of the table, which is built from the
    problem it names) and return its value."""
    try:
        return node.declare_parameter(CONFIG_FILE.name, CONFIG_FILE.default,
                                      CONFIG_FILE.descriptor(CONFIG_FILE.default)).value
    except ParameterException as e:
        raise ConfigError(_start_reason(CONFIG_FILE, e)) from e


def _resolved(table: Iterable[Param]):
    values: dict = {}
    for p in table:
        d = p.resolve_default(values)
        values[p.name] = d
        yield p, d


def doc_list(table: Sequence[Param], width: int = 88) -> str:
    """The parameter list of a node's docstring, one bullet per parameter."""
    lines = []
    for p, d in _resolved(table):
        t = _TYPE_NAMES[p.ptype(d)]
        head = [t + (", read-only" if p.read_only else "")]
        head.append("default " + (p.doc_default if p.doc_default is not None else _fmt(d)))
        if p.range is not None:
            head.append(("" if p.range_label == "allowed range" else p.range_label + " ")
                        + p.interval())
        if p.choices is not None:
            head.append(" | ".join(p.choices))
        if p.constraint:
            head.append(p.constraint)
        text = f"* ``{p.name}`` ({'; '.join(head)}): {p.description}"
        lines.extend(textwrap.wrap(text, width, subsequent_indent="  ",
                                   break_on_hyphens=False))
    return "\n".join(lines)


def yaml_defaults(node_name: str, table: Sequence[Param]) -> dict:
    """``{node_name: {'ros__parameters': {name: default}}}`` of a table (a params file)."""
    return {node_name: {"ros__parameters": {p.name: d for p, d in _resolved(table)}}}


#: The key of a params file's node entry: any namespace (``/**/controller``), so that one
#: file serves ``__ns:=/uav1`` as well.
def params_file_key(node_name: str) -> str:
    return f"/**/{node_name}"


def params_file_text(node_name: str, table: Sequence[Param], header: str = "") -> str:
    """A params YAML of ``table``'s defaults, ``ros__parameters`` under
    :func:`params_file_key`, every parameter with its description, type, range or choices
    as a comment (``ros2 run ... --ros-args --params-file FILE``). A parameter whose default
    comes from the problem file (one with ``doc_default``) is written commented out, with
    the shipped problem's value: a node given the file and another ``config_file`` then
    takes that problem's default, not the shipped one's (uncomment it to fix the value)."""
    lines = [f"# {ln}".rstrip() for ln in header.splitlines()]
    lines += [f"{params_file_key(node_name)}:", "  ros__parameters:"]
    for p, d in _resolved(table):
        what = [_TYPE_NAMES[p.ptype(d)]]
        if p.read_only:
            what.append("read-only")
        if p.range is not None:
            what.append(("" if p.range_label == "allowed range" else p.range_label + " ")
                        + p.interval())
        if p.choices is not None:
            what.append(" | ".join(p.choices))
        if p.constraint:
            what.append(p.constraint)
        if p.doc_default is not None:
            what.append(f"default: {p.doc_default}")
        comment = f"{p.description} ({'; '.join(what)})"
        lines.extend(textwrap.wrap(comment, 95, initial_indent="    # ",
                                   subsequent_indent="    #   ", break_on_hyphens=False))
        value = yaml.safe_dump({p.name: d}, default_flow_style=True, width=1000).strip()
        lines.append(f"    {'# ' if p.doc_default is not None else ''}{value[1:-1]}")
    return "\n".join(lines) + "\n"
