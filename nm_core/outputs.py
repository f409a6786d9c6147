"""Safe output files: written beside the target under a temporary name, renamed when complete."""
from __future__ import annotations

import contextlib
import os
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


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, *, inputs: tuple = (), overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; it replaces ``path`` only if the block succeeds.

    The temporary name keeps the suffix so that writers that pick a format by suffix work.
    """
    p = check_output(path, inputs=inputs, overwrite=overwrite)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".part{p.suffix}", dir=p.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, p)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
