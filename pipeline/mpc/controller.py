"""The receding-horizon controller: learned block dynamics + a sampling planner.

Every ``M`` steps (one block, 50 ms) the controller re-plans: it builds the online history
of the last ``L`` measured blocks with the shared block transform
(:func:`pipeline.data.blocks.block_features` on the measured ``p``, ``f_s`` and the applied
``f_r``), normalizes it with the training statistics, and lets the planner score ``K``
candidate reference-force sequences (``K x H x 2``, Y and Z) in one batch through the
shared :func:`pipeline.models.rollout.rollout` and :func:`pipeline.mpc.cost.cutting_cost`.
The first block of the best plan is applied at the control rate through the damping law
``u = Ka (f_s - f_r)`` (:func:`pipeline.control.damping.damping_command`).

X is not planned: a set-point stiffness holds the knife's X where the trial started,
``u_x = -kp_x (p_x - p_x0) + Ka f_s,x``, i.e. ``f_r,x = Ka^-1 kp_x (p_x - p_x0)``
(:func:`pipeline.control.damping.reference_force` with ``p_d = p_x0``, ``dp_d = 0``).

History padding: before ``L`` blocks have been measured the history is padded in front by
repeating the first block, the knife at rest before the trial (``Δp = 0``, ``f_s`` the
first reading, ``f_r = 0``); the decision at ``t = 0`` sees only that block.

The decision path is lean: ``torch.inference_mode()``, the history is one ``1 x L x M x 9``
tensor encoded once by the rollout and broadcast to the ``K`` candidates, the
normalized future-force tensor ``K x H x M x 3`` is preallocated and filled in place, and
the cost's positions come out of the rollout directly: the denormalization and the inverse
block transform are one linear readout (:func:`pipeline.mpc.cost.offsets_readout`) that the
rollout folds into the model's last layer, so the positions relative to the targets,
``K x H x M x 2``, are one product (:func:`pipeline.mpc.cost.offsets_cost` scores them:
the same cost as :func:`pipeline.mpc.cost.cutting_cost`).
"""

from __future__ import annotations

import time
from typing import Callable, List, Optional, Tuple

import numpy as np
import torch

from pipeline.config import Params
from pipeline.mpc.cost import cutting_cost, offsets_cost, offsets_readout
from pipeline.control.damping import damping_command, damping_command_xyz, reference_force, reference_force_xyz
from pipeline.mpc.planner import Plan, Planner, make_planner, score_in_simulator
from pipeline.data.blocks import FEATURES, block_features
from pipeline.data.normalize import Normalizer
from pipeline.models.base import BlockDynamics
from pipeline.models.rollout import rollout

_DP, _FR = FEATURES["dp"], FEATURES["f_r"]

