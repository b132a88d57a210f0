"""Closed-loop cutting trials in the simulator: the MPC with a learned model, the tracking
controller baseline and the simulator-scored oracle, on the same trials; their metrics.

Trials: ``mpc.trials_per_class`` per class of ``params.classes`` (or a given subset).  A
trial's object size and seeds come from ``mpc.seed``, the class name and the trial index
only (:func:`pipeline.seeding.stable_seed`), so every controller meets the same
objects and a trial's result does not depend on which worker ran it.  The knife starts
``sim.start_clearance`` above the object; the env reports success (board reached), the
torque limit and non-finite states; ``mpc.timeout_s`` of simulated time is a timeout.  The
constant push (``push``) also ends when it has stalled (``stalled``, a failure): its knife
edge descended less than ``mpc.push.stall_mm`` over the last ``mpc.push.stall_s``.

Metrics per trial (:class:`TrialResult`):

- ``mean_cost``: the Appendix cost per decision averaged over the trial, computed on the
  *realized* trajectory with the one cost implementation: for every block ``j`` the cost
  of the measured blocks ``j .. j+H-1`` (positions ``H x M x 3``, the block's mean
  applied ``f_r`` on Y, Z as ``v``), averaged over ``j``.  The same number for the MPC,
  the oracle and the tracking controller, independent of the model's own predictions.
- ``time_to_cut_s``: simulated time until the knife reached the board (successes only).
- ``saw_amplitude_mm``: half the peak-to-peak ``p_y`` while the knife edge is below the
  object's top (in contact), mm; 0 if it never got there.  It cannot tell a sweep from
  sawing; the two sawing metrics of :mod:`pipeline.evaluation.sawing` can:
- ``saw_reversals``: ``p_y`` direction reversals in contact with the hysteresis
  ``mpc.saw_hysteresis`` (m);
- ``lateral_travel_per_mm``: ``p_y`` path length in contact / descent in contact.

:func:`summarize` averages them per class and overall: ``success_rate`` over all trials;
``mean_cost`` and ``time_to_cut_s`` over the successful trials (the paper discards failed
ones; ``null`` when none succeeded); ``saw_amplitude_mm``, ``saw_reversals`` and
``lateral_travel_per_mm`` over all trials (what the controller did, also when it failed).

Controllers: ``mpc`` (a learned model, run once per training seed by the stage, see
:func:`run_mpc_stage`), ``damping_law`` (the same MPC with the damping-law model as its
predictor: a physics prior, no learning), ``tracking`` and ``oracle``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch
from tqdm import tqdm

from pipeline.atomic import atomic_write_json, atomic_write_text
from pipeline.config import Params
from pipeline.control.damping import damping_command_xyz, reference_force_xyz
from pipeline.evaluation import sawing
from pipeline.evaluation.animation import write_trial_gifs
from pipeline.mpc.cost import cutting_cost
from pipeline.seeding import stable_seed

CONTROLLERS = ("mpc", "tracking", "oracle", "damping_law", "damping_law_identified", "push")
# planners scored by a predictor: need data/blocks/stats.json (and the identified law data/blocks/train.npz)
MODEL_CONTROLLERS = ("mpc", "damping_law", "damping_law_identified")
METRIC_KEYS = ("success_rate", "mean_cost", "time_to_cut_s", "saw_amplitude_mm", "saw_reversals",
               "lateral_travel_per_mm", "trials")
TRAJECTORY_COLUMNS = ("class", "trial", "t", "p_y", "p_z", "f_r_y", "f_r_z")
DEFAULT_STATS = Path("data/blocks/stats.json")


@dataclass
class TrialSpec:
    """One closed-loop trial: class, index, the env seed and the object size."""

    class_name: str
    trial: int
    seed: int
    size: Dict[str, float]


@dataclass
class TrialResult:
    """Outcome and metrics of one trial, with its trajectory at the control rate.

    Arrays (``N``): ``t`` s, ``p_y`` relative to the sawing centre (m), ``p_z`` height
    above the board (m), ``f_r_y``/``f_r_z`` applied reference force (N).
    """

    class_name: str
    role: str
    trial: int
    seed: int
    size: Dict[str, float]
    controller: str
    outcome: str
    time_s: float
    time_to_cut_s: Optional[float]
    mean_cost: float
    saw_amplitude_mm: float
    n_decisions: int
    decision_ms_median: Optional[float]
    wall_s: float
    saw_reversals: int = 0
    lateral_travel_per_mm: Optional[float] = None
    t: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    p_y: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    p_z: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    f_r_y: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    f_r_z: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))

    @property
    def success(self) -> bool:
        return self.outcome == "success"


# --------------------------------------------------------------------------- trials
def plan_trials(params: Params, classes: Optional[Sequence[str]] = None,
                trials_per_class: Optional[int] = None) -> List[TrialSpec]:
    """The closed-loop trials, in a fixed order (class order of params, then index)."""
    from pipeline.data.tracking import sample_size  # pybullet only where trials are run

    names = list(params.classes) if classes is None else list(classes)
    unknown = [c for c in names if c not in params.classes]
    if unknown:
        raise KeyError(f"classes.{unknown[0]}: no such class (known: {', '.join(params.classes)})")
    n = params.mpc.trials_per_class if trials_per_class is None else int(trials_per_class)
    if n < 1:
        raise ValueError(f"mpc.trials_per_class: must be >= 1, got {n}")
    specs = []
    for name in names:
        for i in range(n):
            seed = stable_seed(params.mpc.seed, "mpc", name, i)
            rng = np.random.default_rng(stable_seed(params.mpc.seed, "mpc-size", name, i))
            size = sample_size(params.classes[name], rng)
            specs.append(TrialSpec(name, i, seed, size))
    return specs


def realized_cost(p: np.ndarray, f_r: np.ndarray, p_table: float, p_center: float, params: Params) -> float:
    """Mean cost per decision of a measured trajectory (see module docstring).

    p, f_r: ``N x 3`` positions (m) and applied reference forces (N) at the control rate.
    """
    M, H = params.preprocess.block_size, params.mpc.horizon
    nb = p.shape[0] // M
    if nb == 0:
        return float("nan")
    P = torch.as_tensor(p[: nb * M].reshape(nb, M, 3), dtype=torch.float64)
    F = torch.as_tensor(f_r[: nb * M, 1:].reshape(nb, M, 2).mean(axis=1), dtype=torch.float64)  # nb x 2
    h = min(H, nb)
    windows = P.unfold(0, h, 1).permute(0, 3, 1, 2)  # W x h x M x 3
    forces = F.unfold(0, h, 1).permute(0, 2, 1)  # W x h x 2
    return float(cutting_cost(windows, forces, p_table, p_center, params.mpc.cost).mean())


def saw_amplitude_mm(p: np.ndarray, object_top_z: float) -> float:
    """Half the peak-to-peak ``p_y`` (mm) over the steps with the edge below the object's top."""
    inside = p[:, 2] < object_top_z
    if not inside.any():
        return 0.0
    y = p[inside, 1]
    return float(0.5 * (y.max() - y.min()) * 1000.0)


