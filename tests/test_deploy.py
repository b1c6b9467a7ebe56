"""Deployment (issue 7): `make install DESTDIR=…` builds the expected tree and its binpick runs the installed demo
to READY over sd_notify and exits 0 on SIGTERM; the systemd units pass `systemd-analyze verify` and score an
exposure ≤ 3.0 in `systemd-analyze security`; the udev rules, the Dockerfile and its HEALTHCHECK are checked."""

from __future__ import annotations

import ctypes
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import sysconfig
import time
import tomllib
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers.env import PROJECT_ROOT
from helpers.processes import free_port, sigterm

from daemon.publish.config import ModbusConfig
from daemon.states import State
from daemon.status_http import _ROUTES, DEFAULT_PORT

PREFIX = "/opt/binpick"
SYSTEMD = PROJECT_ROOT / "systemd"
UNITS = ("binpick.service", "binpick@.service")
MAX_EXPOSURE = 3.0




@pytest.fixture(scope="module")
def destdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """`make install DESTDIR=…`, reusing this venv's dependencies (BINPICK_REUSE_SITE) so it takes seconds."""
    root = tmp_path_factory.mktemp("install") / "root"
    real_prefix_existed = Path(PREFIX).exists()
    base_python = getattr(sys, "_base_executable", sys.executable)
    proc = subprocess.run(["make", "--no-print-directory", "install", f"DESTDIR={root}", f"PYTHON={base_python}",
                           f"BINPICK_REUSE_SITE={sysconfig.get_path('purelib')}"],
                          cwd=PROJECT_ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "systemctl daemon-reload" in proc.stdout and "enable --now binpick" in proc.stdout
    assert "udevadm control --reload-rules" in proc.stdout and "http://127.0.0.1:8080/" in proc.stdout
    assert Path(PREFIX).exists() == real_prefix_existed, "make install with DESTDIR touched the real /opt/binpick"
    return root


def test_make_install_produces_the_expected_tree(destdir: Path) -> None:
    opt = destdir / PREFIX.lstrip("/")
    expected = [
        "etc/binpick/binpick.toml", "etc/systemd/system/binpick.service", "etc/systemd/system/binpick@.service",
        "etc/udev/rules.d/99-binpick.rules",
        "opt/binpick/venv/bin/binpick", "opt/binpick/venv/bin/python", "opt/binpick/venv/pyvenv.cfg",
        "opt/binpick/models/binpick-pens.int8.onnx", "opt/binpick/models/binpick-pens.int8.json",
        "opt/binpick/models/binpick-pens.onnx", "opt/binpick/models/binpick-pens.json",
        "opt/binpick/models/binpick-pens.rebox.onnx",
        "opt/binpick/share/demo/demo.toml", "opt/binpick/share/demo/recording/recording.json",
        "opt/binpick/share/systemd/port502.conf", "opt/binpick/share/doc/deployment.md",
    ]
    missing = [p for p in expected if not (destdir / p).exists()]
    assert not missing, missing
    assert {p.name for p in destdir.iterdir()} == {"etc", "opt"}  # nothing else under the root
    for unit in UNITS:
        assert (destdir / "etc/systemd/system" / unit).read_bytes() == (SYSTEMD / unit).read_bytes()
    # The venv's scripts find their interpreter beside themselves: no absolute path into DESTDIR anywhere in bin/.
    for script in (opt / "venv/bin").iterdir():
        if script.is_file() and not script.is_symlink():
            assert str(destdir) not in script.read_text(errors="replace"), script
    assert (opt / "venv/bin/binpick").read_text().startswith("#!/bin/sh\n'''exec' ")
    # The installed distribution needs no PyTorch (only its train extra would).
    metadata = next((opt / "venv/lib").glob("python3*/site-packages/binpick-*.dist-info/METADATA")).read_text()
    requires = [ln for ln in metadata.splitlines() if ln.startswith("Requires-Dist:")]
    assert requires and all("extra ==" in ln for ln in requires if "torch" in ln)
    assert not list((opt / "venv/lib").glob("python3*/site-packages/torch"))


def test_installed_configurations_point_at_the_installed_files(destdir: Path) -> None:
    conf = tomllib.loads((destdir / "etc/binpick/binpick.toml").read_text())
    assert conf["detector"]["model"] == f"{PREFIX}/models/binpick-pens.int8.onnx"
    assert conf["camera"]["replay"]["path"] == f"{PREFIX}/share/demo/recording"
    assert conf["status"]["bind"] == "127.0.0.1" and conf["modbus"]["enabled"] is False
    demo = tomllib.loads((destdir / "opt/binpick/share/demo/demo.toml").read_text())
    assert demo["camera"]["replay"]["path"] == "recording"
    assert demo["detector"]["model"] == "../../models/binpick-pens.int8.onnx"
    # The example configuration is valid once /opt/binpick is where the test installed it.
    staged = destdir / "etc/binpick/staged.toml"
    staged.write_text((destdir / "etc/binpick/binpick.toml").read_text().replace(f'"{PREFIX}/',
                                                                                  f'"{destdir}{PREFIX}/'))
    check = subprocess.run([str(destdir / "opt/binpick/venv/bin/binpick"), "config", "check", str(staged)],
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr


def healthcheck_command(root: Path | None = None) -> list[str]:
    """The Dockerfile's HEALTHCHECK command (exec form); with ``root``, its interpreter as installed under it."""
    text = (PROJECT_ROOT / "Dockerfile").read_text().replace("\\\n", " ")
    line = next(ln for ln in text.splitlines() if ln.startswith("HEALTHCHECK "))
    command = json.loads(line[line.index("CMD ") + 4:])
    return [f"{root}{command[0]}", *command[1:]] if root is not None else command


def set_mdwe() -> None:
    """In the child, before exec: the kernel's W^X (PR_SET_MDWE), what MemoryDenyWriteExecute=yes enforces."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(65, 1, 0, 0, 0)  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN; EINVAL before Linux 6.3: run without


def mdwe_supported() -> bool:
    probe = subprocess.run([sys.executable, "-c", "import ctypes, sys; libc = ctypes.CDLL(None); "
                            "sys.exit(libc.prctl(65, 1, 0, 0, 0) != 0 or libc.prctl(66, 0, 0, 0, 0) != 1)"])
    return probe.returncode == 0


def test_installed_binpick_runs_the_installed_demo_to_ready_and_stops_on_sigterm(destdir: Path,
                                                                                 tmp_path: Path) -> None:
    demo_dir = destdir / "opt/binpick/share/demo"
    status_port, modbus_port = free_port(), free_port()
    text = (demo_dir / "demo.toml").read_text()
    cfg = demo_dir / "demo-test-ports.toml"  # beside demo.toml, so its relative paths resolve the same way
    cfg.write_text(text.replace("port = 8080", f"port = {status_port}").replace("port = 5020", f"port = {modbus_port}"))
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(str(tmp_path / "notify.sock"))
    listener.settimeout(1.0)
    mdwe = mdwe_supported()
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "NOTIFY_SOCKET": str(tmp_path / "notify.sock"),
           "PYTHONUNBUFFERED": "1", "ORT_DISABLE_TELEMETRY": "1", "HOME": "/proc/nonexistent"}  # as in the unit
    proc = subprocess.Popen([str(destdir / "opt/binpick/venv/bin/binpick"), "run", "--config", str(cfg)],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=set_mdwe if mdwe else None)
    messages: list[str] = []

    def wait_for(message: str, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                messages.extend(listener.recv(4096).decode().splitlines())
            except TimeoutError:
                continue
            if message in messages:
                return
        raise AssertionError(f"{message} not received: {messages}, exit code {proc.poll()}")

    try:
        wait_for("READY=1", 45.0)
        wait_for("WATCHDOG=1", 10.0)
        # The Dockerfile's HEALTHCHECK against this daemon: healthy (a cycle has run: READY, BIN_EMPTY, ...).
        health = subprocess.run(healthcheck_command(destdir), capture_output=True, text=True, timeout=30,
                                env={**env, "BINPICK_STATUS_PORT": str(status_port)})
        assert health.returncode == 0, health.stdout + health.stderr
    finally:
        code, stopped_in, err = sigterm(proc, 15.0)
        listener.setblocking(False)
        try:
            while True:
                messages.extend(listener.recv(4096).decode().splitlines())
        except BlockingIOError:
            pass
        listener.close()
    assert code == 0 and stopped_in <= 5.0, err
    assert any(m == "STOPPING=1" for m in messages), messages
    assert "telemetry" not in err.lower(), err  # ORT_DISABLE_TELEMETRY=1: no attempt to persist a device ID
    # Nothing answers any more: the HEALTHCHECK now fails.
    down = subprocess.run(healthcheck_command(destdir), capture_output=True, text=True, timeout=30,
                          env={**env, "BINPICK_STATUS_PORT": str(status_port)})
    assert down.returncode != 0


def staged_unit(destdir: Path, unit: str, folder: Path) -> Path:
    """A copy of the installed unit whose ExecStart names the binary installed under DESTDIR (verify needs it)."""
    text = (destdir / "etc/systemd/system" / unit).read_text()
    exec_start = next(ln for ln in text.splitlines() if ln.startswith("ExecStart="))
    binary = exec_start.removeprefix("ExecStart=").split()[0]
    assert binary == f"{PREFIX}/venv/bin/binpick"
    assert os.access(destdir / binary.lstrip("/"), os.X_OK)
    path = folder / unit.replace("@.", "@cell1.")
    path.write_text(text.replace(exec_start, exec_start.replace(binary, f"{destdir}{binary}", 1)))
    return path


@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_verify_passes(unit: str, destdir: Path, tmp_path: Path,
                                       require_tool: Callable[[str], str]) -> None:
    analyze = require_tool("systemd-analyze")
    path = staged_unit(destdir, unit, tmp_path)
    proc = subprocess.run([analyze, "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and path.name not in proc.stdout + proc.stderr, proc.stdout + proc.stderr


def exposure(analyze: str, unit: Path) -> float:
    proc = subprocess.run([analyze, "security", "--offline=true", f"--threshold={round(MAX_EXPOSURE * 10)}",
                           str(unit)], capture_output=True, text=True, timeout=60)
    match = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", proc.stdout)
    assert match, proc.stdout + proc.stderr
    assert proc.returncode == 0, proc.stdout + proc.stderr  # --threshold: non-zero above 3.0
    return float(match.group(1))


@pytest.mark.parametrize("unit", UNITS)
def test_systemd_analyze_security_exposure_is_at_most_3(unit: str, destdir: Path, tmp_path: Path,
                                                        require_tool: Callable[[str], str]) -> None:
    analyze = require_tool("systemd-analyze")
    path = staged_unit(destdir, unit, tmp_path)
    plain = exposure(analyze, path)
    drop_in = tmp_path / (path.name + ".d")
    drop_in.mkdir()
    (drop_in / "port502.conf").write_bytes((destdir / "opt/binpick/share/systemd/port502.conf").read_bytes())
    with_502 = exposure(analyze, path)  # --offline reads the drop-in folder beside the unit file
    print(f"systemd-analyze security {unit}: exposure {plain} (with port502.conf {with_502})")
    assert plain <= with_502 <= MAX_EXPOSURE
    docs = (PROJECT_ROOT / "docs" / "deployment.md").read_text()
    assert f"exposure {plain}" in docs and f"{with_502} with the port-502 drop-in" in docs, (plain, with_502)


def unit_settings(unit: str) -> dict[str, list[str]]:
    settings: dict[str, list[str]] = {}
    for line in (SYSTEMD / unit).read_text().splitlines():
        if "=" in line and not line.startswith(("#", "[")):
            key, value = line.split("=", 1)
            settings.setdefault(key, []).append(value)
    return settings


def test_units_sandbox_and_template() -> None:
    single, template = unit_settings("binpick.service"), unit_settings("binpick@.service")
    assert single["Type"] == ["notify"] and single["NotifyAccess"] == ["main"] and single["WatchdogSec"]
    assert single["Restart"] == ["on-failure"] and single["DynamicUser"] == ["yes"]
    assert single["ProtectSystem"] == ["strict"] and single["CapabilityBoundingSet"] == [""]
    assert single["DevicePolicy"] == ["closed"]
    assert single["LimitNOFILE"] == ["4096"]  # above the daemon's own bounds, not systemd's default soft 1024
    assert sorted(single["DeviceAllow"]) == ["char-ttyACM rw", "char-ttyUSB rw", "char-usb_device rw"]
    assert single["ExecStart"] == [f"{PREFIX}/venv/bin/binpick run --config /etc/binpick/binpick.toml"]
    assert template["ExecStart"] == [f"{PREFIX}/venv/bin/binpick run --config /etc/binpick/%i.toml"]
    assert template["StateDirectory"] == ["binpick/%i"] and template["LogsDirectory"] == ["binpick/%i"]
    per_instance = {"Description", "ExecStart", "StateDirectory", "LogsDirectory", "WorkingDirectory"}
    assert {k: v for k, v in single.items() if k not in per_instance} == \
           {k: v for k, v in template.items() if k not in per_instance}
    drop_in = unit_settings("binpick.service.d/port502.conf")
    assert drop_in == {"CapabilityBoundingSet": ["CAP_NET_BIND_SERVICE"],
                       "AmbientCapabilities": ["CAP_NET_BIND_SERVICE"]}
    # The daemon's own interface: `binpick run --config`, exit 2 on a configuration error (not restarted).
    assert single["RestartPreventExitStatus"] == ["2"]


def test_udev_rules_cover_oak_and_realsense_for_the_services_group() -> None:
    rules = [ln for ln in (SYSTEMD / "99-binpick.rules").read_text().splitlines() if ln and not ln.startswith("#")]
    granted: dict[str, set[str]] = {}
    groups, modes = set(), set()
    for line in rules:
        vendor = re.search(r'ATTR\{idVendor\}=="([0-9a-f]{4})"', line)
        product = re.search(r'ATTR\{idProduct\}=="([0-9a-f|]+)"', line)
        if vendor and product:
            granted.setdefault(vendor.group(1), set()).update(product.group(1).split("|"))
            groups.update(re.findall(r'GROUP="(\w+)"', line))
            modes.update(re.findall(r'MODE="(\d+)"', line))
    assert {"2485", "f63b", "f63c", "f63d"} <= granted["03e7"]  # OAK-D unbooted, booted, bootloader, flash-booted
    assert {"0b5c", "0b07", "0ad3"} <= granted["8086"]  # D455, D435, D415
    assert modes == {"0660"}  # group only, nothing for others
    assert groups and groups <= set(unit_settings("binpick.service")["SupplementaryGroups"][0].split())


def test_dockerfile_is_multi_stage_non_root_without_torch_with_a_real_healthcheck() -> None:
    text = (PROJECT_ROOT / "Dockerfile").read_text()
    joined = text.replace("\\\n", " ")
    instructions = [ln.strip() for ln in joined.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    stages = [ln.split()[-1] for ln in instructions if ln.startswith("FROM ")]
    assert stages == ["build", "runtime"]
    assert all("slim" in ln for ln in instructions if ln.startswith("FROM "))
    runtime = instructions[next(i for i, ln in enumerate(instructions) if ln.endswith("AS runtime")):]
    assert any(ln.startswith("COPY --from=build") for ln in runtime)
    users = [ln.split()[1] for ln in runtime if ln.startswith("USER ")]
    assert users and users[-1].split(":")[0] not in ("root", "0")
    assert "torch" not in joined.replace('import torch', '') and "[train]" not in joined
    assert "install.sh" in joined  # the same install as `make install`, with its train-extra refusal
    # HEALTHCHECK: stdlib only, the daemon's own rule (/healthz), no second copy of it here.
    command = healthcheck_command()
    code = command[-1]
    assert command[:2] == [f"{PREFIX}/venv/bin/python", "-c"] and "curl" not in joined
    assert "'/healthz'" in code and "/healthz" in _ROUTES and "r.status == 200" in code
    assert not any(s.name.lower() in code for s in State)
    exposed = {int(p.split("/")[0]) for ln in runtime if ln.startswith("EXPOSE ") for p in ln.split()[1:]}
    assert exposed == {DEFAULT_PORT, ModbusConfig().port}
    assert f"BINPICK_STATUS_PORT={DEFAULT_PORT}" in joined
    for ln in instructions:  # every COPY source exists in the checkout and is not excluded by .dockerignore
        if ln.startswith("COPY ") and "--from=" not in ln:
            for source in shlex.split(ln)[1:-1]:
                assert (PROJECT_ROOT / source).exists(), source
    ignored = (PROJECT_ROOT / ".dockerignore").read_text().split()
    assert ".venv" in ignored and ".git" in ignored
    assert not {"daemon", "tools", "models", "config", "scripts", "systemd"} & set(ignored)
    docs = (PROJECT_ROOT / "docs" / "deployment.md").read_text()
    assert "--device-cgroup-rule='c 189:* rmw'" in docs and "-v /dev/bus/usb:/dev/bus/usb" in docs
    assert "--device /dev/ttyUSB0" in docs
