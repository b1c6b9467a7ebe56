"""DRBox-v2 priors, ArIoU180 matching (checked against shapely polygons), box encoding, and ``binpick priors``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

from daemon.detect.encoding import VARIANCES, decode, encode
from daemon.detect.priors import (
    IGNORED,
    NEGATIVE,
    PriorConfig,
    derive_sizes_from_labels,
    make_priors,
    match_priors,
    prior_count,
)
from daemon.geometry.iou import ariou180_matrix
from daemon.geometry.rbox import normalize_rbox, rbox_to_corners
from tools.cli import main as cli_main
from tools.labels.rbox_set import RboxSetWriter
from tools.synth.generate import generate

PEN = (150.0, 140.0, 78.0, 18.0, 33.0)


def polygon_ariou(prior: np.ndarray, gt: np.ndarray) -> float:
    """Reference ArIoU180: shapely IoU of the prior turned to the GT's angle with the GT, times |cos Δθ|."""
    turned = Polygon(rbox_to_corners([*prior[:4], gt[4]]))
    target = Polygon(rbox_to_corners(gt))
    iou = turned.intersection(target).area / turned.union(target).area
    return iou * abs(np.cos(np.deg2rad(prior[4] - gt[4])))


def grid_priors(locations: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Priors in make_priors layout from arbitrary locations ``(L, 4)``: every angle at every location."""
    out = np.empty((len(locations), len(angles), 5))
    out[..., :4] = locations[:, None, :]
    out[..., 4] = angles
    return out.reshape(-1, 5)


def angle_gap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Absolute difference of two axis angles, modulo 180°."""
    d = np.mod(np.asarray(a) - np.asarray(b), 180.0)
    return np.minimum(d, 180.0 - d)


# --- prior generation --------------------------------------------------------------------------------------


def test_fork_prior_count() -> None:
    cfg = PriorConfig.fork(20.0)
    assert [cfg.feature_size(s) for s in cfg.strides] == [75, 38]
    assert cfg.angles().tolist() == [0, 20, 40, 60, 80, 100, 120, 140, 160]
    assert prior_count(cfg) == (75**2 + 38**2) * 9 * 2 == 127_242
    assert make_priors(cfg).shape == (127_242, 5)
    assert prior_count(PriorConfig.fork(10.0)) == 2 * prior_count(cfg)


def test_centres_and_ordering() -> None:
    cfg = PriorConfig(image_size=15, strides=(4, 8), sizes=(((6, 2), (3, 3)), ((10, 4),)), angle_step_deg=60)
    priors = make_priors(cfg)
    assert [cfg.feature_size(s) for s in cfg.strides] == [4, 2]  # ceil(15 / 4), ceil(15 / 8)
    assert len(priors) == prior_count(cfg) == 4 * 4 * 2 * 3 + 2 * 2 * 1 * 3
    assert not priors.flags.writeable
    # level 0, y = 1, x = 2, size 1, angle 2: ((y·F + x)·S + s)·A + k
    assert priors[((1 * 4 + 2) * 2 + 1) * 3 + 2].tolist() == [10.0, 6.0, 3.0, 3.0, 120.0]
    # level 1 starts after 96 priors; y = 1, x = 0, size 0, angle 1
    assert priors[96 + ((1 * 2 + 0) * 1 + 0) * 3 + 1].tolist() == [4.0, 12.0, 10.0, 4.0, 60.0]
    assert priors[:3, 4].tolist() == [0.0, 60.0, 120.0]  # angles innermost
    assert priors[95].tolist() == [14.0, 14.0, 3.0, 3.0, 120.0]  # last of level 0: centre (3 + 0.5)·4
    fork = make_priors(PriorConfig.fork())
    assert fork[:, :2].min() == 2.0 and fork[:, :2].max() == 300.0  # stride 8: (37 + 0.5)·8


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="divide 180"):
        PriorConfig(angle_step_deg=25)
    with pytest.raises(ValueError, match="length >= width"):
        PriorConfig(strides=(4,), sizes=(((15, 90),),))
    with pytest.raises(ValueError, match="for each of the 2 strides"):
        PriorConfig(strides=(4, 8), sizes=(((15, 15),),))
    assert PriorConfig(strides=[4], sizes=[[[90, 15]]]).sizes == (((90.0, 15.0),),)  # the paper's described box


# --- ArIoU180 against shapely ----------------------------------------------------------------------------------


