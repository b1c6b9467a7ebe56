"""Read-only status page, JSON API and Prometheus metrics over HTTP, served from the daemon's :class:`StatusSource`.

Endpoints: ``/`` (the page a technician opens: annotated frame, state, targets, the objects that are not pickable
and why, timings; it polls the API each second), ``/api/status``, ``/api/targets``, ``/metrics`` (text format
0.0.4), ``/snapshot.jpg``, ``/healthz``.

``/api/targets`` is a JSON list of the last cycle's detected objects: the pick targets first, in pick order
(``rank`` 0 is the next pick), then the objects that are not pickable. Each object carries ``pickable`` (bool),
``reason`` (null, or why it is not pickable: ``score``, ``clearance``, ``near_wall``… see
:class:`daemon.reasons.Reason`) and ``reason_code`` (0, or that reason's code as on Modbus); a not-pickable
object's ``rank`` is null. ``class_id`` is the id Modbus and RTDE carry; ``/api/status`` ``classes`` lists every id
with its class name. Filter on ``pickable`` to get the targets alone. ``tilt_deg`` is how steeply the part's
axis rises along ``yaw_deg``'s direction; ``tilt_low_confidence`` is true where the depth cannot say (the tilt is
then 0).
Only GET and HEAD are answered (405 otherwise). Binds to loopback unless told otherwise; stdlib only.
"""

from __future__ import annotations

import json
import logging
import math
import re
import socketserver
import threading
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Literal, Protocol
from urllib.parse import urlsplit

from daemon.status_page import PAGE

logger = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8080
WORKERS = 16
"""Requests served at once (each on its own thread); more wait their turn."""
BACKLOG = 256
"""Listen backlog: connections the kernel holds while every worker is busy (a browser plus scrapers)."""

_TEXT = "text/plain; charset=utf-8"
_HTML = "text/html; charset=utf-8"
_JSON = "application/json"
_JPEG = "image/jpeg"
_METRICS = "text/plain; version=0.0.4; charset=utf-8"

_METRIC_NAME = re.compile(r"[a-zA-Z_:][a-zA-Z0-9_:]*")
_LABEL_NAME = re.compile(r"[a-zA-Z_][a-zA-Z0-9_]*")
_CSP = ("default-src 'none'; img-src 'self'; connect-src 'self'; style-src 'unsafe-inline'; "
        "script-src 'unsafe-inline'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'")


