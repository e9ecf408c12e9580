"""The ``solver`` section: IPOPT's options by case (``case<N>.<option>``) and for the
case-0 solve the robust cases start from (``start.<option>``), checked against IPOPT's
own names, types and ranges (:func:`check_solver_options`, run by
:class:`~.settings.OCPSettings` and for :class:`~.robust_ocp.RobustOCP`'s
``solver_options``)."""

from __future__ import annotations

import contextlib
import ctypes
import functools
import io
import math
import os
import re
import sys
import tempfile
from typing import Mapping, Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core import symbolics
from robust_traj_ros.core.checks import ConfigError

#: the head of a ``solver`` key that applies to the case-0 solve a robust case starts
#: from (:func:`start_options`), not to case 0's own plan
START = "start"


def is_start_key(key: str) -> bool:
    """``key`` is a ``start.<option>`` key of the ``solver`` section (:func:`start_options`)."""
    return key.partition(".")[0] == START


def start_options(solver_options: Mapping) -> dict:
    """The ``solver`` section of the case-0 solve that a robust case starts from (its
    default start, and the start ``compare`` and ``stress`` give cases 1-3): every
    ``start.<name>`` in place of ``case0.<name>``. Without ``start.`` keys this is the
    section itself, and the robust cases start from case 0's own plan."""
    out = {k: v for k, v in solver_options.items() if not is_start_key(k)}
    for key, val in solver_options.items():
        if is_start_key(key):
            out[f"case0.{key.partition('.')[2]}"] = val
    return out


def ipopt_options(case: int, solver_options: dict) -> dict:
    """nlpsol options from the ``solver`` section: IPOPT options by their name (or
    ``ipopt.<name>``, or another plugin's ``<plugin>.<name>``); ``case<N>.<name>``
    applies to case N only, after the common ones. ``start.<name>`` keys are not
    options of any case's own solve (:func:`start_options`)."""
    sopts = {k: v for k, v in solver_options.items() if not is_start_key(k)}
    opts = {
        "ipopt.print_level": int(sopts.pop("print_level", 0)),
        "print_time": False,
        "ipopt.sb": "yes",
        "error_on_fail": False,
    }
    case_opts = {}
    for key, val in sopts.items():
        head, _, rest = key.partition(".")
        if head.startswith("case") and head[4:].isdigit() and rest:
            if int(head[4:]) == int(case):
                case_opts[rest] = val
            continue
        opts[key if "." in key else f"ipopt.{key}"] = val
    for key, val in case_opts.items():
        if key == "print_level":
            opts["ipopt.print_level"] = int(val)
        else:
            opts[key if "." in key else f"ipopt.{key}"] = val
    return opts


_CASE_KEY = re.compile(r"^case(\d+)$")

def per_case(key: str):
    """(case, option) of a ``case<N>.<option>`` key, else None."""
    head, _, rest = key.partition(".")
    m = _CASE_KEY.match(head)
    return (int(m.group(1)), rest) if m else None


