"""The in-process cache of built NLP solvers, by structure.

The NLP's expressions depend on the model's dynamics, the grid, the case, the
transcription, the weights and the options. The nominal parameter p0, the worst-case
offsets and the variable and row scales (which depend on P and the tf limit) are NLP
parameters; bounds, the initial state and the tf limits are variable bounds. An OCP
that differs only in those (a re-plan, a changed estimate) reuses the solver.

Bounded, least recently used first out: an entry holds one SX NLP and its IPOPT
instance(s), ~70 MB for case 3 at N = 100 and ~140 MB at N = 200 (measured).
``ROBUST_TRAJ_OCP_CACHE=<entries>`` sets the bound (default 6); 0 turns the cache off
(every OCP builds its own solver).
"""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass, field
from typing import Iterable, Optional

import casadi as ca
import numpy as np

from robust_traj_ros.core import symbolics


@dataclass
class SharedSolver:
    """The symbolic part of a build, shared by every OCP of the same structure."""

    nlp: dict
    solver: ca.Function
    lo: np.ndarray      # constraint bounds before row scaling
    hi: np.ndarray
    gidx: np.ndarray    # row -> entry of the row-scale table (nlp.RowScales)
    terms: ca.Function  # (z, params) -> (mayer, sensitivity, gain regularization)
    opts: dict
    #: the options every IPOPT instance of :attr:`nlp` takes beside :attr:`opts`: its
    #: derivative functions and the stop check
    #: (:func:`~robust_traj_ros.core.ocp.solve.instance_options`; kept here: the
    #: callback must outlive the instances)
    instance_options: dict = field(default_factory=dict)
    name: str = "robust_ocp"
    warm_solver: Optional[ca.Function] = None
    rows: Optional[ca.Function] = None
    #: one IPOPT instance per structure: one solve at a time
    lock: threading.Lock = field(default_factory=threading.Lock)

    def row_function(self) -> ca.Function:
        """(z, params) -> the NLP's (scaled) constraint rows g (built on first use, kept)."""
        if self.rows is None:
            with symbolics.LOCK:
                fn = ca.Function(f"{self.name}_rows", [self.nlp["x"], self.nlp["p"]],
                                 [self.nlp["g"]])
            with CACHE.lock:
                if self.rows is None:
                    self.rows = fn
        return self.rows

    def warm(self, warm_options: dict) -> ca.Function:
        """The IPOPT instance with ``warm_options`` added (built on first use, then kept
        with the cold one)."""
        if self.warm_solver is None:
            opts = dict(self.opts)
            for key, val in warm_options.items():
                opts[f"ipopt.{key}"] = val
            with symbolics.LOCK:
                solver = ca.nlpsol(f"{self.name}_warm", "ipopt", self.nlp,
                                   dict(opts, **self.instance_options))
            with CACHE.lock:
                if self.warm_solver is None:
                    self.warm_solver = solver
        return self.warm_solver


class BuildCache:
    """Built solvers by structure key, least recently used first."""

    def __init__(self, max_entries: int):
        self.max_entries = max_entries
        self.entries: dict[str, SharedSolver] = {}
        self.lock = threading.Lock()

    def get(self, key: str) -> Optional[SharedSolver]:
        with self.lock:
            entry = self.entries.pop(key, None)
            if entry is not None:
                self.entries[key] = entry              # most recently used last
        return entry

    def put(self, key: str, entry: SharedSolver) -> SharedSolver:
        """Keep ``entry`` (evicting the least recently used); returns the entry of that
        key, which another thread may have put first."""
        if self.max_entries <= 0:
            return entry
        with self.lock:
            while len(self.entries) >= self.max_entries:
                self.entries.pop(next(iter(self.entries)))
            return self.entries.setdefault(key, entry)

    def clear(self) -> None:
        with self.lock:
            self.entries.clear()

    def __contains__(self, key: str) -> bool:
        return key in self.entries

    def keys(self) -> set[str]:
        with self.lock:
            return set(self.entries)


CACHE = BuildCache(int(os.environ.get("ROBUST_TRAJ_OCP_CACHE", "6")))


def clear_build_cache() -> None:
    """Forget every cached NLP solver (the next OCP of each structure is built anew)."""
    CACHE.clear()


def structure_key(text: Iterable, arrays: Iterable) -> str:
    """Hash of everything an NLP's expressions depend on: text parts (str() of each)
    and numeric arrays, with CasADi's version."""
    hsh = hashlib.sha256()
    for part in (*text, ca.__version__):
        hsh.update(str(part).encode())
    for a in arrays:
        hsh.update(np.ascontiguousarray(np.asarray(a, float)).tobytes())
        hsh.update(b"|")
    return hsh.hexdigest()
