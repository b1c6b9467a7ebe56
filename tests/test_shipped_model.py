"""The shipped model: loads with its card, finds the real pens of the paper's cell, works on fresh scenes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.env import PROJECT_ROOT

from daemon.annotate import GREEN, YELLOW, draw_rboxes, scale_rboxes
from daemon.config import Config
from daemon.detect.detector import Detector
from daemon.geometry.iou import ariou180_matrix
from daemon.markers import BoardPose
from daemon.perception import Perception
from daemon.picking import PickRules, candidates, fingers_clear, select_picks
from daemon.pose import Pose
from daemon.pose.tuning import DEFAULT_TUNING, PoseTuning
from daemon.reasons import Reason
from daemon.recording import Recording
from tools.synth.generate import generate

SHIPPED = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"


@pytest.fixture(scope="module")
def detector() -> Detector:
    return Detector(SHIPPED)


def test_shipped_model_card(detector: Detector) -> None:
    card = detector.card
    assert card.precision == "int8" and card.classes == ["pen"] and card.backbone == "compact"
    assert card.training["command"].startswith("binpick train") and card.gflops < 1.0
    assert SHIPPED.stat().st_size < 5e6
    assert card.rebox is not None and card.rebox.training["command"].startswith("binpick train-rebox")
    assert detector.reboxer is not None and (SHIPPED.parent / card.rebox.file).stat().st_size < 5e6


def _found(det_boxes: np.ndarray, gt: np.ndarray, threshold: float = 0.5) -> np.ndarray:
    """Per ground-truth box: is some detection at ArIoU180 >= threshold (detection turned to the GT)?"""
    if not len(det_boxes):
        return np.zeros(len(gt), bool)
    return (ariou180_matrix(det_boxes, gt) >= threshold).any(axis=0)


def _wall_side(depth_mm: np.ndarray, K: np.ndarray, board_pose: BoardPose, pose: Pose) -> int | None:
    """The side of a part (0: −v, 1: +v, as :func:`fingers_clear` orders its fingers) on which a bin wall's top
    stands beside its middle: depth higher than 40 mm (no pile of pens here is) within 60 mm of its axis; None if
    on neither side or both."""
    v, u = np.mgrid[0:depth_mm.shape[0], 0:depth_mm.shape[1]]
    ok = depth_mm > 0
    rays = np.c_[u[ok], v[ok], np.ones(ok.sum())] @ np.linalg.inv(K).T
    board = (rays * depth_mm[ok][:, None] - board_pose.t) @ board_pose.R
    yaw = np.deg2rad(pose.yaw_deg)
    offset = board[:, :2] - pose.position_mm[:2]
    along = offset @ [np.cos(yaw), np.sin(yaw)]
    across = offset @ [-np.sin(yaw), np.cos(yaw)]
    high = (np.abs(along) < 10) & (np.abs(across) < 60) & (-board[:, 2] > 40)
    sides = {int(a > 0) for a in across[high]}
    return sides.pop() if len(sides) == 1 else None


def test_real_frame_pens_are_refused_where_a_bin_wall_stands_beside_them(detector: Detector,
                                                                         real_scene: Path) -> None:
    """The paper's frame: each pen lies 10-20 mm from a wall of the bin (the walls' tops stand 15-55 mm from
    the pens' axes, in the colour image as in the depth). The default gripper has room on the floor side of the
    two highlighters (its fingertips half a pen above the floor), none on any pen's wall side: nothing is
    offered, for clearance."""
    rec = Recording(real_scene)
    frame = rec.read(0)
    perception = Perception.from_config(Config(), detector=detector, board=rec.info.board)
    result = perception.process(frame.color, frame.depth, frame.K, rec.info.camera.dist)
    assert result.view is not None and result.view.pose is not None and len(result.poses) == 3
    rules = PickRules()
    cands = candidates(result.detections, result.poses, perception.sizes_of(result.detections.class_ids))
    assert [c.grasp_depth_mm for c in cands] == [7.5] * 3  # half the default 15 mm thickness, as it always was
    sel = select_picks(cands, rules, depth_mm=frame.depth, K=frame.K, board_pose=result.view.pose)
    assert sel.order == [] and sel.rejected == dict.fromkeys(range(3), Reason.CLEARANCE)
    free_sides = 0
    for c in cands:
        wall = _wall_side(frame.depth, frame.K, result.view.pose, c.pose)
        assert wall is not None
        clear = fingers_clear(c.pose, frame.depth, frame.K, result.view.pose, rules.gripper, c.grasp_depth_mm)
        assert not clear[wall], f"a finger would come down on the wall beside the pen at {c.pose.position_mm}"
        free_sides += clear[1 - wall]
    assert free_sides >= 2


def test_real_frame_every_pen_found_and_no_false_positive(detector: Detector, real_scene: Path,
                                                          tmp_path: Path) -> None:
    """Acceptance on the real D455 frame: marker ID1 is hidden there, so the ROI comes from the board pose."""
    rec = Recording(real_scene)
    frame = rec.read(0)
    result = Perception(rec.info.board, detector).process(frame.color, frame.depth, frame.K)
    assert result.view is not None and result.view.predicted == (1,)
    gt = np.array([o.rbox for o in frame.objects])
    det = result.detections
    assert _found(det.boxes, gt).all(), f"missed pens: {det.boxes.round(1)} vs {gt}"
    matched = (ariou180_matrix(det.boxes, gt) >= 0.5).any(axis=1)
    assert matched.all(), f"false positives above {detector.score_threshold}: {det.boxes[~matched].round(1)}"
    picture = draw_rboxes(result.roi, gt, color=YELLOW, scale=2.0)
    picture = draw_rboxes(picture, scale_rboxes(det.boxes, 2.0), color=GREEN, thickness=2,
                          labels=[f"{s:.2f}" for s in det.scores])
    assert cv2.imwrite(str(tmp_path / "real_frame_detections.png"), picture)


def test_int8_model_computes_what_its_fp32_source_does_on_this_cpu(detector: Detector, real_scene: Path,
                                                                    tmp_path: Path) -> None:
    """int8 weights at full range overflow the 16-bit sums of a CPU without VNNI (AVX2), and the same model then
    scores other boxes than on the machine it was checked on (up to 0.42 apart, offsets 1.7 apart); with 7-bit
    weights the int8 model stays within 0.17 of fp32 everywhere, on any x86 CPU."""
    from daemon.detect.postprocess import class_probabilities
    from daemon.height_map import roi_height_map

    fp32 = Detector(SHIPPED.with_name("binpick-pens.onnx"))
    generate(tmp_path / "rec", 4, seed=6161, preset="paper", progress=False)
    frames = [(rec, f) for rec in (Recording(real_scene), Recording(tmp_path / "rec")) for f in rec]
    sure = 0
    for rec, f in frames:
        result = Perception(rec.info.board, detector).process(f.color, f.depth, f.K)
        height = roi_height_map(f.depth, result.view.H, f.K, result.view.pose, detector.size)
        (loc8, conf8), (loc32, conf32) = detector.infer(result.roi, height), fp32.infer(result.roi, height)
        score8, score32 = (class_probabilities(c)[:, 1] for c in (conf8, conf32))
        assert np.abs(score8 - score32).max() < 0.25
        on_pen = score32 > 0.5
        assert np.abs(loc8[on_pen] - loc32[on_pen]).max() < 0.8
        sure += int(on_pen.sum())
    assert sure > 100


def test_fresh_generated_scenes(detector: Detector, tmp_path: Path) -> None:
    """A regression guard on 8 fresh paper-like frames (the full figures come from `binpick eval`)."""
    generate(tmp_path / "fresh", 8, seed=424242, preset="paper", progress=False)
    rec = Recording(tmp_path / "fresh")
    perception = Perception(rec.info.board, detector)
    found = total = false = 0
    for f in rec:
        result = perception.process(f.color, f.depth, f.K)
        gt = np.array([o.rbox for o in f.objects]).reshape(-1, 5)
        easy = np.array([not o.difficult for o in f.objects], bool)
        found += int(_found(result.detections.boxes, gt[easy]).sum())
        total += int(easy.sum())
        if len(result.detections):
            false += int((~(ariou180_matrix(result.detections.boxes, gt) >= 0.5).any(axis=1)).sum()) if len(gt) \
                else len(result.detections)
    assert total > 15
    assert found / total >= 0.9 and false <= 0.1 * total


def test_eval_threshold_leaves_the_daemons_detections_and_poses_as_they_are(detector: Detector,
                                                                            tmp_path: Path) -> None:
    """``binpick eval`` keeps detections down to 0.05 for the PR curve; those above the operating threshold,
    their boxes and their poses must still be exactly what the daemon (cut at that threshold) computes, or the
    figures would describe another pipeline. The low-score boxes neither vote nor hide depth."""
    generate(tmp_path / "rec", 10, seed=8080, preset="paper", progress=False)
    rec = Recording(tmp_path / "rec")
    daemon = Perception(rec.info.board, detector)
    evaluation = Perception(rec.info.board, Detector(SHIPPED, score_threshold=0.05))
    compared = 0
    for f in rec:
        sure, every = daemon.process(f.color, f.depth, f.K), evaluation.process(f.color, f.depth, f.K)
        n = len(sure.detections)
        assert len(every.detections) > n  # the tail exists, or nothing is tested
        np.testing.assert_array_equal(every.detections.scores[:n], sure.detections.scores)
        np.testing.assert_allclose(every.detections.boxes[:n], sure.detections.boxes, atol=1e-9)
        np.testing.assert_allclose([p.position_mm for p in every.poses[:n]], [p.position_mm for p in sure.poses],
                                   atol=1e-6)
        compared += n
    assert compared > 20
    # a daemon cut lower keeps exactly the evaluation's boxes above its cut: each PR-curve point is a daemon's,
    # though the looser NMS applies below the operating threshold
    lower = Perception(rec.info.board, Detector(SHIPPED, score_threshold=0.3))
    unsure = 0
    for f in list(rec)[:5]:
        cut, every = lower.process(f.color, f.depth, f.K), evaluation.process(f.color, f.depth, f.K)
        np.testing.assert_array_equal(cut.detections.scores, every.detections.scores[every.detections.scores > 0.3])
        unsure += int(np.count_nonzero(cut.detections.scores <= detector.sure_score))
    assert unsure > 0


def test_boxes_whose_depth_shows_the_floor_are_dropped_and_no_pen_with_them(tmp_path: Path) -> None:
    """Between the pens of a pile the network scores boxes over the bin floor; a part's top lies at least half its
    thickness above the table, so those boxes go, and no pen is lost with them."""
    generate(tmp_path / "rec", 8, seed=9191, preset="paper", progress=False)
    rec = Recording(tmp_path / "rec")
    detector = Detector(SHIPPED, score_threshold=0.05)
    perception = Perception(rec.info.board, detector)
    keeping_all = Perception(rec.info.board, detector, tuning={1: PoseTuning(floor_share=-np.inf)})
    floor_mm = DEFAULT_TUNING.floor_share * perception.part_thickness_mm
    dropped = 0
    for f in rec:
        kept = perception.process(f.color, f.depth, f.K)
        every = keeping_all.process(f.color, f.depth, f.K)
        on_floor = np.array([not p.low_confidence and p.position_mm[2] < floor_mm for p in every.poses], bool)
        assert not any(not p.low_confidence and p.position_mm[2] < floor_mm for p in kept.poses)
        assert len(kept.detections) == len(every.detections) - int(on_floor.sum())
        gt = np.array([o.rbox for o in f.objects]).reshape(-1, 5)
        if on_floor.any() and len(gt):  # a pen a dropped box overlaps is still found, by a box over the pen
            assert _found(kept.detections.boxes, gt)[_found(every.detections.boxes[on_floor], gt)].all()
        dropped += int(on_floor.sum())
    assert dropped > 10


def test_eval_lists_and_draws_the_largest_position_errors(tmp_path: Path) -> None:
    """``binpick eval --worst N``: the N matched objects farthest off, largest first, the first of them the
    report's maximum, and with ``--plots`` a picture of each of their frames."""
    import json

    from tools.cli import main as cli

    generate(tmp_path / "rec", 4, seed=5151, preset="paper", progress=False)
    out, plots = tmp_path / "eval.json", tmp_path / "plots"
    assert cli(["eval", "--dataset", str(tmp_path / "rec"), "--model", str(SHIPPED), "--json", str(out),
                "--plots", str(plots), "--annotate", "0", "--worst", "3"]) == 0
    report = json.loads(out.read_text())
    worst = report["worst_position_errors"]
    errors = [w["position_error_mm"] for w in worst]
    assert len(worst) == 3 and errors == sorted(errors, reverse=True)
    assert errors[0] == pytest.approx(report["pose"]["position_error_mm"]["max"], abs=0.01)
    assert {p.name for p in plots.glob("worst_*.png")} == {f"worst_{w['frame']}.png" for w in worst}


