"""Benchmark the perception cycle (``binpick bench``): per-stage latency, fps, prior matching (FORMATS.md §4).

Frames are read into memory first, so disk speed is not measured; a few warm-up cycles are not counted.
The cycle is the daemon's own, built by its code from ``--config`` (``[detector]`` with its threshold, ``[pose]``,
``[roi]``; the recording's board and lens distortion), or from the built-in defaults (the model card's operating
threshold). ``--baseline MODEL`` times a second model in the same run, cycle for cycle in alternating order, so that
both meet the same machine; the report then has its figures and the difference.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from tqdm import tqdm

from daemon.atomic import write_json_atomic
from daemon.detect.cpu import this_cpu
from daemon.perception import STAGES, Perception
from daemon.recording import Recording
from daemon.stage_timer import StageTimer, StageTimes
from tools import pipeline_args
from tools.cli import int_at_least
from tools.priors_cmd import load_ground_truth, matching_row

WARMUP = 5


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="a recording (labels optional)")
    parser.add_argument("--json", required=True, help="where to write the FORMATS.md §4 report")
    parser.add_argument("--frames", type=int_at_least(1), default=200, help="cycles to time (frames repeat)")
    pipeline_args.add_arguments(parser, "the daemon configuration whose cycle is timed: [detector], [pose], [roi] "
                                        "(default: the built-in defaults)")
    parser.add_argument("--baseline", metavar="MODEL",
                        help="also time this model (with its card) in the same run, alternating with the first, and "
                             "report both and the difference")


def _stages(times: StageTimes) -> dict[str, dict[str, float]]:
    median, p95 = times.median(), times.percentile(95)
    return {s: {"median": median[s], "p95": p95[s]} for s in STAGES}


def main(args: argparse.Namespace) -> int:
    try:
        config = pipeline_args.with_options(pipeline_args.configured(args), args)
        rec = Recording(args.dataset)
        perception = Perception.from_config(config, board=rec.info.board)
        baseline = None if args.baseline is None else Perception.from_config(
            dataclasses.replace(config, detector=dataclasses.replace(config.detector, model=args.baseline)),
            board=rec.info.board)
    except pipeline_args.STARTUP_ERRORS as e:
        return pipeline_args.startup_failure(e)
    detector = perception.detector
    frames = [rec.read(i) for i in tqdm(rec.indices[: args.frames], desc="load", unit="frame", disable=None)]
    dist = rec.info.camera.dist
    pipelines = [perception] if baseline is None else [perception, baseline]
    for f in frames[:WARMUP]:
        for p in pipelines:
            p.process(f.color, f.depth, f.K, dist)
    times = [StageTimes(STAGES) for _ in pipelines]
    walls_ms = [0.0 for _ in pipelines]
    for n in tqdm(range(args.frames), desc="bench", unit="cycle", disable=None):
        f = frames[n % len(frames)]
        for k in (range(len(pipelines)) if n % 2 == 0 else reversed(range(len(pipelines)))):
            cycle = StageTimer()
            times[k].add(pipelines[k].process(f.color, f.depth, f.K, dist).timings_ms)
            walls_ms[k] += cycle.lap("cycle")
    _, labels = load_ground_truth(Path(args.dataset), detector.size)
    matching = matching_row(detector.card.priors, labels)["s_per_1000_images"] if labels else None
    report = {
        "frames": args.frames,
        "threads": args.threads,
        "stages_ms": _stages(times[0]),
        "fps": round(args.frames / (walls_ms[0] / 1e3), 2),
        "model": str(detector.model_path),
        "prior_matching_s_per_1000_images": None if matching is None else round(float(matching), 3),
        "precision": detector.card.precision,
        "cpu": this_cpu(),
    }
    if baseline is not None:
        report["baseline"] = {"model": str(baseline.detector.model_path), "precision": baseline.detector.card.precision,
                              "stages_ms": _stages(times[1]), "fps": round(args.frames / (walls_ms[1] / 1e3), 2)}
        report["total_ms_median_minus_baseline"] = round(
            report["stages_ms"]["total"]["median"] - report["baseline"]["stages_ms"]["total"]["median"], 3)
    write_json_atomic(args.json, report)
    cpu = report["cpu"]
    print(f"{args.frames} cycles, {args.threads} threads, {detector.card.precision}, {cpu['model']} "
          f"({'VNNI' if cpu['vnni'] else 'no VNNI'}): " + ", ".join(
        f"{s} {report['stages_ms'][s]['median']:.2f}" for s in STAGES) + f" ms (median); {report['fps']} fps")
    if baseline is not None:
        print(f"baseline {report['baseline']['model']}: total {report['baseline']['stages_ms']['total']['median']:.2f} "
              f"ms (median), {report['baseline']['fps']} fps; difference "
              f"{report['total_ms_median_minus_baseline']:+.2f} ms")
    if matching is not None:
        print(f"prior matching: {matching:.2f} s per 1000 images")
    print(f"report: {args.json}")
    return 0
