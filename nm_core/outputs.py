"""Safe output files: written beside the target under a temporary name, renamed when complete."""
from __future__ import annotations

import contextlib
import errno
import os
import signal
import shutil
import tempfile
from pathlib import Path
from typing import Iterator


class OutputError(ValueError):
    """An output path that must not be written; the message names it."""


def check_output(path: str | os.PathLike, *, inputs: tuple = (), overwrite: bool = False) -> Path:
    """Refuse an output that is one of the inputs, that exists (without ``overwrite``),
    or whose folder is missing."""
    p = Path(path)
    for i in inputs:
        if i is not None and Path(i).exists() and p.exists() and os.path.samefile(p, i):
            raise OutputError(f"{p}: output is the same file as the input")
        if i is not None and Path(i).resolve() == p.resolve():
            raise OutputError(f"{p}: output is the same file as the input")
    if p.exists() and not overwrite:
        raise OutputError(f"{p}: output exists (pass --overwrite to replace it)")
    if p.is_dir():
        raise OutputError(f"{p}: output is a folder")
    if not p.parent.resolve().is_dir():
        raise OutputError(f"{p}: folder {p.parent} does not exist")
    return p


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


HELD = frozenset({signal.SIGINT, signal.SIGTERM})
FULL = frozenset({errno.ENOSPC, errno.EFBIG, errno.EDQUOT})   # the disk (or a quota) is full


@contextlib.contextmanager
def held_signals() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM over a block; one that arrives meanwhile lands at its end.

    For spawning helper processes: Python drops an exception raised while it forks (the
    interrupt would be lost), and one raised between spawning a helper and registering its
    cleanup would orphan the helper.
    """
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, inputs: tuple = (), overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds.

    The temporary name keeps the suffix so that writers that pick a format by suffix work.
    """
    p = check_output(path, inputs=inputs, overwrite=overwrite)
    # Ctrl-C or SIGTERM between creating the file and entering the cleanup would leave it
    # behind: hold them until the cleanup is armed, then let a pending one land inside it.
    old = signal.pthread_sigmask(signal.SIG_BLOCK, HELD)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".part{p.suffix}", dir=p.parent)
    except BaseException:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        raise
    try:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
        os.close(fd)
        os.chmod(tmp, 0o666 & ~current_umask())  # mkstemp's 0600 would outlive the rename
        yield Path(tmp)
        os.replace(tmp, p)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        # errors of the temporary file are the output's, as far as the user can tell
        if isinstance(e, OSError) and (e.filename == tmp or (e.errno in FULL and not e.filename)):
            strerror = e.strerror if e.filename == tmp else f"writing failed ({e.strerror})"
            raise OSError(e.errno, strerror, str(p)) from None
        raise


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
