"""Generate synthetic recordings: scene sampling → ray casting → sensor models → ground truth → files.

Frame ``i`` of seed ``s`` is drawn from its own generator ``default_rng([s, i])``, so a dataset is the same
whatever the number of workers, and any single frame can be regenerated alone. A preset with families draws
each frame's families from that generator's child and records them in the frame's ``synthetic.families``.
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from daemon.board import Board
from daemon.recording import CameraInfo, GroundTruthObject, RecordingInfo, RecordingWriter
from tools.synth.groundtruth import ground_truth
from tools.synth.presets import PRESETS, Preset, draw_families
from tools.synth.render import render
from tools.synth.scene import HEIGHT, WIDTH, Scene, sample_scene
from tools.synth.sensor import color_image, depth_image

FRAME_PERIOD_S = 1.0 / 15.0


@dataclass
class SyntheticFrame:
    """One generated frame with its ground truth, the true camera pose (board → camera) and its scene."""

    color: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    objects: list[GroundTruthObject]
    extra: dict[str, Any]
    scene: Scene
    ids: np.ndarray
    """The render's object-id buffer (``render.TABLE``, ``render.BIN`` incl. clutter, ``render.PEN_ID0`` + i)."""


def generate_frame(seed: int, index: int, preset: Preset, board: Board, roi_size_px: int = 300) -> SyntheticFrame:
    """Render frame ``index`` of the dataset with ``seed``."""
    rng = np.random.default_rng([seed, index])
    frame_preset, families = draw_families(preset, rng.spawn(1)[0])
    scene = sample_scene(rng, frame_preset, board)
    r = render(scene)
    color = color_image(rng, scene, r)
    depth = depth_image(rng, scene, r)
    objects = ground_truth(scene, r, roi_size_px)
    floor = scene.bin.floor_origin
    extra = {
        "synthetic": {
            "preset": preset.name,
            "seed": seed,
            "camera_pose": {"R": scene.camera.R.tolist(), "t": scene.camera.t.tolist()},
            "baseline_mm": scene.camera.baseline_mm,
            "bin_floor": {"point_mm": floor.tolist(), "normal": (-scene.bin.frame[:, 2]).tolist()},
        }
    }
    if families:
        extra["synthetic"]["families"] = families
    if preset.parts:
        extra["synthetic"]["parts"] = [spec.name for spec in preset.parts]
    return SyntheticFrame(color, depth, scene.camera.K, objects, extra, scene, r.ids)


def _write_one(job: tuple[Path, int, int, Preset, Board, int, RecordingInfo]) -> int:
    out, seed, index, preset, board, roi_size, info = job
    f = generate_frame(seed, index, preset, board, roi_size)
    writer = RecordingWriter.existing(out, info)
    writer.write(index, f.color, f.depth, timestamp_s=index * FRAME_PERIOD_S, K=f.K, objects=f.objects,
                 extra=f.extra)
    return len(f.objects)


def recording_info(preset: Preset, board: Board, roi_size_px: int = 300) -> RecordingInfo:
    """recording.json of a synthetic dataset; K is per frame (each scene draws its own camera)."""
    fx = float(np.mean(preset.fx))
    K = np.array([[fx, 0, (WIDTH - 1) / 2], [0, fx, (HEIGHT - 1) / 2], [0, 0, 1.0]])
    return RecordingInfo("synthetic", CameraInfo(WIDTH, HEIGHT, K), board, roi_size_px)


def generate(out: str | Path, frames: int, seed: int, preset: str | Preset = "paper", board: Board | None = None,
             workers: int = 1, roi_size_px: int = 300, progress: bool = True) -> int:
    """Write a ``frames``-frame recording to ``out``; returns the number of objects written.

    ``preset`` is a name of ``PRESETS`` or a preset (e.g. narrowed by ``presets.with_families``).
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise ValueError(f"unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
        preset = PRESETS[preset]
    board = board or Board()
    out = Path(out)
    info = recording_info(draw_families(preset, np.random.default_rng([seed, 0]).spawn(1)[0])[0], board,
                          roi_size_px)  # with camera families: frame 0's camera (every frame has its own K)
    RecordingWriter(out, info)
    jobs = [(out, seed, i, preset, board, roi_size_px, info) for i in range(frames)]
    bar = tqdm(total=frames, desc=f"synth {preset.name}", unit="frame", disable=not progress)
    total = 0
    with bar:
        if workers <= 1:
            for job in jobs:
                total += _write_one(job)
                bar.update()
        else:
            with ProcessPoolExecutor(max_workers=min(workers, os.cpu_count() or 1)) as pool:
                for n in pool.map(_write_one, jobs, chunksize=1):
                    total += n
                    bar.update()
    return total
