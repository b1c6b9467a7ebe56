"""Part specs (FORMATS.md §5): the shipped examples load, and every broken rule is refused naming file and key."""

from __future__ import annotations

from pathlib import Path

import pytest

from daemon.config import ConfigError
from tools.cli import main as cli
from tools.synth.part_spec import load_part_spec, load_part_specs

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "config" / "parts").glob("*.toml"))

GOOD = """\
[part]
name = "aa-cell"
class = "battery"
shape = "cylinder"
length_mm = [49.5, 50.5]
width_mm = [14.0, 14.5]
colors = [[0.05, 0.05, 0.05], [0.02, 0.30, 0.60]]
specular = [0.1, 0.6]

[part.cap]
length_mm = [1.0, 1.2]
width_mm = 5.5
colors = [[0.6, 0.6, 0.6]]

[part.grasp]
offset_mm = 0.0
"""


def _spec(tmp_path: Path, text: str, name: str = "aa.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(old: str, new: str) -> str:
    assert old in GOOD
    return GOOD.replace(old, new)


def test_the_shipped_examples_load_with_their_classes() -> None:
    specs = {s.name: s for s in load_part_specs(EXAMPLES)}
    assert {"pens", "aa-cell", "m8x40-hex-bolt"} <= set(specs)
    assert specs["pens"].cls == "pen" and specs["pens"].shape == "flat_bar"
    aa = specs["aa-cell"]
    assert aa.shape == "cylinder" and aa.width_mm[1] == 14.5
    assert aa.length_mm[1] + aa.cap.length_mm[1] == pytest.approx(50.5)
    bolt = specs["m8x40-hex-bolt"]
    assert bolt.shape == "hex_prism" and bolt.cap.width_mm[1] == 13.0 and bolt.length_mm[1] == 40.0


def test_a_number_is_a_fixed_size_and_keys_keep_their_meaning(tmp_path: Path) -> None:
    spec = load_part_spec(_spec(tmp_path, GOOD))
    assert spec.cls == "battery" and spec.cap.width_mm == (5.5, 5.5) and spec.specular == (0.1, 0.6)
    assert spec.colors[1] == (0.02, 0.30, 0.60) and spec.grasp.offset_mm == 0.0


BAD = [
    pytest.param(_edit("length_mm = [49.5, 50.5]", "length_mm = [-1.0, 50.5]"), "part.length_mm[0]", "> 0",
                 id="negative-size"),
    pytest.param(_edit("width_mm = [14.0, 14.5]", "width_mm = 0"), "part.width_mm[0]", "> 0", id="zero-size"),
    pytest.param(_edit("width_mm = [14.0, 14.5]", "width_mm = [15.0, 14.0]"), "part.width_mm", "min 15 > max 14",
                 id="min-over-max"),
    pytest.param(_edit("length_mm = [1.0, 1.2]", "length_mm = [2.0, 1.0]"), "part.cap.length_mm", "min 2 > max 1",
                 id="cap-min-over-max"),
    pytest.param(_edit("width_mm = [14.0, 14.5]", "width_mm = [14.0, 60.0]"), "part.width_mm", "length_mm",
                 id="wider-than-long"),
    pytest.param(_edit('shape = "cylinder"', 'shape = "sphere"'), "part.shape", "'sphere'", id="unknown-shape"),
    *[pytest.param(_edit('shape = "cylinder"', f'shape = "{s}"\nthickness_mm = 5.0'), "part.thickness_mm",
                   "no thickness", id=f"thickness-for-{s}") for s in ("cylinder", "capsule", "hex_prism")],
    *[pytest.param(_edit('shape = "cylinder"', f'shape = "{s}"'), "part.thickness_mm", "needs its thickness",
                   id=f"no-thickness-for-{s}") for s in ("flat_bar", "box", "l_profile")],
    pytest.param(_edit("width_mm = 5.5", "width_mm = 5.5\nthickness_mm = 3.0"), "part.cap.thickness_mm",
                 "no thickness", id="cap-thickness-for-a-cylinder"),
    pytest.param(_edit("[0.02, 0.30, 0.60]", "[0.02, 1.30, 0.60]"), "part.colors[1][1]", "<= 1",
                 id="colour-above-1"),
    pytest.param(_edit("[[0.6, 0.6, 0.6]]", "[[-0.1, 0.6, 0.6]]"), "part.cap.colors[0][0]", ">= 0",
                 id="cap-colour-below-0"),
    pytest.param(_edit("[0.02, 0.30, 0.60]", "[0.02, 0.30]"), "part.colors[1]", "array of 3", id="colour-of-2"),
    pytest.param(_edit("specular = [0.1, 0.6]", "specular = [0.1, 1.6]"), "part.specular[1]", "<= 1",
                 id="specular-above-1"),
    pytest.param(_edit('name = "aa-cell"', 'name = "AA cell"'), "part.name", "[a-z0-9-]+", id="bad-name"),
    pytest.param(_edit('class = "battery"', 'class = ""'), "part.class", "expected", id="empty-class"),
    pytest.param(_edit('class = "battery"\n', ""), "part.class", "missing", id="no-class"),
    pytest.param(_edit("width_mm = 5.5\n", ""), "part.cap.width_mm", "missing", id="cap-without-width"),
    pytest.param(_edit("specular", "specularity"), "part.specularity", "unknown key", id="typo-in-part"),
    pytest.param(_edit("colors = [[0.05", "colours = [[0.05"), "part.colours", "unknown key",
                 id="typo-of-a-required-key"),
    pytest.param(_edit("colors = [[0.05, 0.05, 0.05], [0.02, 0.30, 0.60]]", 'colors = "black"'), "part.colors",
                 "expected an array, got a string", id="colors-not-an-array"),
    pytest.param(_edit("length_mm = [49.5, 50.5]", 'length_mm = "50"'), "part.length_mm",
                 "one number (a fixed size) or a [min, max] array of 2, got a string", id="size-as-a-string"),
    pytest.param(_edit("offset_mm", "ofset_mm"), "part.grasp.ofset_mm", "unknown key", id="typo-in-grasp"),
    pytest.param(_edit("[part.cap]", "[part.head]"), "part.head", "unknown key", id="unknown-table"),
    pytest.param(GOOD.replace("[part]", "[parts]", 1), "parts", "unknown key", id="typo-in-the-part-table"),
    pytest.param("# nothing yet\n", "part", "missing", id="no-part-table"),
    pytest.param(GOOD + "\n[extra]\nx = 1\n", "extra", "unknown key", id="unknown-top-level-key"),
    pytest.param(_edit("offset_mm = 0.0", "offset_mm = 40.0"), "part.grasp.offset_mm", "beyond the part's end",
                 id="grasp-off-the-part"),
    pytest.param(_edit('shape = "cylinder"', 'shape = "box"\nthickness_mm = 6.0\nwall_mm = 1.0'), "part.wall_mm",
                 "only an l_profile", id="wall-for-a-box"),
]


@pytest.mark.parametrize(("text", "key", "message"), BAD)
def test_a_broken_rule_is_refused_naming_file_and_key(text: str, key: str, message: str, tmp_path: Path) -> None:
    path = _spec(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_part_spec(path)
    assert (err.value.file, err.value.key) == (str(path), key)
    assert message in err.value.message


@pytest.mark.parametrize(("text", "key", "message"), [p for p in BAD if p.id in {
    "negative-size", "min-over-max", "wider-than-long", "unknown-shape", "thickness-for-cylinder", "colour-above-1",
    "typo-in-part"}])
def test_synth_refuses_a_bad_spec_with_exit_2_and_writes_nothing(text: str, key: str, message: str, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = _spec(tmp_path, text)
    out = tmp_path / "out"
    assert cli(["synth", "--out", str(out), "--frames", "1", "--seed", "1", "--quiet", "--part", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"{path}: {key}: " in err and message in err
    assert not out.exists()


def test_duplicate_names_in_one_run_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    first, second = _spec(tmp_path, GOOD, "a.toml"), _spec(tmp_path, GOOD.replace("battery", "cell"), "b.toml")
    out = tmp_path / "out"
    assert cli(["synth", "--out", str(out), "--frames", "1", "--seed", "1", "--quiet", "--part", str(first),
                "--part", str(second)]) == 2
    err = capsys.readouterr().err
    assert f"{second}: part.name: 'aa-cell' is already the name of {first}" in err
    assert not out.exists()


def test_a_malformed_or_missing_file_is_named(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    broken = _spec(tmp_path, "[part\nname = 1")
    for path in (broken, tmp_path / "absent.toml"):
        assert cli(["synth", "--out", str(tmp_path / "out"), "--frames", "1", "--seed", "1", "--part", str(path)]) == 2
        assert str(path) in capsys.readouterr().err