@dataclass(frozen=True)
class Metric:
    """One Prometheus sample: its family (``name``, ``help``, ``type``), value and labels."""

    name: str
    help: str
    type: Literal["gauge", "counter"]
    value: float
    labels: Mapping[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Reject what the exposition format cannot carry, where the daemon builds it rather than at scrape time."""
        if not _METRIC_NAME.fullmatch(self.name):
            raise ValueError(f"invalid metric name {self.name!r}")
        if self.type not in ("gauge", "counter"):
            raise ValueError(f"metric {self.name}: type must be 'gauge' or 'counter', not {self.type!r}")
        for label in self.labels:
            if not _LABEL_NAME.fullmatch(label) or label.startswith("__"):
                raise ValueError(f"metric {self.name}: invalid label name {label!r}")


class StatusSource(Protocol):
    """What the daemon exposes to the page; called from request threads, so every method must be thread-safe."""

    def status(self) -> dict[str, Any]:
        """JSON-able: state, state_code, healthy (``State.healthy``), level (``State.level``: ok / warn / fault),
        message, cycle, fps, timings_ms, faults, camera, markers, model, classes (the model's class ids, as Modbus and
        RTDE give them, with their names), uptime_s…"""
        ...

    def targets(self) -> list[dict[str, Any]]:
        """JSON-able detected objects: pick targets first (next pick first), then the not pickable (``pickable``
        false, with their ``reason``)."""
        ...

    def annotated_jpeg(self) -> bytes | None:
        """The latest annotated frame as JPEG, None before the first one."""
        ...

    def metrics(self) -> list[Metric]:
        """The samples for ``/metrics``."""
        ...


def render_metrics(metrics: Iterable[Metric]) -> str:
    """Prometheus text exposition 0.0.4: one HELP/TYPE header per family with all of its samples below it."""
    families: dict[str, list[Metric]] = {}
    for metric in metrics:
        families.setdefault(metric.name, []).append(metric)
    lines: list[str] = []
    for name, samples in families.items():
        head = samples[0]
        lines += [f"# HELP {name} {_escape(head.help, quote=False)}", f"# TYPE {name} {head.type}"]
        seen: set[frozenset[tuple[str, str]]] = set()
        for metric in samples:
            if (metric.type, metric.help) != (head.type, head.help):
                raise ValueError(f"metric {name}: samples disagree on type or help")
            key = frozenset((k, str(v)) for k, v in metric.labels.items())
            if key in seen:
                raise ValueError(f"metric {name}: duplicate labels {dict(metric.labels)}")
            seen.add(key)
            labels = ",".join(f'{k}="{_escape(str(v), quote=True)}"' for k, v in metric.labels.items())
            lines.append(f"{name}{{{labels}}} {_format_value(metric.value)}" if labels
                         else f"{name} {_format_value(metric.value)}")
    return "".join(line + "\n" for line in lines)


def _escape(text: str, *, quote: bool) -> str:
    """Backslash and newline escaped (and double quotes, in label values), as the text format requires."""
    text = text.replace("\\", "\\\\").replace("\n", "\\n")
    return text.replace('"', '\\"') if quote else text


def _format_value(value: float) -> str:
    """A sample value as the text format spells it: integers exact, ``NaN``, ``+Inf``, ``-Inf``."""
    if isinstance(value, int):
        return str(int(value))
    value = float(value)
    if math.isnan(value):
        return "NaN"
    if math.isinf(value):
        return "+Inf" if value > 0 else "-Inf"
    return repr(value)


Response = tuple[HTTPStatus, str, bytes]


def _json(obj: Any) -> Response:
    """A JSON response; NaN/Infinity are refused (a 500) because browsers cannot parse them."""
    return HTTPStatus.OK, _JSON, json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()


def _health(source: StatusSource) -> Response:
    """200 ``ok <state>`` while the daemon is healthy (``State.healthy``), else 503 with the state and message."""
    status = source.status()
    state = str(status.get("state", "unknown"))
    if status.get("healthy") is True:
        return HTTPStatus.OK, _TEXT, f"ok {state}\n".encode()
    why = f"unhealthy {state}: {status.get('message', '')}"[:300]
    return HTTPStatus.SERVICE_UNAVAILABLE, _TEXT, why.encode() + b"\n"


def _snapshot(source: StatusSource) -> Response:
    """The annotated JPEG, or 503 before the first frame."""
    jpeg = source.annotated_jpeg()
    if jpeg is None:
        return HTTPStatus.SERVICE_UNAVAILABLE, _TEXT, b"no frame yet\n"
    return HTTPStatus.OK, _JPEG, bytes(jpeg)


_ROUTES: dict[str, Callable[[StatusSource], Response]] = {
    "/": lambda source: (HTTPStatus.OK, _HTML, PAGE),
    "/api/status": lambda source: _json(source.status()),
    "/api/targets": lambda source: _json(source.targets()),
    "/metrics": lambda source: (HTTPStatus.OK, _METRICS, render_metrics(source.metrics()).encode()),
    "/snapshot.jpg": _snapshot,
    "/healthz": _health,
}


class _Server(ThreadingHTTPServer):
    """ThreadingHTTPServer carrying the source, with a bounded worker count; broken connections go to the log.

    At most :data:`WORKERS` requests are served at once. The next connection waits accepted in the serving
    thread, the ones after it in the listen backlog (:data:`BACKLOG`), so a crowd of clients costs neither a
    thread nor a file descriptor each.
    """

    daemon_threads = True
    request_queue_size = BACKLOG

    def __init__(self, address: tuple[str, int], source: StatusSource) -> None:
        """Bind ``address`` (raises OSError when taken) and keep ``source`` for the handlers."""
        self.source = source
        self._workers = threading.BoundedSemaphore(WORKERS)
        self.closing = threading.Event()
        super().__init__(address, _Handler)

    def server_bind(self) -> None:
        """Bind without HTTPServer's reverse-DNS lookup of the host, which stalls on a cell PC without DNS."""
        socketserver.TCPServer.server_bind(self)
        self.server_name, self.server_port = str(self.server_address[0]), int(self.server_address[1])

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that vanished mid-response is routine on a status page: debug log only."""
        logger.debug("status request from %s failed", client_address, exc_info=True)

    def process_request(self, request: Any, client_address: Any) -> None:
        """Serve on a worker thread once one is free; give up on the connection when the server stops meanwhile."""
        while not self._workers.acquire(timeout=0.1):
            if self.closing.is_set():
                self.shutdown_request(request)
                return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self._workers.release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        """The worker thread's body: the request, then its worker slot back."""
        try:
            super().process_request_thread(request, client_address)
        finally:
            self._workers.release()


class _Handler(BaseHTTPRequestHandler):
    """Routes GET/HEAD to :data:`_ROUTES`; 404 for unknown paths, 405 for other methods, 500 when the source fails."""

    server: _Server
    server_version = "binpick-status"
    sys_version = ""
    timeout = 10  # a client that sends nothing must not hold a thread forever

    def parse_request(self) -> bool:
        """Parse as usual, then answer every method except GET and HEAD with 405: the server is read-only."""
        if not super().parse_request():
            return False
        if self.command in ("GET", "HEAD"):
            return True
        self._send(HTTPStatus.METHOD_NOT_ALLOWED, _TEXT, b"read-only: GET or HEAD\n", ("Allow", "GET, HEAD"))
        return False

    def do_GET(self) -> None:
        """Serve the route, its source errors as a short 500."""
        route = _ROUTES.get(urlsplit(self.path).path)
        if route is None:
            self._send(HTTPStatus.NOT_FOUND, _TEXT, b"not found\n")
            return
        try:
            status, content_type, body = route(self.server.source)
        except Exception as exc:
            logger.warning("status page: %s failed: %r", self.path, exc, exc_info=logger.isEnabledFor(logging.DEBUG))
            message = f"status source failed: {type(exc).__name__}: {exc}"[:300]
            self._send(HTTPStatus.INTERNAL_SERVER_ERROR, _TEXT, message.encode() + b"\n")
            return
        self._send(status, content_type, body)

    do_HEAD = do_GET  # _send leaves out the body

    def _send(self, status: HTTPStatus, content_type: str, body: bytes, *headers: tuple[str, str]) -> None:
        """Write one complete response, never cached; the body is omitted for HEAD."""
        self.send_response(status)
        for name, value in (("Content-Type", content_type), ("Content-Length", str(len(body))),
                            ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                            ("Content-Security-Policy", _CSP), *headers):
            self.send_header(name, value)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def log_message(self, format: str, *args: Any) -> None:
        """Request lines go to ``logging`` at debug, not to stderr (journald would get one line per poll)."""
        logger.debug("%s %s", self.address_string(), format % args)


class StatusServer:
    """The status HTTP server in a daemon thread: :meth:`start` binds and serves, :meth:`stop` returns within 1 s."""

    def __init__(self, source: StatusSource, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT) -> None:
        """Serve ``source`` on ``host:port`` (port 0: an ephemeral port, see :attr:`address`) once started."""
        self._source = source
        self._bind = (host, port)
        self._httpd: _Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        """The bound (host, port) of the running server."""
        if self._httpd is None:
            raise RuntimeError("status server is not running")
        host, port = self._httpd.server_address[:2]
        return str(host), int(port)

    @property
    def url(self) -> str:
        """The page's URL, e.g. ``http://127.0.0.1:8080/``."""
        host, port = self.address
        return f"http://{host}:{port}/"

    def start(self) -> None:
        """Bind (OSError if the port is taken) and serve in a daemon thread."""
        if self._httpd is not None:
            raise RuntimeError("status server already running")
        httpd = _Server(self._bind, self._source)
        self._thread = threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="status-http", daemon=True)
        self._httpd = httpd
        self._thread.start()
        logger.info("status page at %s", self.url)

    def stop(self) -> None:
        """Stop serving and close the socket; in-flight requests finish on their own daemon threads."""
        if self._httpd is None or self._thread is None:
            return
        httpd, thread = self._httpd, self._thread
        self._httpd = self._thread = None
        httpd.closing.set()
        httpd.shutdown()
        httpd.server_close()
        thread.join(timeout=1.0)
