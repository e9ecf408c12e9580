"""Validation of user input: every error names the field and the allowed range.

:class:`ConfigError` is the one exception type for invalid configuration, whatever the
source (problem file, campaign spec, command line, ROS parameter). The ``check_*``
helpers return the validated value or raise it with a dotted ``path`` to the field.
"""

from __future__ import annotations

import keyword
import math
import os
from pathlib import Path
from typing import Mapping

import numpy as np
import yaml


class ConfigError(ValueError):
    """A configuration value is missing, mistyped or out of range."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """PyYAML's safe loader, refusing a mapping that names a key twice (PyYAML keeps the
    last one silently: a second ``CD0:`` would replace the first unseen)."""


def _mapping_of_unique_keys(loader, node, deep=False):
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            first = seen.setdefault(key, key_node.start_mark.line)
        except TypeError:             # (an unhashable key: the constructor refuses it)
            continue
        if first != key_node.start_mark.line:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r} (first at line {first + 1})",
                key_node.start_mark)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
                                 _mapping_of_unique_keys)


def yaml_load(text: str):
    """``yaml.safe_load`` that refuses duplicate keys (``yaml.YAMLError`` naming the key and
    both lines): every problem file and campaign spec is read with it."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


#: the largest noise seed anywhere (command line, campaign spec, problem file, the sim_uav
#: node): 2**32 - 1 (numpy's default_rng takes any integer >= 0)
MAX_SEED = 2**32 - 1

#: how far ahead of a receiver's clock a message may be stamped [s] (clock offsets between
#: hosts, a message that overtakes the clock's own); further ahead it is refused (the
#: controller's estimate and state inputs, the estimator's inputs, the bridge's controls)
FUTURE_TOLERANCE_S = 0.25

# ----------------------------------------------------------------- checkers
def _is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)

def bounds_problem(lower: float, upper: float) -> str | None:
    """Why the bounds ``lower <= value <= upper`` (numbers, -inf / inf for none) admit no
    finite value, in words naming the bound that is wrong; None if they admit one. The one
    rule for the bounds of a state, a control, a rate limit and a path constraint's row."""
    if math.isnan(lower) or math.isnan(upper):
        return f"bounds must not be NaN (got [{lower}, {upper}])"
    if lower > upper:
        return f"lower bound {lower} > upper bound {upper}"
    if lower == math.inf or upper == -math.inf:
        wrong = "the lower bound is inf" if lower == math.inf else "the upper bound is -inf"
        return (f"bounds [{lower}, {upper}] admit no finite value: {wrong} (a lower bound may "
                f"be -inf, an upper bound inf, not the other way round)")
    return None


def rate_limits_problem(lower: float, upper: float) -> str | None:
    """Why ``lower <= du/dt <= upper`` are no rate limits of a control (they must admit
    holding it still: lower in [-inf, 0], upper in [0, inf]), in words; None if they are."""
    p = bounds_problem(lower, upper)
    if p is not None:
        return p
    if lower > 0 or upper < 0:
        wrong = (f"the lower limit {lower} is > 0" if lower > 0
                 else f"the upper limit {upper} is < 0")
        return (f"rate limits [{lower}, {upper}] must admit 0: {wrong} (a lower limit is in "
                f"[-inf, 0], an upper limit in [0, inf]: the control can be held)")
    return None


#: what a name of a state, control, uncertain parameter or constant must be
NAME_RULE = ("a name is a Python identifier and not a keyword (letters, digits and _, not "
             "starting with a digit: 'V', 'C_L'), as the terms of a problem file use it")


def name_problem(name) -> str | None:
    """Why ``name`` cannot name a state, control, uncertain parameter or constant
    (:data:`NAME_RULE`), None if it can."""
    if not isinstance(name, str):
        return f"{name!r} ({type(name).__name__}) is not a valid name; {NAME_RULE}"
    if not name.isidentifier() or keyword.iskeyword(name):
        return f"{name!r} is not a valid name; {NAME_RULE}"
    return None


def check_number(path: str, v, lo: float = -math.inf, hi: float = math.inf,
                 allow_inf: bool = False) -> float:
    """Return v as float, or raise ConfigError naming ``path`` and [lo, hi]."""
    if not _is_number(v):
        raise ConfigError(f"{path}: expected a number in [{lo}, {hi}], got {v!r} "
                          f"({type(v).__name__})")
    v = float(v)
    if math.isnan(v):
        raise ConfigError(f"{path}: NaN is not allowed (allowed range [{lo}, {hi}])")
    if math.isinf(v) and not allow_inf:
        raise ConfigError(f"{path}: must be finite (allowed range [{lo}, {hi}]), got {v}")
    if not (lo <= v <= hi):
        raise ConfigError(f"{path}: {v} is outside the allowed range [{lo}, {hi}]")
    return v

def check_int(path: str, v, lo: int, hi: int) -> int:
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool):
        raise ConfigError(f"{path}: expected an integer in [{lo}, {hi}], got {v!r}")
    if not (lo <= int(v) <= hi):
        raise ConfigError(f"{path}: {v} is outside the allowed range [{lo}, {hi}]")
    return int(v)

def check_choice(path: str, v, choices) -> str:
    if v not in choices:
        raise ConfigError(f"{path}: {v!r} is not one of {list(choices)}")
    return v

def _mapping(path: str, v) -> Mapping:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{path}: expected a mapping, got {type(v).__name__}")
    return v

def _require(d: Mapping, key: str, path: str):
    if key not in d:
        raise ConfigError(f"{path}.{key}: missing required key" if path
                          else f"{key}: missing required key")
    return d[key]

def _unknown_keys(d: Mapping, allowed, path: str) -> None:
    extra = sorted(set(d) - set(allowed))
    if extra:
        raise ConfigError(f"{path}: unknown key(s) {extra}; allowed {sorted(allowed)}")

def load_yaml_file(path: os.PathLike | str, parse, what: str = "config file"):
    """Read a YAML file and validate it with ``parse(raw, source=...)``; every error is a
    :class:`ConfigError` that names the file (and, from ``parse``, the field)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read {what} {path}: {e.strerror}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"cannot read {what} {path}: not a UTF-8 text file (byte "
                          f"{e.start}: {e.reason})") from e
    except ValueError as e:         # e.g. an embedded NUL in the path
        raise ConfigError(f"cannot read {what} {path!r}: {e}") from e
    try:
        raw = yaml_load(text)
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: invalid YAML: {e}") from e
    if raw is None:
        raise ConfigError(f"{path}: the file is empty")
    try:
        return parse(raw, source=str(path))
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from e
