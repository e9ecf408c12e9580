"""Output files that are complete or absent, and the interrupt that discards the rest.

Every file a command writes (plans, figures, logs, campaign parts and manifests) goes
through :func:`atomic_open`: it is written to a temporary name beside its target
(``.<name>.tmp-<pid>-<n>``), flushed to the disk (``fsync``) and renamed onto the target
(``os.replace``, atomic on POSIX). A reader, or a crash, never sees half a file.

An interrupted command (``robust_traj_ros.apps.common``: SIGINT, SIGTERM) calls
:func:`discard` before it exits without the interpreter's teardown: the temporary files
of the writes still under way are removed, the hooks registered with :func:`on_discard`
run (e.g. remove a recording directory the run created, stop a campaign's worker
processes), and from then on no output is started or completed (the writing thread
blocks until the process is gone). Creating and renaming a temporary file happen under
one lock with that step, so no temporary file survives the interrupt and no output is
completed after it.

A set of files that belong together (the figures of one run) is written to a
temporary directory (:func:`temp_path`, created with :func:`make_dirs`) and moved into
place with :func:`replace_all`: the renames (and the removal of an earlier run's figures
that the set does not replace) happen under the same lock, so an interrupt sees all of
them done or none. :class:`FileSet` does both for a directory (the campaign's
figures; :class:`robust_traj_ros.apps.common.OutDir` adds the lock of an ``--out-dir``).

The hooks run in the reverse order of their registration, as nested blocks unwind: the
hook of an inner step (stop the processes drawing into a directory) runs before that of
the step around it (remove that directory).
"""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import threading
from pathlib import Path
from typing import Callable, Iterator, Optional

__all__ = ["atomic_open", "write_text", "write_bytes", "save_figure", "emit", "discard",
           "on_discard", "discarded", "temp_files_of", "temp_files_in", "temp_path",
           "replace_all", "make_dirs", "cannot_create_in", "FileSet", "written_here",
           "FIGURE_MARK"]

_lock = threading.Lock()
_discarded = False
_temps: set[Path] = set()
_hooks: dict[int, Callable[[], None]] = {}
_counter = itertools.count()
#: the PNG text chunk (keyword, text) of every figure :func:`save_figure` writes
FIGURE_MARK = ("Software", "robust_traj_ros")


def _after_fork_in_child() -> None:
    """A forked child (e.g. a figure worker of ``apps.plots.render``) starts with a lock of
    its own and none of the parent's temporary files or discard hooks: the lock may have
    been held by another thread at the fork, and the parent's files and hooks are the
    parent's to clean up."""
    global _lock
    _lock = threading.Lock()
    _temps.clear()
    _hooks.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


def _temp_pattern(name: str, pid="*", n="*") -> str:
    """The name of a temporary file of :func:`atomic_open` for target ``name`` (``*``:
    a glob)."""
    return f".{name}.tmp-{pid}-{n}"


def temp_files_of(path, pid: int) -> list[Path]:
    """The temporary files that process ``pid`` left beside ``path`` (see
    :func:`atomic_open`): what to remove after killing a worker that was writing it."""
    path = Path(path)
    return sorted(path.parent.glob(_temp_pattern(path.name, pid)))


def temp_files_in(directory, name: str = "*") -> list[Path]:
    """The temporary files of any process in ``directory``, for targets matching ``name``
    (a glob): what is left of writes a crash or a kill interrupted."""
    return sorted(Path(directory).glob(_temp_pattern(name)))


def discarded() -> bool:
    """Has :func:`discard` run (the process is being interrupted)?"""
    return _discarded


def _temp_name(path: Path) -> Path:
    return path.with_name(_temp_pattern(path.name, os.getpid(), next(_counter)))


def temp_path(path) -> Path:
    """A new temporary name beside ``path`` (``.<name>.tmp-<pid>-<n>``, the pattern of
    :func:`temp_files_in`), e.g. a directory to write a set of files into before
    :func:`replace_all`. Nothing is created."""
    return _temp_name(Path(path))


def replace_all(moves, remove=()) -> None:
    """Rename each ``(source, target)`` of ``moves`` onto its target (``os.replace``), then
    delete the files ``remove``, all of it under the lock of :func:`discard`: an interrupt
    sees every target replaced and every file removed, or nothing done (after
    :func:`discard` this blocks until the process is gone)."""
    moves = [(Path(a), Path(b)) for a, b in moves]
    with _lock:
        for src, dst in moves:
            os.replace(src, dst)
        for f in remove:
            Path(f).unlink(missing_ok=True)


