"""The labeller's HTTP server (``binpick label``): the page, and a JSON API over a :class:`Labeller`.

Endpoints: ``GET /`` (the page), ``GET /api/frames`` (the recording, the classes, the ROI size and every frame
with whether it is labelled), ``GET /api/frames/N`` (frame N's boxes: its labels, else the model's),
``GET /api/frames/N/roi.png`` (its ROI image) and ``POST /api/frames/N`` with ``{"objects": [...]}`` (save). A
refused request gets 400 (404 for an unknown path) with ``{"error": message}``, the message naming the problem.
Loopback by default, stdlib only, as the daemon's status page (:mod:`daemon.status_http`).
"""

from __future__ import annotations

import json
import logging
import re
import socketserver
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import urlsplit

from daemon.recording import RecordingError
from tools.labels.label_objects import SaveError
from tools.labels.label_page import PAGE
from tools.labels.labeller import Labeller

logger = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8090
MAX_BODY = 1 << 20
"""Bytes a save may carry (a thousand boxes take some 100 kB)."""

_CSP = ("default-src 'none'; img-src 'self'; connect-src 'self'; style-src 'unsafe-inline'; "
        "script-src 'unsafe-inline'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")
_FRAME = re.compile(r"^/api/frames/(-?\d{1,9})(/roi\.png)?$")

Response = tuple[HTTPStatus, str, bytes]


def _json(obj: Any, status: HTTPStatus = HTTPStatus.OK) -> Response:
    return status, "application/json", json.dumps(obj, allow_nan=False).encode()


def _error(message: str, status: HTTPStatus = HTTPStatus.BAD_REQUEST) -> Response:
    return _json({"error": message}, status)


def handle_get(labeller: Labeller, path: str) -> Response:
    """The response to ``GET path``."""
    if path == "/":
        return HTTPStatus.OK, "text/html; charset=utf-8", PAGE
    if path == "/api/frames":
        return _json({"recording": str(labeller.recording.root), "classes": labeller.classes,
                      "roi_size_px": labeller.roi_size_px, "frames": labeller.frames()})
    m = _FRAME.match(path)
    if m is None:
        return _error(f"not found: {path}", HTTPStatus.NOT_FOUND)
    index = int(m.group(1))
    if m.group(2):
        return HTTPStatus.OK, "image/png", labeller.roi_png(index)
    return _json(labeller.frame(index))


def handle_post(labeller: Labeller, path: str, body: bytes) -> Response:
    """The response to ``POST path`` with ``body``: a save of frame N's objects."""
    m = _FRAME.match(path)
    if m is None or m.group(2):
        return _error(f"not found: {path} (a save goes to /api/frames/N)", HTTPStatus.NOT_FOUND)
    try:
        payload = json.loads(body, parse_constant=_refuse_constant)
    except (ValueError, UnicodeDecodeError) as e:
        return _error(f"the body is not valid JSON ({e})")
    index = int(m.group(1))
    objects = labeller.save(index, payload)
    return _json({"index": index, "saved": len(objects), "objects": objects})


def _refuse_constant(name: str) -> Any:
    """JSON has no NaN or Infinity; Python's parser would take them, the labeller does not."""
    raise ValueError(f"{name} is not a finite number")


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer carrying the labeller, without the reverse-DNS lookup of the host on bind."""

    daemon_threads = True

    def __init__(self, address: tuple[str, int], labeller: Labeller) -> None:
        self.labeller = labeller
        super().__init__(address, _Handler)

    def server_bind(self) -> None:
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = str(self.server_address[0]), int(self.server_address[1])


class _Handler(BaseHTTPRequestHandler):
    """GET and POST to :func:`handle_get` / :func:`handle_post`; refusals as 400, failures as 500."""

    server: _Server
    server_version = "binpick-label"
    sys_version = ""
    timeout = 30

    def do_GET(self) -> None:
        self._answer(lambda: handle_get(self.server.labeller, urlsplit(self.path).path))

    def do_POST(self) -> None:
        text = self.headers.get("Content-Length") or "0"
        length = int(text) if text.isdigit() else -1
        if not 0 < length <= MAX_BODY:
            self._send(*_error(f"a save needs a JSON body of 1 .. {MAX_BODY} bytes (Content-Length {text!r})"))
            self.close_connection = True
            return
        body = self.rfile.read(length)
        self._answer(lambda: handle_post(self.server.labeller, urlsplit(self.path).path, body))

    def _answer(self, respond: Any) -> None:
        try:
            response = respond()
        except SaveError as e:
            response = _error(str(e))
        except (RecordingError, OSError) as e:
            logger.warning("label request %s failed: %s", self.path, e)
            response = _error(str(e), HTTPStatus.INTERNAL_SERVER_ERROR)
        self._send(*response)

    def _send(self, status: HTTPStatus, content_type: str, body: bytes) -> None:
        self.send_response(status)
        for name, value in (("Content-Type", content_type), ("Content-Length", str(len(body))),
                            ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                            ("Content-Security-Policy", _CSP)):
            self.send_header(name, value)
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        logger.debug("%s %s", self.address_string(), format % args)


class LabelServer:
    """The labeller's HTTP server in a daemon thread: built bound (port 0: any free one; OSError when taken),
    :meth:`start` serves, :meth:`stop` closes."""

    def __init__(self, labeller: Labeller, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        self._httpd = _Server((host, port), labeller)
        self._thread = threading.Thread(target=self._httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="label-http", daemon=True)

    @property
    def url(self) -> str:
        """The page's URL, e.g. ``http://127.0.0.1:8090/``."""
        host, port = self._httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def start(self) -> LabelServer:
        """Serve in a daemon thread; returns the server, for ``LabelServer(...).start()``."""
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving and close the socket."""
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=1.0)
