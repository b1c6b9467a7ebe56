"""``binpick import rolabelimg|dota SRC --out SET``: convert annotation files and their images into a .rbox image set.

Every annotation file is read and its image found before anything is written, so a bad label leaves no
half-written set behind. Class names become ids by their position in ``--classes`` (1, 2, …); a name not in
that list is an error naming the file. The ``.rbox`` format has no difficult flag: difficult objects are kept
and counted in the summary.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from tools.labels.annotation import Annotation, LabelError
from tools.labels.dota import read_dota
from tools.labels.rbox_set import RboxSetWriter, check_class_names, class_ids, is_image
from tools.labels.rolabelimg import read_rolabelimg

READERS: dict[str, tuple[str, Callable[[Path], Annotation]]] = {
    "rolabelimg": ("*.xml", read_rolabelimg),
    "dota": ("*.txt", read_dota),
}
"""Format name → (annotation file pattern in SRC, reader)."""

DEFAULT_CLASSES = ("pen",)


def add_classes_option(parser: argparse.ArgumentParser) -> None:
    """The ``--classes NAME,...`` option shared by the commands that write .rbox sets."""
    parser.add_argument("--classes", type=_class_list, default=list(DEFAULT_CLASSES), metavar="NAME,...",
                        help="class names in id order (ids 1, 2, ...; 0 is the background); an object of "
                             f"another class is an error (default: {','.join(DEFAULT_CLASSES)})")


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``binpick import``."""
    parser.add_argument("format", choices=sorted(READERS), help="annotation format")
    parser.add_argument("src", type=Path, metavar="SRC",
                        help="folder of annotation files (roLabelImg *.xml, DOTA *.txt, e.g. DOTA's labelTxt)")
    parser.add_argument("--images", type=Path, metavar="DIR",
                        help="folder of the images (default: SRC); an image is found by the name the annotation "
                             "gives (roLabelImg <filename>) or by the annotation file's stem")
    parser.add_argument("--out", type=Path, required=True, metavar="SET",
                        help="output .rbox set folder (must be new or empty)")
    add_classes_option(parser)


def main(args: argparse.Namespace) -> int:
    """Run the import; prints one summary line, or one error line and returns 1."""
    try:
        images, objects, difficult = import_annotations(args.format, args.src, args.images or args.src, args.out,
                                                        args.classes)
    except (LabelError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"imported {images} images with {objects} objects ({difficult} marked difficult, kept) into {args.out}")
    return 0


@dataclass(frozen=True)
class _Item:
    annotation: Annotation
    image: Path
    class_ids: np.ndarray


def import_annotations(fmt: str, src: Path, images_dir: Path, out: Path, classes: list[str]) -> tuple[int, int, int]:
    """Convert every annotation file of ``src`` into the set ``out``; returns (images, objects, difficult)."""
    pattern, reader = READERS[fmt]
    for folder in (src, images_dir):
        if not folder.is_dir():
            raise LabelError(folder, "not a directory")
    files = sorted(src.glob(pattern))
    if not files:
        raise LabelError(src, f"no annotation files ({pattern})")
    images = {p.name: p for p in images_dir.iterdir() if p.is_file() and is_image(p)}
    items = []
    for path in tqdm(files, desc=f"read {fmt}", unit="file", disable=None):
        annotation = reader(path)
        ids = class_ids(annotation.class_names, classes, path)
        items.append(_Item(annotation, _find_image(annotation, images, images_dir), ids))
    writer = RboxSetWriter(out, classes)
    for item in tqdm(items, desc="write set", unit="image", disable=None):
        writer.add(item.image.name, item.image, item.annotation.boxes, item.class_ids)
    return (len(items), sum(len(i.annotation.class_names) for i in items),
            sum(int(i.annotation.difficult.sum()) for i in items))


def _find_image(annotation: Annotation, images: dict[str, Path], images_dir: Path) -> Path:
    named = annotation.image_name
    if named is not None and Path(named).name in images:
        return images[Path(named).name]
    stems = [Path(named).stem] if named is not None else []
    for stem in [*stems, annotation.source.stem]:
        found = sorted(p for p in images.values() if p.stem == stem)
        if len(found) > 1:
            raise LabelError(annotation.source, f"ambiguous image: {', '.join(p.name for p in found)} in {images_dir}")
        if found:
            return found[0]
    wanted = " or ".join(f"{s}.*" for s in dict.fromkeys([*stems, annotation.source.stem]))
    raise LabelError(annotation.source, f"no image {wanted} in {images_dir}")


def _class_list(text: str) -> list[str]:
    try:
        return check_class_names([n.strip() for n in text.split(",")], "--classes")
    except LabelError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
