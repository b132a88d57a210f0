"""Sampling planners over reference-force sequences: random shooting (the paper's), CEM,
MPPI, and the simulator-scored oracle.

A plan is ``H x 2``: the reference force ``f_r`` on Y and Z for each of the next ``H``
blocks (constant within a block).  Every planner draws candidates ``K x H x 2`` and
scores them all in ONE call of a score function ``K x H x 2 -> K`` (the learned model's
batched rollout + :func:`pipeline.mpc.cost.cutting_cost`, see
:mod:`pipeline.mpc.controller`); there is no Python loop over candidates, except in the
oracle, whose score runs each candidate in the simulator.

Candidates (documented in ``docs/mpc.md``):

- ``shooting``: ``K`` sequences uniform in the box ``mpc.sampling.fy x fz``: one force
  held over the whole horizon (``per_block: false``, the paper's "25 potential inputs"),
  or drawn independently per block (``per_block: true``).  With ``warm_start`` candidate 0
  is the previous best plan shifted by one block (its last block repeated), so a good plan
  is never lost.  ``sampling.strokes`` of the uniform candidates (the last ones) are
  replaced by sawing strokes: ``f_y = ±a`` reversing its sign once, at a random block
  ``1..H-1``, ``a`` uniform in the upper half of the ``fy`` range, ``f_z`` uniform and held.
  The model still decides: a stroke is chosen only when its predicted cost is lowest.
- ``cem``: ``cem_iterations`` rounds of ``K`` Gaussian samples (the noise, like the
  uniform draw, held over the horizon or per block) around a mean (the shifted
  previous plan, or the box centre), std ``noise_std`` at first and then the elite's
  std; the ``cem_elite`` best refit the mean and std; returns the best sample seen.
- ``mppi``: ``K`` Gaussian perturbations (std ``noise_std``) of the shifted nominal
  plan, averaged with weights ``softmax(-(C - min C) / mppi_lambda)``.
- ``oracle``: the ``shooting`` candidates scored by :func:`score_in_simulator`.

All samples are clipped to the box.  Randomness comes from the planner's own
``torch.Generator`` seeded per trial, so a trial's result does not depend on anything
else running in the process.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np
import torch

from pipeline.config import MpcConfig

ScoreFn = Callable[[torch.Tensor], torch.Tensor]  # K x H x 2 candidates -> K costs
PLANNERS = ("shooting", "cem", "mppi", "oracle")


@dataclass
class Plan:
    """The planner's answer: ``forces`` ``H x 2`` (N, Y and Z per block) and the cost of
    the best scored candidate."""

    forces: torch.Tensor
    cost: float


class Planner:
    """Random shooting over the force box; base class of CEM and MPPI.

    Args:
        cfg: the ``mpc`` params (``n_candidates``, ``horizon``, ``sampling``, ...).
        seed: seeds the planner's generator (deterministic per trial).
    """

    def __init__(self, cfg: MpcConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.K = cfg.n_candidates
        self.H = cfg.horizon
        s = cfg.sampling
        self.lo = torch.tensor([s.fy[0], s.fz[0]], dtype=torch.float32)  # 2
        self.hi = torch.tensor([s.fy[1], s.fz[1]], dtype=torch.float32)  # 2
        self.span = self.hi - self.lo  # 2
        self.noise_std = torch.tensor(s.noise_std, dtype=torch.float32)  # 2
        self.warm_start = s.warm_start
        self.draw_h = self.H if s.per_block else 1  # blocks drawn independently per candidate
        self.strokes = min(s.strokes, self.K)
        self.generator = torch.Generator().manual_seed(int(seed))
        self._draw = torch.empty(self.K, self.draw_h, 2)
        self._buffer = torch.empty(self.K, self.H, 2)  # preallocated candidates
        self.previous: Optional[torch.Tensor] = None  # H x 2, the last plan

    def reset(self) -> None:
        """Forget the previous plan (start of a trial)."""
        self.previous = None

    def shifted_previous(self) -> Optional[torch.Tensor]:
        """The previous plan moved one block ahead, its last block repeated (``H x 2``)."""
        if self.previous is None:
            return None
        return torch.cat([self.previous[1:], self.previous[-1:]], dim=0)

    def nominal(self) -> torch.Tensor:
        """The centre of the sampling: the shifted previous plan, else the box centre (``H x 2``)."""
        prev = self.shifted_previous()
        if prev is not None:
            return prev
        return ((self.lo + self.hi) / 2).expand(self.H, 2).clone()

    def uniform(self) -> torch.Tensor:
        """``K x H x 2`` candidates uniform in the box (written into the preallocated buffer)."""
        torch.rand(self.K, self.draw_h, 2, generator=self.generator, out=self._draw)
        return self._buffer.copy_(self._draw.expand(self.K, self.H, 2)).mul_(self.span).add_(self.lo)

    def with_strokes(self, candidates: torch.Tensor) -> torch.Tensor:
        """Replace the last ``sampling.strokes`` of ``K x H x 2`` candidates by sawing strokes
        (one reversal of ``f_y`` at a random block; see the module docstring), in place."""
        n = self.strokes
        if n == 0:
            return candidates
        g = self.generator
        top = float(torch.maximum(self.lo[0].abs(), self.hi[0].abs()))
        amp = top * (0.5 + 0.5 * torch.rand(n, generator=g))  # n
        sign = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)  # n
        switch = torch.randint(1, max(self.H, 2), (n,), generator=g)  # n: first block of the other sign
        blocks = torch.arange(self.H).unsqueeze(0)  # 1 x H
        f_y = (sign * amp).unsqueeze(1) * torch.where(blocks < switch.unsqueeze(1), 1.0, -1.0)  # n x H
        f_z = self.lo[1] + (self.hi[1] - self.lo[1]) * torch.rand(n, 1, generator=g)  # n x 1
        strokes = torch.stack([f_y, f_z.expand(n, self.H)], dim=-1)  # n x H x 2
        candidates[self.K - n:] = torch.maximum(torch.minimum(strokes, self.hi), self.lo)
        return candidates

    def gaussian(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``K x H x 2`` samples ``mean + std * N(0, 1)`` clipped to the box."""
        torch.randn(self.K, self.draw_h, 2, generator=self.generator, out=self._draw)
        return self._buffer.copy_(self._draw.expand(self.K, self.H, 2)).mul_(std).add_(mean).clamp_(self.lo, self.hi)

    def _with_warm_start(self, candidates: torch.Tensor, first: Optional[torch.Tensor]) -> torch.Tensor:
        if self.warm_start and first is not None:
            candidates[0] = first
        return candidates

    def plan(self, score: ScoreFn) -> Plan:
        """Draw, score in one batch, keep the best; remembers it for the next warm start."""
        candidates = self._with_warm_start(self.with_strokes(self.uniform()), self.shifted_previous())
        costs = score(candidates)
        i = int(torch.argmin(costs))
        return self._keep(candidates[i], float(costs[i]))

    def _keep(self, forces: torch.Tensor, cost: float) -> Plan:
        self.previous = forces.detach().clone()
        return Plan(forces=self.previous, cost=cost)


