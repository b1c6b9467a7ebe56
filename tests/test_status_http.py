"""Status HTTP server on loopback: every endpoint, 404/405/500, quiet logging, prompt stop, and the page in Chromium."""

from __future__ import annotations

import json
import re
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from email.message import Message
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from helpers.chromium import run_chromium

from daemon.annotate import draw_rboxes
from daemon.status_http import WORKERS, Metric, StatusServer, render_metrics

STATUS: dict[str, Any] = {
    "state": "picking", "state_code": 1, "healthy": True, "level": "ok", "message": "3 pickable pens, next seq 41",
    "cycle": 1234, "fps": 9.8,
    "timings_ms": {"capture": 1.2, "markers": 2.1, "detect": 3.4, "pose": 0.6, "select": 0.2, "publish": 0.1},
    "faults": {"camera_reconnects": 0, "markers_missing": 2},
    "camera": {"backend": "replay", "resolution": "640x480"}, "markers": {"seen": "0 2 3", "drift_px": 0.4},
    "model": {"name": "drbox-compact", "precision": "int8"}, "uptime_s": 3725.0, "version": "0.1.0",
}
TARGETS: list[dict[str, Any]] = [
    {"seq": 41, "x_m": 0.1234, "y_m": -0.2561, "z_m": 0.0453, "yaw_deg": 37.5, "tilt_deg": 14.37,
     "tilt_low_confidence": False, "score": 0.97, "status": "ready"},
    {"seq": 42, "x_m": 0.2010, "y_m": -0.1804, "z_m": 0.0391, "yaw_deg": -12.0, "tilt_deg": -6.5,
     "tilt_low_confidence": False, "score": 0.93, "status": "ready"},
    {"seq": 43, "x_m": 0.0702, "y_m": -0.3318, "z_m": 0.0312, "yaw_deg": 88.1, "tilt_deg": 0.0,
     "tilt_low_confidence": True, "score": 0.88, "status": "ready"},
    {"seq": 44, "x_m": 0.1502, "y_m": -0.2018, "z_m": 0.0215, "yaw_deg": 4.0, "tilt_deg": 31.0,
     "tilt_low_confidence": False, "score": 0.71, "status": "left", "pickable": False, "reason": "too_steep",
     "reason_code": 6},
]
METRICS = [
    Metric("binpick_cycles_total", "Perception cycles run.", "counter", 1234),
    Metric("binpick_stage_ms", "Last cycle's stage time.", "gauge", 3.4, {"stage": "detect"}),
    Metric("binpick_faults_total", "Faults by kind.", "counter", 2, {"kind": "markers_missing"}),
    Metric("binpick_stage_ms", "Last cycle's stage time.", "gauge", 1.2, {"stage": "capture"}),
]
EXPECTED_METRICS = """\
# HELP binpick_cycles_total Perception cycles run.
# TYPE binpick_cycles_total counter
binpick_cycles_total 1234
# HELP binpick_stage_ms Last cycle's stage time.
# TYPE binpick_stage_ms gauge
binpick_stage_ms{stage="detect"} 3.4
binpick_stage_ms{stage="capture"} 1.2
# HELP binpick_faults_total Faults by kind.
# TYPE binpick_faults_total counter
binpick_faults_total{kind="markers_missing"} 2
"""


def annotated_frame() -> bytes:
    """A camera-like JPEG: a bin with three coloured pens, outlined and labelled as the daemon would."""
    image = np.full((480, 640, 3), (70, 74, 78), np.uint8)
    cv2.rectangle(image, (90, 40), (550, 440), (150, 160, 165), -1)
    boxes = np.array([[240, 180, 140, 30, 37.5], [400, 260, 140, 30, -12.0], [300, 360, 140, 30, 88.1]])
    for (cx, cy, length, width, angle), colour in zip(boxes, [(0, 200, 255), (255, 120, 0), (80, 80, 230)],
                                                      strict=True):
        corners = cv2.boxPoints(((cx, cy), (length, width), -angle)).astype(np.int32)
        cv2.fillConvexPoly(image, corners, colour)
    image = draw_rboxes(image, boxes, labels=["#41 0.97", "#42 0.93", "#43 0.88"], thickness=2)
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    return buf.tobytes()