# rollout's signature without the model: (1 x L x M x 9 history, K x H x M x 3 future f_r),
# both normalized -> K x H x M x 3 normalized predicted displacements
Predictor = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class ModelScorer:
    """Scores candidates ``K x H x 2`` with a dynamics model: prediction + cost -> ``K``.

    The prediction is the learned ``model``'s :func:`rollout`, or any ``predictor`` with
    rollout's signature (:data:`Predictor`, e.g. the damping-law model).  Holds everything
    that stays fixed during a trial (model, normalization as tensors, cost settings) and,
    per decision, the normalized history and the last position.
    """

    def __init__(self, model: Optional[BlockDynamics], normalizer: Normalizer, params: Params,
                 predictor: Optional[Predictor] = None) -> None:
        if (model is None) == (predictor is None):
            raise ValueError("ModelScorer: give exactly one of a model and a predictor")
        self.model = model
        self.predict: Predictor = predictor if predictor is not None else self._rollout
        self.cost_cfg = params.mpc.cost
        self.M = params.preprocess.block_size
        if model is not None and model.block_size != self.M:
            raise ValueError(
                f"preprocess.block_size: {self.M} differs from the model's block size {model.block_size}"
            )
        self.normalizer = normalizer
        mean = torch.as_tensor(normalizer.mean, dtype=torch.float32)
        std = torch.as_tensor(normalizer.std, dtype=torch.float32)
        self.dp_mean, self.dp_std = mean[_DP], std[_DP]  # 3
        self.fr_mean, self.fr_std = mean[_FR], std[_FR]  # 3
        # float32 scalars: the X column's normalization in the tensors' own arithmetic
        self._fr_x_mean, self._fr_x_std = np.float32(self.fr_mean[0].item()), np.float32(self.fr_std[0].item())
        self._fr_yz_mean, self._fr_yz_std = self.fr_mean[1:].clone(), self.fr_std[1:].clone()  # 2
        self._future: Optional[torch.Tensor] = None  # K x H x M x 3, reused between decisions
        self._readout: Optional[Tuple[int, torch.Tensor, torch.Tensor]] = None  # (H, R, r)
        self.history: Optional[torch.Tensor] = None  # 1 x L x M x 9 normalized
        self.p_last = torch.zeros(3)
        self.f_r_x = 0.0
        self.p_table = 0.0
        self.p_center = 0.0
        self._last_y = self._last_z = 0.0  # p_last's Y and Z

    def set_decision(self, history: np.ndarray, p_last: np.ndarray, f_r_x: float) -> None:
        """history: ``L x M x 9`` physical blocks; p_last: ``3`` the last measured position
        of the last history block (the predicted displacements' origin); f_r_x: the X
        reference force held over the horizon."""
        self.history = torch.as_tensor(self.normalizer.normalize(history), dtype=torch.float32).unsqueeze(0)
        # positions relative to p_last keep float32 precise; the cost's targets move with them
        p_last = np.asarray(p_last, dtype=np.float64)
        self.p_last = torch.as_tensor(p_last, dtype=torch.float64)
        self._last_y, self._last_z = float(p_last[1]), float(p_last[2])
        self.f_r_x = float(f_r_x)

    def _rollout(self, history: torch.Tensor, future_f_r: torch.Tensor) -> torch.Tensor:
        return rollout(self.model, history, future_f_r)

    def future_forces(self, candidates: torch.Tensor) -> torch.Tensor:
        """``K x H x 2`` candidates (N) -> ``K x H x M x 3`` normalized reference forces."""
        K, H, _ = candidates.shape
        if self._future is None or self._future.shape[:2] != (K, H):
            # one f_r per block, expanded over its M steps (the rollout uses that); views of
            # its X and (Y, Z) columns, written in place every decision
            self._future = torch.empty(K, H, 1, 3)
            self._future_x, self._future_yz = self._future[..., 0], self._future[..., 0, 1:]
        self._future_x.fill_(float((np.float32(self.f_r_x) - self._fr_x_mean) / self._fr_x_std))
        torch.sub(candidates, self._fr_yz_mean, out=self._future_yz).div_(self._fr_yz_std)
        return self._future.expand(K, H, self.M, 3)

    def __call__(self, candidates: torch.Tensor) -> torch.Tensor:
        """``K x H x 2`` candidate forces (N) -> ``K`` costs."""
        if not torch.is_inference_mode_enabled():
            with torch.inference_mode():
                return self(candidates)
        K, H, _ = candidates.shape
        R, r0 = self.readout(H)
        # the offsets' targets: the board and the sawing centre, relative to p_last
        r = torch.sub(r0, r0.new_tensor((self.p_center - self._last_y, self.p_table - self._last_z))).view(-1)
        future = self.future_forces(candidates)
        if self.model is not None:
            q = rollout(self.model, self.history, future, readout=(R, r))  # K x (H M 2)
        else:
            dp = self.predict(self.history, future)  # K x H x M x 3 normalized
            q = torch.addmm(r, dp.reshape(K, -1), R)
        return offsets_cost(q.view(K, H, self.M, 2), candidates, self.cost_cfg)

    def readout(self, H: int) -> Tuple[torch.Tensor, torch.Tensor]:
        """:func:`pipeline.mpc.cost.offsets_readout` for ``H`` blocks with the training
        statistics (``R: (H M 3) x (H M 2)``, ``r: (H M) x 2``), made once per ``H``."""
        if self._readout is None or self._readout[0] != H:
            R, r = offsets_readout(self.dp_mean, self.dp_std, H, self.M)
            self._readout = (H, R, r.view(-1, 2))
        return self._readout[1], self._readout[2]