class PushController:
    """The constant-push baseline (no model, no sawing): holds ``f_r = (X stiffness, 0, F)`` and records ``t (N,)``, ``p, f_s, f_r (N x 3)``."""

    def __init__(self, ka: float, kp_x: float, force: float, p0: np.ndarray, max_steps: int) -> None:
        self.ka = np.full(3, float(ka))
        self.kp = np.array([float(kp_x), 0.0, 0.0])
        self._ka3, self._kp3 = tuple(self.ka.tolist()), tuple(self.kp.tolist())
        self.force = float(force)
        self.p_x0 = float(p0[0])
        self.t = np.zeros(max_steps)
        self.p, self.f_s, self.f_r = (np.zeros((max_steps, 3)) for _ in range(3))
        self.n = 0

    def record(self, obs) -> tuple:
        """Store ``obs`` and its reference force; returns ``f_r`` (``3``, N)."""
        i = self.n
        p = np.asarray(obs.p, dtype=float)
        pl = p.tolist()  # plain floats: the numpy functions' numbers, bit for bit
        f_x = reference_force_xyz(pl, (self.p_x0, pl[1], pl[2]), (0.0, 0.0, 0.0), self._kp3, self._ka3)[0]
        f_r = (f_x, 0.0, self.force)
        self.t[i], self.p[i], self.f_s[i], self.f_r[i] = float(obs.t), p, obs.f_s, f_r
        self.n = i + 1
        return f_r

    def command(self, obs) -> tuple:
        """Record ``obs`` and return ``u = Ka (f_s - f_r)`` (``3``, m/s)."""
        f_r = self.record(obs)
        return damping_command_xyz(obs.f_s.tolist(), f_r, self._ka3)


