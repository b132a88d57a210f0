"""Data collection: the paper's mix of tracking-controller trials for one object class.

Per class (``classes.<name>.trials``): ``train`` and ``val`` trials whose gains are, in the
proportions of ``collect.gain_mix``, tuned for the object (the class gains jittered per
trial by ``gains.object_jitter``), for the class (``gains.cls``), general
(``collect.general_gains``) or the class gains at a Ka drawn log-uniform over the test
trials' range (``ka_range``: so that no test Ka lies outside the training gains); and
``test_repetitions`` x ``collect.test_ka`` test trials with the class gains at each Ka.  On top of these *tracking* trials, ``collect.exploration``
adds to each split, per class, ``round(share x tracking trials of the split)`` exploration
trials (:mod:`pipeline.data.exploration`: reference forces held per block inside the MPC's
sampling box, the regime the MPC plans in).  Every trial has its own seed (noise, size) derived from
``collect.seed``, the class name and the trial's index, so one class's trials do not
depend on any other class and two runs give identical arrays.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np
from tqdm import tqdm

from pipeline.atomic import atomic_write_json
from pipeline.config import GainSet, Params, to_dict
from pipeline.data.exploration import STYLES, exploration_count, trial_ka
from pipeline.data.trial import save_trial
from pipeline.parallel import map_ordered
from pipeline.seeding import stable_seed

GAIN_SOURCES = ("object", "class", "general", "ka_range")


@dataclass
class TrialSpec:
    """One trial to run: a plain record, so a list of them maps onto a process pool."""

    trial_id: str
    class_name: str
    split: str  # train | val | test
    gain_source: str  # object | class | general | ka_range (tracking) | exploration
    gains: Optional[GainSet]  # tracking gains; None for exploration trials
    seed: int
    regime: str = "tracking"  # tracking | exploration
    style: str = ""  # exploration: push | saw | random
    ka: float = 0.0  # exploration: the admittance gain (all axes)


def allocate(n: int, fractions: Dict[str, float]) -> List[str]:
    """``n`` gain sources in the proportions ``fractions`` (largest remainder), interleaved
    so that a small split still mixes sources."""
    keys = [k for k in GAIN_SOURCES if k in fractions]
    exact = {k: n * fractions[k] for k in keys}
    counts = {k: int(np.floor(v)) for k, v in exact.items()}
    for k in sorted(keys, key=lambda k: (exact[k] - counts[k], -keys.index(k)), reverse=True):
        if sum(counts.values()) >= n:
            break
        counts[k] += 1
    order: List[str] = []
    left = dict(counts)
    while len(order) < n:
        for k in keys:
            if left[k]:
                order.append(k)
                left[k] -= 1
    return order


def _jitter(gains: GainSet, spread: float, rng: np.random.Generator) -> GainSet:
    """Object-tuned gains: each class gain scaled by a factor in [1 - spread, 1 + spread]."""

    def scale(v: float) -> float:
        return float(v * (1.0 + spread * rng.uniform(-1.0, 1.0)))

    return GainSet(
        kp=[scale(v) for v in gains.kp],
        ka=[scale(v) for v in gains.ka],
        descent_rate=scale(gains.descent_rate),
        saw_amplitude=scale(gains.saw_amplitude),
        saw_frequency=scale(gains.saw_frequency),
    )


def plan_class_trials(params: Params, class_name: str) -> List[TrialSpec]:
    """The trials of one class, in a fixed order."""
    if class_name not in params.classes:
        raise KeyError(f"classes.{class_name}: no such class (known: {', '.join(params.classes)})")
    cls = params.classes[class_name]
    base = params.collect.seed
    specs: List[TrialSpec] = []
    for split in ("train", "val"):
        n = getattr(cls.trials, split)
        for i, source in enumerate(allocate(n, params.collect.gain_mix)):
            seed = stable_seed(base, class_name, split, i)
            rng = np.random.default_rng(seed)
            if source == "object":
                gains = _jitter(cls.gains.cls, cls.gains.object_jitter, rng)
            elif source == "class":
                gains = dataclasses.replace(cls.gains.cls)
            elif source == "ka_range":
                gains = dataclasses.replace(cls.gains.cls, ka=[trial_ka(params, split, i, rng)] * 3)
            else:
                gains = dataclasses.replace(params.collect.general_gains)
            specs.append(TrialSpec(f"{split}_{i:03d}", class_name, split, source, gains, seed))
    for rep in range(cls.trials.test_repetitions):
        for j, ka in enumerate(params.collect.test_ka):
            seed = stable_seed(base, class_name, "test", rep, j)
            gains = dataclasses.replace(cls.gains.cls, ka=[float(ka)] * 3)
            specs.append(TrialSpec(f"test_r{rep}_ka{j}", class_name, "test", "class", gains, seed))
    return specs + plan_exploration_trials(params, class_name, specs)


def plan_exploration_trials(params: Params, class_name: str, tracking: List[TrialSpec]) -> List[TrialSpec]:
    """The exploration trials of one class: per split ``collect.exploration[split]`` x its
    tracking trials (halves up), styles cycled, Ka by :func:`pipeline.data.exploration.trial_ka`."""
    specs: List[TrialSpec] = []
    for split in ("train", "val", "test"):
        n_tracking = sum(s.split == split for s in tracking)
        for i in range(exploration_count(n_tracking, params.collect.exploration.get(split, 0.0))):
            seed = stable_seed(params.collect.seed, class_name, "exploration", split, i)
            ka = trial_ka(params, split, i, np.random.default_rng(seed))
            specs.append(TrialSpec(f"{split}_x{i:03d}", class_name, split, "exploration", None, seed,
                                   regime="exploration", style=STYLES[i % len(STYLES)], ka=ka))
    return specs


class _RunTrial:
    """Runs one :class:`TrialSpec` of a class (picklable; each process builds its own env
    on first use and reuses it, as one sequential run does)."""

    def __init__(self, params: Params, class_name: str) -> None:
        self.params, self.class_name = params, class_name
        self.env = None

    def __call__(self, spec: TrialSpec):
        from pipeline.data.exploration import run_exploration_trial
        from pipeline.sim.env import CuttingEnv  # pybullet only where trials are run
        from pipeline.data.tracking import run_tracking_trial, sample_size

        params, class_name = self.params, self.class_name
        cls = params.classes[class_name]
        if self.env is None:
            self.env = CuttingEnv(params.sim, gui=params.sim.gui)
        size = sample_size(cls, np.random.default_rng(spec.seed + 1))
        if spec.regime == "exploration":
            trial = run_exploration_trial(params, class_name, spec.ka, spec.style, size, spec.seed, env=self.env)
        else:
            trial = run_tracking_trial(
                params, class_name, spec.gains, size, spec.seed,
                saw=spec.gains.saw_frequency > 0, env=self.env,
            )
            trial.meta.update(gains=to_dict(spec.gains), regime="tracking")
        trial.meta.update(
            trial_id=spec.trial_id, split=spec.split, role=cls.split,
            gain_source=spec.gain_source, seed=spec.seed, size=size, source="sim",
        )
        trial.meta["class"] = class_name
        return trial

    def close(self) -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def __getstate__(self) -> dict:
        return {"params": self.params, "class_name": self.class_name, "env": None}


def collect_class(params: Params, class_name: str, out_dir: Path | str, progress: bool = True) -> List[Path]:
    """Run and write every trial of ``class_name`` into ``out_dir`` (one ``.npz`` each,
    written atomically) plus ``index.json`` (one line of metadata per trial).  The trials
    run in ``collect.workers`` processes (:func:`pipeline.parallel.map_ordered`); the files
    are identical for any number of workers."""
    specs = plan_class_trials(params, class_name)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: List[Path] = []
    index = []
    bar = tqdm(total=len(specs), desc=f"collect {class_name}", unit="trial", disable=not progress)

    def write(i: int, trial) -> None:
        paths.append(save_trial(trial, out_dir / f"{specs[i].trial_id}.npz"))
        index.append({k: trial.meta.get(k) for k in (
            "trial_id", "split", "regime", "gain_source", "outcome", "time_to_board_s", "seed")})
        bar.set_postfix(outcome=trial.meta.get("outcome"))
        bar.update()

    try:
        map_ordered(_RunTrial(params, class_name), specs, params.collect.workers,
                    name=lambda spec: f"{class_name} trial {spec.trial_id}", on_result=write)
    finally:
        bar.close()
    atomic_write_json(out_dir / "index.json", index, indent=1)
    return paths