class CemPlanner(Planner):
    """Cross-entropy method: refit a diagonal Gaussian to the ``cem_elite`` best samples."""

    def plan(self, score: ScoreFn) -> Plan:
        mean = self.nominal()
        std = self.noise_std.expand(self.H, 2).clone()
        best_forces, best_cost = mean, float("inf")
        n_elite = self.cfg.cem_elite
        for it in range(self.cfg.cem_iterations):
            candidates = self.gaussian(mean, std)
            if it == 0:
                candidates = self._with_warm_start(candidates, self.shifted_previous())
            costs = score(candidates)
            order = torch.argsort(costs)
            if float(costs[order[0]]) < best_cost:
                best_cost = float(costs[order[0]])
                best_forces = candidates[order[0]].clone()
            elite = candidates[order[:n_elite]]  # E x H x 2
            mean = elite.mean(dim=0)
            # a floor keeps the search alive when the elite collapse onto one sample
            std = elite.std(dim=0, unbiased=False).clamp_min(0.05 * float(self.noise_std.max()) + 1e-6)
        return self._keep(best_forces, best_cost)


class MppiPlanner(Planner):
    """MPPI: cost-weighted average of Gaussian perturbations of the nominal plan."""

    def plan(self, score: ScoreFn) -> Plan:
        nominal = self.nominal()
        candidates = self._with_warm_start(self.gaussian(nominal, self.noise_std), nominal)
        costs = score(candidates)
        weights = torch.softmax(-(costs - costs.min()) / self.cfg.mppi_lambda, dim=0)  # K
        forces = torch.einsum("k,khn->hn", weights, candidates).clamp(self.lo, self.hi)
        return self._keep(forces, float(costs.min()))


def make_planner(cfg: MpcConfig, seed: int = 0, kind: Optional[str] = None) -> Planner:
    """The planner named by ``kind`` (default ``cfg.planner``); the oracle samples like shooting."""
    kind = kind or cfg.planner
    if kind not in PLANNERS:
        raise ValueError(f"mpc.planner: '{kind}' is not one of {', '.join(PLANNERS)}")
    if kind == "cem":
        return CemPlanner(cfg, seed)
    if kind == "mppi":
        return MppiPlanner(cfg, seed)
    return Planner(cfg, seed)


# (block index h, f_r (Y, Z)) -> M x 3 positions, None on failure; h == 0 starts a candidate
BlockRunner = Callable[[int, np.ndarray], Optional[np.ndarray]]
PositionCost = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (K x H x M x 3, K x H x 2) -> K


def score_in_simulator(env, candidates: torch.Tensor, run_block: BlockRunner, cost: PositionCost) -> torch.Tensor:
    """The oracle's score: run each candidate's H blocks in the simulator itself.

    Args:
        env: a ``CuttingEnv`` with ``save_state()`` / ``restore_state(token)``.
        candidates: ``K x H x 2`` reference forces (N).
        run_block: ``run_block(h, f_yz)`` executes block ``h`` of a candidate with the
            reference force ``f_yz`` (Y, Z) from the env's current state (``h == 0``: a
            new candidate, from the restored state) and returns its ``M x 3`` positions;
            ``None`` when the trial failed (torque limit, non-finite state).  When the knife reaches the board early the
            runner pads with the last position (the knife rests on the board).
        cost: the same cost as the model-based planners, over absolute positions.

    Returns:
        ``K`` costs; ``inf`` for a candidate that made the trial fail.  The env is left
        exactly in the state it had on entry.
    """
    K, H, _ = candidates.shape
    token = env.save_state()
    costs = torch.full((K,), float("inf"), dtype=torch.float64)
    forces = candidates.detach().cpu().numpy()
    try:
        for k in range(K):  # the simulator is not batched: one candidate after the other
            blocks = []
            for h in range(H):
                pos = run_block(h, forces[k, h])
                if pos is None:
                    break
                blocks.append(pos)
            if len(blocks) == H:
                p = torch.as_tensor(np.stack(blocks)[None], dtype=torch.float64)  # 1 x H x M x 3
                costs[k] = float(cost(p, candidates[k : k + 1].to(torch.float64))[0])
            env.restore_state(token)
    finally:
        env.restore_state(token)
        if hasattr(env, "discard_state"):
            env.discard_state(token)  # free the snapshot's pybullet memory
    return costs
