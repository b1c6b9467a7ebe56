"""A copy of the shipped model with a card changed, and a configuration that runs it: for tests of what a card or a
``[detector]`` table may carry, without touching models/."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from daemon.detect.model_card import card_path
from helpers.env import PROJECT_ROOT

MODEL = PROJECT_ROOT / "models" / "binpick-pens.int8.onnx"


def model_with_card(folder: Path, **card: object) -> Path:
    """A copy of the shipped model whose card has ``card``'s keys set as well."""
    folder.mkdir(exist_ok=True)
    data = json.loads(card_path(MODEL).read_text())
    data.update(card)
    for f in (MODEL.name, data["rebox"]["file"]):
        shutil.copy(MODEL.parent / f, folder / f)
    (folder / card_path(MODEL).name).write_text(json.dumps(data))
    return folder / MODEL.name


def config_for(folder: Path, model: Path, extra: str = "") -> Path:
    """``folder/cell.toml`` running ``model``, with ``extra`` TOML after its ``[detector]`` table."""
    cfg = folder / "cell.toml"
    cfg.write_text(f'[detector]\nmodel = "{model}"\n{extra}')
    return cfg