def _load_normalizer(stats_path: Optional[Path]):
    from pipeline.data.normalize import Normalizer

    stats = Path(stats_path) if stats_path is not None else DEFAULT_STATS
    if not stats.exists():
        raise FileNotFoundError(f"{stats}: no normalization statistics (run the preprocess stage)")
    return Normalizer.load(stats)


def _load_learned_model(params: Params, model_dir: Optional[Path]):
    from pipeline.models.io import load_model

    if model_dir is None:
        raise ValueError("run_closed_loop: controller 'mpc' needs model_dir")
    model, info = load_model(model_dir)
    if int(info["history_blocks"]) != params.preprocess.history_blocks:
        raise ValueError(
            f"preprocess.history_blocks: {params.preprocess.history_blocks} but {model_dir} was trained "
            f"with {info['history_blocks']} history blocks"
        )
    return model


def damping_law_predictor(params: Params, normalizer):
    """The damping-law model as an MPC predictor with :func:`pipeline.models.rollout.rollout`'s
    signature: ``(1 x L x M x 9, K x H x M x 3) -> K x H x M x 3`` normalized ``Δp̂``, the
    knife moving at ``Ka (f_s - f_r)`` with ``f_s`` held at the last block and ``Ka = mpc.ka``."""
    from pipeline.models.damping_law import DampingLawPredictor

    law = DampingLawPredictor(normalizer, 1.0 / params.sim.control_hz)
    ka = float(params.mpc.ka)

    def predict(history: torch.Tensor, future_f_r: torch.Tensor) -> torch.Tensor:
        return law(history, future_f_r, ka)

    return predict


def _identified_law(params: Params, normalizer, stats_path: Optional[Path], lag: Optional[float] = None):
    """LSTM-DL's prior alone (:func:`pipeline.models.lstm_dl.identified_damping_law`) as the
    MPC's model: Ka identified at every decision from the history, the velocity lag ``lag``
    (the ``velocity_lag`` stage's) or, without it, fitted on the training windows next to
    ``stats_path`` -- the same number that stage fits."""
    from pipeline.models.lstm_dl import fit_split_velocity_lag, identified_damping_law

    dt = 1.0 / params.sim.control_hz
    if lag is None:
        blocks = (Path(stats_path) if stats_path is not None else DEFAULT_STATS).parent
        if not (blocks / "train.npz").exists():
            raise FileNotFoundError(f"{blocks / 'train.npz'}: no training blocks to fit the velocity lag on "
                                    "(run the preprocess stage)")
        lag = fit_split_velocity_lag(blocks, params.preprocess.history_blocks, params.train.horizon, dt)["velocity_lag"]
    return identified_damping_law(normalizer, dt, lag=lag, block_size=params.preprocess.block_size)


