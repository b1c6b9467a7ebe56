"""Documentation that users rely on stays true: the formats contract and the README's commands."""

from __future__ import annotations

import re
import subprocess

from helpers.env import PROJECT_ROOT, skip_or_fail

from tools.cli import COMMANDS


def test_formats_doc_is_the_shared_contract() -> None:
    """docs/formats.md is the contract outside tools depend on: it must equal ../shared/FORMATS.md."""
    shared = PROJECT_ROOT.parent / "shared" / "FORMATS.md"
    if not shared.is_file():
        skip_or_fail(f"{shared} not found")
    assert (PROJECT_ROOT / "docs" / "formats.md").read_text() == shared.read_text()


def test_readme_quick_start_is_two_make_targets_that_exist() -> None:
    readme = (PROJECT_ROOT / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["make demo", "make test"]
    makefile = (PROJECT_ROOT / "Makefile").read_text()
    for target in ("demo", "test"):
        assert re.search(rf"^{target}:", makefile, re.M)


def test_make_test_leaves_out_only_the_slow_tests_and_ci_runs_them_all() -> None:
    """`make test` is the fast loop (``-m "not slow"``); `make test-all`, which .ci/run runs, runs every test."""

    def pytest_command(target: str) -> str:
        plan = subprocess.run(["make", "-n", target], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=30,
                              check=True).stdout
        return next(line for line in plan.splitlines() if "-m pytest" in line)

    assert '-m "not slow"' in pytest_command("test")
    assert pytest_command("test-all").split("-m pytest", 1)[1].split() == ["-q"]
    assert re.search(r"^time make test-all$", (PROJECT_ROOT / ".ci" / "run").read_text(), re.M)


def test_readme_mentions_only_existing_subcommands() -> None:
    readme = (PROJECT_ROOT / "README.md").read_text()
    used = set(re.findall(r"`binpick ([a-z]+)", readme))
    assert used and used <= set(COMMANDS)


def test_urscript_example_uses_the_registers_the_daemon_writes() -> None:
    from daemon.publish import rtde

    script = (PROJECT_ROOT / "tools" / "urscript" / "binpick_pick.script").read_text()
    floats = {int(n) for n in re.findall(r"read_input_float_register\((\d+)\)", script)}
    ints = {int(n) for n in re.findall(r"read_input_integer_register\((\d+)\)", script)}
    acks = {int(n) for n in re.findall(r"write_output_integer_register\((\d+)", script)}
    assert floats == set(rtde.POSE_REGISTERS)
    assert ints == {rtde.EPOCH_REGISTER, rtde.STATE_REGISTER, rtde.SEQ_REGISTER}
    assert acks == {rtde.ACK_REGISTER}
    # the grasp along the part (docs/ur3.md), approached along its normal: the tool's z, not the base's
    assert "pick = pose_trans(level, p[0, 0, 0, 0, tilt, 0])" in script
    assert "above = pose_trans(pick, p[0, 0, -APPROACH, 0, 0, 0])" in script and "pose_add" not in script
    doc = (PROJECT_ROOT / "docs" / "ur3.md").read_text()
    for register in (f"input int {rtde.SEQ_REGISTER}", f"input int {rtde.STATE_REGISTER}",
                     f"output int {rtde.ACK_REGISTER}"):
        assert register in doc


def test_pose_doc_lists_every_tuning_key_with_its_default() -> None:
    """docs/pose.md's table is the reference for ``[pose.tuning.<class>]``: one row per key, with the default."""
    import dataclasses

    from daemon.pose.tuning import PoseTuning

    doc = (PROJECT_ROOT / "docs" / "pose.md").read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| ([^|]+?) \|", doc, re.M))
    assert rows == {f.name: f"{f.default:g}" for f in dataclasses.fields(PoseTuning)}


def test_docs_links_and_pictures_point_at_files_of_the_repository() -> None:
    """Every relative link and picture of the README and docs/*.md (code blocks aside) names a file that exists."""
    docs = [PROJECT_ROOT / "README.md", *sorted((PROJECT_ROOT / "docs").glob("*.md"))]
    targets = 0
    for doc in docs:
        text = re.sub(r"```.*?```", "", doc.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s#]+)(?:#[^)]*)?\)", text):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            targets += 1
            assert (doc.parent / target).exists(), f"{doc.relative_to(PROJECT_ROOT)}: {target} does not exist"
    assert targets
