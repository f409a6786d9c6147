"""The studio's web server: the page, its assets and a small JSON API, on 127.0.0.1 only.

Every request must carry the session's random token (``?token=`` or the ``X-Token`` header),
else 403. Only the page's own assets and the files of the open project's folder are served;
a path that leaves that folder (``..``, an absolute path, a symlink out of it) or an unknown
route is 404. Uploads are bounded (``MAX_UPLOAD``); a bad one is a 4xx with a message the page
shows, and the server goes on.
"""
from __future__ import annotations

import json
import logging
import secrets
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from .session import Exists, Session

log = logging.getLogger(__name__)

HOST = "127.0.0.1"
MAX_UPLOAD = 64 << 20          # bytes: the largest picture a page may upload
MAX_JSON = 1 << 20             # bytes: the largest JSON request
PAGES = ("index", "assets", "files")   # routes outside api/
API = ("state", "frame", "preview", "track", "upload", "export", "project")
ASSETS = {"studio.js": "text/javascript", "studio.css": "text/css"}
TYPES = {".json": "application/json", ".html": "text/html", ".png": "image/png", ".jpg": "image/jpeg",
         ".mp4": "video/mp4", ".txt": "text/plain", ".jsx": "text/plain", ".nk": "text/plain",
         ".exr": "image/x-exr"}