class FakeSource:
    """A StatusSource whose answers (and failures) the test sets."""

    def __init__(self) -> None:
        self.jpeg: bytes | None = annotated_frame()
        self.error: Exception | None = None
        self.status_value: dict[str, Any] = STATUS
        self.metrics_value: list[Metric] = METRICS

    def status(self) -> dict[str, Any]:
        if self.error is not None:
            raise self.error
        return self.status_value

    def targets(self) -> list[dict[str, Any]]:
        return TARGETS

    def annotated_jpeg(self) -> bytes | None:
        return self.jpeg

    def metrics(self) -> list[Metric]:
        return self.metrics_value


@pytest.fixture
def source() -> FakeSource:
    return FakeSource()


@pytest.fixture
def server(source: FakeSource) -> Iterator[StatusServer]:
    srv = StatusServer(source, "127.0.0.1", 0)
    srv.start()
    yield srv
    srv.stop()


def request(server: StatusServer, path: str, method: str = "GET") -> tuple[int, Message, bytes]:
    """(status code, headers, body) of one request; HTTP errors are answers too."""
    req = urllib.request.Request(server.url.rstrip("/") + path, method=method)
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return resp.status, resp.headers, resp.read()
    except urllib.error.HTTPError as err:
        with err:
            return err.code, err.headers, err.read()


def test_binds_loopback_ephemeral_port(server: StatusServer) -> None:
    host, port = server.address
    assert host == "127.0.0.1"
    assert port > 0
    assert server.url == f"http://127.0.0.1:{port}/"


def test_page(server: StatusServer) -> None:
    code, headers, body = request(server, "/")
    page = body.decode()
    assert code == 200
    assert headers["Content-Type"] == "text/html; charset=utf-8"
    assert headers["Cache-Control"] == "no-store"
    assert '<img id="frame"' in page
    assert all(s in page for s in ("/snapshot.jpg?t=", "/api/status", "/api/targets", 'id="state"'))
    assert "http://" not in page and "https://" not in page  # no external resources, no CDN
    assert "default-src 'none'" in headers["Content-Security-Policy"]


@pytest.mark.parametrize(("path", "expected"), [("/api/status", STATUS), ("/api/targets", TARGETS)])
def test_json_api(server: StatusServer, path: str, expected: Any) -> None:
    code, headers, body = request(server, path)
    assert code == 200
    assert headers["Content-Type"] == "application/json"
    assert headers["Cache-Control"] == "no-store"
    assert json.loads(body) == expected


def test_metrics_endpoint(server: StatusServer) -> None:
    code, headers, body = request(server, "/metrics")
    assert code == 200
    assert headers["Content-Type"] == "text/plain; version=0.0.4; charset=utf-8"
    assert body.decode() == EXPECTED_METRICS


def test_metrics_text_format_escaping_and_values() -> None:
    text = render_metrics([
        Metric("m", 'Help with \\ and\nnewline and "quotes".', "gauge", float("nan"), {"a": 'x\\y"z\nw', "b": "1"}),
        Metric("m", 'Help with \\ and\nnewline and "quotes".', "gauge", float("inf"), {"a": "2"}),
        Metric("m", 'Help with \\ and\nnewline and "quotes".', "gauge", float("-inf")),
        Metric("n", "Integers stay exact.", "counter", 2**53 + 1),
        Metric("n_f", "Floats round-trip.", "gauge", np.float64(0.1)),
    ])
    assert text == (
        '# HELP m Help with \\\\ and\\nnewline and "quotes".\n'
        "# TYPE m gauge\n"
        'm{a="x\\\\y\\"z\\nw",b="1"} NaN\n'
        'm{a="2"} +Inf\n'
        "m -Inf\n"
        "# HELP n Integers stay exact.\n"
        "# TYPE n counter\n"
        "n 9007199254740993\n"
        "# HELP n_f Floats round-trip.\n"
        "# TYPE n_f gauge\n"
        "n_f 0.1\n"
    )
    assert render_metrics([]) == ""


def test_metric_validation() -> None:
    with pytest.raises(ValueError, match="metric name"):
        Metric("2fast", "x", "gauge", 1)
    with pytest.raises(ValueError, match="type"):
        Metric("m", "x", "histogram", 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="label name"):
        Metric("m", "x", "gauge", 1, {"__reserved": "v"})
    with pytest.raises(ValueError, match="disagree"):
        render_metrics([Metric("m", "x", "gauge", 1, {"a": "1"}), Metric("m", "x", "counter", 1, {"a": "2"})])
    with pytest.raises(ValueError, match="duplicate"):
        render_metrics([Metric("m", "x", "gauge", 1, {"a": "1"}), Metric("m", "x", "gauge", 2, {"a": "1"})])