def test_closed_form_ariou_equals_polygon_reference() -> None:
    rng = np.random.default_rng(7)
    n = 400
    length = rng.uniform(5, 120, n)
    priors = np.column_stack([rng.uniform(100, 200, n), rng.uniform(100, 200, n), length,
                              length * rng.uniform(0.1, 1.0, n), rng.uniform(0, 180, n)])
    gt = np.column_stack([rng.uniform(120, 180, n), rng.uniform(120, 180, n), rng.uniform(10, 100, n),
                          rng.uniform(5, 30, n), rng.uniform(0, 180, n)])
    gt = normalize_rbox(gt)
    special = [  # (prior, gt): nested, identical, perpendicular, shared edge, parallel offset, disjoint
        ([150, 150, 10, 4, 30], [150, 150, 80, 20, 30]),
        ([150, 150, 80, 20, 30], [150, 150, 80, 20, 30]),
        ([150, 150, 80, 20, 120], [150, 150, 80, 20, 30]),
        ([150, 170, 80, 20, 0], [150, 150, 80, 20, 0]),
        ([160, 153, 60, 16, 10], [150, 150, 80, 20, 10]),
        ([20, 20, 15, 15, 0], [150, 150, 80, 20, 45]),
    ]
    cases = [*zip(priors, gt, strict=True), *((np.array(p, float), np.array(g, float)) for p, g in special)]
    for prior, target in cases:
        expected = polygon_ariou(prior, target)
        assert ariou180_matrix([prior], [target])[0, 0] == pytest.approx(expected, abs=1e-9)
    assert ariou180_matrix(*([np.array(b)] for b in special[1]))[0, 0] == pytest.approx(1.0)
    assert ariou180_matrix(*([np.array(b)] for b in special[2]))[0, 0] == pytest.approx(0.0, abs=1e-12)
    assert ariou180_matrix(*([np.array(b)] for b in special[3]))[0, 0] == 0.0


def test_match_quality_is_ariou_of_each_prior() -> None:
    rng = np.random.default_rng(3)
    locations = np.column_stack([rng.uniform(100, 200, 300), rng.uniform(100, 200, 300),
                                 rng.uniform(20, 100, 300), rng.uniform(5, 20, 300)])
    priors = grid_priors(locations, np.arange(0, 180, 30.0))
    matched, quality = match_priors(priors, [PEN], threshold=0.5)
    reference = np.array([polygon_ariou(p, np.array(PEN)) for p in priors])
    np.testing.assert_allclose(quality, reference, atol=1e-9)
    positive = reference >= 0.5
    positive[reference.argmax()] = True
    np.testing.assert_array_equal(matched, np.where(positive, 0, NEGATIVE))


# --- matching rules --------------------------------------------------------------------------------------------


def test_best_prior_is_forced_positive_below_threshold() -> None:
    """The fork's square priors never reach ArIoU180 0.5 with a pen: only the forced best prior is positive."""
    priors = make_priors(PriorConfig.fork())
    matched, quality = match_priors(priors, [PEN])
    assert np.flatnonzero(matched >= 0).tolist() == [int(ariou180_matrix(priors, [PEN])[:, 0].argmax())]
    assert 0 < quality[matched == 0][0] < 0.5


def test_threshold_and_best_gt() -> None:
    priors = make_priors(PriorConfig.shipped())
    gt = np.array([PEN, (170.0, 150.0, 78.0, 18.0, 40.0)])  # crossing pens compete for priors
    q = ariou180_matrix(priors, gt)
    forced = [int(q[:, k].argmax()) for k in range(2)]
    others = np.setdiff1d(np.arange(len(priors)), forced)
    counts = []
    for threshold in (0.5, 0.7):
        matched, quality = match_priors(priors, gt, threshold=threshold)
        expected = np.where(q.max(axis=1) >= threshold, q.argmax(axis=1), NEGATIVE)
        np.testing.assert_array_equal(matched[others], expected[others])
        np.testing.assert_allclose(quality[others], q.max(axis=1)[others], atol=1e-12)
        assert matched[forced].tolist() == [0, 1]
        assert (expected == 0).any() and (expected == 1).any()
        counts.append(int((matched >= 0).sum()))
    assert counts[0] > counts[1] > 2


def test_gts_sharing_a_best_prior_each_get_one() -> None:
    priors = make_priors(PriorConfig.fork())
    matched, _ = match_priors(priors, [PEN, PEN])
    assert (matched == 0).sum() == 1 and (matched == 1).sum() == 1


