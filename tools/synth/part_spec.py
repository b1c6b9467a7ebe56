"""Part specs (FORMATS.md §5): a TOML file describing one kind of part, read into a checked :class:`PartSpec`.

Every size is a ``[min, max]`` range (or one number, a fixed size) drawn per part. The rules of §5 are enforced
at load, each refusal naming the file and the dotted key (``parts/aa.toml: part.width_mm: min 15 > max 14``),
with the loader of :mod:`daemon.config`, so an unknown key (a typo) is refused like in the daemon's config.
"""

from __future__ import annotations

import re
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any, Literal, get_args

from daemon.config import ConfigError, from_mapping, read_toml
from daemon.constraints import Between, FieldError, Positive
from daemon.pose.sizes import PartSizes

Shape = Literal["flat_bar", "cylinder", "capsule", "box", "hex_prism", "l_profile"]
SHAPES: tuple[str, ...] = get_args(Shape)
ROUND_SHAPES = frozenset({"cylinder", "capsule", "hex_prism"})
"""Shapes whose section is set by ``width_mm`` alone (a diameter, or the hexagon's width across flats)."""

Unit = Annotated[float, Between(0, 1)]
SizeRange = tuple[Positive, Positive]
Color = tuple[Unit, Unit, Unit]
"""Linear BGR reflectance, each channel 0..1."""

_NAME = re.compile(r"[a-z0-9-]+")
_CLASS = re.compile(r"[a-z0-9][a-z0-9_-]*")
_SIZE_KEYS = ("length_mm", "width_mm", "thickness_mm", "wall_mm")


def _check_range(key: str, r: tuple[float, float] | None) -> None:
    if r is not None and r[0] > r[1]:
        raise FieldError(key, f"min {r[0]:g} > max {r[1]:g}")


def _check_thickness(shape: str, thickness: tuple[float, float] | None, key: str = "thickness_mm") -> None:
    if shape in ROUND_SHAPES and thickness is not None:
        raise FieldError(key, f"a {shape} has no thickness (its width_mm sets its section); remove the key")


@dataclass(frozen=True)
class CapSpec:
    """A second segment at one end of the part (a pen's cap, a bolt's head), of the part's own shape."""

    length_mm: SizeRange
    width_mm: SizeRange
    thickness_mm: SizeRange | None = None
    """flat_bar / box / l_profile: the cap's height; by default the body's, scaled like its width."""
    colors: tuple[Color, ...] | None = None
    """One drawn per part; by default the body's colours."""

    def __post_init__(self) -> None:
        for key in ("length_mm", "width_mm", "thickness_mm"):
            _check_range(key, getattr(self, key))
        if self.colors is not None and not self.colors:
            raise FieldError("colors", "expected at least one colour")


@dataclass(frozen=True)
class GraspSpec:
    """Where the gripper takes the part."""

    offset_mm: float = 0.0
    """Along the axis from the middle of the whole part (cap included), positive toward the cap."""


@dataclass(frozen=True)
class PartSpec:
    """One kind of part: its class, shape, size ranges, colours and material, optional cap and grasp point.

    ``length_mm`` is the body's length; a cap adds its own length at one end.
    """

    name: str
    cls: str
    shape: Shape
    length_mm: SizeRange
    width_mm: SizeRange
    """cylinder / capsule: diameter; hex_prism: across flats; the others: width."""
    colors: tuple[Color, ...]
    thickness_mm: SizeRange | None = None
    """flat_bar / box / l_profile only (required there): the height when lying flat."""
    wall_mm: SizeRange | None = None
    """l_profile only: the thickness of its two legs (default an eighth of the width)."""
    specular: tuple[Unit, Unit] = (0.25, 0.25)
    cap: CapSpec | None = None
    grasp: GraspSpec = field(default_factory=GraspSpec)

    def __post_init__(self) -> None:
        if not _NAME.fullmatch(self.name):
            raise FieldError("name", f"expected lower-case letters, digits and '-' ([a-z0-9-]+), got {self.name!r}")
        if not _CLASS.fullmatch(self.cls):
            raise FieldError("cls", f"expected lower-case letters, digits, '_' and '-', got {self.cls!r}")
        for key in ("length_mm", "width_mm", "thickness_mm", "wall_mm", "specular"):
            _check_range(key, getattr(self, key))
        if self.width_mm[1] > self.length_mm[0]:
            raise FieldError("width_mm", f"max {self.width_mm[1]:g} > length_mm min {self.length_mm[0]:g}: "
                                         "a part is not wider than it is long")
        _check_thickness(self.shape, self.thickness_mm)
        if self.shape not in ROUND_SHAPES and self.thickness_mm is None:
            raise FieldError("thickness_mm", f"a {self.shape} needs its thickness (its height lying flat)")
        if self.cap is not None:
            _check_thickness(self.shape, self.cap.thickness_mm, "cap.thickness_mm")
        if self.wall_mm is not None:
            if self.shape != "l_profile":
                raise FieldError("wall_mm", f"only an l_profile has walls, not a {self.shape}")
            thinnest = min(self.width_mm[0], self.thickness_mm[0]) if self.thickness_mm else self.width_mm[0]
            if self.wall_mm[1] >= thinnest:
                raise FieldError("wall_mm", f"max {self.wall_mm[1]:g} >= the smallest width or thickness "
                                            f"{thinnest:g}: the legs would fill the profile")
        if not self.colors:
            raise FieldError("colors", "expected at least one colour")
        half = (self.length_mm[0] + (self.cap.length_mm[0] if self.cap else 0.0)) / 2
        if abs(self.grasp.offset_mm) > half:
            raise FieldError("grasp.offset_mm", f"{self.grasp.offset_mm:g} lies beyond the part's end (half its "
                                                f"shortest length is {half:g})")

    @property
    def mean_height_mm(self) -> float:
        """The mean height of the body lying flat (for a hexagon on a face: its width across flats)."""
        r = self.thickness_mm if self.thickness_mm is not None else self.width_mm
        return (r[0] + r[1]) / 2

    def pose_sizes(self) -> PartSizes:
        """The sizes the pose measures this part with (a model card's ``parts`` entry): the mean whole length, cap
        included, and the body's mean height lying flat as its thickness and resting top. No grasp offset: the
        detector cannot tell the cap's end from the other (:mod:`daemon.pose.sizes`)."""
        cap = (self.cap.length_mm[0] + self.cap.length_mm[1]) / 2 if self.cap else 0.0
        height = round(self.mean_height_mm, 3)
        return PartSizes(part_length_mm=round((self.length_mm[0] + self.length_mm[1]) / 2 + cap, 3),
                         part_thickness_mm=height, part_top_height_mm=height)


