"""Runs on one host that cannot see each other: a DDS domain per run, discovery off, locks.

Two flights on one host used to exchange messages (same domain, discovery on the host): one
received the other's clock, states and reference. Isolation here is by construction:

* :class:`DomainLock` takes a ROS domain id that no other run of this package holds: the
  first id of :data:`DOMAIN_IDS` whose lock file (``<lock dir>/domain-<id>.lock``) it can
  ``flock`` exclusively, starting at an offset from the process id so that parallel runs do
  not all try the same ids first. The lock is held until :meth:`DomainLock.release` (or the
  process ends: the kernel drops it, so a killed run leaves nothing behind).
* :func:`init_isolated` initializes an rclpy context on that domain with automatic
  discovery ``OFF`` (``ROS_AUTOMATIC_DISCOVERY_RANGE`` set for the ``rclpy.init`` only): the
  nodes of one context (one DDS participant) still talk to each other, nothing outside the
  process can join. ``discovery="localhost"`` keeps the run observable from this host (its
  domain is printed); the domain lock then keeps other runs of this package out, and
  :func:`foreign_nodes` tells what else is there.
* :class:`DirectoryLock` refuses an output directory that another run is writing to; its
  lock file is removed when it is released, and a killed holder leaves a file that the
  next run takes over (the kernel dropped its ``flock``).

A lock belongs to the process that took it: a process forked while it is held (the
figure process of ``robust-traj fly``, a figure worker) closes its copy of the lock's file
descriptor at once, so a child that outlives a killed holder does not keep the lock.

Nothing here imports rclpy at module level (the lock classes serve the test harness, which
must not start ROS).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Iterable, Optional

__all__ = ["DOMAIN_IDS", "DISCOVERY_RANGES", "DomainLock", "DirectoryLock",
           "DirectoryInUseError", "NoFreeDomainError", "init_isolated", "foreign_nodes",
           "lock_dir"]

#: The domain ids handed out: 1-101 (0 is everybody's default; ids above 101 collide with
#: the ephemeral port range of Linux for some participant ids, REP-2000 / the DDS port map).
DOMAIN_IDS = tuple(range(1, 102))
#: ``discovery`` argument of :func:`init_isolated` -> ``ROS_AUTOMATIC_DISCOVERY_RANGE``.
DISCOVERY_RANGES = {"off": "OFF", "localhost": "LOCALHOST"}
_LOCK_DIR_ENV = "ROBUST_TRAJ_LOCK_DIR"


class NoFreeDomainError(RuntimeError):
    """Every domain id of :data:`DOMAIN_IDS` is held by another run."""


class DirectoryInUseError(RuntimeError):
    """Another run holds the lock of an output directory."""


def lock_dir() -> Path:
    """Where the domain locks live: ``$ROBUST_TRAJ_LOCK_DIR`` or
    ``<tmp>/robust_traj_ros-locks`` (one directory for every user of the host, sticky and
    world-writable like /tmp, since DDS domains are shared by every user)."""
    d = Path(os.environ.get(_LOCK_DIR_ENV) or Path(tempfile.gettempdir()) /
             "robust_traj_ros-locks")
    if not d.is_dir():
        d.mkdir(parents=True, exist_ok=True)
        with contextlib.suppress(OSError):
            d.chmod(0o1777)
    return d


#: the locks held by this process, whose descriptors a forked child closes (see the module
#: docstring)
_held: "weakref.WeakSet" = weakref.WeakSet()


def _forget_in_child() -> None:
    """In a forked child: close the inherited descriptors of the parent's locks (closing
    one copy keeps the parent's ``flock``; only an explicit unlock or the last copy
    closed would drop it)."""
    for lock in list(_held):
        fd, lock._fd = lock._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
    _held.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_in_child)


def _alive(pid: int) -> bool:
    """Is process ``pid`` running (a process of another user included)?"""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _try_lock(path: Path) -> Optional[int]:
    """An fd holding an exclusive flock of ``path``, or None if another process holds it."""
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise
    return fd


class DomainLock:
    """A ROS domain id held by this process (see the module docstring).

    ``ids``: the candidates (default :data:`DOMAIN_IDS`); ``start``: where to begin in them
    (default: from the process id). Raises :class:`NoFreeDomainError` when all are held.
    """

    def __init__(self, ids: Iterable[int] = DOMAIN_IDS, start: Optional[int] = None,
                 directory: Optional[os.PathLike] = None):
        ids = list(ids)
        d = Path(directory) if directory is not None else lock_dir()
        k0 = (os.getpid() * 7 if start is None else int(start)) % len(ids)
        self._fd: Optional[int] = None
        for k in range(len(ids)):
            domain = ids[(k0 + k) % len(ids)]
            fd = _try_lock(d / f"domain-{domain}.lock")
            if fd is not None:
                self.domain, self._fd, self.path = domain, fd, d / f"domain-{domain}.lock"
                _held.add(self)
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
                return
        raise NoFreeDomainError(f"every ROS domain id {ids[0]}..{ids[-1]} is held by another "
                                f"run (locks in {d})")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is not None:
            _held.discard(self)
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> "DomainLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _same_file(fd: int, path: Path) -> bool:
    """Does ``path`` still name the file open as ``fd`` (not removed, not replaced)?"""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


class DirectoryLock:
    """An exclusive lock of an output directory (``<dir>/.robust_traj.lock``, created with
    the directory; :attr:`created` says whether this lock created it), held until
    :meth:`release`, which removes the lock file, or the end of the process (a killed
    holder leaves the file, unlocked: the next run takes it over). Raises
    :class:`DirectoryInUseError` naming the lock file and the process that holds it when
    another run does, and ``ValueError`` when ``path`` is a file."""

    NAME = ".robust_traj.lock"

    def __init__(self, path: os.PathLike, what: str = "--out-dir"):
        self.directory = Path(path)
        if self.directory.exists() and not self.directory.is_dir():
            raise ValueError(f"{what}: {str(self.directory)!r} exists and is not a directory")
        self.created = not self.directory.exists()
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / self.NAME
        self._mutex = threading.Lock()          # release() from an interrupt and the run
        for _ in range(100):     # a holder removing the file as we lock it: lock the new one
            fd = _try_lock(self.path)
            if fd is None:
                raise DirectoryInUseError(self._in_use(what))
            if _same_file(fd, self.path):
                break
            os.close(fd)
        else:                                   # (cannot happen but by a storm of runs)
            raise DirectoryInUseError(self._in_use(what))
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as e:                    # a full disk: name the file, leave none
            with contextlib.suppress(OSError):
                self.path.unlink()
            os.close(fd)
            if self.created:
                with contextlib.suppress(OSError):
                    self.directory.rmdir()
            raise OSError(e.errno, e.strerror, str(self.path)) from e
        self._fd: Optional[int] = fd
        _held.add(self)

    def _in_use(self, what: str) -> str:
        """Why the lock cannot be had: the lock file, and the process its holder wrote in it
        (and whether that one still runs)."""
        try:
            text = self.path.read_text().strip()
        except OSError:
            text = ""
        where = f"{what}: {str(self.directory)!r} is in use by another run"
        if not text.isdigit():
            return (f"{where} (its lock file {str(self.path)!r} is locked); choose another "
                    "directory")
        pid = int(text)
        if _alive(pid):
            return (f"{where} (process {pid} holds its lock file {str(self.path)!r}); choose "
                    "another directory")
        return (f"{where}: its lock file {str(self.path)!r} names process {pid}, which has "
                "ended, and is still locked by a process that one started; the lock is free "
                "when that process ends (or choose another directory)")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Remove the lock file and unlock (idempotent; thread-safe)."""
        with self._mutex:
            fd, self._fd = self._fd, None
            if fd is None:
                return
            _held.discard(self)
            with contextlib.suppress(OSError):
                if _same_file(fd, self.path):   # removed while locked: see __init__
                    self.path.unlink()
            with contextlib.suppress(OSError):
                fcntl.flock(fd, fcntl.LOCK_UN)
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> "DirectoryLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def init_isolated(context, discovery: str = "off", domain: Optional[DomainLock] = None
                  ) -> DomainLock:
    """``rclpy.init`` of ``context`` on a domain of its own (``domain``, or a new
    :class:`DomainLock`) with automatic discovery ``discovery`` (``off``: only the nodes of
    this context talk to each other; ``localhost``: visible from this host). Returns the
    lock, which the caller releases after shutting the context down."""
    import rclpy  # noqa: PLC0415 (the locks above serve processes without ROS)

    if discovery not in DISCOVERY_RANGES:
        raise ValueError(f"discovery: {discovery!r} is not one of {list(DISCOVERY_RANGES)}")
    lock = domain if domain is not None else DomainLock()
    key = "ROS_AUTOMATIC_DISCOVERY_RANGE"
    saved = os.environ.get(key)
    os.environ[key] = DISCOVERY_RANGES[discovery]      # rcl reads it in rcl_init
    try:
        rclpy.init(context=context, domain_id=lock.domain)
    except Exception:
        if domain is None:
            lock.release()
        raise
    finally:
        if saved is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = saved
    return lock


def foreign_nodes(node, own: Iterable[tuple[str, str]]) -> list[str]:
    """Fully qualified names of the nodes ``node`` sees that are not in ``own`` ((name,
    namespace) pairs): participants of another run on this domain."""
    mine = {(n, ns) for n, ns in own}
    out = []
    for name, ns in node.get_node_names_and_namespaces():
        if (name, ns) not in mine:
            out.append(ns.rstrip("/") + "/" + name)
    return sorted(out)
