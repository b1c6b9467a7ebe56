"""A step's verdict for people (checks with reasons, what to do next) and for scripts (``--json``), and its
prompts: a technician confirms each action, ``--yes`` answers every question for unattended runs."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.atomic import write_json_atomic


@dataclass(frozen=True)
class Check:
    """One pass/fail criterion with the measured value in words."""

    name: str
    ok: bool
    detail: str


@dataclass
class StepReport:
    """Everything a step found: checks, figures (JSON-able), files written, the next thing to do."""

    step: str
    checks: list[Check] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)
    written: list[str] = field(default_factory=list)
    next_step: str = ""

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def check(self, name: str, ok: bool, detail: str) -> bool:
        self.checks.append(Check(name, bool(ok), detail))
        return bool(ok)

    def to_json(self) -> dict[str, Any]:
        return {"step": self.step, "ok": self.ok,
                "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in self.checks],
                "figures": self.figures, "written": self.written, "next": self.next_step}

    def print(self) -> None:
        for c in self.checks:
            print(f"  [{'PASS' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
        for path in self.written:
            print(f"  wrote {path}")
        verdict = "PASS" if self.ok else "FAIL"
        failed = ", ".join(c.name for c in self.checks if not c.ok)
        print(f"calibrate {self.step}: {verdict}" + (f" ({failed})" if failed else ""))
        if self.next_step:
            print(f"next: {self.next_step}")

    def save_json(self, path: Path) -> None:
        write_json_atomic(path, json.loads(json.dumps(self.to_json(), default=float)))


class Prompter:
    """Questions to the technician on the terminal; with ``assume_yes`` every question is answered yes."""

    def __init__(self, assume_yes: bool) -> None:
        self.assume_yes = assume_yes

    def say(self, text: str) -> None:
        print(text, flush=True)

    def confirm(self, question: str) -> bool:
        """A yes/no question (default yes); end of input counts as no."""
        if self.assume_yes:
            return True
        try:
            answer = input(f"{question} [Y/n] ").strip().lower()
        except EOFError:
            return False
        return answer in ("", "y", "yes")

    def begin(self, report: StepReport, instructions: str, question: str) -> bool:
        """Tell the technician what to prepare and ask to go on; a no is recorded as a failed start."""
        self.say(instructions)
        if self.confirm(question):
            return True
        report.check("started", False, "cancelled by the technician")
        return False

    def ask(self, question: str) -> str:
        """A free-text answer ("" with ``assume_yes`` or at the end of input)."""
        if self.assume_yes:
            return ""
        try:
            return input(f"{question} ").strip()
        except EOFError:
            return ""
