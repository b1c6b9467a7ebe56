"""DRBox-v2 ``.rbox`` image sets: a folder of images, each with ``<image file name>.rbox``, plus ``classes.txt``.

Layout (as in ZongxuPan/DrBox-v2-tensorflow, ``data/test/001118.jpg`` + ``001118.jpg.rbox``)::

    <set>/
      classes.txt         # class names, one per line: line k names class id k; id 0 is the background
      000000.png
      000000.png.rbox     # one object per line: "cx cy L W class angle"

A label line is ``cx cy L W class angle``: centre and sides in pixels (L along the main axis), the class an
integer id >= 1, the angle in degrees counter-clockwise on screen. We write single spaces and six decimals
like the reference's own files (its reader splits on ``' '``), with boxes normalised (FORMATS.md §1); we read
any whitespace and normalise what we read. An image without objects has an empty label file.
``classes.txt`` is our addition (the reference trains a single class, id 1, and ignores the column); a set
without it still reads, with class ids unchecked.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from daemon.atomic import write_bytes_atomic, write_png_atomic
from daemon.geometry.rbox import normalize_rbox
from tools.labels.annotation import LabelError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
LABEL_SUFFIX = ".rbox"
CLASSES_FILE = "classes.txt"


@dataclass(frozen=True)
class RboxImage:
    """One image of a set and its objects."""

    image: Path
    boxes: np.ndarray
    """(N, 5) float64 normalised rboxes in the image's pixels."""
    class_ids: np.ndarray
    """(N,) int64, 1-based indices into :attr:`RboxSet.classes`."""


@dataclass(frozen=True)
class RboxSet:
    """A whole image set as read from disk."""

    root: Path
    classes: list[str]
    """``classes[k - 1]`` names class id k; empty when the set has no ``classes.txt``."""
    images: list[RboxImage]


def is_image(path: Path) -> bool:
    """True for a file name with one of :data:`IMAGE_SUFFIXES` (any case)."""
    return path.suffix.lower() in IMAGE_SUFFIXES


def label_path(image: Path) -> Path:
    """The label file of ``image``: its full file name plus ``.rbox`` (``000000.png.rbox``)."""
    return image.with_name(image.name + LABEL_SUFFIX)


def check_class_names(names: Sequence[str], source: str | Path) -> list[str]:
    """``names`` as a list if non-empty, each name unique and without whitespace; else :class:`LabelError`."""
    if not names:
        raise LabelError(source, "no class names")
    problem = _class_name_problem(names)
    if problem is not None:
        raise LabelError(source, problem[1])
    return list(names)


def class_ids(names: Sequence[str], classes: Sequence[str], source: str | Path) -> np.ndarray:
    """(N,) int64 ids (1-based positions in ``classes``) of ``names``; an unknown name is a :class:`LabelError`."""
    ids = {n: i for i, n in enumerate(classes, start=1)}
    for name in names:
        if name not in ids:
            raise LabelError(source, f"class {name!r} is not one of the set's classes ({', '.join(classes)})")
    return np.array([ids[n] for n in names], dtype=np.int64)


def read_classes(path: str | Path) -> list[str]:
    """The class names of a ``classes.txt``: one per line, line k naming class id k; trailing blank lines allowed."""
    names = [line.strip() for line in _read_text(Path(path)).splitlines()]
    while names and not names[-1]:
        names.pop()
    problem = _class_name_problem(names)
    if problem is not None:
        raise LabelError(path, problem[1], problem[0] + 1)
    return check_class_names(names, path)