class TrialRunner:
    """Runs trials of one controller in this process: one env, the model loaded once."""

    def __init__(self, params: Params, controller: str, model_dir: Optional[Path],
                 stats_path: Optional[Path] = None, push_force: Optional[float] = None,
                 model: Optional[torch.nn.Module] = None, env: Any = None,
                 velocity_lag: Optional[float] = None) -> None:
        """``model``: the MPC's model prepared by another runner of the same arguments (a
        worker gets the main process's, so the identified law's velocity lag is fitted once);
        ``velocity_lag``: that law's lag (None: fitted on the training split);
        ``env``: a :class:`~pipeline.sim.env.CuttingEnv` shared with other runners (every trial
        resets it; :meth:`close` leaves it open), else one of its own, made on first use."""
        if controller not in CONTROLLERS:
            raise ValueError(f"controller: '{controller}' is not one of {', '.join(CONTROLLERS)}")
        if controller == "push" and push_force is None:
            raise ValueError("run_closed_loop: controller 'push' needs push_force")
        self.params = params
        self.controller = controller
        self.push_force = None if push_force is None else float(push_force)
        self.model = self.normalizer = self.predictor = None
        if controller in MODEL_CONTROLLERS:
            self.normalizer = _load_normalizer(stats_path)
        if model is not None and controller in ("mpc", "damping_law_identified"):
            self.model = model
        elif controller == "mpc":
            self.model = _load_learned_model(params, model_dir)
        elif controller == "damping_law_identified":
            self.model = _identified_law(params, self.normalizer, stats_path, velocity_lag)
        if controller == "damping_law":
            self.predictor = damping_law_predictor(params, self.normalizer)
        self._env = env
        self._owns_env = env is None

    @property
    def env(self):
        if self._env is None:
            from pipeline.sim.env import CuttingEnv

            self._env = CuttingEnv(self.params.sim, gui=False)
        return self._env

    def close(self) -> None:
        if self._env is not None and self._owns_env:
            self._env.close()
        self._env = None

    def run(self, spec: TrialSpec) -> TrialResult:
        wall = time.perf_counter()
        if self.controller == "tracking":
            res = self._tracking(spec)
        elif self.controller == "push":
            res = self._push(spec)
        else:
            res = self._mpc(spec)
        res.wall_s = time.perf_counter() - wall
        return res

    def _result(self, spec: TrialSpec, t: np.ndarray, p: np.ndarray, f_r: np.ndarray, outcome: str,
                time_to_cut: Optional[float], decisions: List[float]) -> TrialResult:
        env, params = self.env, self.params
        p_table, p_center = float(env.board_z), float(env.object_center_y)
        return TrialResult(
            class_name=spec.class_name,
            role=params.classes[spec.class_name].split,
            trial=spec.trial,
            seed=spec.seed,
            size=spec.size,
            controller=self.controller,
            outcome=outcome,
            time_s=float(t[-1]) if len(t) else 0.0,
            time_to_cut_s=time_to_cut if outcome == "success" else None,
            mean_cost=realized_cost(p, f_r, p_table, p_center, params),
            saw_amplitude_mm=saw_amplitude_mm(p, float(env.object_top_z)),
            saw_reversals=sawing.saw_reversals(p[:, 1], p[:, 2], float(env.object_top_z), params.mpc.saw_hysteresis),
            lateral_travel_per_mm=sawing.lateral_travel_per_mm(p[:, 1], p[:, 2], float(env.object_top_z)),
            n_decisions=len(decisions),
            decision_ms_median=float(np.median(decisions) * 1000.0) if decisions else None,
            wall_s=0.0,
            t=t.astype(np.float64),
            p_y=(p[:, 1] - p_center),
            p_z=(p[:, 2] - p_table),
            f_r_y=f_r[:, 1].copy(),
            f_r_z=f_r[:, 2].copy(),
        )

    def _mpc(self, spec: TrialSpec) -> TrialResult:
        from pipeline.mpc.controller import build_controller

        params, env = self.params, self.env
        n_max = int(round(params.mpc.timeout_s * params.sim.control_hz))
        kind = "oracle" if self.controller == "oracle" else params.mpc.planner
        ctrl = build_controller(params, self.model, self.normalizer, seed=stable_seed(spec.seed, "planner"),
                                max_steps=n_max, planner_kind=kind, predictor=self.predictor)
        obs = env.reset(spec.class_name, params.classes[spec.class_name], spec.size, spec.seed,
                        start_clearance=params.sim.start_clearance, timeout_s=params.mpc.timeout_s)
        if kind == "oracle":
            ctrl.use_oracle(env)
        ctrl.reset(obs, p_table=env.board_z, p_center=env.object_center_y)
        outcome: Optional[str] = None
        for _ in range(n_max):
            if obs.done:
                outcome = obs.outcome
                break
            if not all(map(math.isfinite, obs.p.tolist() + obs.f_s.tolist())):
                outcome = "non_finite"
                break
            obs = env.step(ctrl.command(obs))
        if outcome is None:
            outcome = obs.outcome if obs.done else "timeout"
        n = ctrl.n
        return self._result(spec, ctrl.t[:n], ctrl.p[:n], ctrl.f_r[:n], str(outcome),
                            float(obs.t) if outcome == "success" else None, ctrl.decision_s)

    def _push(self, spec: TrialSpec) -> TrialResult:
        """The constant-push baseline: ``f_r = (X set-point stiffness, 0, F)``, ``Ka = mpc.ka``."""
        params, env = self.params, self.env
        n_max = int(round(params.mpc.timeout_s * params.sim.control_hz))
        obs = env.reset(spec.class_name, params.classes[spec.class_name], spec.size, spec.seed,
                        start_clearance=params.sim.start_clearance, timeout_s=params.mpc.timeout_s)
        ctrl = PushController(params.mpc.ka, params.mpc.kp_x, float(self.push_force), obs.p, n_max + 1)
        # stalled: the edge descended less than stall_mm over the last stall_s (window steps)
        window = int(round(params.mpc.push.stall_s * params.sim.control_hz))
        stall_m = params.mpc.push.stall_mm * 1e-3
        stalled = False
        while not obs.done and ctrl.n < n_max:
            obs = env.step(ctrl.command(obs))
            # ctrl.p[n - window] is the edge window steps before obs (recorded: steps 0..n-1)
            if window and ctrl.n >= window and not obs.done and ctrl.p[ctrl.n - window, 2] - obs.p[2] < stall_m:
                stalled = True
                break
        ctrl.record(obs)  # the final observation
        outcome = str(obs.outcome) if obs.done else "stalled" if stalled else "timeout"
        n = ctrl.n
        return self._result(spec, ctrl.t[:n], ctrl.p[:n], ctrl.f_r[:n], outcome,
                            float(obs.t) if outcome == "success" else None, [])

    def _tracking(self, spec: TrialSpec) -> TrialResult:
        from pipeline.data.tracking import run_tracking_trial

        params = self.params
        gains = params.collect.general_gains
        trial = run_tracking_trial(params, spec.class_name, gains, spec.size, spec.seed,
                                   saw=gains.saw_frequency > 0, timeout_s=params.mpc.timeout_s, env=self.env)
        outcome = str(trial.meta.get("outcome", "timeout"))
        ttb = trial.meta.get("time_to_board_s")
        return self._result(spec, trial.t, trial.p, trial.f_r, outcome,
                            float(ttb) if ttb is not None else None, [])


