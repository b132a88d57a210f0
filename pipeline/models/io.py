"""Saving and loading trained dynamics models.

Layout: ``models/<name>/seed<s>/model.pt`` for each seed of ``train.seeds``.  A file
holds the weights and ``info`` (``arch``, ``sizes``, ``name``, ``label``, ``seed``, ``M``,
``history_blocks`` plus training metadata), enough to rebuild the model without params.
"""

from __future__ import annotations

import io
import json
import re
from pathlib import Path
from typing import Any, Dict, List, Tuple

import torch

from pipeline.atomic import atomic_write_bytes
from pipeline.models.base import BlockDynamics
from pipeline.models.registry import build_model

MODEL_FILE = "model.pt"
REQUIRED_INFO = ("arch", "sizes", "name", "label", "seed", "M", "history_blocks")
_SEED_DIR = re.compile(r"^seed(\d+)$")


class ModelFormatError(ValueError):
    """A model directory or file is missing or malformed; the message names the path."""


def save_model(path: Path | str, model: BlockDynamics, info: Dict[str, Any]) -> Path:
    """Write ``model`` + ``info`` to ``path`` (a ``model.pt`` file or a directory that
    gets one), atomically.  ``arch``, ``sizes`` and ``M`` are filled in from the model."""
    path = Path(path)
    if path.suffix != ".pt":
        path = path / MODEL_FILE
    # a JSON round trip: pickle's memo follows object identity (a string shared or not in the
    # calling process), the file's bytes must follow only the values
    info = json.loads(json.dumps(dict(info, arch=model.arch, sizes=model.sizes(), M=model.block_size)))
    missing = [k for k in REQUIRED_INFO if k not in info]
    if missing:
        raise ValueError(f"save_model: info lacks {', '.join(missing)}")
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    buf = io.BytesIO()
    torch.save({"info": info, "state_dict": state}, buf)
    return atomic_write_bytes(path, buf.getvalue())


def list_seeds(model_dir: Path | str) -> List[int]:
    """The seeds trained under ``models/<name>`` (sub-directories ``seed<s>`` with a
    model file), ascending."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        return []
    seeds = []
    for child in model_dir.iterdir():
        m = _SEED_DIR.match(child.name)
        if m and (child / MODEL_FILE).exists():
            seeds.append(int(m.group(1)))
    return sorted(seeds)


def _resolve(path: Path) -> Path:
    if path.is_file():
        return path
    if (path / MODEL_FILE).exists():
        return path / MODEL_FILE
    seeds = list_seeds(path)
    if seeds:
        return path / f"seed{seeds[0]}" / MODEL_FILE
    raise ModelFormatError(f"{path}: no {MODEL_FILE} here nor in a seed<s>/ sub-directory")


def load_model(path: Path | str, map_location: str = "cpu") -> Tuple[BlockDynamics, Dict[str, Any]]:
    """Load ``models/<name>`` (its first seed), ``models/<name>/seed<s>`` or a ``model.pt``.

    Returns ``(model in eval mode, info)``.
    """
    file = _resolve(Path(path))
    try:
        blob = torch.load(file, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many kinds on a corrupt file
        raise ModelFormatError(f"{file}: not a readable model file ({exc})") from exc
    if not isinstance(blob, dict) or "info" not in blob or "state_dict" not in blob:
        raise ModelFormatError(f"{file}: expected keys info and state_dict")
    info = blob["info"]
    missing = [k for k in REQUIRED_INFO if k not in info]
    if missing:
        raise ModelFormatError(f"{file}: info lacks {', '.join(missing)}")
    try:
        model = build_model(info["arch"], int(info["M"]), **info["sizes"])
        model.load_state_dict(blob["state_dict"])
    except (ValueError, RuntimeError, TypeError) as exc:
        raise ModelFormatError(f"{file}: weights do not fit arch {info['arch']} {info['sizes']} ({exc})") from exc
    model.eval()
    return model, info