class Refused(Exception):
    """A request answered with an error status and a message for the page."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


def asset(name: str) -> bytes:
    return resources.files("markeredit.studio").joinpath("assets", name).read_bytes()


def project_file(folder: Path, name: str) -> Path:
    """``name`` inside ``folder``, never outside it (``..``, absolute, a symlink out): else Refused 404."""
    rel = Path(unquote(name))
    if rel.is_absolute() or ".." in rel.parts or not rel.parts:
        raise Refused(HTTPStatus.NOT_FOUND, "no such file")
    path = folder / rel
    try:
        real = path.resolve(strict=True)
    except (OSError, RuntimeError):
        raise Refused(HTTPStatus.NOT_FOUND, "no such file") from None
    if not real.is_relative_to(folder.resolve()) or not real.is_file():
        raise Refused(HTTPStatus.NOT_FOUND, "no such file")
    return real


class Studio(ThreadingHTTPServer):
    """The server of one session, with its token."""

    daemon_threads = True

    def __init__(self, session: Session, port: int = 0):
        self.session, self.token = session, secrets.token_urlsafe(24)
        super().__init__((HOST, port), Handler)

    def handle_error(self, request, client_address) -> None:
        # a page closed or reloaded midway (a broken pipe): nothing the user must hear of
        log.debug("the connection from %s ended midway", client_address, exc_info=True)

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.server_address[1]}/?token={self.token}"


class Handler(BaseHTTPRequestHandler):
    server: Studio
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args) -> None:   # noqa: A002 - http.server's name
        log.debug("%s %s", self.address_string(), format % args)

    # --- answers --------------------------------------------------------------------------

    def _send(self, status: HTTPStatus, body: bytes, kind: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        self.wfile.write(body)

    def _json(self, value, status: HTTPStatus = HTTPStatus.OK) -> None:
        self._send(status, json.dumps(value).encode(), "application/json")

    def _body(self, limit: int) -> bytes:
        self.consumed = True
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            self.close_connection = True     # its body is not read: it must not be read as a request
            raise Refused(HTTPStatus.LENGTH_REQUIRED, "the request has no length")
        if int(length) > limit:
            self.close_connection = True
            raise Refused(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                          f"too large: {int(length) / 2 ** 20:.1f} MB (at most {limit / 2 ** 20:.0f} MB)")
        return self.rfile.read(int(length))

    def _args(self) -> dict:
        try:
            value = json.loads(self._body(MAX_JSON) or b"{}")
        except (json.JSONDecodeError, UnicodeDecodeError):
            raise Refused(HTTPStatus.BAD_REQUEST, "the request is not JSON") from None
        if not isinstance(value, dict):
            raise Refused(HTTPStatus.BAD_REQUEST, "the request is not a JSON object")
        return value

    # --- routing --------------------------------------------------------------------------

    def _authorised(self, query: dict) -> bool:
        given = self.headers.get("X-Token") or (query.get("token") or [""])[0]
        return secrets.compare_digest(given.encode(), self.server.token.encode())

    def _handle(self, method: str) -> None:
        self.consumed = method == "get"
        try:
            self._route(method)
        finally:
            if not self.consumed:      # a body the route did not read must not be read as the next request
                self.close_connection = True

    def _route(self, method: str) -> None:
        url = urlsplit(self.path)
        query = parse_qs(url.query)
        try:
            if not self._authorised(query):
                raise Refused(HTTPStatus.FORBIDDEN, "this page needs the studio's token (open the URL it printed)")
            parts = [p for p in url.path.split("/") if p] or ["index"]
            if parts[0] == "api" and len(parts) > 1 and parts[1] in API:     # api/<name>/...
                parts = parts[1:]
            elif parts[0] not in PAGES:
                parts = ["-"]
            route = getattr(self, f"{method}_{parts[0]}", None) if parts[0] != "-" else None
            if route is None:
                raise Refused(HTTPStatus.NOT_FOUND, "no such page")
            route(parts[1:], query)
        except Refused as e:
            self._json({"error": str(e)}, e.status)
        except (ValueError, LookupError, OSError) as e:
            self._json({"error": str(e).splitlines()[0] if str(e) else type(e).__name__}, HTTPStatus.BAD_REQUEST)

    def do_GET(self) -> None:
        self._handle("get")

    def do_POST(self) -> None:
        self._handle("post")

    # --- GET ------------------------------------------------------------------------------

    def get_index(self, rest: list[str], query: dict) -> None:
        if rest:
            raise Refused(HTTPStatus.NOT_FOUND, "no such page")
        # the page's own assets carry the token too: a browser sends no header for them
        page = asset("index.html").replace(b"@TOKEN@", self.server.token.encode())
        self._send(HTTPStatus.OK, page, "text/html; charset=utf-8")

    def get_assets(self, rest: list[str], query: dict) -> None:
        if len(rest) != 1 or rest[0] not in ASSETS:
            raise Refused(HTTPStatus.NOT_FOUND, "no such asset")
        self._send(HTTPStatus.OK, asset(rest[0]), f"{ASSETS[rest[0]]}; charset=utf-8")

    def get_state(self, rest: list[str], query: dict) -> None:
        s = self.server.session
        info = s.info
        self._json({"video": s.video.name, "frames": info.frames, "fps": info.fps, "width": info.width,
                    "height": info.height, "decoded": s.decoded, "project": s.project.__dict__,
                    "project_file": s.project_path.name, "job": s.job.view() if s.job else None,
                    "track": {str(i): v for i, v in list(s.track.items())}})

    def get_frame(self, rest: list[str], query: dict) -> None:
        try:
            data = self.server.session.frame_jpeg(_index(rest))
        except LookupError as e:
            raise Refused(HTTPStatus.NOT_FOUND, str(e)) from None
        if data is None:
            raise Refused(HTTPStatus.NOT_FOUND, "that frame is not decoded yet")
        self._send(HTTPStatus.OK, data, "image/jpeg")

    def get_preview(self, rest: list[str], query: dict) -> None:
        if len(rest) != 2 or rest[0] not in ("insert", "propagate"):
            raise Refused(HTTPStatus.NOT_FOUND, "no such preview")
        self._send(HTTPStatus.OK, self.server.session.preview(rest[0], _index(rest[1:])), "image/jpeg")

    def get_files(self, rest: list[str], query: dict) -> None:
        s = self.server.session
        path = project_file(s.folder, "/".join(rest))
        if not path.name.startswith(f"{s.video.stem}."):    # the project's own files only
            raise Refused(HTTPStatus.NOT_FOUND, "no such file")
        self._send(HTTPStatus.OK, path.read_bytes(), TYPES.get(path.suffix.lower(), "application/octet-stream"))

    # --- POST -----------------------------------------------------------------------------

    def post_track(self, rest: list[str], query: dict) -> None:
        a = self._args()
        keyframe = a.get("keyframe", 0)
        if type(keyframe) is not int:
            raise Refused(HTTPStatus.BAD_REQUEST, "keyframe must be a whole number")
        job = self.server.session.start_track(keyframe, a.get("corners"), a.get("fixes") or [])
        self._json({"job": job.view()})

    def post_upload(self, rest: list[str], query: dict) -> None:
        if len(rest) != 1 or rest[0] not in ("ad", "edit"):
            raise Refused(HTTPStatus.NOT_FOUND, "upload an ad or an edit")
        name = (query.get("name") or ["the upload"])[0]
        data = self._body(MAX_UPLOAD)
        self._json({"name": self.server.session.set_picture(rest[0], name, data)})

    def post_export(self, rest: list[str], query: dict) -> None:
        replace = self._args().get("replace") is True
        try:
            self._json({"job": self.server.session.start_export(replace).view()})
        except Exists as e:
            self._json({"error": str(e), "exists": e.names}, HTTPStatus.CONFLICT)

    def post_project(self, rest: list[str], query: dict) -> None:
        self._args()
        s = self.server.session
        s.save_project()
        self._json({"file": s.project_path.name})


def _index(rest: list[str]) -> int:
    if len(rest) != 1 or not rest[0].isdigit():
        raise Refused(HTTPStatus.NOT_FOUND, "no such frame")
    return int(rest[0])


def serve(server: Studio, ready=lambda url: None) -> None:
    """Serve until Ctrl-C (KeyboardInterrupt, raised here) or ``server.shutdown``."""
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True,
                              name="studio-server")
    thread.start()
    ready(server.url)
    try:
        while thread.is_alive():
            thread.join(0.5)
    finally:
        server.shutdown()
        server.server_close()
