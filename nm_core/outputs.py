"""Safe output files: written beside the target under a temporary name, renamed when complete."""
from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import re
import shutil
import signal
import stat
import tempfile
import threading
import time
from pathlib import Path
from typing import Iterator

log = logging.getLogger("nm_core")


class OutputError(ValueError):
    """An output path that must not be written; the message names it."""


def check_output(path: str | os.PathLike, *, inputs: tuple = (), overwrite: bool = False) -> Path:
    """Refuse an output that is one of the inputs, that exists (without ``overwrite``), that
    is not a regular file (a device, a FIFO), or whose folder is missing."""
    p = Path(path)
    for i in inputs:
        if i is not None and Path(i).exists() and p.exists() and os.path.samefile(p, i):
            raise OutputError(f"{p}: output is the same file as the input")
        if i is not None and Path(i).resolve() == p.resolve():
            raise OutputError(f"{p}: output is the same file as the input")
    if p.exists() and not p.is_file() and not p.is_dir():
        raise OutputError(f"{p}: is not a regular file (a device, a FIFO or a socket); an output "
                          "never replaces one, even with --overwrite")
    if p.exists() and not overwrite:
        raise OutputError(f"{p}: output exists (pass --overwrite to replace it)")
    if p.is_dir():
        raise OutputError(f"{p}: output is a folder")
    if not p.parent.resolve().is_dir():
        raise OutputError(f"{p}: folder {p.parent} does not exist")
    check_writable(p.parent, p.name)
    return p


def check_suffix(path: str | os.PathLike, suffixes: tuple[str, ...], what: str) -> None:
    """Refuse a data output whose suffix does not say what goes in it (a track file named
    .mp4, a map archive named .png), before any work."""
    p = Path(path)
    if p.suffix.lower() not in suffixes:
        got = f"suffix {p.suffix!r}" if p.suffix else "no suffix"
        need = suffixes[0] if len(suffixes) == 1 else "one of " + ", ".join(suffixes)
        raise OutputError(f"{p}: {what} needs {need} ({got})")


def check_writable(folder: str | os.PathLike, name: str | None = None) -> None:
    """Refuse a folder that files cannot be created in, naming the folder.

    Tried by creating (and removing) a file there: permission bits alone do not tell, since
    root passes them everywhere and a read-only mount or a pseudo file system fails anyway.
    """
    d = Path(folder)
    try:
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=d)
    except OSError as e:
        raise OutputError(f"{d}: folder is not writable ({e.strerror or e})"
                          + (f", for the output {name}" if name else "")) from None
    os.close(fd)
    os.unlink(probe)


def check_outputs(outputs, *, inputs: tuple = (), overwrite: bool = False) -> list[Path]:
    """``check_output`` for every output of one command (paths, or ``(path, option name)``;
    None skipped), and refuse two outputs that are the same file: all before any work."""
    seen: dict[Path, str] = {}
    checked = []
    for o in outputs:
        o, label = o if isinstance(o, tuple) else (o, None)
        if o is None:
            continue
        p = check_output(o, inputs=inputs, overwrite=overwrite)
        key = p.resolve()
        if key in seen:
            both = f" ({seen[key]} and {label})" if label and seen[key] else ""
            raise OutputError(f"{p}: given as two outputs{both}; name each its own file")
        seen[key] = label or ""
        checked.append(p)
    return checked


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


HELD = frozenset({signal.SIGINT, signal.SIGTERM, signal.SIGHUP})
FULL = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})   # the disk (or a quota) is full


