"""Property-based fuzz (hypothesis) of the configuration and recording readers: bad input raises their own error.

Configuration: random mappings shaped like the schema (known keys at every level with values of the right
type or anything TOML or JSON can hold, plus unknown keys) through ``from_mapping``, and damaged bytes of
``config/example.toml`` through ``load_config``: the result is a Config or a ConfigError naming the file and a
key that exists in the input. Recording: random or damaged ``recording.json`` and frame metadata, truncated or
corrupted PNGs: the result is a readable recording / frame or a RecordingError naming the damaged file.
Needs the ``dev`` extra (hypothesis).
"""

from __future__ import annotations

import dataclasses
import json
import re
import tempfile
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.board import Board
from daemon.config import Config, ConfigError, from_mapping, load_config
from daemon.recording import CameraInfo, Recording, RecordingError, RecordingInfo, RecordingWriter

EXAMPLE = Path(__file__).resolve().parents[2] / "config" / "example.toml"
FILE = "/cell/binpick.toml"
_KEY_PART = re.compile(r"\[(\d+)\]|([^.\[\]]+)")

junk_key = st.text(st.characters(blacklist_characters=".[]", blacklist_categories=("Cs",)), min_size=1, max_size=8)
scalars = (st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=12) | st.datetimes()
           | st.dates() | st.times())
anything = st.recursive(scalars, lambda inner: st.lists(inner, max_size=4) | st.dictionaries(junk_key, inner,
                                                                                            max_size=4), max_leaves=8)
"""Any value a TOML or JSON parser can return."""


def typed(tp: Any) -> st.SearchStrategy[Any]:
    """Values shaped like configuration type ``tp`` (sections recursively), often but not always valid."""
    origin, args = get_origin(tp), get_args(tp)
    if dataclasses.is_dataclass(tp):
        return section(tp)
    if origin in (Union, types.UnionType):
        return st.just("") | st.one_of([typed(a) for a in args if a is not type(None)])
    if origin is Literal:
        return st.sampled_from(args)
    if origin is tuple:
        inner = [args[0]] if len(args) == 2 and args[1] is Ellipsis else list(args)
        return st.lists(st.one_of([typed(a) for a in inner]), min_size=len(inner) - 1, max_size=len(inner) + 1)
    if origin is list:
        return st.lists(typed(args[0]), max_size=4)
    if origin is dict:
        return st.dictionaries(st.integers(-2, 9).map(str) | junk_key, typed(args[1]), max_size=5)
    simple = {bool: st.booleans(), int: st.integers(-10, 70000), float: st.floats(), str: st.text(max_size=12)}
    return simple.get(tp, st.text(max_size=20))  # Path


def section(cls: type) -> st.SearchStrategy[dict[str, Any]]:
    """A table for dataclass ``cls``: some of its keys, each typed or anything, sometimes an unknown key."""
    hints = get_type_hints(cls)

    @st.composite
    def draw_section(draw: Callable[[st.SearchStrategy[Any]], Any]) -> dict[str, Any]:
        names = draw(st.lists(st.sampled_from(sorted(hints)), unique=True, max_size=len(hints)))
        out = {n: draw(typed(hints[n]) if draw(st.integers(0, 4)) else anything) for n in names}
        if draw(st.integers(0, 9)) == 0:
            out[draw(junk_key)] = draw(anything)
        return out

    return draw_section()


def resolves(data: Any, key: str) -> bool:
    """True when dotted ``key`` (``a.b[2].c``; "" is the top level) names a value inside ``data``."""
    node = data
    for index, name in _KEY_PART.findall(key):
        if index and isinstance(node, list) and int(index) < len(node):
            node = node[int(index)]
        elif name and isinstance(node, dict) and name in node:
            node = node[name]
        else:
            return False
    return True


def check_config_mapping(data: Any) -> None:
    """``from_mapping`` gives a Config or a ConfigError naming the file and a key of ``data``."""
    try:
        from_mapping(Config, data, file=FILE, base_dir=Path("/cell"))
    except ConfigError as e:
        assert e.file == FILE and str(e).startswith(f"{FILE}: "), e
        assert resolves(data, e.key), f"key {e.key!r} is not in the input: {e}"


def damaged(original: bytes) -> st.SearchStrategy[bytes]:
    """``original`` truncated, with bytes replaced or inserted, or random bytes."""
    n = len(original)
    cut = st.integers(0, n).map(lambda i: original[:i])
    flip = st.tuples(st.integers(0, n - 1), st.binary(min_size=1, max_size=4)).map(
        lambda p: original[: p[0]] + p[1] + original[p[0] + len(p[1]):])
    insert = st.tuples(st.integers(0, n), st.binary(min_size=1, max_size=8)).map(
        lambda p: original[: p[0]] + p[1] + original[p[0]:])
    return cut | flip | insert | st.binary(max_size=200)


def check_config_file(raw: bytes) -> None:
    """``load_config`` on these bytes gives a Config or a ConfigError naming the file."""
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "binpick.toml"
        path.write_bytes(raw)
        try:
            load_config(path)
        except ConfigError as e:
            assert e.file == str(path) and str(e).startswith(f"{path}: "), e


def tiny_recording(root: Path) -> Path:
    """A valid two-frame 32×24 recording with ground truth in frame 1."""
    K = np.array([[40.0, 0.0, 15.5], [0.0, 41.0, 11.5], [0.0, 0.0, 1.0]])
    board = Board(markers={0: (0.0, 0.0), 1: (550.0, 0.0), 2: (0.0, 550.0), 3: (550.0, 550.0)})
    writer = RecordingWriter(root, RecordingInfo("fuzz", CameraInfo(32, 24, K), board))
    rng = np.random.default_rng(0)
    for i in range(2):
        writer.write(i, rng.integers(0, 256, (24, 32, 3), dtype=np.uint8),
                     rng.integers(0, 5000, (24, 32), dtype=np.uint16), timestamp_s=float(i))
    return root