# --------------------------------------------------------------------------- workers
@dataclass(frozen=True)
class ClosedLoopJob:
    """One controller's run of the trials: ``controller`` (:data:`CONTROLLERS`), its
    ``model_dir`` (``mpc``: ``models/<name>/seed<s>``), ``push_force`` (``push``, N) and
    ``velocity_lag`` (``damping_law_identified``: the law's lag; None fits it)."""

    controller: str
    model_dir: Optional[Path] = None
    push_force: Optional[float] = None
    velocity_lag: Optional[float] = None

    def runner(self, params: Params, stats_path: Optional[Path], model: Optional[torch.nn.Module] = None,
               env: Any = None) -> TrialRunner:
        return TrialRunner(params, self.controller, self.model_dir, stats_path, self.push_force, model, env,
                           self.velocity_lag)


_WORKER: Dict[str, Any] = {}


def _init_worker(params: Params, jobs: Dict[Any, ClosedLoopJob], stats_path: Optional[Path],
                 models: Dict[Any, Optional[torch.nn.Module]]) -> None:
    torch.set_num_threads(1)  # each worker one core; results identical to a 1-worker run
    _WORKER.update(params=params, jobs=jobs, stats_path=stats_path, models=models, runners={}, env=None)


def _run_in_worker(item: tuple) -> tuple:
    """``(job key, spec)`` -> ``(job key, result)``: the job's runner, made on its first trial
    in this worker, runs in the worker's one env."""
    key, spec = item
    w = _WORKER
    runner = w["runners"].get(key)
    if runner is None:
        if w["env"] is None:
            from pipeline.sim.env import CuttingEnv

            w["env"] = CuttingEnv(w["params"].sim, gui=False)
        runner = w["runners"][key] = w["jobs"][key].runner(w["params"], w["stats_path"], w["models"][key], w["env"])
    return key, runner.run(spec)


def run_closed_loop_jobs(
    params: Params,
    jobs: Dict[Any, ClosedLoopJob],
    classes: list[str] | None = None,
    trials_per_class: int | None = None,
    workers: int | None = None,
    stats_path: Path | None = None,
    progress: bool = False,
) -> Dict[Any, List[TrialResult]]:
    """The trials of :func:`plan_trials` for every job (e.g. one per model seed, or per push
    force): ``{key: results in plan order}``, the same as one :func:`run_closed_loop` per job.

    One pool of ``workers`` processes (default ``mpc.workers``; spawn, each with its own
    pybullet DIRECT client and one torch thread) serves all the jobs, so a stage pays its
    workers' start-up (importing torch and the pipeline, loading the scene) once rather
    than per job, and the last trials of one job overlap the first of the next.  Each trial
    depends only on its job and its spec (the env is reset, the planner seeded from the
    spec), so the results do not depend on ``workers``.  ``progress``: a tqdm bar over all
    the trials on stderr and one line per finished trial.
    """
    specs = plan_trials(params, classes, trials_per_class)
    controllers = ", ".join(dict.fromkeys(job.controller for job in jobs.values()))
    bar = tqdm(total=len(specs) * len(jobs), desc=f"closed loop {controllers}", unit="trial", file=sys.stderr,
               disable=not progress)
    n_workers = max(1, min(params.mpc.workers if workers is None else int(workers), len(specs) * len(jobs)))
    out: Dict[Any, List[TrialResult]] = {key: [] for key in jobs}
    try:
        if n_workers == 1:
            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # the same arithmetic as in a worker
            try:
                for key, job in jobs.items():
                    runner = job.runner(params, stats_path)
                    try:
                        out[key] = [_report(runner.run(s), bar) for s in specs]
                    finally:
                        runner.close()
            finally:
                torch.set_num_threads(threads)
            return out
        # fail on bad input before spawning; the workers get each job's model (loaded, or fitted, once)
        models = {key: job.runner(params, stats_path).model for key, job in jobs.items()}
        items = [(key, spec) for key in jobs for spec in specs]
        ctx = mp.get_context("spawn")
        with ctx.Pool(n_workers, initializer=_init_worker, initargs=(params, jobs, stats_path, models)) as pool:
            for key, r in pool.imap(_run_in_worker, items, chunksize=1):
                out[key].append(_report(r, bar))
        return out
    finally:
        bar.close()


