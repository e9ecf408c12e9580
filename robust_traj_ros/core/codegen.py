"""CasADi functions compiled to machine code once per machine, kept on disk.

:func:`compiled` takes a CasADi function and returns one that computes the same numbers:
its C code (CasADi's code generator) compiled by the C compiler into a shared library
and loaded with ``casadi.external``. The library is kept in the cache directory under
a hash of its source, the compiler command, CasADi's version and the machine type, so a
machine compiles each function once (~0.25 s for the certificate's RK4 step) and every
later process loads it (~1 ms).

The same numbers: the generated code performs the operations of CasADi's virtual
machine in its order, and the compiler is told not to contract a multiplication and
an addition into one fused operation (``-ffp-contract=off``; no ``-ffast-math``), so the
results are the virtual machine's bit for bit (a test checks it).

Where the code is not compiled, :func:`compiled` returns the function itself (the
virtual machine, the same numbers, about twice as slow) and says why once per process
(a ``RuntimeWarning``): ``ROBUST_TRAJ_CODEGEN=0`` turns compilation off; no compiler
(``CC``, else ``cc``), a failed compilation, an unwritable cache directory or a function
CasADi cannot generate code for fall back. A library that does not load (a damaged file,
another machine's) is built again, once. Libraries are only ever renamed into place, never
written over, so a process that has one loaded keeps its copy.

The directory keeps the :data:`MAX_LIBRARIES` most recently used libraries: loading one
marks it used (its modification time), and each build removes the least recently used
beyond that count (a process that has one loaded keeps its mapping; a later process
builds it again).

Environment: ``ROBUST_TRAJ_CODEGEN`` (``0`` off, default on), ``ROBUST_TRAJ_CODEGEN_DIR``
(the cache directory; default ``$XDG_CACHE_HOME/robust_traj_ros/codegen``, else
``~/.cache/robust_traj_ros/codegen``), ``CC`` (the compiler, default ``cc``).
"""

from __future__ import annotations

import hashlib
import os
import platform
import re
import shlex
import subprocess
import sys
import tempfile
import threading
import warnings
from pathlib import Path
from typing import Optional

import casadi as ca

__all__ = ["compiled", "cache_dir", "enabled", "FLAGS"]

#: the compiler's flags: optimized, position-independent, no fused multiply-add
FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")

#: the longest a compilation may take [s] before the function falls back
COMPILE_TIMEOUT_S = 300.0

#: libraries the cache directory keeps, the most recently used (module docstring)
MAX_LIBRARIES = 64

_lock = threading.Lock()
_loaded: dict[str, ca.Function] = {}
_warned: set[str] = set()


def enabled() -> bool:
    """Compilation is on (``ROBUST_TRAJ_CODEGEN`` is not ``0``, ``off``, ``no`` or
    ``false``)."""
    return os.environ.get("ROBUST_TRAJ_CODEGEN", "1").strip().lower() not in (
        "0", "off", "no", "false")


def cache_dir() -> Path:
    """Where the compiled libraries are kept (module docstring)."""
    env = os.environ.get("ROBUST_TRAJ_CODEGEN_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "robust_traj_ros" / "codegen"


def _compiler() -> list[str]:
    return shlex.split(os.environ.get("CC") or "cc")


def _fall_back(fn: ca.Function, why: str) -> ca.Function:
    with _lock:
        first = why not in _warned
        _warned.add(why)
    if first:
        warnings.warn(f"codegen: {fn.name()} runs in CasADi's virtual machine (the same "
                      f"numbers, slower): {why}", RuntimeWarning, stacklevel=3)
    return fn


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to machine code (module docstring), or ``fn`` itself where it
    cannot be. The library is built on the first call on a machine and loaded after; a
    library that does not load (another machine's, a damaged file) is built again once."""
    if not enabled():
        return fn
    name = fn.name()
    try:
        gen = ca.CodeGenerator(name, {"with_header": False})
        gen.add(fn)
        source = gen.dump()
    except RuntimeError as e:
        return _fall_back(fn, f"CasADi cannot generate its C code: {str(e).strip()[:300]}")
    cc = _compiler()
    # (the machine in the key: a home directory shared by an x86_64 and an aarch64 host
    # keeps one library for each, instead of each host rebuilding over the other's)
    key = hashlib.sha256("\0".join([source, *cc, *FLAGS, ca.__version__, sys.platform,
                                    platform.machine()]).encode()).hexdigest()[:20]
    with _lock:
        hit = _loaded.get(key)
    if hit is not None:
        return hit
    library = cache_dir() / f"{name}_{key}.so"
    for attempt in (1, 2):
        if not library.exists():
            why = _build(source, cc, library)
            if why is not None:
                return _fall_back(fn, why)
            _prune(library.parent, MAX_LIBRARIES)
        try:
            ext = ca.external(name, str(library))
            _mark_used(library)
            break
        except RuntimeError as e:
            if attempt == 2:
                return _fall_back(fn, f"cannot load {library}: {str(e).strip()[:300]}")
            library.unlink(missing_ok=True)        # build it again, once
    with _lock:
        _loaded[key] = ext
    return ext


def _mark_used(library: Path) -> None:
    try:
        os.utime(library)
    except OSError:             # (a read-only cache still serves; pruning is best effort)
        pass


#: the names :func:`compiled` gives its libraries (only those are pruned: the cache
#: directory may be one the user shares with other files)
_LIBRARY_NAME = re.compile(r"^.+_[0-9a-f]{20}\.so$")


def _prune(directory: Path, keep: int) -> None:
    """Remove our libraries of ``directory`` beyond the ``keep`` most recently used."""
    used = []
    for lib in directory.glob("*.so"):
        if not _LIBRARY_NAME.match(lib.name):
            continue
        try:
            used.append((lib.stat().st_mtime, lib.name, lib))
        except OSError:         # (removed by another process meanwhile)
            continue
    used.sort(reverse=True)
    for _, _, lib in used[keep:]:
        try:
            lib.unlink()
        except OSError:
            pass


def _build(source: str, cc: list[str], library: Path) -> Optional[str]:
    """Compile ``source`` into ``library`` (written under a temporary name, then renamed:
    a reader sees all of it or nothing); None, or why it could not."""
    directory = library.parent
    try:
        directory.mkdir(parents=True, exist_ok=True, mode=0o700)   # (loaded as code)
        with tempfile.TemporaryDirectory(dir=directory, prefix=".build-") as tmp:
            src = Path(tmp) / "source.c"
            src.write_text(source)
            out = Path(tmp) / library.name
            try:
                run = subprocess.run([*cc, *FLAGS, str(src), "-o", str(out), "-lm"],
                                     capture_output=True, text=True,
                                     timeout=COMPILE_TIMEOUT_S, check=False)
            except FileNotFoundError:
                return f"no C compiler {shlex.join(cc)!r} (set CC)"
            except subprocess.TimeoutExpired:
                return f"{shlex.join(cc)} took more than {COMPILE_TIMEOUT_S:g} s"
            if run.returncode != 0:
                said = (run.stderr or run.stdout).strip()[:300]
                return (f"{shlex.join(cc)} failed (exit {run.returncode})"
                        + (f": {said}" if said else ""))
            os.replace(out, library)
    except OSError as e:
        return f"cannot write the cache directory {directory}: {e}"
    return None