def test_eval_reports_the_picks_the_daemon_would_offer(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``binpick eval``: the picks the daemon would offer lie on pens; ``--config`` takes the rules of a daemon
    configuration, and a broken one is refused naming its key."""
    import json

    from tools.cli import main as cli

    generate(tmp_path / "rec", 4, seed=5252, preset="paper", progress=False)
    out, rec = tmp_path / "eval.json", str(tmp_path / "rec")
    assert cli(["eval", "--dataset", rec, "--model", str(SHIPPED), "--json", str(out)]) == 0
    picks = json.loads(out.read_text())["picks"]
    assert picks["rules"]["min_score"] == 0.6 and picks["frames"] == 4 and picks["frames_with_pick"] >= 3
    assert picks["all"]["picks"] >= picks["frames_with_pick"] and picks["all"]["over_15_mm"] == 0
    assert picks["first"]["position_error_mm"]["max"] < 5.0
    config = tmp_path / "cell.toml"
    config.write_text((PROJECT_ROOT / "config" / "example.toml").read_text().replace("min_score = 0.6",
                                                                                    "min_score = 0.99"))
    capsys.readouterr()
    assert cli(["eval", "--dataset", rec, "--model", str(SHIPPED), "--json", str(out), "--config", str(config)]) == 0
    picks = json.loads(out.read_text())["picks"]
    assert picks["rules"]["min_score"] == 0.99 and picks["frames_with_pick"] == 0 and picks["all"]["picks"] == 0
    assert picks["first"]["position_error_mm"]["mean"] is None  # no pick: null, not a perfect-looking 0.0 mm
    assert "first pick mean n/a / max n/a mm" in capsys.readouterr().out
    config.write_text(config.read_text().replace("min_score = 0.99", 'min_score = "high"'))
    capsys.readouterr()
    assert cli(["eval", "--dataset", rec, "--model", str(SHIPPED), "--json", str(out), "--config", str(config)]) == 2
    assert "picking.min_score" in capsys.readouterr().err


def test_bench_writes_the_formats_report(tmp_path: Path) -> None:
    from tools.cli import main as cli

    generate(tmp_path / "rec", 2, seed=5, preset="paper", progress=False)
    out = tmp_path / "bench.json"
    assert cli(["bench", "--dataset", str(tmp_path / "rec"), "--model", str(SHIPPED), "--json", str(out),
                "--frames", "8"]) == 0
    import json

    report = json.loads(out.read_text())
    assert set(report) >= {"frames", "threads", "stages_ms", "fps", "model", "prior_matching_s_per_1000_images"}
    assert set(report["stages_ms"]) == {"markers", "warp", "infer", "decode_nms", "pose", "total"}
    assert all(set(v) == {"median", "p95"} and v["median"] >= 0 for v in report["stages_ms"].values())
    assert report["frames"] == 8 and report["threads"] == 2 and report["fps"] > 0
    assert report["prior_matching_s_per_1000_images"] > 0
    assert set(report["cpu"]) == {"model", "vnni", "avx2"} and report["cpu"]["model"]


def test_bench_times_a_baseline_model_in_the_same_run(tmp_path: Path) -> None:
    from tools.cli import main as cli

    generate(tmp_path / "rec", 2, seed=5, preset="paper", progress=False)
    out, fp32 = tmp_path / "bench.json", SHIPPED.with_name("binpick-pens.onnx")
    assert cli(["bench", "--dataset", str(tmp_path / "rec"), "--model", str(SHIPPED), "--baseline", str(fp32),
                "--json", str(out), "--frames", "6"]) == 0
    import json

    report = json.loads(out.read_text())
    base = report["baseline"]
    assert report["model"] == str(SHIPPED) and report["precision"] == "int8"
    assert base["model"] == str(fp32) and base["precision"] == "fp32" and base["fps"] > 0
    assert set(base["stages_ms"]) == set(report["stages_ms"])
    assert report["total_ms_median_minus_baseline"] == pytest.approx(
        report["stages_ms"]["total"]["median"] - base["stages_ms"]["total"]["median"], abs=1e-3)
    assert cli(["bench", "--dataset", str(tmp_path / "rec"), "--baseline", str(tmp_path / "none.onnx"),
                "--json", str(tmp_path / "b2.json"), "--frames", "2"]) == 1  # a missing model: a runtime failure
    assert not (tmp_path / "b2.json").exists()


def test_bench_names_the_cpu_and_whether_it_has_vnni() -> None:
    from daemon.detect.cpu import cpu_summary

    xeon = "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Platinum\nflags\t\t: fpu sse2 avx2 avx512f avx512_vnni\n"
    epyc = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse2 avx2\n\nprocessor\t: 1\n"
    assert cpu_summary(xeon) == {"model": "Intel(R) Xeon(R) Platinum", "vnni": True, "avx2": True}
    assert cpu_summary(epyc) == {"model": "AMD EPYC", "vnni": False, "avx2": True}
    assert cpu_summary("") == {"model": "unknown", "vnni": False, "avx2": False}