class MpcController:
    """Receding-horizon MPC at the control rate: call :meth:`reset` at the start of a
    trial, then :meth:`command` with every observation; it returns the velocity ``u``.

    Args:
        params: the project params (``mpc``, ``preprocess.block_size``/``history_blocks``,
            ``sim.control_hz``).
        planner: a :class:`Planner` (shooting / CEM / MPPI).
        scorer: a ``K x H x 2 -> K`` score; a :class:`ModelScorer` for the learned model,
            or ``None`` for the oracle (set with :meth:`use_oracle`).
        max_steps: capacity of the measurement buffers (steps of the longest trial).
    """

    def __init__(self, params: Params, planner: Planner, scorer: Optional[ModelScorer], max_steps: int) -> None:
        self.params = params
        self.M = params.preprocess.block_size
        self.L = params.preprocess.history_blocks
        self.ka = np.full(3, params.mpc.ka)
        self.kp = np.array([params.mpc.kp_x, 0.0, 0.0])
        self.planner = planner
        self.scorer = scorer
        self._oracle_env = None
        n = int(max_steps) + self.M
        self.p = np.zeros((n, 3))
        self.f_s = np.zeros((n, 3))
        self.f_r = np.zeros((n, 3))
        self.t = np.zeros(n)
        self.n = 0
        self.decision_s: List[float] = []  # wall time of every decision, s
        self.p_x0 = 0.0
        self.p_table = 0.0
        self.p_center = 0.0
        self.current = np.zeros(2)  # f_r (Y, Z) of the block being applied
        self._ka3, self._kp3 = tuple(self.ka.tolist()), tuple(self.kp.tolist())

    # ------------------------------------------------------------------ trial
    def reset(self, obs, p_table: float, p_center: float) -> None:
        """Start a trial from ``obs`` with the board height and the sawing centre."""
        self.n = 0
        self.decision_s = []
        self.planner.reset()
        self.p_x0 = float(obs.p[0])
        self.p_table, self.p_center = float(p_table), float(p_center)
        if self.scorer is not None:
            self.scorer.p_table, self.scorer.p_center = self.p_table, self.p_center
        self.f_s0 = np.asarray(obs.f_s, dtype=float).copy()

    def use_oracle(self, env) -> None:
        """Score candidates in the simulator ``env`` itself (the upper bound)."""
        self._oracle_env = env

    def reference(self, p: np.ndarray, f_yz: np.ndarray) -> np.ndarray:
        """The full ``3`` reference force: X from the set-point stiffness, Y and Z planned."""
        p_d = np.array([self.p_x0, p[1], p[2]])
        f_r = reference_force(p, p_d, np.zeros(3), self.kp, self.ka)
        f_r[1:] = f_yz
        return f_r

    def command(self, obs) -> tuple:
        """Record ``obs``, re-plan on a block boundary, return ``u`` (``3``, m/s)."""
        i = self.n
        if i >= self.p.shape[0]:
            raise RuntimeError(f"MpcController: more than {self.p.shape[0]} steps; raise max_steps")
        p = np.asarray(obs.p, dtype=float)
        f_s = np.asarray(obs.f_s, dtype=float)
        self.p[i], self.f_s[i], self.t[i] = p, f_s, float(obs.t)
        if i % self.M == 0:
            t0 = time.perf_counter()
            plan = self.decide()
            self.decision_s.append(time.perf_counter() - t0)
            self.current = plan.forces[0].numpy().astype(float)
        # :meth:`reference` and the damping law on plain floats (the same numbers, bit for bit)
        pl = p.tolist()
        f_x = reference_force_xyz(pl, (self.p_x0, pl[1], pl[2]), (0.0, 0.0, 0.0), self._kp3, self._ka3)[0]
        f_y, f_z = self.current.tolist()
        f_r = (f_x, f_y, f_z)
        self.f_r[i] = f_r
        self.n = i + 1
        return damping_command_xyz(f_s.tolist(), f_r, self._ka3)

    # ------------------------------------------------------------------ decision
    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """The online history ``L x M x 9`` (physical units) and its last position ``3``."""
        M, L = self.M, self.L
        nb = self.n // M  # complete measured blocks
        rest = np.zeros((1, M, 9))
        rest[0, :, 3:6] = self.f_s0  # the knife at rest before the trial
        if nb == 0:
            return np.repeat(rest, L, axis=0), self.p[0].copy()
        if nb > L:
            # one extra block in front so that the first kept block is relative to its predecessor
            s = (nb - L - 1) * M
            blocks = block_features(self.p[s : nb * M], self.f_s[s : nb * M], self.f_r[s : nb * M], M)[1:]
        else:
            blocks = block_features(self.p[: nb * M], self.f_s[: nb * M], self.f_r[: nb * M], M)
            if nb < L:
                blocks = np.concatenate([np.repeat(rest, L - nb, axis=0), blocks], axis=0)
        return blocks, self.p[nb * M - 1].copy()

    def decide(self) -> Plan:
        """One MPC decision at a block boundary: the best ``H x 2`` plan."""
        if self._oracle_env is not None:
            return self.planner.plan(self._oracle_score)
        if self.scorer is None:
            raise RuntimeError("MpcController: no scorer (model) and no oracle env")
        history, p_last = self.history()
        i = self.n
        f_r_x = float(self.reference(self.p[i], self.current)[0])
        self.scorer.set_decision(history, p_last, f_r_x)
        return self.planner.plan(self.scorer)

    # ------------------------------------------------------------------ oracle
    def _oracle_score(self, candidates: torch.Tensor) -> torch.Tensor:
        """``K x H x 2`` -> ``K``: each candidate run in the simulator from the decision's
        state (:func:`score_in_simulator` restores the env), scored by the same cost."""
        env = self._oracle_env
        p0, fs0 = self.p[self.n].copy(), self.f_s[self.n].copy()
        sim = {}

        def run_block(h: int, f_yz: np.ndarray) -> Optional[np.ndarray]:
            if h == 0:
                sim.update(p=p0.copy(), f_s=fs0.copy(), done=False)
            pos = np.empty((self.M, 3))
            for j in range(self.M):
                pos[j] = sim["p"]
                if sim["done"]:
                    continue  # on the board: the knife rests there
                u = damping_command(sim["f_s"], self.reference(sim["p"], f_yz), self.ka)
                obs = env.step(u)
                if not np.all(np.isfinite(obs.p)) or (obs.done and obs.outcome != "success"):
                    return None
                sim.update(p=np.asarray(obs.p, float), f_s=np.asarray(obs.f_s, float), done=bool(obs.done))
            return pos

        def cost(p: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
            return cutting_cost(p, f, self.p_table, self.p_center, self.params.mpc.cost)

        return score_in_simulator(env, candidates, run_block, cost)


def build_controller(
    params: Params,
    model: Optional[BlockDynamics],
    normalizer: Optional[Normalizer],
    seed: int,
    max_steps: int,
    planner_kind: Optional[str] = None,
    predictor: Optional[Predictor] = None,
) -> MpcController:
    """An :class:`MpcController` with the configured planner, scored by ``model``'s rollout or
    by ``predictor`` (rollout's signature); neither for the oracle."""
    kind = planner_kind or params.mpc.planner
    planner = make_planner(params.mpc, seed=seed, kind=kind)
    scorer = None
    if kind != "oracle":
        if (model is None and predictor is None) or normalizer is None:
            raise ValueError(f"mpc.planner: '{kind}' needs a model and data/blocks/stats.json")
        scorer = ModelScorer(model, normalizer, params, predictor=predictor)
    return MpcController(params, planner, scorer, max_steps)
