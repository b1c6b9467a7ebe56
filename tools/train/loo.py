"""Leave-one-frame-out figures of a fine-tune (``binpick train --loo DIR``): a handful of labelled real frames
cannot be split into a training and a test set, so each frame in turn is held out, the model fine-tuned on the
others (and the generated data) and evaluated on it by ``binpick eval``'s whole pipeline.

Each fold lives in ``OUT/loo/frame_NNNNNN/``: ``train/`` and ``held_out/`` (copies of DIR with only the other
frames, or only that frame, labelled), ``run/`` (the fine-tune), ``model.onnx`` (fp32, of ``last.pt``: the
held-out frame picks no checkpoint) and ``eval.json``; the figures over the folds go to ``OUT/loo.json``.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

from daemon.atomic import write_json_atomic
from daemon.recording import Recording
from tools.train.export import export_onnx, write_model
from tools.train.trainer import TrainConfig, load_checkpoint, train

SCORE_THRESHOLD, NMS_IOU, NMS_IOU_UNSURE = 0.5, 0.3, 0.4
"""The fold models' operating thresholds: ``binpick export``'s defaults."""


def labelled_frames(recording: Path) -> list[int]:
    """The indices of the recording's frames that carry objects (labelled, possibly as holding nothing)."""
    rec = Recording(recording)
    return [i for i in rec.indices if "objects" in rec.read_meta(i)]


def copy_labelled(recording: Path, dst: Path, keep: set[int]) -> Path:
    """A copy of ``recording`` at ``dst`` whose frames outside ``keep`` lose their objects (unlabelled)."""
    shutil.copytree(recording, dst)
    rec = Recording(dst)
    for i in rec.indices:
        meta = json.loads(rec.frame_path(i, "json").read_text())
        if i not in keep and meta.pop("objects", None) is not None:
            write_json_atomic(rec.frame_path(i, "json"), meta)
    return dst


def without(paths: list[str], recording: Path) -> list[str]:
    """``paths`` less any that is ``recording``: its frames are the folds' to hold out, never trained on whole."""
    return [p for p in paths if Path(p).resolve() != recording.resolve()]


def _figures(report: dict[str, Any]) -> dict[str, Any]:
    """What a fold reports: its objects, AP11 at ArIoU 0.5 and 0.7, the mean position error (null: none matched)."""
    return {"objects": report["objects"], "ap11_50": report["ap11"]["0.5"], "ap11_70": report["ap11"]["0.7"],
            "position_error_mm": report["pose"]["position_error_mm"]["mean"]}


def _mean(values: list[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return sum(known) / len(known) if known else None


def leave_one_out(cfg: TrainConfig, real: Path) -> dict[str, Any]:
    """Fine-tune one model per labelled frame of ``real`` without it, evaluate each on its held-out frame; the
    per-frame figures and their means, also written to ``OUT/loo.json``."""
    from tools.cli import main as cli  # the evaluation is binpick eval's, unchanged

    frames = labelled_frames(real)
    if len(frames) < 2:
        raise ValueError(f"--loo {real}: {len(frames)} labelled frame(s); leaving one out needs at least 2, one to "
                         "hold out and the others to fine-tune on (label more frames with binpick label)")
    folds = []
    others = without(cfg.data, real)
    for i in frames:
        root = Path(cfg.out) / "loo" / f"frame_{i:06d}"
        if root.exists():
            shutil.rmtree(root)
        train_rec = copy_labelled(real, root / "train", set(frames) - {i})
        held_out = copy_labelled(real, root / "held_out", {i})
        print(f"leave-one-frame-out: holding out frame {i} of {real}", flush=True)
        run = train(replace(cfg, data=[*others, str(train_rec)], val=[str(held_out)], out=str(root / "run")))
        model, meta = load_checkpoint(run.parent / "last.pt")
        onnx = root / "model.onnx"
        export_onnx(model, onnx, int(meta["priors"]["image_size"]))
        write_model(onnx, name=f"loo-frame-{i}", precision="fp32", meta=meta, score_threshold=SCORE_THRESHOLD,
                    nms_iou=NMS_IOU, nms_iou_unsure=NMS_IOU_UNSURE)
        report_path = root / "eval.json"
        if cli(["eval", "--dataset", str(held_out), "--json", str(report_path), "--model", str(onnx),
                "--threads", str(cfg.threads)]) != 0:
            raise ValueError(f"the evaluation of {onnx} on {held_out} failed")
        folds.append({"frame": i, **_figures(json.loads(report_path.read_text()))})
    summary = {"recording": str(real), "frames": len(folds), "folds": folds,
               "mean": {k: _mean([f[k] for f in folds]) for k in ("ap11_50", "ap11_70", "position_error_mm")}}
    write_json_atomic(Path(cfg.out) / "loo.json", summary)
    return summary


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The leave-one-frame-out figures as printed: one line per held-out frame, then the means."""
    def row(name: str, f: dict[str, Any]) -> str:
        pos = "-" if f["position_error_mm"] is None else f"{f['position_error_mm']:.1f} mm"
        return f"{name}: AP11@0.5 {f['ap11_50']:.3f}  AP11@0.7 {f['ap11_70']:.3f}  position error {pos}"

    return ([row(f"frame {f['frame']} ({f['objects']} objects)", f) for f in summary["folds"]]
            + [row(f"mean over {summary['frames']} held-out frames", summary["mean"])])
