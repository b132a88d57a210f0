"""Does a model rank the MPC's candidate actions as the physics does?

The MPC only asks its model which of ``K`` candidate reference-force sequences is cheapest.
This metric asks exactly that, at decision states of the **test exploration trials**
(reference forces held per block, the MPC's regime):

1. *States* (:func:`build_states`, the ``ranking`` stage, once for every variant):
   ``evaluate.ranking.states`` decision states per role (seen / unseen), drawn with
   ``evaluate.ranking.seed`` (trials round-robin over the role's classes, the decision block
   uniform in ``[L, blocks - 1]``).  The simulator is brought to the state by replaying the
   trial's recorded commands from ``reset`` with the trial's seed and size (the replay is
   checked against the recorded positions).  At the state the planner's own candidate
   sampling (:meth:`pipeline.mpc.planner.Planner.uniform`, ``mpc.n_candidates`` x
   ``mpc.horizon``, seeded per state) draws the candidates, and the oracle's scoring
   (:class:`pipeline.mpc.controller.MpcController`'s simulator score with
   :func:`pipeline.mpc.planner.score_in_simulator`: each candidate simulated for H blocks
   from ``env.save_state()``, the realized positions priced by
   :func:`pipeline.mpc.cost.cutting_cost`) gives the true costs.  Saved with the MPC's
   online history (:meth:`MpcController.history`) in ``data/ranking/states.npz``.
2. *Score* (:func:`ranking_spearman`, in the evaluate stage): the model prices the same
   candidates from the same history as the MPC does (:class:`pipeline.mpc.controller.ModelScorer`:
   rollout + the same cost); the Spearman rank correlation of its ``K`` costs with the
   simulator's, per state, averaged over the states of each role (``total``: all states).
   A candidate that made the simulated trial fail (torque stop) costs ``inf`` and ranks last.
   States where either cost vector is constant (no ranking to compare) are left out and
   counted (``ranking_skipped``).

Ka: each state uses its trial's Ka, for the simulated candidates and for the damping-law
baseline.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np
import torch

from pipeline.atomic import atomic_write_npz
from pipeline.config import Params
from pipeline.data.normalize import Normalizer
from pipeline.data.trial import Trial, load_trial, trial_paths
from pipeline.mpc.controller import ModelScorer, MpcController
from pipeline.mpc.cost import absolute_positions, cutting_cost
from pipeline.mpc.planner import make_planner
from pipeline.seeding import stable_seed

log = logging.getLogger(__name__)
ROLES = ("seen", "unseen")
# replayed positions must match the recording to this (m): the simulator is deterministic
REPLAY_TOL_M = 1e-6


class RankingError(ValueError):
    """Inputs of the ranking metric are missing or inconsistent; the message names the file."""


@dataclass
class RankingStates:
    """``S`` decision states with ``K`` candidates of ``H`` blocks (``M`` steps, ``L`` history)."""

    history: np.ndarray  # S x L x M x 9 physical blocks (the MPC's online history)
    p_last: np.ndarray  # S x 3 last measured position of the history
    f_r_x: np.ndarray  # S, the X reference force held over the horizon
    p_table: np.ndarray  # S
    p_center: np.ndarray  # S
    ka: np.ndarray  # S, the trial's Ka (all axes)
    candidates: np.ndarray  # S x K x H x 2 (N, Y and Z per block)
    sim_cost: np.ndarray  # S x K, the simulator's (oracle's) costs
    role: np.ndarray  # S str
    trial_class: np.ndarray  # S str
    trial_id: np.ndarray  # S str
    block: np.ndarray  # S int, the decision block

    def __len__(self) -> int:
        return int(self.ka.shape[0])

    @classmethod
    def empty(cls, L: int, M: int, K: int, H: int) -> "RankingStates":
        """No state (no test exploration trial): every Spearman is then None."""
        z = lambda *shape: np.zeros((0, *shape))  # noqa: E731
        s = np.array([], dtype=str)
        return cls(z(L, M, 9), z(3), z(), z(), z(), z(), z(K, H, 2), z(K), s, s, s, np.zeros(0, dtype=np.int64))

    def save(self, path: Path | str) -> None:
        atomic_write_npz(path, asdict(self))

    @classmethod
    def load(cls, path: Path | str) -> "RankingStates":
        path = Path(path)
        if not path.exists():
            raise RankingError(f"{path}: no ranking states (run the ranking stage)")
        try:
            with np.load(path, allow_pickle=False) as z:
                return cls(**{f.name: np.array(z[f.name]) for f in fields(cls)})
        except KeyError as exc:
            raise RankingError(f"{path}: missing array {exc}") from exc


# --------------------------------------------------------------------------- states
def _test_exploration_trials(trials_dir: Path) -> List[tuple]:
    out = []
    for path in trial_paths(trials_dir):
        trial = load_trial(path)
        if trial.meta.get("regime") == "exploration" and trial.meta.get("split") == "test":
            out.append((path, trial))
    return out


def pick_states(trials: Sequence[tuple], params: Params) -> List[tuple]:
    """``(path, trial, block)`` decision states: per role ``evaluate.ranking.states``, trials
    round-robin over the role's classes (sorted), the block uniform in ``[L, blocks - 1]``."""
    rk, M, L = params.evaluate.ranking, params.preprocess.block_size, params.preprocess.history_blocks
    picked = []
    for role in ROLES:
        by_class: Dict[str, List[tuple]] = {}
        for path, trial in trials:
            if trial.meta.get("role") == role and len(trial) // M > L:
                by_class.setdefault(trial.object_class, []).append((path, trial))
        if not by_class:
            continue
        classes = sorted(by_class)
        rng = np.random.default_rng(stable_seed(rk.seed, "ranking", role))
        for i in range(rk.states):
            items = sorted(by_class[classes[i % len(classes)]], key=lambda pt: pt[1].trial_id)
            path, trial = items[(i // len(classes)) % len(items)]
            block = int(rng.integers(L, len(trial) // M))
            picked.append((path, trial, block))
    return picked


def _ka(trial: Trial, path: Path) -> float:
    ka = (trial.meta.get("gains") or {}).get("ka")
    if ka is None:
        raise RankingError(f"{path}: exploration trial without gains.ka in its meta")
    return float(np.asarray(ka, dtype=float).reshape(-1)[0])


def replay_to_state(env, params: Params, trial: Trial, path: Path, ctrl: MpcController, steps: int):
    """Reset ``env`` as the trial's collection did and replay its recorded commands
    ``u_n = Ka (f_s_n - f_r_n)`` for ``steps`` steps, filling ``ctrl``'s measurement buffers
    as the MPC would; returns the observation at step ``steps``."""
    from pipeline.control.damping import damping_command

    cls = params.classes[trial.object_class]
    obs = env.reset(trial.object_class, cls, trial.meta["size"], int(trial.meta["seed"]))
    ctrl.reset(obs, p_table=env.board_z, p_center=env.object_center_y)
    for n in range(steps):
        if np.max(np.abs(np.asarray(obs.p) - trial.p[n])) > REPLAY_TOL_M:
            raise RankingError(
                f"{path}: the replay left the recorded trajectory at step {n}; the simulator or its "
                "params changed since collection (re-run collect)"
            )
        ctrl.p[n], ctrl.f_s[n], ctrl.f_r[n], ctrl.t[n] = obs.p, obs.f_s, trial.f_r[n], obs.t
        obs = env.step(damping_command(obs.f_s, trial.f_r[n], ctrl.ka))
    ctrl.n = steps
    ctrl.p[steps], ctrl.f_s[steps], ctrl.t[steps] = obs.p, obs.f_s, obs.t
    ctrl.current = np.asarray(trial.f_r[steps, 1:], dtype=float)
    return obs


def build_states(params: Params, trials_dir: Path | str, progress: bool = False) -> RankingStates:
    """Draw the decision states and score their candidates in the simulator (see the module
    docstring).  Raises :class:`RankingError` when no test exploration trial exists."""
    from pipeline.sim.env import CuttingEnv

    trials_dir = Path(trials_dir)
    M, L = params.preprocess.block_size, params.preprocess.history_blocks
    empty = RankingStates.empty(L, M, params.mpc.n_candidates, params.mpc.horizon)
    if params.preprocess.source != "trials":
        log.warning("ranking: preprocess.source is %s; the ranking needs simulated exploration trials: no state",
                    params.preprocess.source)
        return empty
    if not trials_dir.is_dir():
        raise RankingError(f"{trials_dir}: trials directory not found (run the collect stage)")
    picked = pick_states(_test_exploration_trials(trials_dir), params)
    if not picked:
        log.warning("ranking: %s has no test exploration trial longer than preprocess.history_blocks "
                    "blocks (collect.exploration.test = 0?): no state", trials_dir)
        return empty
    rows: Dict[str, list] = {f.name: [] for f in fields(RankingStates)}
    env = CuttingEnv(params.sim, gui=False)
    try:
        for i, (path, trial, block) in enumerate(picked):
            steps = block * M
            ctrl = MpcController(params, make_planner(params.mpc, 0, "shooting"), None, max_steps=len(trial))
            ka = _ka(trial, path)
            ctrl.ka = np.full(3, ka)
            replay_to_state(env, params, trial, path, ctrl, steps)
            history, p_last = ctrl.history()
            planner = make_planner(params.mpc, stable_seed(params.evaluate.ranking.seed, "candidates", i), "shooting")
            candidates = planner.uniform().clone()
            ctrl.use_oracle(env)
            sim_cost = ctrl._oracle_score(candidates).numpy()  # the oracle's scoring, env restored
            f_r_x = float(ctrl.reference(ctrl.p[steps], ctrl.current)[0])
            for key, value in (("history", history), ("p_last", p_last), ("f_r_x", f_r_x),
                               ("p_table", ctrl.p_table), ("p_center", ctrl.p_center), ("ka", ka),
                               ("candidates", candidates.numpy()), ("sim_cost", sim_cost),
                               ("role", trial.meta["role"]), ("trial_class", trial.object_class),
                               ("trial_id", trial.trial_id), ("block", block)):
                rows[key].append(value)
            if progress:
                print(f"ranking state {i + 1}/{len(picked)}: {trial.object_class}/{trial.trial_id} block {block}",
                      flush=True)
    finally:
        env.close()
    return RankingStates(**{k: np.asarray(v) for k, v in rows.items()})


# --------------------------------------------------------------------------- scoring
Predictor = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class PredictorScorer(ModelScorer):
    """The MPC's :class:`ModelScorer` with any predictor ``(history, future_f_r, ka) -> Δp̂``
    (normalized) in place of the rollout: the damping law, or a learned model."""

    def __init__(self, predictor: Predictor, normalizer: Normalizer, params: Params, block_size: int) -> None:
        # ModelScorer only reads the model's block size
        super().__init__(SimpleNamespace(block_size=block_size), normalizer, params)  # type: ignore[arg-type]
        self.predictor = predictor
        self.ka = torch.zeros(1, 3, dtype=torch.float64)

    def __call__(self, candidates: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            dp = self.predictor(self.history, self.future_forces(candidates), self.ka)  # K x H x M x 3
            dp = dp.expand(candidates.shape[0], -1, -1, -1)  # a candidate-blind predictor returns 1 row
            dp = dp * self.dp_std + self.dp_mean  # metres
            p = absolute_positions(dp, torch.zeros(3))  # relative to p_last
            origin = self.p_last
            return cutting_cost(
                p, candidates, self.p_table - float(origin[2]), self.p_center - float(origin[1]), self.cost_cfg
            )


def spearman(a: np.ndarray, b: np.ndarray) -> Optional[float]:
    """Spearman rank correlation of two cost vectors (ties: average ranks; ``inf`` ranks last);
    None if either is constant."""
    from scipy.stats import rankdata

    ra, rb = rankdata(np.nan_to_num(a, posinf=np.finfo(float).max)), rankdata(np.nan_to_num(b, posinf=np.finfo(float).max))
    if np.ptp(ra) == 0 or np.ptp(rb) == 0:
        return None
    return float(np.corrcoef(ra, rb)[0, 1])


def ranking_spearman(predictor: Predictor, states: RankingStates, normalizer: Normalizer,
                     params: Params) -> Dict[str, Optional[float]]:
    """Mean Spearman per role over the states (``{seen, unseen, total}``, None without a
    state) and ``skipped``: states left out because a cost vector was constant."""
    M = states.history.shape[2]
    scorer = PredictorScorer(predictor, normalizer, params, M)
    rho: List[Optional[float]] = []
    for s in range(len(states)):
        scorer.set_decision(states.history[s], states.p_last[s], float(states.f_r_x[s]))
        scorer.p_table, scorer.p_center = float(states.p_table[s]), float(states.p_center[s])
        scorer.ka = torch.full((1, 3), float(states.ka[s]), dtype=torch.float64)
        model_cost = scorer(torch.as_tensor(states.candidates[s], dtype=torch.float32)).double().numpy()
        rho.append(spearman(model_cost, states.sim_cost[s]))
    out: Dict[str, Optional[float]] = {}
    roles = states.role.astype(str)
    for role in ROLES + ("total",):
        vals = [r for r, ro in zip(rho, roles) if r is not None and (role == "total" or ro == role)]
        out[role] = float(np.mean(vals)) if vals else None
    out["skipped"] = int(sum(r is None for r in rho))
    return out


def write_states_summary(states: RankingStates, path: Path | str) -> None:
    """A small JSON next to the states: counts per role and class (for the report)."""
    roles = states.role.astype(str).tolist()
    summary = {"states": len(states), "roles": {r: roles.count(r) for r in ROLES},
               "classes": sorted(set(states.trial_class.astype(str).tolist())),
               "candidates": int(states.candidates.shape[1]), "horizon": int(states.candidates.shape[2])}
    Path(path).write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