def run_closed_loop(
    params: Params,
    controller: str,
    model_dir: Path | None,
    classes: list[str] | None = None,
    trials_per_class: int | None = None,
    workers: int | None = None,
    stats_path: Path | None = None,
    progress: bool = False,
    push_force: float | None = None,
) -> list[TrialResult]:
    """Run the closed-loop trials of ``controller`` (``mpc`` | ``tracking`` | ``oracle`` | ...):
    :func:`run_closed_loop_jobs` with one job.

    ``model_dir`` (``models/<name>``) and ``stats_path`` (default
    ``data/blocks/stats.json``) are needed by ``mpc``; the results, in :func:`plan_trials`
    order, do not depend on ``workers``; ``push_force`` (N) is the constant f_r.z of the
    ``push`` controller.
    """
    job = ClosedLoopJob(controller, Path(model_dir) if model_dir is not None else None, push_force)
    return run_closed_loop_jobs(params, {None: job}, classes, trials_per_class, workers, stats_path, progress)[None]


def _report(r: TrialResult, bar: tqdm) -> TrialResult:
    if not bar.disable:
        bar.write(f"{r.controller} {r.class_name} #{r.trial}: {r.outcome} after {r.time_s:.2f} s "
                  f"simulated, cost {r.mean_cost:.3f}, saw {r.saw_amplitude_mm:.1f} mm, {r.saw_reversals} reversals "
                  f"({r.wall_s:.1f} s wall)", file=sys.stderr)
    bar.update()
    return r


# --------------------------------------------------------------------------- metrics
def _mean(values: List[float]) -> Optional[float]:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.mean(values)) if values else None


def _group(results: Sequence[TrialResult]) -> Dict[str, Any]:
    ok = [r for r in results if r.success]
    return {
        "success_rate": float(len(ok) / len(results)) if results else 0.0,
        "mean_cost": _mean([r.mean_cost for r in ok]),
        "time_to_cut_s": _mean([r.time_to_cut_s for r in ok]),
        "saw_amplitude_mm": _mean([r.saw_amplitude_mm for r in results]),
        "saw_reversals": _mean([float(r.saw_reversals) for r in results]),
        "lateral_travel_per_mm": _mean([r.lateral_travel_per_mm for r in results]),
        "trials": len(results),
    }


def summarize(results: Sequence[TrialResult]) -> dict:
    """``{"overall": {...}, "classes": {"<class>": {...}}}`` with the keys of
    :data:`METRIC_KEYS` (see the module docstring for each definition)."""
    classes: Dict[str, List[TrialResult]] = {}
    for r in results:
        classes.setdefault(r.class_name, []).append(r)
    return {"overall": _group(list(results)), "classes": {c: _group(rs) for c, rs in classes.items()}}


def write_trajectories(results: Sequence[TrialResult], path: Path, classes: Sequence[str]) -> Path:
    """CSV ``class, trial, t, p_y, p_z, f_r_y, f_r_z`` of the trials of ``classes``."""
    fh = io.StringIO(newline="")
    w = csv.writer(fh)
    w.writerow(TRAJECTORY_COLUMNS)
    for r in results:
        if r.class_name not in classes:
            continue
        for row in zip(r.t, r.p_y, r.p_z, r.f_r_y, r.f_r_z):
            w.writerow([r.class_name, r.trial] + [f"{v:.6g}" for v in row])
    return atomic_write_text(path, fh.getvalue())


