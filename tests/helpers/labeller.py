"""The labeller under test: a small recording to label, the real server on a free loopback port, its JSON API."""

from __future__ import annotations

import json
import shutil
import urllib.error
import urllib.request
from argparse import Namespace
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from daemon.perception import Perception
from daemon.recording import Recording
from tools import pipeline_args
from tools.cli import main as cli
from tools.labels.label_server import LabelServer
from tools.labels.labeller import Labeller


def synth_recording(out: Path) -> Path:
    """Two generated frames of the paper's cell, as ``binpick synth`` writes them (both with ground truth)."""
    assert cli(["synth", "--out", str(out), "--frames", "2", "--seed", "1", "--preset", "paper", "--quiet"]) == 0
    return out


def copy_unlabelled(src: Path, dst: Path, frames: tuple[int, ...]) -> dict[int, list[dict[str, Any]]]:
    """Copy the recording ``src`` to ``dst`` with ``frames`` stripped of their objects, as ``binpick record``
    leaves them; returns the objects taken out, per frame."""
    shutil.copytree(src, dst)
    taken = {}
    for i in frames:
        path = dst / "frames" / f"{i:06d}.json"
        meta = json.loads(path.read_text())
        taken[i] = meta.pop("objects")
        path.write_text(json.dumps(meta, indent=2))
    return taken


@contextmanager
def serving(recording: Path) -> Iterator[str]:
    """The labeller on ``recording`` with the shipped model, served on 127.0.0.1 port 0; yields its URL."""
    rec = Recording(recording)
    args = Namespace(config=None, model=None, threads=2, no_second_stage=False, score_threshold=None, nms_iou=None,
                     nms_iou_unsure=None)
    config = pipeline_args.with_options(pipeline_args.configured(args), args)
    server = LabelServer(Labeller(rec, Perception.from_config(config, board=rec.info.board)), "127.0.0.1", 0).start()
    try:
        yield server.url
    finally:
        server.stop()


def get_json(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=60) as r:
        return json.load(r)


def post(url: str, body: bytes | str | Any) -> tuple[int, Any]:
    """POST ``body`` (bytes or text as is, anything else as JSON): the status and the decoded JSON answer."""
    data = body if isinstance(body, bytes) else body.encode() if isinstance(body, str) else json.dumps(body).encode()
    request = urllib.request.Request(url, data=data, method="POST", headers={"Content-Type": "application/json"})
    try:
        with urllib.request.urlopen(request, timeout=60) as r:
            return r.status, json.load(r)
    except urllib.error.HTTPError as e:
        with e:
            return e.code, json.load(e)