def _as_ranges(table: Any) -> Any:
    """A size given as one number becomes the fixed range [v, v]."""
    if not isinstance(table, dict):
        return table
    return {k: [v, v] if k in (*_SIZE_KEYS, "specular") and isinstance(v, int | float) and not isinstance(v, bool)
            else v for k, v in table.items()}


def _renamed(e: ConfigError) -> ConfigError:
    """The error with the dataclass field ``cls`` called by its TOML key, ``class``, and a size of the wrong type
    told both forms it may take."""
    message = re.sub(r"\bcls\b", "class", e.message)
    if e.key.rsplit(".", 1)[-1] in (*_SIZE_KEYS, "specular") and message.startswith("expected an array of 2"):
        message = message.replace("an array of 2", "one number (a fixed size) or a [min, max] array of 2", 1)
    return ConfigError(e.file, re.sub(r"\bcls\b", "class", e.key), message)


def parse_part_spec(data: Any, file: str | Path) -> PartSpec:
    """A part spec from parsed TOML ``data`` (a ``[part]`` table); raises :class:`ConfigError`."""
    if not isinstance(data, dict) or "part" not in data:
        raise ConfigError(file, "part", "missing: a part spec is a [part] table")
    extra = sorted(set(data) - {"part"})
    if extra:
        raise ConfigError(file, extra[0], "unknown key (a part spec has only the [part] table)")
    part = data["part"]
    if isinstance(part, dict):
        if "cls" in part:
            raise ConfigError(file, "part.cls", "unknown key (the class is given as `class`)")
        part = _as_ranges({("cls" if k == "class" else k): v for k, v in part.items()})
        if "cap" in part:
            part["cap"] = _as_ranges(part["cap"])
        _check_required(PartSpec, part, file, "part")
        if isinstance(part.get("cap"), dict):
            _check_required(CapSpec, part["cap"], file, "part.cap")
    try:
        return from_mapping(PartSpec, part, file=file, key="part")
    except ConfigError as e:
        raise _renamed(e) from None


def _check_required(cls: type, table: dict[str, Any], file: str | Path, key: str) -> None:
    """A key without a default that the table leaves out is refused by name (the loader would not name it).

    A table with an unknown key is left to the loader, which names that key: a typo (``colours``) is the likelier
    cause of a missing one (``colors``)."""
    if set(table) - {f.name for f in fields(cls)}:
        return
    for f in fields(cls):
        if f.default is MISSING and f.default_factory is MISSING and f.name not in table:
            raise _renamed(ConfigError(file, f"{key}.{f.name}", "missing"))


def load_part_spec(path: str | Path) -> PartSpec:
    """Read and check one part spec file."""
    path = Path(path)
    return parse_part_spec(read_toml(path), path)


def load_part_specs(paths: list[str | Path]) -> tuple[PartSpec, ...]:
    """Every spec of one run; names must be unique among them."""
    specs: list[PartSpec] = []
    seen: dict[str, Path] = {}
    for p in paths:
        spec = load_part_spec(p)
        if spec.name in seen:
            raise ConfigError(p, "part.name", f"{spec.name!r} is already the name of {seen[spec.name]}")
        seen[spec.name] = Path(p)
        specs.append(spec)
    return tuple(specs)