@contextlib.contextmanager
def held_signals() -> Iterator[None]:
    """Hold Ctrl-C, SIGTERM and SIGHUP over a block; one that arrives meanwhile lands at its end.

    For spawning helper processes: Python drops an exception raised while it forks (the
    interrupt would be lost), and one raised between spawning a helper and registering its
    cleanup would orphan the helper.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


class OutputGroup:
    """The outputs of one command, landing together: each is written under its temporary
    name, and ``commit`` renames them all at the end; ``discard`` removes them all."""

    def __init__(self):
        self.staged: list[tuple[Path, Path]] = []     # (temporary, final)
        self.locks: list[int] = []                    # held on the temporary files until they land

    def _release(self) -> None:
        for fd in self.locks:
            with contextlib.suppress(OSError):
                os.close(fd)
        self.locks = []

    def commit(self) -> None:
        """Rename every staged output into place, or none: an output that already exists is
        first kept aside (a hard link beside it, or a rename where links are not possible),
        and when any rename fails, what landed is taken back and the old files restored.
        Signals are held meanwhile, so Ctrl-C cannot stop it halfway."""
        with held_signals():
            self._commit()

    def _commit(self) -> None:
        kept: list[tuple[Path, Path, bool]] = []      # (final, its old file aside, linked)
        landed: list[Path] = []
        current = None
        try:
            for _, final in self.staged:
                current = final
                if final.exists():
                    kept.append(_keep_aside(final))
            for tmp, final in self.staged:
                current = final
                os.replace(tmp, final)
                landed.append(final)
        except BaseException as e:
            olds = {final: (old, linked) for final, old, linked in kept}
            for done in landed:         # none or all: take back what already landed
                if done not in olds:
                    with contextlib.suppress(OSError):
                        os.unlink(done)
            for final, (old, linked) in olds.items():   # and put the user's old files back
                with contextlib.suppress(OSError):
                    if linked and final not in landed:
                        os.unlink(old)  # the old file is still in place (renaming a link onto it is a no-op)
                    else:
                        os.replace(old, final)
            self.discard()
            if isinstance(e, OSError):
                raise OSError(e.errno, f"writing failed ({e.strerror})", str(current)) from None
            raise
        for _, old, _ in kept:
            with contextlib.suppress(OSError):
                os.unlink(old)
        self.staged = []
        self._release()

    def discard(self) -> None:
        for tmp, _ in self.staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        self.staged = []
        self._release()


def _keep_aside(final: Path) -> tuple[Path, Path, bool]:
    """Keep an existing output under a hidden name beside it until the group has landed:
    a hard link leaves the file in place meanwhile; a rename is the fallback."""
    fd, old = tempfile.mkstemp(prefix=f".{final.stem}.", suffix=f".old{final.suffix}", dir=final.parent)
    os.close(fd)
    os.unlink(old)
    try:
        os.link(final, old)
        return final, Path(old), True
    except OSError:
        os.replace(final, old)
        return final, Path(old), False


STALE_AFTER = 60.0     # seconds a temporary file must have been left alone to count as stale


def _lock(fd: int) -> None:
    """Mark a temporary file as in use by this process: a later run removes only unlocked
    ones (the lock goes with the process, however it ends, kill -9 included)."""
    with contextlib.suppress(OSError):
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def remove_stale_parts(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files of the output ``path`` that a killed run left behind
    (``.NAME.XXXXXXXX.part.SUFFIX`` beside it): only those no live process holds locked and
    that nothing has written for a minute. Returns what was removed."""
    p = Path(path)
    pattern = re.compile(re.escape(f".{p.stem}.") + r"[a-z0-9_]{8}" + re.escape(f".part{p.suffix}"))
    removed = []
    try:
        names = [n for n in os.listdir(p.parent) if pattern.fullmatch(n)]
    except OSError:
        return removed
    for name in names:
        stale = p.parent / name
        try:
            st = os.lstat(stale)
            if not stat.S_ISREG(st.st_mode) or time.time() - st.st_mtime < STALE_AFTER:
                continue
            fd = os.open(stale, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)   # held: a live run is writing it
            os.unlink(stale)
            removed.append(stale)
            log.warning(f"{stale}: removed a temporary file that a killed run left behind")
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


# Each thread its own groups: a server that runs a command's work in a thread of its own (the
# studio's exports) must see those outputs land when that work ends, not when the server does.
_LOCAL = threading.local()


def _groups() -> list[OutputGroup]:
    return _LOCAL.__dict__.setdefault("groups", [])


@contextlib.contextmanager
def output_group() -> Iterator[OutputGroup]:
    """Make every ``atomic_output`` inside the block (in this thread) land together when it
    ends, or none of them if it fails. Nested groups join the outermost one."""
    groups = _groups()
    if groups:
        yield groups[-1]
        return
    g = OutputGroup()
    groups.append(g)
    try:
        yield g
        groups.remove(g)
        g.commit()
    except BaseException:
        if g in groups:
            groups.remove(g)
        g.discard()
        raise


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, inputs: tuple = (), overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds
    (inside an ``output_group``, when the whole group does).

    The temporary name keeps the suffix so that writers that pick a format by suffix work.
    """
    p = check_output(path, inputs=inputs, overwrite=overwrite)
    groups = _groups()
    group = groups[-1] if groups else None
    if group is not None and any(final.resolve() == p.resolve() for _, final in group.staged):
        raise OutputError(f"{p}: given as two outputs; name each its own file")
    # A signal between creating the file and entering the cleanup would leave it behind:
    # hold them until the cleanup is armed, then let a pending one land inside it.
    remove_stale_parts(p)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".part{p.suffix}", dir=p.parent)
    except BaseException:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        raise
    _lock(fd)    # held until the file lands or is removed (by the group, when in one)
    try:
        if group is not None:
            group.staged.append((Path(tmp), p))
            group.locks.append(fd)
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 would outlive the rename
        yield Path(tmp)
        if group is None:
            os.replace(tmp, p)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        # errors of the temporary file are the output's, as far as the user can tell
        if isinstance(e, OSError) and (e.filename == tmp or (e.errno in FULL and not e.filename)):
            strerror = e.strerror if e.filename == tmp else f"writing failed ({e.strerror})"
            raise OSError(e.errno, strerror, str(p)) from None
        raise
    finally:
        if group is None:
            os.close(fd)


@contextlib.contextmanager
def atomic_folder(path: str | os.PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``path`` that replaces it only if the block succeeds.

    An existing non-empty folder is refused unless ``overwrite``.
    """
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise OutputError(f"{out}: exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"{out}: folder exists and is not empty (pass --overwrite to replace it)")
    if not out.parent.resolve().is_dir():
        raise OutputError(f"{out}: folder {out.parent} does not exist")
    check_writable(out.parent, out.name)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp's 0700 would outlive the rename
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