def flush_c_stdio() -> None:
    """Flush the C library's stdio buffers (IPOPT prints with printf: what it printed
    reaches fd 1 only when flushed, so flush before fd 1 is redirected back)."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):      # no libc to flush through
        pass


@contextlib.contextmanager
def _captured_stdout():
    """Python's sys.stdout (where CasADi's Python interface sends IPOPT's messages) and fd
    1 (C output) into buffers while the block runs; yields a function that returns what
    was captured."""
    sys.stdout.flush()
    flush_c_stdio()
    saved = os.dup(1)
    text = io.StringIO()
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 1)

        def read():
            flush_c_stdio()
            tmp.seek(0)
            return text.getvalue() + tmp.read().decode(errors="replace")
        try:
            with contextlib.redirect_stdout(text):
                yield read
        finally:
            flush_c_stdio()
            os.dup2(saved, 1)
            os.close(saved)


def _creation_error(opts: dict) -> Optional[str]:
    """Why IPOPT (through CasADi) refuses the nlpsol options ``opts`` on a one-variable
    NLP, or None: CasADi checks its own option names and types, IPOPT every name, type
    and range against its registered options when the solver is created, and what an
    option needs when IPOPT starts (the library of a linear solver: ``linear_solver
    ma27`` is a valid setting, but without HSL's library IPOPT stops with
    ``Invalid_Option``) when it solves that NLP."""
    x = ca.SX.sym("x")
    with _captured_stdout() as out:
        try:
            solver = ca.nlpsol("option_check", "ipopt", {"x": x, "f": x * x},
                               {**opts, "ipopt.print_level": 1, "error_on_fail": False})
        except Exception as e:  # noqa: BLE001 - CasADi raises RuntimeError with the reason
            text = str(e)
            printed = out()
        else:
            solver(x0=0.5)
            if solver.stats().get("return_status") != "Invalid_Option":
                return None
            m = re.search(r"Exception message: (.+)", out())
            return "refused by IPOPT when it starts" + (f": {m.group(1).strip()[:200]}"
                                                        if m else "")
    if "No such IPOPT option" in text:
        return "not an IPOPT option"
    m = re.search(r"Unknown option: (\S+)", text)
    if m:
        return f"unknown option {m.group(1)!r} (neither CasADi's nor IPOPT's)"
    if "type mismatch" in text or "is_" in text:
        return "wrong type for this option"
    m = re.search(r'Setting: "([^"]*)" is not a valid setting for Option: (\S+)', printed)
    if m:
        lines = [ln.strip() for ln in printed.splitlines() if ln.strip()]
        detail = ""
        for i, ln in enumerate(lines):
            if ln.startswith("Description:") and i + 1 < len(lines):
                detail = lines[i + 1]
                if detail.startswith("Valid Settings"):
                    detail = "valid: " + ", ".join(v.split(" (")[0] for v in lines[i + 2:]
                                                   if not v.startswith(("Default", "###")))
                break
        return f"{m.group(1)!r} is not a valid setting ({detail})" if detail else \
            f"{m.group(1)!r} is not a valid setting"
    first = text.strip().splitlines()[-1] if text.strip() else type(text).__name__
    return f"refused by IPOPT: {first[:200]}"


@functools.lru_cache(maxsize=256)
def _option_type(name: str) -> Optional[str]:
    """The type nlpsol's IPOPT interface takes for option ``name`` (``ipopt.max_iter``):
    'int', 'double', 'string' or 'bool', None if unknown. CasADi converts a float given to
    an integer option (``max_iter: .inf`` becomes 0, ``2.5`` becomes 2), so the type is
    asked for: a list value fails its type assertion, which names the type."""
    x = ca.SX.sym("x")
    with _captured_stdout():
        try:
            ca.nlpsol("option_type", "ipopt", {"x": x, "f": x * x},
                      {name: [0], "print_time": False, "ipopt.sb": "yes",
                       "ipopt.print_level": 0})
        except Exception as e:  # noqa: BLE001 - the assertion names the type
            m = re.search(r'Assertion "is_(int|double|string|bool)\(\)" failed', str(e))
            return m.group(1) if m else None
    return None


def _integer_value_error(name: str, val) -> Optional[str]:
    """Why the float ``val`` is no value of IPOPT's integer option ``name``, or None."""
    if not isinstance(val, (float, np.floating)) or _option_type(name if "." in name else
                                                  f"ipopt.{name}") != "int":
        return None
    if not math.isfinite(val) or val != int(val):
        return f"{val!r} is not an integer (an integer option of IPOPT)"
    if not -2 ** 31 <= val < 2 ** 31:
        return f"{val!r} is outside IPOPT's integer range [-2^31, 2^31 - 1]"
    return None


#: the answers of :func:`_check`, by the section's items (the :data:`_CHECKED_SIZE` latest)
_CHECKED: dict = {}
_CHECKED_SIZE = 256
_NOT_CHECKED = object()


def _check_cached(items: tuple) -> Optional[tuple[str, str]]:
    """:func:`_check` of a section, once: a section checked before costs a look-up. A new one
    is checked under :data:`~robust_traj_ros.core.symbolics.LOCK` (it creates IPOPT
    instances, whose derivatives are CasADi's symbolic work, and it redirects fd 1 while
    they run: one at a time, and not beside an NLP build in another thread)."""
    bad = _CHECKED.get(items, _NOT_CHECKED)
    if bad is _NOT_CHECKED:
        with symbolics.LOCK:
            bad = _CHECKED.get(items, _NOT_CHECKED)
            if bad is _NOT_CHECKED:
                bad = _check(items)
                if len(_CHECKED) >= _CHECKED_SIZE:
                    _CHECKED.pop(next(iter(_CHECKED)))
                _CHECKED[items] = bad
    return bad