def test_snapshot(server: StatusServer, source: FakeSource) -> None:
    code, headers, body = request(server, "/snapshot.jpg?t=1712345678")
    assert code == 200
    assert headers["Content-Type"] == "image/jpeg"
    assert body == source.jpeg
    assert cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR).shape == (480, 640, 3)


def test_snapshot_before_first_frame(server: StatusServer, source: FakeSource) -> None:
    source.jpeg = None
    code, headers, body = request(server, "/snapshot.jpg")
    assert code == 503
    assert headers["Content-Type"] == "text/plain; charset=utf-8"
    assert body == b"no frame yet\n"


def test_healthz(server: StatusServer, source: FakeSource) -> None:
    code, headers, body = request(server, "/healthz")
    assert (code, headers["Content-Type"], body) == (200, "text/plain; charset=utf-8", b"ok picking\n")
    source.status_value = {**STATUS, "state": "camera_fault", "healthy": False, "message": "camera lost"}
    assert request(server, "/healthz")[::2] == (503, b"unhealthy camera_fault: camera lost\n")
    source.status_value = {k: v for k, v in STATUS.items() if k != "healthy"}  # a source that does not say
    assert request(server, "/healthz")[0] == 503


def test_head_has_headers_without_body(server: StatusServer) -> None:
    _, get_headers, get_body = request(server, "/api/status")
    code, headers, body = request(server, "/api/status", "HEAD")
    assert code == 200
    assert body == b""
    assert headers["Content-Type"] == "application/json"
    assert int(headers["Content-Length"]) == len(get_body) == int(get_headers["Content-Length"])


@pytest.mark.parametrize("path", ["/nope", "/api/status/", "/api", "/index.html", "/snapshot.png"])
def test_unknown_path_is_404(server: StatusServer, path: str) -> None:
    code, _, body = request(server, path)
    assert (code, body) == (404, b"not found\n")


@pytest.mark.parametrize("method", ["POST", "PUT", "DELETE", "PATCH", "OPTIONS", "BREW"])
@pytest.mark.parametrize("path", ["/", "/api/status", "/nope"])
def test_other_methods_are_405(server: StatusServer, method: str, path: str) -> None:
    code, headers, body = request(server, path, method)
    assert code == 405
    assert headers["Allow"] == "GET, HEAD"
    assert body == b"read-only: GET or HEAD\n"


def test_source_error_is_500_and_server_keeps_serving(server: StatusServer, source: FakeSource) -> None:
    source.error = RuntimeError("camera thread gone")
    code, headers, body = request(server, "/api/status")
    assert code == 500
    assert headers["Content-Type"] == "text/plain; charset=utf-8"
    assert body == b"status source failed: RuntimeError: camera thread gone\n"
    source.error = None
    assert request(server, "/api/status")[0] == 200


@pytest.mark.parametrize(("attribute", "bad"), [
    ("status_value", {"fps": float("nan")}),  # not JSON: a browser could not parse it
    ("metrics_value", [Metric("m", "x", "gauge", 1), Metric("m", "x", "counter", 2)]),
])
def test_invalid_source_data_is_500(server: StatusServer, source: FakeSource, attribute: str, bad: Any) -> None:
    setattr(source, attribute, bad)
    assert request(server, "/api/status" if attribute == "status_value" else "/metrics")[0] == 500
    assert request(server, "/healthz")[0] == (503 if attribute == "status_value" else 200)


def test_logging_is_quiet(server: StatusServer, source: FakeSource, capfd: pytest.CaptureFixture[str]) -> None:
    source.error = RuntimeError("boom")
    for path in ("/", "/api/status", "/nope"):
        request(server, path)
    with socket.create_connection(server.address, timeout=5) as sock:
        sock.sendall(b"NOT HTTP AT ALL\r\n\r\n")
        sock.recv(1024)
    out, err = capfd.readouterr()
    assert (out, err) == ("", "")


def test_stop_is_prompt_even_with_an_idle_client(source: FakeSource) -> None:
    srv = StatusServer(source, "127.0.0.1", 0)
    srv.start()
    address = srv.address
    with socket.create_connection(address, timeout=5):  # connected, never sends a request
        time.sleep(0.1)
        started = time.monotonic()
        srv.stop()
        assert time.monotonic() - started < 1.0
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(address, timeout=5).close()
    srv.stop()  # idempotent
    with pytest.raises(RuntimeError):
        _ = srv.address


def test_start_twice_is_an_error(server: StatusServer) -> None:
    with pytest.raises(RuntimeError, match="already"):
        server.start()


