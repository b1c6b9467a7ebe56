"""Writing a step's result into the cell's calibration file: the previous file kept, the step stamped."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from daemon import __version__
from daemon.calibration import StepRecord, load_or_new_calibration, now_stamp, save_calibration
from tools.calibrate.report import StepReport
from tools.calibrate.source import Cell


def store(cell: Cell, report: StepReport, frames: int, residual: float, residual_unit: str, **parts: Any) -> None:
    """Replace ``parts`` (baseline, table, robot) of the calibration, record the step, save atomically."""
    path = cell.require_calibration_path()
    cal = load_or_new_calibration(path)
    summary = {c.name: c.detail for c in report.checks}
    record = StepRecord(now_stamp(), __version__, cell.source, frames, round(float(residual), 4), residual_unit,
                        summary)
    save_calibration(replace(cal, **parts, steps={**cal.steps, report.step: record}), path)
    report.written.append(str(path))