EDGE_VALUES = (0, -1, 1e999, -1e999, float("nan"), 2**64, 1e-300, True, None, "", [], {})
"""Values at the edges of what JSON can carry (1e999 is written as Infinity)."""


def leaf_paths(doc: Any, prefix: tuple[str | int, ...] = ()) -> list[tuple[str | int, ...]]:
    """Key paths of every value inside ``doc`` (tables and arrays included)."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    out = [prefix] if prefix else []
    for k, v in items:
        out.extend(leaf_paths(v, (*prefix, k)))
    return out


def json_bytes(original: dict[str, Any]) -> st.SearchStrategy[bytes]:
    """JSON documents: anything, ``original`` with one value (at any depth) replaced or removed, or damaged bytes."""
    paths = st.sampled_from(leaf_paths(original))
    values = anything | st.sampled_from(EDGE_VALUES) | st.just(REMOVE)
    return (anything.map(lambda v: json.dumps(v, default=str).encode())
            | st.tuples(paths, values).map(lambda pv: replaced(original, *pv))
            | damaged(json.dumps(original).encode()))


REMOVE = object()
"""As a replacement value: delete the key instead."""


def replaced(original: Any, path: tuple[str | int, ...], value: Any) -> bytes:
    """``original`` as JSON bytes with the value at ``path`` replaced by ``value`` (or removed: REMOVE)."""
    doc = json.loads(json.dumps(original))
    node = doc
    for k in path[:-1]:
        node = node[k]
    if value is REMOVE and isinstance(node, dict):
        del node[path[-1]]
    else:
        node[path[-1]] = None if value is REMOVE else value
    return json.dumps(doc, default=str).encode()


def _with_file(name: str, raw: bytes, read: Callable[[Path], Any]) -> None:
    """Write ``raw`` over ``name`` of a fresh tiny recording; ``read`` must succeed or raise a RecordingError
    naming a file of the recording (a bad size in recording.json is reported on the image it does not fit)."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "rec"
        for rel, data in ORIGINALS.items():
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
        target = root / name
        target.write_bytes(raw)
        try:
            read(root)
        except RecordingError as e:
            assert Path(e.path) == root or root in Path(e.path).parents, e


def check_recording_json(raw: bytes) -> None:
    _with_file("recording.json", raw, lambda root: [f.color.shape for f in Recording(root)])


def check_frame_json(raw: bytes) -> None:
    _with_file("frames/000001.json", raw, lambda root: Recording(root).read(1))


def check_png(name: str, raw: bytes) -> None:
    def read(root: Path) -> None:
        frame = Recording(root).read(0)
        assert frame.color.shape == (24, 32, 3) and frame.depth.shape == (24, 32)

    _with_file(f"frames/000000.{name}", raw, read)


def _originals() -> dict[str, bytes]:
    """Every file of the tiny recording, by path inside it."""
    with tempfile.TemporaryDirectory() as tmp:
        root = tiny_recording(Path(tmp) / "rec")
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


ORIGINALS = _originals()
PNGS = st.sampled_from(("color.png", "depth.png")).flatmap(
    lambda n: st.tuples(st.just(n), damaged(ORIGINALS[f"frames/000000.{n}"])))
PROPERTIES: dict[str, tuple[st.SearchStrategy[Any], Callable[[Any], None]]] = {
    "config mapping (from_mapping)": (section(Config), check_config_mapping),
    "config file bytes (load_config)": (damaged(EXAMPLE.read_bytes()), check_config_file),
    "recording.json": (json_bytes(json.loads(ORIGINALS["recording.json"])), check_recording_json),
    "frame metadata": (json_bytes(json.loads(ORIGINALS["frames/000001.json"])), check_frame_json),
    "PNG truncated / corrupted": (PNGS, lambda p: check_png(*p)),
}
"""Each fuzzed reader: its input strategy and the property every input must satisfy."""


def edge_sweep() -> list[str]:
    """Every value of recording.json and of a frame's metadata replaced by each of EDGE_VALUES in turn (an
    exhaustive sweep, where random examples would rarely hit one field with one value): the failures."""
    failures = []
    for name, check in (("recording.json", check_recording_json), ("frames/000001.json", check_frame_json)):
        doc = json.loads(ORIGINALS[name])
        for path in leaf_paths(doc):
            for value in EDGE_VALUES:
                try:
                    check(replaced(doc, path, value))
                except Exception as e:
                    failures.append(f"{name}: {'.'.join(map(str, path))} = {value!r}: {type(e).__name__}: {e}")
    return failures


def fuzz_settings(max_examples: int, derandomize: bool = False) -> settings:
    """Bounded, no example database, no deadline (the machine may be busy)."""
    return settings(max_examples=max_examples, deadline=None, database=None, derandomize=derandomize,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def fuzz_readers(max_examples: int = 200, derandomize: bool = False) -> list[dict[str, Any]]:
    """Run every property; one row per reader with 'passed' and the falsifying example when it failed."""
    rows = []
    for name, (strategy, check) in PROPERTIES.items():
        test = fuzz_settings(max_examples, derandomize)(given(strategy)(check))
        try:
            test()
            rows.append({"reader": name, "examples": max_examples, "passed": True, "failure": None})
        except Exception as e:  # hypothesis re-raises the falsifying example's error
            rows.append({"reader": name, "examples": max_examples, "passed": False,
                         "failure": f"{type(e).__name__}: {e}"[:2000]})
    return rows