def test_ignore_mask() -> None:
    priors = make_priors(PriorConfig.shipped())
    gt = np.array([PEN, (60.0, 60.0, 75.0, 17.0, 120.0)])
    plain, _ = match_priors(priors, gt)
    matched, _ = match_priors(priors, gt, ignore=[False, True])
    assert (plain == 1).sum() > 1
    np.testing.assert_array_equal(matched == IGNORED, plain == 1)
    np.testing.assert_array_equal(matched == 0, plain == 0)
    assert not np.any(matched == 1)
    # an ignored GT's best prior never displaces a normal GT's own best prior
    fork = make_priors(PriorConfig.fork())
    matched, _ = match_priors(fork, [PEN, PEN], ignore=[True, False])
    assert (matched == 1).sum() == 1 and (matched == IGNORED).sum() == 1
    assert int(np.flatnonzero(matched == 1)[0]) == int(ariou180_matrix(fork, [PEN])[:, 0].argmax())


def test_no_gt_and_gt_outside() -> None:
    priors = make_priors(PriorConfig.fork())
    for gt in (np.zeros((0, 5)), [(-500.0, -500.0, 78.0, 18.0, 0.0)]):
        matched, quality = match_priors(priors, gt)
        assert np.all(matched == NEGATIVE) and np.all(quality == 0.0)
    with pytest.raises(ValueError, match="layout"):
        match_priors(np.random.default_rng(0).permutation(priors), [PEN])
    with pytest.raises(ValueError, match="one flag per"):
        match_priors(priors, [PEN], ignore=[True, False])


# --- encoding ----------------------------------------------------------------------------------------------------


def test_encode_decode_round_trip() -> None:
    rng = np.random.default_rng(11)
    n = 5000
    length = rng.uniform(10, 120, n)
    width = length * rng.choice([1.0, 0.25, 0.5], n)  # square priors as in the fork, and elongated ones
    angles = rng.choice(np.arange(0, 180, 20.0), n)
    priors = np.column_stack([rng.uniform(0, 300, n), rng.uniform(0, 300, n), length, width, angles])
    dtheta = np.concatenate([rng.uniform(-45, 45, n - 4), [45.0, -45.0, 44.999999, -44.999999]])
    gl = rng.uniform(20, 100, n)
    gt = np.column_stack([priors[:, 0] + rng.uniform(-20, 20, n), priors[:, 1] + rng.uniform(-20, 20, n),
                          gl, gl * rng.uniform(0.1, 0.95, n), np.mod(angles + dtheta, 180.0)])
    # angles near the 0/180 wrap: prior 0° with GT just below 180°, prior 160° with GT just above 0°
    gt[:2, 4], priors[:2, 4] = [179.9999, 0.0001], [0.0, 0.0]
    gt[2:4, 4], priors[2:4, 4] = [5.0, 179.99], [160.0, 140.0]
    back = decode(encode(gt, priors), priors)
    np.testing.assert_allclose(back[:, :4], gt[:, :4], rtol=0, atol=1e-9)
    assert angle_gap(back[:, 4], gt[:, 4]).max() < 1e-9
    assert np.all((back[:, 4] >= 0) & (back[:, 4] < 180))


