"""Architecture name -> :class:`BlockDynamics` class, and building a model from params."""

from __future__ import annotations

from typing import Dict, Type

from pipeline.models.base import BlockDynamics
from pipeline.models.lstm import LSTMDynamics
from pipeline.models.lstm_dl import DampingResidualLSTM
from pipeline.models.rnn import RNNDynamics

ARCHS: Dict[str, Type[BlockDynamics]] = {"lstm": LSTMDynamics, "rnn": RNNDynamics, "lstm_dl": DampingResidualLSTM}


def build_model(arch: str, block_size: int, **sizes: int) -> BlockDynamics:
    """A fresh model of ``arch`` (``lstm`` | ``rnn`` | ``lstm_dl``) for blocks of ``block_size`` steps;
    ``sizes`` override the paper's defaults (e.g. ``hidden_size``)."""
    if arch not in ARCHS:
        raise ValueError(f"arch: '{arch}' is not one of {', '.join(ARCHS)}")
    return ARCHS[arch](block_size=block_size, **sizes)
