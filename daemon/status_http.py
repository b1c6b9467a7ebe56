"""Read-only status page, JSON API and Prometheus metrics over HTTP, served from the daemon's :class:`StatusSource`.

Endpoints: ``/`` (the page a technician opens: annotated frame, state, targets, the objects that are not pickable
and why, timings; it polls the API each second), ``/api/status``, ``/api/targets``, ``/metrics`` (text format
0.0.4), ``/snapshot.jpg``, ``/healthz``.

``/api/targets`` is a JSON list of the last cycle's detected objects: the pick targets first, in pick order
(``rank`` 0 is the next pick), then the objects that are not pickable. Each object carries ``pickable`` (bool),
``reason`` (null, or why it is not pickable: ``score``, ``clearance``, ``near_wall``… see
:class:`daemon.reasons.Reason`) and ``reason_code`` (0, or that reason's code as on Modbus); a not-pickable
object's ``rank`` is null. Filter on ``pickable`` to get the targets alone.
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
        message, cycle, fps, timings_ms, faults, camera, markers, model, uptime_s…"""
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
    "/": lambda source: (HTTPStatus.OK, _HTML, _PAGE),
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


_PAGE: bytes = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>binpick status</title>
<style>
:root { --bg: #eceff3; --panel: #fff; --ink: #1d232a; --muted: #5c6773; --line: #dde2e7; --head: #161b22;
  --ok: #1a7f37; --warn: #bf8700; --fault: #cf222e; --unknown: #57606a; }
* { box-sizing: border-box; }
[hidden] { display: none !important; }
body { margin: 0; background: var(--bg); color: var(--ink);
  font: 14px/1.4 system-ui, "Segoe UI", Roboto, "DejaVu Sans", sans-serif; }
header { background: var(--head); color: #e6edf3; display: flex; align-items: center; gap: 18px;
  flex-wrap: wrap; padding: 12px 20px; }
.brand { color: #8b98a5; font-weight: 600; letter-spacing: .05em; }
#state { background: var(--unknown); color: #fff; border-radius: 6px; padding: 4px 16px;
  font-size: 28px; font-weight: 700; letter-spacing: .03em; text-transform: uppercase; }
#state.ok { background: var(--ok); } #state.warn { background: var(--warn); }
#state.fault { background: var(--fault); }
#code { color: #8b98a5; font-size: 13px; }
#message { flex: 1; min-width: 220px; font-size: 18px; }
.facts { display: flex; gap: 18px; color: #8b98a5; font-size: 13px; }
.facts b { color: #e6edf3; font-weight: 600; font-variant-numeric: tabular-nums; }
#conn.down b { color: #ff7b72; }
main { display: grid; grid-template-columns: minmax(0, 3fr) minmax(320px, 2fr); gap: 16px; padding: 16px 20px;
  align-items: start; }
@media (max-width: 900px) { main { grid-template-columns: 1fr; } }
.side { display: flex; flex-direction: column; gap: 16px; min-width: 0; }
.panel { background: var(--panel); border: 1px solid var(--line); border-radius: 6px; padding: 10px 14px; }
h2 { margin: 0 0 6px; color: var(--muted); font-size: 12px; letter-spacing: .06em; text-transform: uppercase; }
#frame-box { background: #0d1117; border-radius: 4px; min-height: 320px; display: flex;
  align-items: center; justify-content: center; }
#frame { display: block; width: 100%; height: auto; max-height: calc(100vh - 150px); object-fit: contain; }
body.stale #frame { opacity: .45; }
#noframe { color: #8b98a5; font-size: 16px; }
.scroll { overflow-x: auto; }
table { width: 100%; border-collapse: collapse; font-variant-numeric: tabular-nums; }
th, td { padding: 3px 8px; border-bottom: 1px solid var(--line); text-align: left; white-space: nowrap; }
tr:last-child td { border-bottom: 0; }
th { color: var(--muted); font-size: 12px; font-weight: 600; }
td.num, th.num { text-align: right; }
tr.next td { background: #dafbe1; font-weight: 600; }
tr.total td { border-top: 2px solid var(--line); font-weight: 600; }
td.bad { color: var(--fault); font-weight: 700; }
.bar { height: 8px; min-width: 1px; background: #54aeff; border-radius: 2px; }
td.barcell { width: 40%; }
.empty { color: var(--muted); font-style: italic; }
</style>
</head>
<body>
<header>
  <span class="brand">BINPICK</span>
  <span id="state">connecting</span><span id="code"></span>
  <span id="message"></span>
  <span class="facts">
    <span>cycle <b id="cycle">–</b></span><span>fps <b id="fps">–</b></span>
    <span>uptime <b id="uptime">–</b></span><span>version <b id="version">–</b></span>
    <span id="conn">updated <b>–</b></span>
  </span>
</header>
<noscript><p>&nbsp;This page needs JavaScript; the raw data is at /api/status and /api/targets.</p></noscript>
<main>
  <section class="panel">
    <h2>Annotated frame</h2>
    <div id="frame-box"><img id="frame" alt="annotated frame" hidden><span id="noframe">no frame yet</span></div>
  </section>
  <div class="side">
    <section class="panel"><h2>Pick targets</h2><div class="scroll"><table id="targets"></table></div></section>
    <section class="panel"><h2>Not pickable <span id="rejected-count"></span></h2>
      <div class="scroll"><table id="rejected"></table></div></section>
    <section class="panel"><h2>Stage timings (ms)</h2><table id="timings"></table></section>
    <section class="panel"><h2>Faults</h2><table id="faults"></table></section>
    <section class="panel"><h2>Camera · markers · model</h2><table id="info"></table></section>
  </div>
</main>
<script>
"use strict";
const $ = (id) => document.getElementById(id);
let lastCycle, loadingFrame = false;

function decimals(v) {
  return Number.isInteger(v) ? 0 : Math.abs(v) < 10 ? 3 : 1;
}
function fmt(v, dec) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return v.toFixed(dec ?? decimals(v));
  if (Array.isArray(v)) return "[" + v.map((x) => fmt(x)).join(", ") + "]";
  if (typeof v === "object") return Object.entries(v).map(([k, x]) => k + ": " + fmt(x)).join(", ");
  return String(v);
}
function cell(row, text, cls, tag) {
  const c = document.createElement(tag || "td");
  c.textContent = text;
  if (cls) c.className = cls;
  row.appendChild(c);
  return c;
}
function fill(table, head, rows, emptyText) {
  table.replaceChildren();
  if (head) { const r = table.insertRow(); head.forEach(([h, cls]) => cell(r, h, cls, "th")); }
  if (!rows.length) cell(table.insertRow(), emptyText, "empty").colSpan = Math.max(1, (head || []).length);
  return rows.map(() => table.insertRow());
}
function uptime(s) {
  if (typeof s !== "number") return "–";
  const d = Math.floor(s / 86400), t = new Date(s * 1000).toISOString().substring(11, 19);
  return d ? d + " d " + t : t;
}
function renderStatus(s) {
  const st = $("state");
  st.textContent = s.state ?? "unknown";
  st.className = ["ok", "warn", "fault"].includes(s.level) ? s.level : "";  // the daemon's one rule, State.level
  $("code").textContent = s.state_code === undefined ? "" : "code " + s.state_code;
  $("message").textContent = s.message ?? "";
  $("cycle").textContent = fmt(s.cycle);
  $("fps").textContent = typeof s.fps === "number" ? s.fps.toFixed(1) : "–";
  $("uptime").textContent = uptime(s.uptime_s);
  $("version").textContent = fmt(s.version);
  const timings = Object.entries(s.timings_ms || {});
  const total = timings.reduce((a, [, ms]) => a + (Number(ms) || 0), 0);
  fill($("timings"), null, timings, "no timings yet").forEach((r, i) => {
    const [stage, ms] = timings[i];
    cell(r, stage); cell(r, Number(ms).toFixed(1), "num");
    const bar = document.createElement("div");
    bar.className = "bar";
    bar.style.width = (total ? 100 * ms / total : 0) + "%";
    cell(r, "", "barcell").appendChild(bar);
  });
  if (timings.length) { const r = $("timings").insertRow(); r.className = "total";
    cell(r, "total"); cell(r, total.toFixed(1), "num"); cell(r, ""); }
  const faults = Object.entries(s.faults || {});
  fill($("faults"), null, faults, "none").forEach((r, i) => {
    cell(r, faults[i][0]); cell(r, fmt(faults[i][1]), faults[i][1] ? "num bad" : "num");
  });
  const info = [];
  for (const key of ["camera", "markers", "model"]) {
    const v = s[key];
    if (v && typeof v === "object" && !Array.isArray(v)) {
      Object.entries(v).forEach(([k, x]) => info.push([key + " · " + k, x]));
    } else if (v !== undefined) info.push([key, v]);
  }
  fill($("info"), null, info, "–").forEach((r, i) => { cell(r, info[i][0]); cell(r, fmt(info[i][1])); });
}
function renderTable(table, rows, emptyText, markNext) {
  const cols = [];
  rows.forEach((t) => Object.keys(t).forEach((k) => { if (!cols.includes(k)) cols.push(k); }));
  // one number of decimals per column, so that 0.5 and 12 line up as 0.500 and 12.000
  const dec = cols.map((k) => Math.max(...rows.map((t) => typeof t[k] === "number" ? decimals(t[k]) : -1)));
  const head = [["#", "num"], ...cols.map((k, j) => [k, dec[j] >= 0 ? "num" : ""])];
  fill(table, rows.length ? head : null, rows, emptyText).forEach((r, i) => {
    if (markNext && i === 0) r.className = "next";
    cell(r, String(i + 1), "num");
    cols.forEach((k, j) => {
      const v = rows[i][k];
      cell(r, fmt(v, dec[j]), k === "reason" ? "bad" : typeof v === "number" ? "num" : "");
    });
  });
}
const OBJECT_KEYS = ["pickable", "reason", "reason_code"];
function without(o, keys) {
  return Object.fromEntries(Object.entries(o).filter(([k]) => !keys.includes(k)));
}
// /api/targets: the pick targets in pick order, then the objects that are not pickable, each with its reason
function renderObjects(objects) {
  const targets = objects.filter((o) => o.pickable !== false).map((o) => without(o, OBJECT_KEYS));
  const left = objects.filter((o) => o.pickable === false)
    .map((o) => ({ reason: o.reason, ...without(o, [...OBJECT_KEYS, "rank"]) }));
  renderTable($("targets"), targets, "no targets", true);
  renderTable($("rejected"), left, "none", false);
  $("rejected-count").textContent = left.length ? "(" + left.length + ")" : "";
}
function refreshFrame() {
  if (loadingFrame) return;
  loadingFrame = true;
  const next = new Image();
  next.onload = () => {
    next.id = "frame"; next.alt = "annotated frame";
    $("frame").replaceWith(next);
    $("noframe").hidden = true;
    loadingFrame = false;
  };
  next.onerror = () => { $("frame").hidden = true; $("noframe").hidden = false; loadingFrame = false; };
  next.src = "/snapshot.jpg?t=" + Date.now();
}
async function getJson(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(r.status + " " + (await r.text()).trim());
  return r.json();
}
function connection(ok, why) {
  $("conn").className = ok ? "" : "down";
  $("conn").lastChild.textContent = ok ? new Date().toTimeString().substring(0, 8) : "no data: " + why;
  document.body.classList.toggle("stale", !ok);
  if (!ok) $("state").className = "";  // a stale green badge must not look like a live one
}
async function poll() {
  try {
    const [s, objects] = await Promise.all([getJson("/api/status"), getJson("/api/targets")]);
    renderStatus(s);
    renderObjects(objects);
    if (s.cycle === undefined || s.cycle !== lastCycle) { lastCycle = s.cycle; refreshFrame(); }
    connection(true);
  } catch (e) {
    connection(false, e.message);
  } finally {
    setTimeout(poll, 1000);
  }
}
poll();
</script>
</body>
</html>
""".encode()