class BlockingStatus:
    """A status() that holds each request until released, counting how many are inside at once."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.lock = threading.Lock()
        self.inside = self.most_inside = 0

    def __call__(self) -> dict[str, Any]:
        with self.lock:
            self.inside += 1
            self.most_inside = max(self.most_inside, self.inside)
        self.release.wait(10)
        with self.lock:
            self.inside -= 1
        return STATUS


def wait_until(condition: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def test_requests_beyond_the_worker_count_wait_their_turn(server: StatusServer, source: FakeSource) -> None:
    blocking = BlockingStatus()
    source.status = blocking  # type: ignore[method-assign]
    clients = WORKERS + 24
    codes: list[int] = []
    threads = [threading.Thread(target=lambda: codes.append(request(server, "/api/status")[0]), daemon=True)
               for _ in range(clients)]
    threads_before = threading.active_count()
    for t in threads:
        t.start()
    try:
        assert wait_until(lambda: blocking.inside == WORKERS)
        time.sleep(0.3)  # the others had their chance to get in too
        assert blocking.most_inside == WORKERS
        assert threading.active_count() - threads_before <= clients + WORKERS  # the clients', and one per worker
    finally:
        blocking.release.set()
        for t in threads:
            t.join(10)
    assert codes == [200] * clients


def test_stop_is_prompt_with_every_worker_busy_and_clients_waiting(source: FakeSource) -> None:
    blocking = BlockingStatus()
    source.status = blocking  # type: ignore[method-assign]
    srv = StatusServer(source, "127.0.0.1", 0)
    srv.start()
    waiting = [socket.create_connection(srv.address, timeout=5) for _ in range(WORKERS + 3)]
    try:
        for s in waiting:
            s.sendall(b"GET /api/status HTTP/1.0\r\n\r\n")
        assert wait_until(lambda: blocking.inside == WORKERS)
        started = time.monotonic()
        srv.stop()
        assert time.monotonic() - started < 1.0
    finally:
        blocking.release.set()
        for s in waiting:
            s.close()


@pytest.mark.slow
def test_page_in_chromium(server: StatusServer, tmp_path: Path, require_tool: Callable[[str], str]) -> None:
    chromium = require_tool("chromium")
    dom = run_chromium(chromium, tmp_path, server.url, "--dump-dom").stdout
    assert re.search(r'<span id="state" class="ok">picking</span>', dom), dom[:3000]
    assert re.search(r'<img[^>]* src="/snapshot\.jpg\?t=\d+"', dom), "annotated frame not loaded"
    assert "3 pickable pens, next seq 41" in dom
    assert all(f"<td class=\"num\">{t['seq']}</td>" in dom for t in TARGETS)
    picks = re.search(r'<table id="targets">(.*?)</table>', dom, re.S)
    left_out = re.search(r'<table id="rejected">(.*?)</table>', dom, re.S)
    assert picks and left_out, dom[:3000]
    assert '<td class="num">44</td>' in left_out[1] and '<td class="bad">too_steep</td>' in left_out[1]
    assert '<td class="num">44</td>' not in picks[1] and "too_steep" not in picks[1]  # no target
    assert '<th class="num">tilt_deg</th>' in picks[1] and '<th>tilt_low_confidence</th>' in picks[1]  # the tilt
    assert all(f'<td class="num">{v}</td>' in picks[1] for v in ("14.370", "-6.500", "0.000"))
    assert '<td class="num">31</td>' in left_out[1]
    assert "detect" in dom and "markers_missing" in dom

    png = tmp_path / "status.png"
    run_chromium(chromium, tmp_path, server.url, f"--screenshot={png}")
    image = cv2.imread(str(png), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (900, 1280, 3)
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200  # text, tables and the JPEG, not a blank page
    assert image[:40].mean() < 60  # the dark header
    green = np.all(np.abs(image.astype(int) - (0x37, 0x7F, 0x1A)) <= 3, axis=2)  # the "ok" state badge (BGR)
    assert green[:80].sum() > 500


@pytest.mark.parametrize(("state", "level"), [("none_pickable", "warn"), ("no_markers", "warn"),
                                              ("camera_fault", "fault")])
@pytest.mark.slow
def test_the_page_colours_the_state_by_the_daemons_level(server: StatusServer, source: FakeSource, tmp_path: Path,
                                                         require_tool: Callable[[str], str], state: str,
                                                         level: str) -> None:
    source.status_value = {**STATUS, "state": state, "level": level}
    dom = run_chromium(require_tool("chromium"), tmp_path, server.url, "--dump-dom").stdout
    assert f'<span id="state" class="{level}">{state}</span>' in dom, dom[:3000]