def trial_table(results: Sequence[TrialResult]) -> List[Dict[str, Any]]:
    """One plain dict per trial (no arrays, no wall-clock timings): outcome and metrics."""
    keys = ("class_name", "role", "trial", "seed", "size", "controller", "outcome", "time_s", "time_to_cut_s",
            "mean_cost", "saw_amplitude_mm", "saw_reversals", "lateral_travel_per_mm", "n_decisions")
    return [{k: getattr(r, k) for k in keys} for r in results]


def timing(results: Sequence[TrialResult]) -> Dict[str, Optional[float]]:
    """Wall-clock figures of a run (machine-dependent, so printed, not written as metrics)."""
    decisions = [r.decision_ms_median for r in results if r.decision_ms_median is not None]
    wall = float(sum(r.wall_s for r in results))
    simulated = float(sum(r.time_s for r in results))
    return {
        "decision_ms_median": float(np.median(decisions)) if decisions else None,
        "wall_s_total": wall,
        "wall_s_per_trial": wall / len(results) if results else None,
        "wall_per_simulated_s": wall / simulated if simulated > 0 else None,
    }


def model_seed_dirs(params: Params, model_dir: Path) -> Dict[int, Path]:
    """``{seed: models/<name>/seed<s>}`` for every seed of ``train.seeds``, checked; a model
    saved directly in ``model_dir`` (no seed sub-directories) is the one seed it records."""
    from pipeline.models.io import list_seeds

    model_dir = Path(model_dir)
    found = set(list_seeds(model_dir))
    if not found and (model_dir / "model.pt").exists():
        return {int(params.train.seeds[0]): model_dir}
    missing = [int(s) for s in params.train.seeds if int(s) not in found]
    if missing:
        raise FileNotFoundError(f"{model_dir}: no trained model for train.seeds {missing} "
                                f"(found seeds {sorted(found)}); run the train stage")
    return {int(s): model_dir / f"seed{int(s)}" for s in params.train.seeds}


def _mean_std(values: Sequence[Optional[float]]) -> tuple[Optional[float], Optional[float]]:
    """Mean and sample std (ddof=1, 0 for one value) of the defined values; None if none is."""
    arr = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    if arr.size == 0:
        return None, None
    return float(arr.mean()), float(arr.std(ddof=1)) if arr.size > 1 else 0.0


def summarize_seeds(per_seed: Dict[int, dict]) -> dict:
    """Mean ± std over seeds of :func:`summarize` outputs (same trials for every seed).

    Every metric of every group (``overall``, ``classes.<class>``) is the mean over the
    seeds where it is defined, with ``<metric>_std`` the sample std (0 for one seed);
    ``trials`` is the trials per seed; ``seeds`` lists them and ``per_seed.seed<s>`` keeps
    each seed's own summary.
    """
    seeds = sorted(per_seed)

    def group(get) -> Dict[str, Any]:
        out: Dict[str, Any] = {}
        for key in METRIC_KEYS:
            if key == "trials":
                out[key] = get(seeds[0])["trials"]
                continue
            out[key], out[f"{key}_std"] = _mean_std([get(s).get(key) for s in seeds])
        return out

    classes = list(per_seed[seeds[0]]["classes"])
    return {
        "overall": group(lambda s: per_seed[s]["overall"]),
        "classes": {c: group(lambda s, c=c: per_seed[s]["classes"][c]) for c in classes},
        "seeds": seeds,
        "per_seed": {f"seed{s}": per_seed[s] for s in seeds},
    }


