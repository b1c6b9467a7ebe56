"""The layers: ``daemon/`` is the runtime and starts without the CLI package (``tools``) or the train extra.

``lint-imports`` (in ``make test``) checks the imports written in the code (pyproject.toml, [tool.importlinter]);
these tests check what a running interpreter actually loads, third-party imports included.
"""

from __future__ import annotations

import subprocess
import sys

from helpers.env import PROJECT_ROOT

NOT_RUNTIME = ("tools", "torch", "onnx", "matplotlib")
"""Top-level packages the runtime must not load: the CLI package and the train extra (onnxruntime is not onnx)."""

REPORT = f"bad = sorted({{m for m in sys.modules if m.split('.')[0] in {NOT_RUNTIME!r}}}); assert not bad, bad"


def _python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)


def test_importing_the_service_loads_no_torch() -> None:
    done = _python("import daemon.service, sys; assert 'torch' not in sys.modules")
    assert done.returncode == 0, done.stderr


def test_the_runtime_loads_neither_the_cli_package_nor_the_train_extra() -> None:
    done = _python(f"import sys, daemon.service, daemon.run\n{REPORT}")
    assert done.returncode == 0, done.stderr


def test_python_m_daemon_starts_without_the_cli_package() -> None:
    """``python -m daemon`` parses its own options (``--help`` lists ``--config``) through :mod:`daemon.run`."""
    done = _python("import runpy, sys\nsys.argv = ['daemon', '--help']\ntry:\n"
                   "    runpy.run_module('daemon', run_name='__main__', alter_sys=True)\n"
                   f"except SystemExit as e:\n    assert e.code == 0, e.code\n{REPORT}")
    assert done.returncode == 0, done.stderr
    assert "--config" in done.stdout and "--print-targets" in done.stdout
