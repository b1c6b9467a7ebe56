"""Run the daemon (``binpick run --config FILE``, ``python -m daemon --config FILE``): capture → detect → pose →
pick selection → publishers.

Stops cleanly (exit 0) on SIGTERM / Ctrl-C at any moment, during start-up too; reloads the calibration on SIGHUP.
A broken configuration (exit 2), a missing or corrupt model or calibration, or an address that cannot be bound
(exit 1) stops it before it reports READY, with the reason.
"""

from __future__ import annotations

import argparse
import logging
import time

from daemon.log_setup import setup_logging
from daemon.publish.config import ModbusConfig
from daemon.signals import Signals


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="the TOML configuration (see config/example.toml)")
    parser.add_argument("--print-targets", action="store_true", help="print each cycle's targets on stdout")
    parser.add_argument("--log-json", action="store_true", help="log JSON lines instead of plain text")
    parser.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))


def _printer(cycle: object) -> None:
    from daemon.service import Cycle

    assert isinstance(cycle, Cycle)
    picks = "; ".join(f"#{n + 1} ({t.position_mm[0]:.1f}, {t.position_mm[1]:.1f}, {t.position_mm[2]:.1f}) mm "
                      f"yaw {t.yaw_deg:.1f}° score {t.score:.2f}" + (" LOW-CONFIDENCE" if t.low_confidence else "")
                      for n, t in enumerate(cycle.targets))  # in rank order
    print(f"cycle {cycle.number} {cycle.state.name} {cycle.timings_ms.get('total', 0.0):.1f} ms: {picks or '-'}",
          flush=True)


def _modbus_address(m: ModbusConfig) -> str:
    """Where the Modbus server listens, for an error message: "TCP 127.0.0.1:5020", "RTU /dev/ttyUSB0"."""
    tcp = [f"TCP {m.bind}:{m.port}"] if m.tcp_enabled else []
    return ", ".join(tcp + ([f"RTU {m.rtu_device}"] if m.rtu_enabled else []))


def main(args: argparse.Namespace) -> int:
    signals = Signals().install()  # first: a SIGTERM during the imports, the model load or the binds exits 0
    try:
        return _run(args, signals)
    finally:
        signals.ignore()  # to the end: a SIGTERM during the exit changes nothing either


def _run(args: argparse.Namespace, signals: Signals) -> int:
    setup_logging(args.log_json, args.log_level)
    log = logging.getLogger("binpick")
    from daemon.calibration import CalibrationError
    from daemon.config import ConfigError, load_config
    from daemon.detect.model_card import ModelError

    try:
        config = load_config(args.config)
        if signals.stop.is_set():  # before the model load, which may take seconds
            log.info("%s during start-up: stopped before ready", signals.received)
            return 0
        from daemon.service import Service

        service = Service(config, stop=signals.stop)
    except (ConfigError, ModelError, CalibrationError) as e:
        log.error("cannot start: %s", e)
        return 2 if isinstance(e, ConfigError) else 1
    signals.attach(service)
    binds = ((service.start_status_page, f"the status page on {config.status.bind}:{config.status.port}"),
             (service.start_publishers, f"the Modbus server ({_modbus_address(config.modbus)})"))
    for start, what in binds:
        if signals.stop.is_set():  # service.run() ends it without READY
            break
        try:
            start()
        except (OSError, RuntimeError) as e:
            log.error("cannot start %s: %s", what, e)
            return 1
    if args.print_targets:
        service.listeners.append(_printer)
    started = time.monotonic()
    service.run()
    log.info("ran %.1f s, %d cycles", time.monotonic() - started, service.counters.cycles)
    return 0