def read_rbox_file(path: str | Path, num_classes: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 5) normalised and class ids (N,) of one label file; ids are checked against ``num_classes``."""
    path = Path(path)
    rows: list[list[float]] = []
    ids: list[int] = []
    for n, line in enumerate(_read_text(path).splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 6:
            raise LabelError(path, f"expected 6 values 'cx cy L W class angle', got {len(parts)}", n)
        try:
            cx, cy, length, width, angle = (float(parts[i]) for i in (0, 1, 2, 3, 5))
            cls = int(parts[4])
        except ValueError:
            raise LabelError(path, f"expected numbers and an integer class id, got {line.strip()!r}", n) from None
        if not np.all(np.isfinite([cx, cy, length, width, angle])):
            raise LabelError(path, "values must be finite", n)
        if length <= 0 or width <= 0:
            raise LabelError(path, f"length and width must be positive, got {length:g} and {width:g}", n)
        if cls < 1 or (num_classes is not None and cls > num_classes):
            known = f"1..{num_classes} in {CLASSES_FILE}" if num_classes is not None else ">= 1"
            raise LabelError(path, f"class id {cls} out of range (expected {known}; 0 is the background)", n)
        rows.append([cx, cy, length, width, angle])
        ids.append(cls)
    return normalize_rbox(np.array(rows, dtype=np.float64).reshape(-1, 5)), np.array(ids, dtype=np.int64)


def write_rbox_file(path: str | Path, boxes: ArrayLike, ids: ArrayLike) -> None:
    """Write one label file atomically: normalised boxes, six decimals, single spaces, one object per line."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c = np.asarray(ids).reshape(-1)
    if len(c) != len(b) or (len(c) and (c.min() < 1 or not np.issubdtype(c.dtype, np.integer))):
        raise ValueError(f"{path}: need one integer class id >= 1 per box, got {c!r} for {len(b)} boxes")
    if not np.all(np.isfinite(b)) or np.any(b[:, 2:4] <= 0):
        raise ValueError(f"{path}: boxes must be finite with positive sides")
    b = normalize_rbox(np.round(b, 6))  # rounding first keeps a wrapped angle from printing as 180.000000
    lines = [f"{x:.6f} {y:.6f} {length:.6f} {width:.6f} {int(k)} {a:.6f}\n"
             for (x, y, length, width, a), k in zip(b, c, strict=True)]
    write_bytes_atomic(path, "".join(lines).encode())


def read_rbox_set(root: str | Path) -> RboxSet:
    """Read and validate a set: every image has its label file and every label file its image."""
    root = Path(root)
    if not root.is_dir():
        raise LabelError(root, "not a directory")
    classes = read_classes(root / CLASSES_FILE) if (root / CLASSES_FILE).is_file() else []
    files = sorted(p for p in root.iterdir() if p.is_file() and not p.name.startswith("."))
    names = {p.name for p in files}
    for p in files:
        if p.name.endswith(LABEL_SUFFIX) and p.name[: -len(LABEL_SUFFIX)] not in names:
            raise LabelError(p, f"label file without its image {p.name[: -len(LABEL_SUFFIX)]}")
    images = []
    for p in filter(is_image, files):
        label = label_path(p)
        if label.name not in names:
            raise LabelError(p, f"image without its label file {label.name}")
        boxes, ids = read_rbox_file(label, len(classes) if classes else None)
        images.append(RboxImage(p, boxes, ids))
    return RboxSet(root, classes, images)


class RboxSetWriter:
    """Writes a new set into an absent or empty folder; every file atomically, each image before its labels."""

    def __init__(self, root: str | Path, classes: Sequence[str]) -> None:
        self.root = Path(root)
        self.classes = check_class_names(classes, "classes")
        if self.root.exists() and (not self.root.is_dir() or any(self.root.iterdir())):
            raise LabelError(self.root, "already exists and is not an empty folder; choose a new output folder")
        self.root.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(self.root / CLASSES_FILE, "".join(f"{n}\n" for n in self.classes).encode())
        self._written: set[str] = set()

    def add(self, name: str, image: np.ndarray | Path, boxes: ArrayLike, ids: ArrayLike) -> Path:
        """Write image ``name`` (an array is encoded as PNG, a path is copied byte for byte) and its labels."""
        dst = self.root / name
        if dst.name != name or not is_image(dst):
            raise ValueError(f"{name!r}: expected an image file name ({', '.join(IMAGE_SUFFIXES)}) without folders")
        if name in self._written:
            raise LabelError(dst, "written twice (two sources give the same image name)")
        c = np.asarray(ids).reshape(-1)
        if len(c) and c.max() > len(self.classes):
            raise ValueError(f"{name}: class id {c.max()} beyond the set's {len(self.classes)} classes")
        if isinstance(image, np.ndarray):
            if dst.suffix.lower() != ".png":
                raise ValueError(f"{name!r}: images given as arrays are written as PNG")
            write_png_atomic(dst, image)
        else:
            write_bytes_atomic(dst, Path(image).read_bytes())
        write_rbox_file(label_path(dst), boxes, c)
        self._written.add(name)
        return dst


def _class_name_problem(names: Sequence[str]) -> tuple[int, str] | None:
    """(index, message) of the first empty, whitespace-containing or repeated name; None if all are fine."""
    seen: set[str] = set()
    for i, name in enumerate(names):
        if not name or name != "".join(name.split()):
            return i, f"class name {name!r} must be non-empty and contain no whitespace"
        if name in seen:
            return i, f"class name {name!r} given twice"
        seen.add(name)
    return None


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise LabelError(path, f"cannot read ({e})") from None
