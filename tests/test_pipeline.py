"""One pipeline from one configuration: the daemon, ``binpick eval`` and ``binpick bench`` build the same
perception (lens distortion, ``[pose]`` part sizes, ``[detector]`` thresholds), and ``[roi] size_px`` is the
model's."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT

from daemon.config import load_config
from daemon.detect.model_card import ModelError
from daemon.perception import Perception
from daemon.recording import Recording, RecordingWriter
from daemon.service import Service
from tools import eval_cmd, pipeline_args
from tools.cli import build_parser
from tools.cli import main as cli
from tools.synth.generate import generate

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"
DIST = np.array([-0.12, 0.06, 0.0015, -0.001, 0.0])
"""A barrel lens, stronger than a D455's colour lens (k1 about -0.05), so that ignoring it shows."""


def distort(image: np.ndarray, K: np.ndarray, dist: np.ndarray, interpolation: int) -> np.ndarray:
    """What a lens with ``dist`` makes of the ideal (pinhole) ``image``: each pixel of the result samples the
    ideal image where its undistorted ray lands."""
    h, w = image.shape[:2]
    grid = np.stack(np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(grid, K, dist, P=K).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(image, ideal[..., 0], ideal[..., 1], interpolation)


@pytest.fixture(scope="module")
def distorted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A one-frame paper scene seen through the barrel lens, with the lens in its recording.json (and the
    labels of the ideal scene: eval evaluates labelled frames)."""
    root = tmp_path_factory.mktemp("pipeline")
    generate(root / "ideal", 1, seed=77, preset="paper", progress=False)
    ideal = Recording(root / "ideal")
    f = ideal.read(0)
    info = dataclasses.replace(ideal.info, camera=dataclasses.replace(ideal.info.camera, dist=DIST))
    RecordingWriter(root / "rec", info).write(0, distort(f.color, f.K, DIST, cv2.INTER_LINEAR),
                                              distort(f.depth, f.K, DIST, cv2.INTER_NEAREST), timestamp_s=0.0, K=f.K,
                                              objects=f.objects)
    return root / "rec"


def _config(folder: Path, recording: Path, extra: str = "") -> Path:
    cfg = folder / "cell.toml"
    cfg.write_text(f'[camera.replay]\npath = "{recording}"\n[detector]\nmodel = "{MODEL}"\n'
                   f"[status]\nenabled = false\n{extra}")
    return cfg


def _eval_frame(cfg: Path, recording: Path, *flags: str) -> tuple[np.ndarray, np.ndarray]:
    """``binpick eval``'s boxes and pick points on the recording's one frame, at the daemon's threshold."""
    args = build_parser(["eval"]).parse_args(["eval", "--dataset", str(recording), "--json", "unused.json",
                                               "--config", str(cfg), "--score-threshold", "0.5", *flags])
    config = pipeline_args.with_options(pipeline_args.configured(args), args)
    rec = Recording(recording)
    perception = Perception.from_config(config, board=rec.info.board)
    frames, *_ = eval_cmd._recording_frames(args, rec, perception, config.picking, None,
                                            perception.detector.sure_score, list(perception.detector.card.classes))
    return frames[0].det_boxes, frames[0].det_position_mm


def test_a_daemon_cycle_and_eval_see_a_distorted_frame_alike(distorted: Path, tmp_path: Path) -> None:
    """The lens distortion reaches the daemon through the camera (here the replay of recording.json's) as it
    reaches eval: the same boxes and pick points; without it they would be millimetres off."""
    cfg = _config(tmp_path, distorted)
    service = Service(load_config(cfg))
    service.listeners.append(lambda _: service.stop())  # one cycle
    service.run()
    cycle = service.latest
    assert cycle is not None and cycle.targets and cycle.state.name == "READY"
    boxes, positions = _eval_frame(cfg, distorted)
    for t in cycle.targets:
        k = int(np.argmin(np.abs(boxes - np.array(t.rbox_roi)).sum(axis=1)))
        np.testing.assert_allclose(boxes[k], t.rbox_roi, atol=1e-9)
        np.testing.assert_allclose(positions[k], t.position_mm, atol=1e-9)
    f = Recording(distorted).read(0)
    pinhole = Perception.from_config(load_config(cfg), detector=service.detector).process(f.color, f.depth, f.K)
    off = min(np.linalg.norm(np.subtract(p.position_mm, cycle.targets[0].position_mm)) for p in pinhole.poses)
    assert off > 1.0, "the lens makes no difference: the test would not see it ignored"


def test_eval_with_a_config_takes_its_part_sizes(distorted: Path, tmp_path: Path) -> None:
    """``[pose]`` part sizes change eval's poses as they change the daemon's."""
    rec = distorted.parent / "ideal"
    default = _config(tmp_path, rec)
    (tmp_path / "thick").mkdir()
    thick = _config(tmp_path / "thick", rec, "[pose]\npart_thickness_mm = 30.0\npart_length_mm = 0.0\n")
    _, before = _eval_frame(default, rec)
    _, after = _eval_frame(thick, rec)
    f = Recording(rec).read(0)
    daemon = Service(load_config(thick)).perception.process(f.color, f.depth, f.K, Recording(rec).info.camera.dist)
    np.testing.assert_allclose(after, [p.position_mm for p in daemon.poses], atol=1e-9)
    assert np.abs(after - before).max() > 1.0


def test_eval_and_bench_refuse_a_roi_size_that_is_not_the_models(distorted: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """``[roi] size_px`` is the model's input size or refused, naming the key: by eval, bench, the daemon at
    start and ``config check``."""
    cfg = _config(tmp_path, distorted, "[roi]\nsize_px = 256\n")
    for command in ("eval", "bench"):
        capsys.readouterr()
        assert cli([command, "--dataset", str(distorted), "--json", str(tmp_path / "o.json"),
                    "--config", str(cfg)]) == 1
        err = capsys.readouterr().err
        assert "roi.size_px = 256" in err and "300 x 300" in err
    with pytest.raises(ModelError, match=r"roi\.size_px = 256"):
        Service(load_config(cfg))
    assert cli(["config", "check", str(cfg)]) == 2
    assert "roi.size_px = 256" in capsys.readouterr().err


def test_bench_times_the_configured_pipeline(distorted: Path, tmp_path: Path) -> None:
    """``binpick bench --config``: the configuration's model, without ``--model``."""
    cfg = _config(tmp_path, distorted)
    out = tmp_path / "bench.json"
    assert cli(["bench", "--dataset", str(distorted), "--json", str(out), "--config", str(cfg), "--frames", "6"]) == 0
    report = json.loads(out.read_text())
    assert report["model"] == str(MODEL) and report["frames"] == 6