def run_mpc_stage(params: Params, name: str, controller: str = "mpc", root: Path | str = ".") -> dict:
    """The ``mpc`` stage: run the trials, write ``metrics/mpc/<name>.json`` and
    ``plots/mpc/<name>/`` (``trajectories.csv``, ``trials.json`` the per-trial outcomes);
    every output is reproducible, the wall-clock :func:`timing` is printed only.

    ``mpc`` runs the same trials with the model of every seed of ``train.seeds``
    (``models/<name>/seed<s>``): the metrics are :func:`summarize_seeds` (mean ± std over
    seeds, ``per_seed`` kept), ``trials.json`` holds every seed's trials (``model_seed``),
    ``trajectories.csv`` the first seed's.  A baseline controller runs once.
    """
    root = Path(root)
    if controller == "oracle" and not params.mpc.oracle:
        raise ValueError("mpc.oracle: is false; the oracle runs K x H x M simulated steps per decision "
                         "(minutes per trial, see docs/mpc.md), set mpc.oracle=true to run it")
    stats = root / DEFAULT_STATS
    if controller == "mpc":
        model_dir = root / "models" / name
        if not model_dir.exists():
            raise FileNotFoundError(f"{model_dir}: no trained model '{name}' (run the train stage)")
        dirs = model_seed_dirs(params, model_dir)
        runs = run_closed_loop_jobs(params, {s: ClosedLoopJob(controller, d) for s, d in dirs.items()},
                                    stats_path=stats, progress=True)
        metrics = summarize_seeds({s: summarize(r) for s, r in runs.items()})
    else:
        lag = None
        if controller == "damping_law_identified":  # the velocity_lag stage's, not fitted again here
            from pipeline.models.lstm_dl import DEFAULT_VELOCITY_LAG, read_velocity_lag

            lag = read_velocity_lag(root / DEFAULT_VELOCITY_LAG)
        runs = run_closed_loop_jobs(params, {None: ClosedLoopJob(controller, velocity_lag=lag)}, stats_path=stats,
                                    progress=True)
        metrics = summarize(runs[None])
    out = root / "metrics" / "mpc" / f"{name}.json"
    atomic_write_json(out, metrics)
    plots = root / "plots" / "mpc" / name
    first = next(iter(runs.values()))
    write_trajectories(first, plots / "trajectories.csv", params.report.sawing_classes)
    write_trial_gifs(first, params, plots)  # plots/mpc/<name>/<class>.gif
    rows = [dict(row, model_seed=s) for s, results in runs.items() for row in trial_table(results)]
    atomic_write_text(plots / "trials.json", json.dumps(rows, indent=1) + "\n")
    all_results = [r for results in runs.values() for r in results]
    print(f"{name}: timing {json.dumps(timing(all_results))}", file=sys.stderr)
    return metrics


# --------------------------------------------------------------------------- push baseline
def push_forces(params: Params) -> List[float]:
    """The push ladder: ``mpc.push.forces`` plus the top of the MPC's f_z box, sorted, unique (N)."""
    return sorted({float(f) for f in params.mpc.push.forces} | {float(params.mpc.sampling.fz[1])})


def force_key(force: float) -> str:
    """The metrics key of a push force: ``4``, ``12.5``."""
    return f"{float(force):g}"


def summarize_push(by_force: Dict[float, Sequence[TrialResult]]) -> dict:
    """``{"forces", "by_force": {F: {class: {success_rate, time_to_cut_s, trials}}},
    "best_force": {class: {force_n, success_rate, time_to_cut_s}}}``: the best force of a
    class has the highest success rate, then the shortest time to cut, then the smallest F."""
    table: Dict[str, Dict[str, Dict[str, Any]]] = {}
    best: Dict[str, Dict[str, Any]] = {}
    for force in sorted(by_force):
        per_class = summarize(by_force[force])["classes"]
        row = {c: {k: m[k] for k in ("success_rate", "time_to_cut_s", "trials")} for c, m in per_class.items()}
        table[force_key(force)] = row
        for c, m in row.items():
            rank = (-m["success_rate"], m["time_to_cut_s"] if m["time_to_cut_s"] is not None else float("inf"))
            if c not in best or rank < best[c]["_rank"]:
                best[c] = {"force_n": float(force), "success_rate": m["success_rate"],
                           "time_to_cut_s": m["time_to_cut_s"], "_rank": rank}
    for m in best.values():
        del m["_rank"]
    return {"forces": [float(f) for f in sorted(by_force)], "by_force": table, "best_force": best}


def run_push_stage(params: Params, root: Path | str = ".") -> dict:
    """The ``mpc_push`` stage: the constant push of every force of :func:`push_forces` on the
    MPC's trials (:func:`plan_trials`); writes ``metrics/mpc/push.json`` and
    ``plots/mpc/push/trials.json`` (every trial's outcome, per force)."""
    root = Path(root)
    by_force = run_closed_loop_jobs(params, {f: ClosedLoopJob("push", push_force=f) for f in push_forces(params)},
                                    progress=True)
    metrics = summarize_push(by_force)
    atomic_write_json(root / "metrics" / "mpc" / "push.json", metrics)
    trials = {force_key(f): trial_table(rs) for f, rs in by_force.items()}
    atomic_write_text(root / "plots" / "mpc" / "push" / "trials.json", json.dumps(trials, indent=1) + "\n")
    return metrics