def cannot_create_in(directory) -> Optional[OSError]:
    """Why no file can be created in ``directory`` (the system's error), or None if one
    can: a temporary file (the pattern of :func:`temp_files_in`) is created and removed at
    once, under the lock of :func:`discard` (an interrupt leaves none). The permission bits
    (``os.access``) do not tell: for root they allow /proc and /sys, where nothing can be
    created, and they ignore a read-only mount."""
    tmp = _temp_name(Path(directory) / ".write-check")
    with _lock:
        try:
            os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        except OSError as e:
            return e
        try:
            tmp.unlink()
        except OSError as e:           # created but not removable: not a usable directory
            return e
    return None


def make_dirs(path) -> Path:
    """Create the directory ``path`` and its parents (if missing) under the lock of
    :func:`discard`: after an interrupt no directory is created either (this blocks until
    the process is gone), so a clean-up hook that removed it does not see it come back."""
    path = Path(path)
    with _lock:
        path.mkdir(parents=True, exist_ok=True)
    return path


class FileSet:
    """A set of files that replace the ones of ``directory`` together: they are written
    into :attr:`staging` (``<directory>/.<name>.tmp-<pid>-<n>``, created by the writer, e.g.
    with :func:`make_dirs`) and moved into ``directory`` by :meth:`commit`
    (:func:`replace_all`: an interrupt sees all of them replaced or none). :meth:`close`
    (at the end; entered as a context manager, also on an interrupt: an :func:`on_discard`
    hook) removes the staging directory, and ``directory`` if it did not exist before and
    is left empty. The staging directories that killed runs left in ``directory`` are
    removed at the start: the caller holds the directory (no other run writes there).
    :meth:`commit` also removes the figures of an earlier run that the new set does not
    replace (e.g. ``track.png`` of a model with a ground track, then a model without):
    only PNGs :func:`save_figure` wrote, never other files."""

    def __init__(self, directory, name: str = "figures"):
        self.directory = Path(directory)
        self.created = not self.directory.exists()
        for old in temp_files_in(self.directory, name):
            shutil.rmtree(old, ignore_errors=True)
        self.staging = temp_path(self.directory / name)
        self._hook: Optional[contextlib.AbstractContextManager] = None

    def final(self, path) -> Path:
        """Where a file of :attr:`staging` goes (another path: itself), as messages name
        it."""
        path = Path(path)
        return self.directory / path.name if path.parent == self.staging else path

    def commit(self, paths) -> list[Path]:
        """Move the files ``paths`` (in :attr:`staging`) into the directory, together, and
        remove the figures an earlier run wrote there (:func:`written_here`) that this set
        does not replace, in the same step: the directory then holds the files of one run
        (a user's own files stay). Return the new paths."""
        moves = [(Path(p), self.directory / Path(p).name) for p in paths]
        new = {dst.name for _, dst in moves}
        stale = [f for f in sorted(self.directory.glob("*.png"))
                 if f.name not in new and written_here(f)]
        replace_all(moves, remove=stale)
        return [dst for _, dst in moves]

    def close(self) -> None:
        """Remove the staging directory, and the directory if this set created it and it
        is empty (idempotent)."""
        shutil.rmtree(self.staging, ignore_errors=True)
        if self.created:
            with contextlib.suppress(OSError):
                self.directory.rmdir()           # only when empty

    def __enter__(self):
        self._hook = on_discard(self.close)
        self._hook.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        hook, self._hook = self._hook, None
        try:
            if hook is not None:
                hook.__exit__(None, None, None)
        finally:
            self.close()


