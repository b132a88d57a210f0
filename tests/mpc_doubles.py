"""Test doubles for the MPC tests: a tiny ``BlockDynamics`` with free-space damping physics
and a minimal point-knife environment with the ``CuttingEnv`` interface used by the MPC
(reset/step/save_state/restore_state, board_z, object_top_z, object_center_y)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch

from pipeline.data.normalize import Normalizer
from pipeline.models.base import BlockDynamics

DT = 0.005


class FreeSpaceDynamics(BlockDynamics):
    """Δp of step m of a block = -(m+1) Ka dt f_r (what u = Ka (f_s - f_r) does in free
    space), in physical units when the normalizer is the identity.  The state counts the
    blocks seen (``1 x B x 1``) so state passing is exercised."""

    arch = "free_space"

    def __init__(self, block_size: int = 10, ka: float = 0.003) -> None:
        super().__init__(block_size)
        self.ka = ka

    def forward(self, x: torch.Tensor, state=None) -> Tuple[torch.Tensor, torch.Tensor]:
        B, T, _ = x.shape
        M = self.block_size
        f_r = x.reshape(B, T, M, 9)[..., 6:9]
        steps = torch.arange(1, M + 1, dtype=x.dtype).reshape(1, 1, M, 1)
        out = (-self.ka * DT * steps * f_r).reshape(B, T, 3 * M)
        count = torch.zeros(1, B, 1) if state is None else state
        return out, count + T

    def sizes(self):
        return {}


def identity_normalizer() -> Normalizer:
    return Normalizer(mean=np.zeros(9), std=np.ones(9))


@dataclass
class Obs:
    t: float
    p: np.ndarray
    f_s: np.ndarray
    torque_ratio: float = 0.0
    done: bool = False
    outcome: Optional[str] = None


class PointKnifeEnv:
    """A point knife moved by the velocity command; inside the object (below its top) a
    spring-like force pushes back up and a viscous one opposes lateral motion."""

    def __init__(self, top: float = 0.03, stiffness: float = 200.0, start: float = 0.05) -> None:
        self.board_z, self.object_top_z, self.object_center_y = 0.0, top, 0.01
        self.k, self.start = stiffness, start
        self.p = np.zeros(3)
        self.t = 0.0
        self.steps = 0

    def _obs(self) -> Obs:
        depth = max(0.0, self.object_top_z - self.p[2])
        f_s = np.array([0.0, 0.0, min(self.k * depth, 8.0)])
        done = self.p[2] <= self.board_z
        return Obs(self.t, self.p.copy(), f_s, done=done, outcome="success" if done else None)

    def reset(self, class_name=None, cls=None, size=None, seed=0, start_clearance=None) -> Obs:
        self.p = np.array([0.0, self.object_center_y, self.start])
        self.t, self.steps = 0.0, 0
        return self._obs()

    def step(self, u: np.ndarray) -> Obs:
        self.p = self.p + DT * np.asarray(u, dtype=float)
        self.t += DT
        self.steps += 1
        return self._obs()

    def save_state(self):
        return (self.p.copy(), self.t, self.steps)

    def restore_state(self, token) -> None:
        self.p, self.t, self.steps = token[0].copy(), token[1], token[2]