def test_encoding_axes_and_scales() -> None:
    """tx runs along the prior's long axis (screen CCW angle, y down) over its length, ty across over its width."""
    prior = np.array([100.0, 100.0, 80.0, 20.0, 30.0])
    a = np.deg2rad(30.0)
    u, v = np.array([np.cos(a), -np.sin(a)]), np.array([np.sin(a), np.cos(a)])
    along = encode([*(prior[:2] + 8 * u), 80, 20, 30], prior) * VARIANCES
    across = encode([*(prior[:2] + 5 * v), 80, 20, 30], prior) * VARIANCES
    np.testing.assert_allclose(along, [0.1, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(across, [0, 0.25, 0, 0, 0], atol=1e-12)
    scaled = encode([100, 100, 160, 10, 40], prior)
    np.testing.assert_allclose(scaled, [0, 0, np.log(2) / 0.2, np.log(0.5) / 0.2, np.tan(np.deg2rad(10)) / 0.1])
    wrapped = encode([100, 100, 80, 20, 170], [100, 100, 80, 20, 0]) * VARIANCES
    assert wrapped[4] == pytest.approx(np.tan(np.deg2rad(-10)))


def test_decode_clips_angle_and_normalises() -> None:
    prior = np.array([100.0, 100.0, 80.0, 20.0, 30.0])
    np.testing.assert_allclose(decode([0, 0, 0, 0, 20], prior), [100, 100, 80, 20, 75])
    np.testing.assert_allclose(decode([0, 0, 0, 0, -20], prior), [100, 100, 80, 20, 165])
    swapped = decode([0, 0, 0, 5 * np.log(8.0), 0], prior)  # width grows past the length: axes swap
    np.testing.assert_allclose(swapped, [100, 100, 160, 80, 120])
    batch = decode(np.zeros((3, 4, 5)), np.broadcast_to(prior, (3, 4, 5)))
    assert batch.shape == (3, 4, 5)


# --- prior sizes from labels --------------------------------------------------------------------------------------


def test_derive_sizes_from_labels() -> None:
    rng = np.random.default_rng(5)
    pens = np.column_stack([rng.uniform(0, 300, 200), rng.uniform(0, 300, 200), rng.normal(76, 2, 200),
                            rng.normal(18, 0.5, 200), rng.uniform(0, 180, 200)])
    boxes = np.column_stack([rng.uniform(0, 300, 50), rng.uniform(0, 300, 50), rng.normal(90, 2, 50),
                             rng.normal(88, 2, 50), rng.uniform(0, 180, 50)])
    cfg = derive_sizes_from_labels(np.concatenate([pens, boxes]), num_sizes=2)
    assert cfg.strides == (4, 8)  # the thin pens need stride 4; the squares fit stride 8
    ((pen,),), ((square,),) = cfg.sizes[:1], cfg.sizes[1:]
    assert pen == pytest.approx((76, 18), abs=0.7) and square == pytest.approx((90, 88), abs=1.0)
    only = derive_sizes_from_labels(pens, num_sizes=1)
    assert only.strides == (4,) and len(only.sizes[0]) == 1
    assert derive_sizes_from_labels([(0, 0, 15, 15, 0), (0, 0, 90, 90, 0)]).strides == (4, 8)  # the fork's choice
    with pytest.raises(ValueError, match="at least"):
        derive_sizes_from_labels(pens[:1], num_sizes=2)


# --- binpick priors ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-frame synthetic recording with ground truth."""
    out = tmp_path_factory.mktemp("priors") / "rec"
    generate(out, 3, seed=1, progress=False)
    return out


def test_priors_command_on_recording(recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "table.json"
    assert cli_main(["priors", "--dataset", str(recording), "--angle-step", "10", "20", "30",
                     "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for row in ("10°    254,484", "20°    127,242", "30°     84,828"):
        assert row in text
    report = json.loads(out.read_text())
    assert report["kind"] == "recording" and report["images"] == 3 and report["objects"] > 0
    assert [r["angle_step_deg"] for r in report["rows"]] == [10, 20, 30]
    assert [r["priors"] for r in report["rows"]] == [254_484, 127_242, 84_828]
    for r in report["rows"]:
        assert r["positives_per_gt"] == 1.0 and r["best_below_threshold"] == 1.0  # square priors vs pens
        assert r["match_s"] > 0 and r["s_per_1000_images"] > 0


def test_priors_command_on_rbox_set(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    writer = RboxSetWriter(tmp_path / "set", ["pen"])
    image = np.zeros((300, 300, 3), np.uint8)
    writer.add("000000.png", image, [PEN, (60, 60, 75, 17, 120)], [1, 1])
    writer.add("000001.png", image, np.zeros((0, 5)), [])
    assert cli_main(["priors", "--dataset", str(tmp_path / "set"), "--preset", "shipped", "--angle-step", "20",
                     "--frames", "1"]) == 0
    text = capsys.readouterr().out
    assert "(rbox-set): 1 images, 2 objects, 0 difficult" in text and "63,621" in text
    assert cli_main(["priors", "--dataset", str(tmp_path / "set"), "--sizes", "90x15", "--strides", "4",
                     "--angle-step", "30"]) == 0
    assert "stride 4: 90x15" in capsys.readouterr().out
    assert cli_main(["priors", "--dataset", str(tmp_path / "set"), "--strides", "4"]) == 2
    assert "--strides applies to --sizes" in capsys.readouterr().err
    assert cli_main(["priors", "--dataset", str(tmp_path / "missing")]) == 1