@contextlib.contextmanager
def atomic_open(path, mode: str = "wb", **kwargs) -> Iterator:
    """Open a temporary file beside ``path`` for writing; on a normal exit of the block it
    is flushed, synced and renamed onto ``path``; on an exception it is removed. ``mode``:
    ``"wb"`` or ``"w"`` (text; ``kwargs`` go to :func:`open`)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    tmp = _temp_name(path)
    with _lock:
        fh = open(tmp, mode.replace("w", "x"), **kwargs)
        _temps.add(tmp)
    try:
        yield fh
        fh.flush()
        os.fsync(fh.fileno())
        fh.close()
        with _lock:
            os.replace(tmp, path)
            _temps.discard(tmp)
    except BaseException as e:
        try:
            fh.close()          # (raises again when its buffer cannot be written: a full disk)
        except OSError:
            pass
        finally:
            with _lock:
                tmp.unlink(missing_ok=True)
                _temps.discard(tmp)
        if isinstance(e, OSError) and e.filename is None and e.errno is not None:
            raise OSError(e.errno, e.strerror, str(path)) from e     # name the target
        raise


def write_text(path, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "w", encoding=encoding) as fh:
        fh.write(text)
    return Path(path)


def write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb") as fh:
        fh.write(data)
    return Path(path)


def save_figure(fig, path, dpi=None, **png_kw) -> Path:
    """A matplotlib figure to ``path`` as PNG, atomically, at ``dpi`` (default: the
    figure's); ``png_kw`` are PIL's PNG options (``compress_level``).

    One draw on an Agg canvas lays the figure out and renders it, and PIL encodes the
    canvas. ``savefig`` would draw a figure with a layout engine twice (a draw to run the
    layout, then the rendering one, which runs the constrained layout again): the same
    pixels in about twice the time."""
    import PIL.Image  # noqa: PLC0415 (figures only)
    import PIL.PngImagePlugin  # noqa: PLC0415 (as above)
    from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: PLC0415 (as above)
    path = Path(path)
    if path.suffix.lower() not in ("", ".png"):
        raise ValueError(f"save_figure: {path.name}: only PNG files are written")
    if dpi is not None:
        fig.set_dpi(dpi)
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    w, h = canvas.get_width_height()
    img = PIL.Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
    info = PIL.PngImagePlugin.PngInfo()
    info.add_text(*FIGURE_MARK)          # what FileSet.commit recognizes as a run's figure
    with atomic_open(path, "wb") as fh:
        img.save(fh, format="png", dpi=(fig.dpi, fig.dpi), pnginfo=info, **png_kw)
    return path


def written_here(path) -> bool:
    """Is ``path`` a PNG that :func:`save_figure` wrote (its text chunk
    :data:`FIGURE_MARK`)? A file that is not a readable PNG, or has no such chunk (a
    user's own image), is not."""
    import PIL.Image  # noqa: PLC0415 (figures only)
    try:
        with PIL.Image.open(path, formats=["PNG"]) as img:
            return img.text.get(FIGURE_MARK[0]) == FIGURE_MARK[1]
    except (OSError, ValueError, SyntaxError):   # not a PNG, unreadable, malformed chunks
        return False


def emit(stream, text: str) -> None:
    """Write ``text`` to ``stream`` (a text stream, or a file descriptor) and flush it,
    under the lock of :func:`discard`: an interrupt sees the whole of a command's final
    output on stdout, or none of it."""
    with _lock:
        if isinstance(stream, int):
            data = text.encode()
            while data:
                data = data[os.write(stream, data):]
        else:
            stream.write(text)
            stream.flush()


@contextlib.contextmanager
def on_discard(hook: Callable[[], None]) -> Iterator[None]:
    """Run ``hook()`` if :func:`discard` is called while the block runs (the hooks of
    blocks entered later run first)."""
    key = next(_counter)
    with _lock:
        _hooks[key] = hook
    try:
        yield
    finally:
        if not _discarded:                # (after discard the lock stays taken)
            with _lock:
                _hooks.pop(key, None)


def discard(timeout: float = 0.5) -> None:
    """The process is about to end on an interrupt: remove every temporary file of an
    unfinished :func:`atomic_open`, run the :func:`on_discard` hooks (the last registered
    first), and keep the lock so that no output is started, completed or emitted any more.
    Waits at most ``timeout`` s for a rename or an :func:`emit` under way; returns (the
    caller exits)."""
    global _discarded
    _lock.acquire(timeout=timeout)      # held until the process ends
    _discarded = True
    for tmp in list(_temps):
        try:
            tmp.unlink()
        except OSError:
            pass
    _temps.clear()
    for hook in reversed(list(_hooks.values())):
        try:
            hook()
        except Exception:  # noqa: BLE001 - a failing hook must not keep the process alive
            pass
