"""``markeredit studio``: a page in the browser to pick the marker's corners in a frame, track,
fix a frame, preview insert-ad and propagate, and export the CLI's files.

``open_studio`` makes the server (on 127.0.0.1, a free port unless given, a random token in
its URL); ``server.serve`` runs it until Ctrl-C. The work is saved as a project file that
``markeredit track --project`` runs again.
"""
from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


def project_path(video: str | os.PathLike) -> Path:
    """The default project file of a video: ``<stem>.project.json`` beside it."""
    v = Path(video)
    return v.with_name(f"{v.stem}.project.json")


@contextlib.contextmanager
def open_studio(video: str | os.PathLike, project: str | os.PathLike | None = None, port: int = 0,
                method: str | None = None) -> Iterator:
    """The studio's server (``server.Studio``) for ``video``, its project file ``project``
    (default ``project_path``: read if it exists, written on save and export). Its scratch
    folder (the decoded frames) is removed when the block ends."""
    import nm_core

    from .server import Studio
    from .session import Session

    path = Path(project) if project is not None else project_path(video)
    with tempfile.TemporaryDirectory(prefix="markeredit-studio-") as scratch:
        session = Session(Path(video), path, Path(scratch), lambda m: nm_core.load_matcher(m))
        if method is not None:
            session.project.method = method
        server = Studio(session, port)
        try:
            yield server
        finally:
            server.server_close()
            session.close()
