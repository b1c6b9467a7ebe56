"""Make the pictures of docs/your-parts.md with binpick's own commands (``make your-parts-pictures``).

Generated scenes of the part specs (``binpick synth``, drawn by ``binpick dataset show``); the AA-cell model's
learning and PR curves (copied from its ``binpick train`` run and ``binpick eval --plots``); its detections on
a frame of the test set (``binpick eval --plots`` at the card's operating threshold); the labeller as a
technician sees it (``binpick record`` of a generated frame through the replay camera, ``binpick label`` with
the model, a headless chromium screenshot). A few seconds; nothing is trained. Frame photos are written as
JPEG, plots and the labeller as PNG.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import cv2

PARTS = Path(__file__).resolve().parent.parent / "config" / "parts"
JPEG_QUALITY = 80
LABELLER_WINDOW = (1400, 860)
"""The browser window of the labeller screenshot, px: the ROI and the panels beside it, nothing below."""


def binpick(*argv: str | Path) -> None:
    """Run ``binpick ARGV`` (this interpreter's), failing loudly."""
    subprocess.run([sys.executable, "-m", "tools.cli", *map(str, argv)], check=True, timeout=600)


def jpeg(src: Path, dst: Path) -> None:
    """``src`` (any image) re-encoded as JPEG at :data:`JPEG_QUALITY`."""
    image = cv2.imread(str(src))
    if image is None:
        raise FileNotFoundError(src)
    cv2.imwrite(str(dst), image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])


def generated_scenes(work: Path, out: Path) -> None:
    """A bin of AA cells and a mixed bin of pens and M8 bolts: the mixed camera frame and both labelled ROIs."""
    binpick("synth", "--out", work / "aa", "--frames", 1, "--seed", 24000, "--part", PARTS / "aa-cell.toml",
            "--quiet")
    binpick("synth", "--out", work / "mixed", "--frames", 3, "--seed", 24100, "--preset", "wide",
            "--part", PARTS / "pens.toml", "--part", PARTS / "m8x40-hex-bolt.toml", "--quiet")
    for name in ("aa", "mixed"):
        binpick("dataset", "show", work / name, "--out", work / f"{name}_show")
    jpeg(work / "aa_show" / "000000.png", out / "aa_scene.jpg")
    jpeg(work / "mixed" / "frames" / "000002.color.png", out / "mixed_camera.jpg")
    jpeg(work / "mixed_show" / "000002.png", out / "mixed_scene.jpg")


def model_figures(run: Path, plots: Path, model: Path, work: Path, out: Path) -> None:
    """The training run's learning curves, its evaluation's PR curves, and the model's detections on frame 2 of
    the test set (seed 31000) at its operating threshold: only the boxes the daemon would act on."""
    shutil.copyfile(run / "learning_curves.png", out / "aa_learning_curves.png")
    shutil.copyfile(plots / "pr_curves.png", out / "aa_pr_curves.png")
    binpick("synth", "--out", work / "aa_test", "--frames", 3, "--seed", 31000, "--part", PARTS / "aa-cell.toml",
            "--quiet")
    binpick("eval", "--dataset", work / "aa_test", "--model", model, "--score-threshold", 0.5,
            "--json", work / "aa_test_eval.json", "--plots", work / "aa_test_plots", "--annotate", 3)
    jpeg(work / "aa_test_plots" / "detections_000002.png", out / "aa_detections.jpg")


def labeller(model: Path, work: Path, out: Path, chromium: str) -> None:
    """A generated frame standing in for the cell, recorded through the replay camera (no labels, as a recording
    of the cell has none), opened in ``binpick label`` with the model's boxes, and shot in headless chromium."""
    binpick("synth", "--out", work / "cell_scene", "--frames", 1, "--seed", 24007, "--part", PARTS / "aa-cell.toml",
            "--quiet")
    config = work / "replay.toml"
    config.write_text('[camera]\nbackend = "replay"\n\n[camera.replay]\npath = "cell_scene"\nloop = false\n')
    binpick("record", "--config", config, "--out", work / "aa_cell")
    server = subprocess.Popen([sys.executable, "-m", "tools.cli", "label", str(work / "aa_cell"), "--model",
                               str(model), "--port", "0"], stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout is not None
        line = server.stdout.readline()  # "labelling DIR (N frames) at URL  (Ctrl+C to stop)"
        if " at http://" not in line:
            raise RuntimeError(f"binpick label did not start: {line!r}")
        url = line.split(" at ", 1)[1].split()[0]
        width, height = LABELLER_WINDOW
        subprocess.run([chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                        "--no-first-run", "--disable-background-networking", "--disable-component-update",
                        "--no-proxy-server", "--hide-scrollbars", f"--user-data-dir={work / 'chromium'}",
                        f"--window-size={width},{height}", "--virtual-time-budget=10000",
                        f"--screenshot={(out / 'labeller.png').resolve()}", url],
                       check=True, timeout=120, capture_output=True)
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(timeout=30)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    parser.add_argument("--run", type=Path, default=Path("runs/aa"),
                        help="the AA model's training run, with its learning_curves.png (default runs/aa)")
    parser.add_argument("--plots", type=Path, default=Path("runs/aa/plots"),
                        help="the AA model's eval --plots folder, with its pr_curves.png (default runs/aa/plots)")
    parser.add_argument("--model", type=Path, default=Path("models/aa.int8.onnx"),
                        help="the AA model (default models/aa.int8.onnx)")
    parser.add_argument("--work", type=Path, default=Path("data/your-parts-pictures"),
                        help="folder for the recordings and plots made on the way (emptied first)")
    parser.add_argument("--out", type=Path, default=Path("docs/images/your-parts"), help="folder for the pictures")
    parser.add_argument("--chromium", default="chromium", help="the chromium binary (default chromium)")
    args = parser.parse_args()
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    args.out.mkdir(parents=True, exist_ok=True)
    generated_scenes(args.work, args.out)
    model_figures(args.run, args.plots, args.model, args.work, args.out)
    labeller(args.model.resolve(), args.work, args.out, args.chromium)
    for picture in sorted(args.out.iterdir()):
        print(f"{picture}  {picture.stat().st_size / 1024:.0f} KB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
