"""Zero-mean, unit-std feature normalization, fitted on the training split only."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_json
from pipeline.data.blocks import FEATURES, N_FEATURES


@dataclass
class Normalizer:
    mean: np.ndarray  # (9,)
    std: np.ndarray  # (9,)

    @classmethod
    def fit(cls, blocks: np.ndarray) -> "Normalizer":
        """blocks: (..., 9) features of the training split."""
        flat = blocks.reshape(-1, N_FEATURES).astype(np.float64)
        std = flat.std(axis=0)
        # a constant feature (e.g. f_r.x held at 0) must not divide by zero
        std = np.where(std < 1e-12, 1.0, std)
        return cls(mean=flat.mean(axis=0), std=std)

    def normalize(self, x: np.ndarray, part: str | None = None) -> np.ndarray:
        sl = FEATURES[part] if part else slice(None)
        return (x - self.mean[sl]) / self.std[sl]

    def denormalize(self, x: np.ndarray, part: str | None = None) -> np.ndarray:
        sl = FEATURES[part] if part else slice(None)
        return x * self.std[sl] + self.mean[sl]

    def to_json(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist(),
                "features": ["dp_x", "dp_y", "dp_z", "fs_x", "fs_y", "fs_z", "fr_x", "fr_y", "fr_z"]}

    def save(self, path: Path | str) -> None:
        atomic_write_json(path, self.to_json())

    @classmethod
    def load(cls, path: Path | str) -> "Normalizer":
        d = json.loads(Path(path).read_text())
        return cls(mean=np.asarray(d["mean"], dtype=np.float64), std=np.asarray(d["std"], dtype=np.float64))
