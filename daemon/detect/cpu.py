"""The CPU the detector runs on, from ``/proc/cpuinfo``: its model, and whether it has VNNI.

Without VNNI (AVX2 only, as on many industrial PCs) ONNX Runtime adds pairs of uint8 × int8 products in 16 bits,
which int8 weights using their full range can overflow: such a model then computes other scores there than on
the machine it was checked on. Weights quantised to 7 bits cannot overflow (docs/design.md).
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

CPUINFO = Path("/proc/cpuinfo")


def cpu_summary(cpuinfo: str) -> dict[str, Any]:
    """``{"model", "vnni", "avx2"}`` of the first processor in ``/proc/cpuinfo`` text ("unknown" without it)."""
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            if fields:
                break  # the first processor's block has ended
            continue
        fields.setdefault(key.strip(), value.strip())
    flags = set(fields.get("flags", "").split())
    return {"model": fields.get("model name", "unknown"), "vnni": bool(flags & {"avx512_vnni", "avx_vnni"}),
            "avx2": "avx2" in flags}


@functools.cache
def this_cpu() -> dict[str, Any]:
    """:func:`cpu_summary` of this machine (all unknown where there is no ``/proc/cpuinfo``)."""
    return cpu_summary(CPUINFO.read_text() if CPUINFO.is_file() else "")