def _check(items: tuple) -> Optional[tuple[str, str]]:
    solver = {k: v for k, _, v in items}
    for key, val in solver.items():
        pc = per_case(key)
        if pc is not None and (pc[0] not in (0, 1, 2, 3) or not pc[1]):
            return key, "per-case options are case0.<option> ... case3.<option>"
        start, rest = is_start_key(key), key.partition(".")[2]
        if start and (not rest or per_case(rest) is not None or is_start_key(rest)):
            return key, ("start options are start.<option>, an option of the case-0 solve "
                         "the robust cases start from")
        name = pc[1] if pc is not None else (rest if start else key)
        if isinstance(val, (int, np.integer)) and not (
                -2 ** 31 <= val < 2 ** 31):       # IPOPT's Index: it would wrap around
            return key, f"{val!r} is outside IPOPT's integer range [-2^31, 2^31 - 1]"
        why = _integer_value_error(name, val)
        if why:
            return key, why
        if name in ("print_level", "ipopt.print_level") and not (
                isinstance(val, (int, np.integer)) and 0 <= val <= 12):
            return key, f"{val!r} is outside the allowed range [0, 12] (an integer)"
    quiet = {"print_time": False, "ipopt.sb": "yes", "ipopt.print_level": 0}
    start = start_options(solver)
    # each case's own solve, then the case-0 solve the robust cases start from
    for case, section in ((0, solver), (1, solver), (2, solver), (3, solver), (0, start)):
        opts = ipopt_options(case, section)
        if _creation_error({**opts, "ipopt.print_level": 0}) is None:
            continue
        # name the culprit: each of this case's options alone
        for key in solver:
            alone = {key: solver[key]}
            if section is start:
                alone = start_options(alone)
            pc = per_case(next(iter(alone)))
            if pc is not None and pc[0] != case:
                continue
            one = ipopt_options(case, alone)
            why = _creation_error({**quiet, **one, "ipopt.print_level": 0}) if key not in (
                "print_level", f"case{case}.print_level", f"{START}.print_level") else None
            if why:
                if why.startswith("wrong type"):
                    why += f" (got {type(solver[key]).__name__} {solver[key]!r})"
                return key, why
        return "", _creation_error({**opts, "ipopt.print_level": 0}) or "refused by IPOPT"
    return None


def check_solver_options(solver_options: Mapping, where: str = "solver") -> None:
    """Raise :class:`ConfigError` naming ``<where>.<key>`` unless every option of the
    ``solver`` section is one CasADi's IPOPT interface accepts for every case, with a
    valid value. First the form: a mapping of option names (strings) to numbers or strings,
    no NaN and no boolean (IPOPT has no boolean option: its yes/no options take the
    strings ``"yes"`` and ``"no"``, and an integer option would take True as 1). Then
    names, types and ranges are IPOPT's own (checked by creating the solver of a
    one-variable NLP with them, a few ms, cached). ``case<N>.<option>`` needs N in 0-3;
    ``start.<option>`` is checked as an option of case 0 (:func:`start_options`). The
    problem file's ``solver`` section, ``OCPSettings.solver`` and ``RobustOCP``'s
    ``solver_options`` are checked by this one function."""
    if not isinstance(solver_options, Mapping):
        raise ConfigError(f"{where}: expected a mapping of IPOPT option names to values "
                          f"(numbers or strings), got {type(solver_options).__name__} "
                          f"{solver_options!r}")
    for key, val in solver_options.items():
        if not isinstance(key, str) or not key:
            raise ConfigError(f"{where}: an option name must be a non-empty string, got "
                              f"{key!r}")
        if isinstance(val, (bool, np.bool_)):
            raise ConfigError(f"{where}.{key}: expected an IPOPT option value (number or "
                              f"string), got the boolean {val!r} (IPOPT's yes/no options "
                              f"take the strings 'yes' and 'no': quote them in YAML)")
        number = isinstance(val, (int, float, np.integer, np.floating))
        if not (isinstance(val, str) or number) or (number and math.isnan(val)):
            raise ConfigError(f"{where}.{key}: expected an IPOPT option value (number or "
                              f"string), got {val!r}")
    # (with each value's type: 1 and 1.0 hash alike, but IPOPT refuses a float where it
    # takes an integer)
    items = tuple(sorted((k, type(v).__name__, v) for k, v in solver_options.items()))
    bad = _check_cached(items)
    if bad is not None:
        key, why = bad
        raise ConfigError(f"{where}.{key}: {why}" if key else f"{where}: {why}")
