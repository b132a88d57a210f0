"""The params schema: every key of ``params.yaml`` with its type, default and bounds.

``load_params()`` merges ``params.yaml`` (and optional profile files from ``conf/``, and
``dotted.key=value`` overrides) onto the structured schema and validates it *before* any
stage does work.  Every error is a :class:`ParamsError` whose message names the dotted key.

Bounds live in each field's metadata (``ge``, ``gt``, ``le``, ``choices``) so one walker
checks them all; cross-key rules (split totals, horizons vs. data) are in ``_check_rules``.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

PROJECT_ROOT = Path(__file__).resolve().parent.parent
PARAMS_FILE = "params.yaml"
# at most this many processes per stage (collect.workers, train.workers, mpc.workers), set by
# a scheduler that runs stages side by side (pipeline.repro); outputs do not depend on them
MAX_WORKERS_ENV = "CUTTING_DYNAMICS_MAX_WORKERS"
WORKER_KEYS = ("collect", "train", "mpc")


class ParamsError(ValueError):
    """A params value is wrong; the message starts with the dotted key."""


def _f(default: Any = dataclasses.MISSING, *, factory: Any = None, **bounds: Any) -> Any:
    """A dataclass field with bounds metadata (ge, gt, le, lt, choices, len)."""
    if factory is not None:
        return field(default_factory=factory, metadata=bounds)
    return field(default=default, metadata=bounds)


# --------------------------------------------------------------------------- classes
@dataclass
class SizeConfig:
    """Object size ranges [min, max] in metres, sampled uniformly per trial.

    ``width`` is along the blade (world Y, the sawing axis), ``height`` along Z (what the
    knife must cut through), ``length`` along X (the object's long axis, across the blade).
    For ``cylinder``/``shell`` the cross-section in the cutting (Y-Z) plane is an ellipse
    of these width and height; ``wall`` is the shell's wall thickness.
    """

    width: List[float] = _f(factory=lambda: [0.04, 0.05], len=2, gt=0)
    height: List[float] = _f(factory=lambda: [0.04, 0.05], len=2, gt=0)
    length: List[float] = _f(factory=lambda: [0.10, 0.15], len=2, gt=0)
    wall: List[float] = _f(factory=lambda: [0.005, 0.008], len=2, gt=0)


@dataclass
class MaterialConfig:
    """Constants of the knife-object force law (DESIGN §4). SI units.

    Toughness is fracture energy per area (J/m^2 = N/m): the fracture front advances when
    the push force exceeds toughness x engaged edge length (reduced by 1/(1+xi^2) when
    slicing).  ``stiffness`` is Young's modulus (Pa) of the elastic indentation before
    fracture (indentation stiffness E x ``sim.indent_factor`` x edge length).  Flank
    friction is Coulomb (static/kinetic) with normal force 2 x ``flank_pressure`` x the
    slot's area, so it grows with depth.  See pipeline/sim/force_law.py, docs/materials.md.
    """

    flesh_toughness: float = _f(100.0, gt=0)
    skin_toughness: float = _f(200.0, gt=0)
    skin_thickness: float = _f(0.001, ge=0)
    stiffness: float = _f(1.0e6, gt=0)
    mu_static: float = _f(0.6, ge=0)
    mu_kinetic: float = _f(0.4, ge=0)
    flank_pressure: float = _f(2000.0, ge=0)  # Pa, the flesh's normal pressure on each flank of the slot
    damping: float = _f(5.0, ge=0)  # N s/m viscous resistance of the flesh while embedded


@dataclass
class GainSet:
    """Data-collection (tracking) controller gains: u = Ka (f_s - f_r), f_r = Ka^-1 (Kp e - dp_d).

    ``kp`` and ``ka`` are the diagonals (X, Y, Z).  The desired trajectory descends along
    Z at ``descent_rate`` (m/s) and saws along Y with ``saw_amplitude`` (m, half of the
    range) at ``saw_frequency`` (Hz); ``saw_frequency = 0`` means no sawing.
    """

    kp: List[float] = _f(factory=lambda: [2.0, 2.0, 2.0], len=3, ge=0)
    ka: List[float] = _f(factory=lambda: [0.005, 0.005, 0.005], len=3, gt=0)
    descent_rate: float = _f(0.004, gt=0)
    saw_amplitude: float = _f(0.015, ge=0)
    saw_frequency: float = _f(0.5, ge=0)


@dataclass
class ClassGains:
    """The paper's mix of collection gains: tuned for the object (per trial jitter around
    ``cls``), for the class (``cls``), and general ones (``collect.general_gains``)."""

    cls: GainSet = field(default_factory=GainSet)
    object_jitter: float = _f(0.2, ge=0, lt=1)  # relative spread of the object-tuned gains


@dataclass
class TrialCounts:
    """How many collection trials of this class go to each split."""

    train: int = _f(0, ge=0)
    val: int = _f(0, ge=0)
    test_repetitions: int = _f(0, ge=0)  # test trials = repetitions x len(collect.test_ka)


@dataclass
class ClassConfig:
    split: str = _f("seen", choices=("seen", "unseen"))
    shape: str = _f("cylinder", choices=("cylinder", "box", "shell"))
    size: SizeConfig = field(default_factory=SizeConfig)
    material: MaterialConfig = field(default_factory=MaterialConfig)
    gains: ClassGains = field(default_factory=ClassGains)
    trials: TrialCounts = field(default_factory=TrialCounts)


# --------------------------------------------------------------------------- sim
@dataclass
class SimConfig:
    control_hz: float = _f(200.0, gt=0)
    substeps: int = _f(2, ge=1)  # physics steps per control step
    gui: bool = False
    sensor_noise_n: float = _f(0.05, ge=0)  # std of the F/T sensor's force noise
    knife_length: float = _f(0.20, gt=0)
    knife_height: float = _f(0.04, gt=0)
    knife_mass: float = _f(0.15, gt=0)
    start_clearance: float = _f(0.02, ge=0)  # knife edge starts this far above the object
    collect_timeout_s: float = _f(60.0, gt=0)
    torque_stop_s: float = _f(0.5, ge=0)  # protective stop after this long at a torque limit
    torque_limit_scale: float = _f(0.085, gt=0)  # scales the Panda's published torque limits
    torque_limit_ratio: float = _f(0.99, gt=0, le=1)  # |tau|/limit counted as "at the limit"
    # scene: the knife starts above the object's centre at (knife_x, knife_y)
    knife_x: float = _f(0.4, gt=0)
    knife_y: float = _f(0.0)
    board_thickness: float = _f(0.02, gt=0)
    # force law (pipeline/sim/force_law.py, docs/materials.md)
    indent_factor: float = _f(1.0, gt=0)  # kappa: wedge contact stiffness = E kappa L_edge
    blade_stiffness: float = _f(1.5e4, gt=0)  # N/m, blade + wrist + arm compliance in series with the contact
    rate_speed: float = _f(0.002, gt=0)  # m/s, v0 of the rate dependence R0 (1 + v/v0)^n
    rate_exponent: float = _f(0.3, ge=0)  # n of the rate dependence (0: rate independent)
    xi_max: float = _f(1.5, ge=0)  # cap on the slice/push ratio xi (a real edge is not ideal)
    push_speed_floor: float = _f(1.0e-3, gt=0)  # m/s, floor of |v_push| in xi (slower slicing is not sawing)
    stick_stiffness: float = _f(3000.0, gt=0)  # N/m, the flanks' stick spring before slipping
    slice_filter_s: float = _f(0.05, gt=0)  # s, low-pass of the edge velocity in xi
    board_stiffness: float = _f(1.0e4, gt=0)  # N/m, the board under the edge
    board_damping: float = _f(20.0, ge=0)  # N s/m
    success_margin: float = _f(5.0e-4, ge=0)  # m, edge this close to the board = success
    command_lag_s: float = _f(0.0425, ge=0)  # s, first-order lag of the arm's velocity loop on the command: the YuMi recordings' (0: none)


# --------------------------------------------------------------------------- collect
@dataclass
class CollectConfig:
    seed: int = _f(0, ge=0)
    test_ka: List[float] = _f(factory=lambda: [0.002, 0.003, 0.005], gt=0)
    general_gains: GainSet = field(default_factory=lambda: GainSet(ka=[0.003, 0.003, 0.003]))
    # fraction of train/val tracking trials that use object-tuned, class, general gains or
    # (ka_range) the class gains at a Ka log-uniform over test_ka's range (pipeline/data/collect.py)
    gain_mix: Dict[str, float] = _f(
        factory=lambda: {"object": 0.3, "class": 0.3, "general": 0.2, "ka_range": 0.2}
    )
    # exploration trials (f_r held per block in the MPC's box) per split, as a fraction of the
    # split's tracking trials of each class (round half up; 0 = none), pipeline/data/exploration.py
    exploration: Dict[str, float] = _f(factory=lambda: {"train": 2.0, "val": 2.0, "test": 1.0}, ge=0)
    workers: int = _f(2, ge=1)  # processes running a class's trials (the files do not depend on it)


# --------------------------------------------------------------------------- preprocess
@dataclass
class RecordingsConfig:
    """Real recordings imported by ``python -m pipeline.recordings import``."""

    roles: Dict[str, str] = _f(factory=lambda: {"carrot": "seen", "potato": "unseen"})  # object name -> seen | unseen
    val_fraction: float = _f(0.3, ge=0, lt=1)  # of the seen trials, to validation


@dataclass
class EmbeddingConfig:
    """The paper's Fig. 2 t-SNE (pipeline.evaluation.embedding): ``trials`` training trials,
    sequences of ``sequence_blocks`` blocks, at most ``max_points`` of them (t-SNE time
    grows ~N log N per iteration: 1000 points x 3000 iterations x 2 datasets ~ 30 s)."""

    trials: int = _f(24, ge=2)
    perplexity: float = _f(30.0, gt=0)
    n_iter: int = _f(3000, ge=250)  # sklearn's TSNE max_iter
    sequence_blocks: int = _f(5, ge=1)
    max_points: int = _f(1000, ge=10)


@dataclass
class PreprocessConfig:
    source: str = _f("trials", choices=("trials", "recordings"))  # preprocess reads data/<source>
    block_size: int = _f(10, ge=1)  # M, steps per block
    history_blocks: int = _f(5, ge=1)  # blocks of history fed to the model before predicting
    max_horizon: int = _f(15, ge=1)  # future blocks kept per sample (evaluation needs 15)
    recordings: RecordingsConfig = field(default_factory=RecordingsConfig)
    embedding: EmbeddingConfig = field(default_factory=EmbeddingConfig)


# --------------------------------------------------------------------------- models
@dataclass
class StageConfig:
    """One row of the paper's hyper-parameter table (RNN has three: one per stage)."""

    lr: float = _f(1e-4, gt=0)
    weight_decay: float = _f(0.0, ge=0)
    epochs: int = _f(10, ge=0)


@dataclass
class ModelConfig:
    label: str = ""  # name in tables and figures (e.g. LSTM-lr-c)
    arch: str = _f("lstm", choices=("lstm", "rnn", "lstm_dl"))  # lstm_dl: damping law + LSTM residual
    lr: float = _f(1e-4, gt=0)
    weight_decay: float = _f(0.0, ge=0)
    gamma: Optional[float] = _f(None, gt=0, le=1)  # LR x gamma at each horizon change
    curriculum: bool = False  # horizon 1 -> train.horizon
    stages: List[StageConfig] = _f(factory=list)  # rnn: the three training stages
    # the f_r paired with block k (pipeline/models/base.py); None: train.pairing
    pairing: Optional[str] = _f(None, choices=("paper", "next"))
    # the regimes whose trials train and validate it; None: both.  The next pairing is
    # causal only on exploration trials (on tracking trials f_r_{k+1} is feedback of p_{k+1})
    regimes: Optional[List[str]] = _f(None, choices=("tracking", "exploration"))
    # lstm_dl: its damping law lags the command through the arm's velocity loop, with the lag
    # fitted on the training windows (pipeline/models/lstm_dl.py); false: no lag
    velocity_lag: bool = False


# --------------------------------------------------------------------------- train
@dataclass
class TrainConfig:
    seeds: List[int] = _f(factory=lambda: [0, 1, 2], ge=0)
    horizon: int = _f(5, ge=1)  # H, blocks predicted in the loss
    epochs_per_horizon: int = _f(10, ge=1)
    final_epochs: int = _f(20, ge=1)
    batch_size: int = _f(64, ge=1)
    num_threads: int = _f(1, ge=1)
    workers: int = _f(2, ge=1)  # processes training seeds at once (results do not depend on it)
    # optimizer steps per Lightning batch: its loop's per-batch cost paid once for several (results do not depend on it)
    steps_per_batch: int = _f(32, ge=1)
    max_train_samples: int = _f(0, ge=0)  # 0 = all; profiles shrink it
    # which f_r goes with block k to predict block k+1 (pipeline/models/base.py): paper = f_r_k
    # (the paper's v_b); next = f_r_{k+1} (leaks the tracking controller's feedback)
    pairing: str = _f("paper", choices=("paper", "next"))
    # keep the weights of the epoch with the lowest val_loss_h among those at the final horizon
    early_stopping: bool = True


# --------------------------------------------------------------------------- evaluate
@dataclass
class RankingConfig:
    """The ranking metric (pipeline/evaluation/ranking.py): decision states of the test
    exploration trials where model and simulator price the same candidates."""

    states: int = _f(12, ge=1)  # decision states per role (seen / unseen)
    seed: int = _f(0, ge=0)  # draws the states and their candidates


@dataclass
class EvaluateConfig:
    max_horizon: int = _f(15, ge=1)  # blocks of the MSE-vs-horizon curve (validation split)
    test_horizon: int = _f(5, ge=1)  # H of the test-split MSE (seen / unseen / total)
    batch_size: int = _f(256, ge=1)  # windows per inference batch
    ranking: RankingConfig = field(default_factory=RankingConfig)


# --------------------------------------------------------------------------- report
@dataclass
class ReportConfig:
    # the paper's Fig. 4: sawing trajectories on a soft and a stiff class (names in classes)
    sawing_classes: List[str] = _f(factory=lambda: ["cake", "eggplant"])
    # the push-ladder table: a constant push should fail on the stiff classes, cut the soft ones
    stiff_classes: List[str] = _f(factory=lambda: ["eggplant", "pepper", "potato", "lemon"])
    soft_classes: List[str] = _f(factory=lambda: ["cake", "banana", "cheese"])


# --------------------------------------------------------------------------- mpc
@dataclass
class CostConfig:
    """The paper's Appendix cost plus a linear cut term: c_cut h^2 + c_cut_linear h
    + c_saw max(0,|p_y - p_c| - d + eps)^2 + c_v |v|^2, h = max(0, p_z - p_table).

    SI units (m, N), position terms averaged over a block's M steps and summed over the H
    blocks; the linear term keeps the value of a millimetre of descent at the board, so the
    effort weight c_v can matter (docs/mpc.md "How the defaults were chosen").
    """

    c_cut: float = _f(1.0e3, ge=0)
    c_cut_linear: float = _f(30.0, ge=0)  # per m: the cut term's gradient near the board
    c_saw: float = _f(1.0e4, ge=0)
    c_v: float = _f(1.0e-6, ge=0)
    d: float = _f(0.02, gt=0)  # sawing half-range around the centre (m) ...
    eps: float = _f(0.005, ge=0)  # ... minus this margin is free of cost


@dataclass
class SamplingConfig:
    """How candidate f_r sequences (Y, Z) are drawn."""

    fy: List[float] = _f(factory=lambda: [-15.0, 15.0], len=2)
    fz: List[float] = _f(factory=lambda: [0.0, 12.5], len=2)  # N: the arm's measured capacity (docs/mpc.md)
    warm_start: bool = True  # include the shifted previous best plan as a candidate
    noise_std: List[float] = _f(factory=lambda: [5.0, 5.0], len=2, ge=0)  # for cem/mppi
    per_block: bool = False  # False: a candidate holds one f_r over the horizon; True: one per block
    strokes: int = _f(0, ge=0)  # candidates replaced by alternating-sign f_y sequences (one reversal)


@dataclass
class PushConfig:
    """The constant-push baseline (stage ``mpc_push``): f_r = (X stiffness, 0, F) for each F."""

    forces: List[float] = _f(factory=lambda: [4.0, 8.0, 12.0, 16.0, 20.0], gt=0)  # N; + the top of sampling.fz
    # a trial whose knife edge descends less than stall_mm in stall_s has stalled: it ends
    # there (outcome "stalled") instead of at mpc.timeout_s; stall_s = 0 runs every trial to the timeout
    stall_s: float = _f(10.0, ge=0)
    stall_mm: float = _f(0.1, ge=0)


@dataclass
class MpcConfig:
    planner: str = _f("shooting", choices=("shooting", "cem", "mppi", "oracle"))
    n_candidates: int = _f(25, ge=1)
    horizon: int = _f(5, ge=1)
    ka: float = _f(0.003, gt=0)
    kp_x: float = _f(2.0, ge=0)  # set-point stiffness holding X
    trials_per_class: int = _f(5, ge=1)
    timeout_s: float = _f(60.0, gt=0)
    seed: int = _f(0, ge=0)
    workers: int = _f(2, ge=1)
    cem_iterations: int = _f(3, ge=1)
    cem_elite: int = _f(5, ge=1)
    mppi_lambda: float = _f(0.01, gt=0)  # MPPI temperature, in cost units
    oracle: bool = False  # also run the simulator-scored planner (upper bound)
    baseline_tracking: bool = True  # also run the tracking controller with general gains
    saw_hysteresis: float = _f(0.003, gt=0)  # m: a p_y reversal counts after moving this far back
    cost: CostConfig = field(default_factory=CostConfig)
    sampling: SamplingConfig = field(default_factory=SamplingConfig)
    push: PushConfig = field(default_factory=PushConfig)


@dataclass
class Params:
    seed: int = _f(0, ge=0)
    classes: Dict[str, ClassConfig] = _f(factory=dict)
    sim: SimConfig = field(default_factory=SimConfig)
    collect: CollectConfig = field(default_factory=CollectConfig)
    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    models: Dict[str, ModelConfig] = _f(factory=dict)
    train: TrainConfig = field(default_factory=TrainConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    report: ReportConfig = field(default_factory=ReportConfig)


# --------------------------------------------------------------------------- loading
def variant_pairing(p: "Params", name: str) -> str:
    """The pairing variant ``name`` trains with: its own ``pairing``, else ``train.pairing``;
    ``lstm_dl``'s residual always the paper's (its law gets the predicted blocks' f_r)."""
    m = p.models[name]
    return "paper" if m.arch == "lstm_dl" else (m.pairing or p.train.pairing)


def _check_value(path: str, value: Any, meta: dict) -> None:
    if value is None:
        return
    if "len" in meta and len(value) != meta["len"]:
        raise ParamsError(f"{path}: expected {meta['len']} values, got {len(value)}")
    items = value if isinstance(value, (list, tuple)) else [value]
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float, str)):
            continue
        if "choices" in meta and v not in meta["choices"]:
            raise ParamsError(f"{path}: '{v}' is not one of {', '.join(meta['choices'])}")
        if isinstance(v, str):
            continue
        if v != v or v in (float("inf"), float("-inf")):
            raise ParamsError(f"{path}: must be finite, got {v}")
        if "ge" in meta and v < meta["ge"]:
            raise ParamsError(f"{path}: must be >= {meta['ge']}, got {v}")
        if "gt" in meta and v <= meta["gt"]:
            raise ParamsError(f"{path}: must be > {meta['gt']}, got {v}")
        if "le" in meta and v > meta["le"]:
            raise ParamsError(f"{path}: must be <= {meta['le']}, got {v}")
        if "lt" in meta and v >= meta["lt"]:
            raise ParamsError(f"{path}: must be < {meta['lt']}, got {v}")


def _walk(obj: Any, path: str) -> None:
    """Check every dataclass field's bounds, recursing into dicts and lists."""
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            sub = f"{path}.{f.name}" if path else f.name
            _check_value(sub, value, dict(f.metadata))
            _walk(value, sub)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _walk(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            _walk(v, f"{path}[{i}]")


def _check_rules(p: Params) -> None:
    """Rules that involve more than one key."""
    if not p.classes:
        raise ParamsError("classes: the class list is empty; define at least one object class")
    for name, c in p.classes.items():
        s = c.size
        for key in ("width", "height", "length", "wall"):
            lo, hi = getattr(s, key)
            if lo > hi:
                raise ParamsError(f"classes.{name}.size.{key}: min {lo} > max {hi}")
        if c.material.mu_kinetic > c.material.mu_static:
            raise ParamsError(
                f"classes.{name}.material.mu_kinetic: {c.material.mu_kinetic} exceeds "
                f"mu_static {c.material.mu_static} (static friction must be >= kinetic)"
            )
        if c.shape == "shell" and s.wall[1] * 2 >= s.width[0]:
            raise ParamsError(f"classes.{name}.size.wall: a shell wall must be thinner than half the width")
        if c.split == "unseen" and (c.trials.train or c.trials.val):
            raise ParamsError(f"classes.{name}.trials: an unseen class has no train/val trials")
        if s.width[1] >= p.sim.knife_length:
            raise ParamsError(
                f"classes.{name}.size.width: {s.width[1]} m is not shorter than the blade "
                f"(sim.knife_length = {p.sim.knife_length} m)"
            )
    if not p.mpc.push.forces:
        raise ParamsError("mpc.push.forces: needs at least one force")
    seen = [n for n, c in p.classes.items() if c.split == "seen"]
    if p.preprocess.source == "trials":
        if not seen:
            raise ParamsError("classes: no class has split 'seen'; nothing to train on")
        if split_totals(p)["train"] == 0:
            raise ParamsError("classes.*.trials.train: add up to 0; nothing to train on")
    mix = p.collect.gain_mix
    if not mix or not set(mix) <= {"object", "class", "general", "ka_range"}:
        raise ParamsError(f"collect.gain_mix: keys must be among object, class, general, ka_range; got {sorted(mix)}")
    if any(v < 0 for v in mix.values()) or abs(sum(mix.values()) - 1.0) > 1e-6:
        raise ParamsError(f"collect.gain_mix: fractions must be >= 0 and add up to 1, got {dict(mix)}")
    if not set(p.collect.exploration) <= {"train", "val", "test"}:
        raise ParamsError(f"collect.exploration: keys must be train, val, test; got {sorted(p.collect.exploration)}")
    if not p.models:
        raise ParamsError("models: no model variant is configured")
    for name, m in p.models.items():
        if m.arch == "rnn" and len(m.stages) != 3:
            raise ParamsError(f"models.{name}.stages: an rnn needs its 3 training stages "
                              f"(encoding, transition, end to end), got {len(m.stages)}")
        if m.arch == "rnn" and not any(s.epochs for s in m.stages):
            raise ParamsError(f"models.{name}.stages: every stage has 0 epochs; nothing to train")
        if m.gamma is not None and not m.curriculum:
            raise ParamsError(f"models.{name}.gamma: learning-rate decay needs curriculum: true")
        if m.arch == "lstm_dl" and m.pairing == "next":
            raise ParamsError(f"models.{name}.pairing: lstm_dl's residual uses the paper pairing "
                              "(its damping law gets the predicted blocks' f_r itself)")
        if m.velocity_lag and m.arch != "lstm_dl":
            raise ParamsError(f"models.{name}.velocity_lag: only lstm_dl has a damping-law prior to lag "
                              f"(arch is {m.arch})")
        if m.regimes is not None and (not m.regimes or len(set(m.regimes)) != len(m.regimes)):
            raise ParamsError(f"models.{name}.regimes: a non-empty list of distinct regimes "
                              f"(tracking, exploration), got {m.regimes}")
        if m.regimes is not None and "tracking" not in m.regimes and p.preprocess.source == "recordings":
            # the importer's trials are the recorded (tracking) controller's: nothing to learn from
            raise ParamsError(f"models.{name}.regimes: {m.regimes}, but the recordings (preprocess.source: "
                              f"recordings) are tracking trials; leave the variant out of this run: "
                              f"dvc exp run -S preprocess.source=recordings -S '~models.{name}'")
    if p.evaluate.max_horizon > p.preprocess.max_horizon:
        raise ParamsError(
            f"evaluate.max_horizon: {p.evaluate.max_horizon} exceeds the blocks kept by "
            f"preprocess.max_horizon ({p.preprocess.max_horizon})"
        )
    for key, h in (("train.horizon", p.train.horizon), ("evaluate.test_horizon", p.evaluate.test_horizon),
                   ("mpc.horizon", p.mpc.horizon)):
        if h > p.preprocess.max_horizon:
            raise ParamsError(f"{key}: {h} exceeds preprocess.max_horizon ({p.preprocess.max_horizon})")
    for role_obj, role in p.preprocess.recordings.roles.items():
        if role not in ("seen", "unseen"):
            raise ParamsError(f"preprocess.recordings.roles.{role_obj}: '{role}' is not seen or unseen")
    for key in ("fy", "fz"):
        lo, hi = getattr(p.mpc.sampling, key)
        if lo >= hi:
            raise ParamsError(f"mpc.sampling.{key}: min {lo} must be below max {hi}")
    if p.mpc.cost.eps >= p.mpc.cost.d:
        raise ParamsError(f"mpc.cost.eps: {p.mpc.cost.eps} must be below mpc.cost.d ({p.mpc.cost.d}), the free sawing band is d - eps")
    for key in ("stiff_classes", "soft_classes"):
        for c in getattr(p.report, key):
            if c not in p.classes:
                raise ParamsError(f"report.{key}: '{c}' is not a key of classes")
    both = set(p.report.stiff_classes) & set(p.report.soft_classes)
    if both:
        raise ParamsError(f"report.soft_classes: {sorted(both)[0]} is also in report.stiff_classes")
    if p.mpc.sampling.strokes > p.mpc.n_candidates - 1:
        raise ParamsError(f"mpc.sampling.strokes: {p.mpc.sampling.strokes} leaves no uniform candidate "
                          f"(mpc.n_candidates = {p.mpc.n_candidates})")
    if p.mpc.cem_elite > p.mpc.n_candidates:
        raise ParamsError(f"mpc.cem_elite: {p.mpc.cem_elite} exceeds mpc.n_candidates ({p.mpc.n_candidates})")


def _profile_files(root: Path, profiles: Sequence[str]) -> List[Path]:
    files = []
    for name in profiles:
        path = Path(name)
        if not path.suffix:
            path = root / "conf" / f"{name}.yaml"
        elif not path.is_absolute():
            path = root / path
        if not path.exists():
            raise ParamsError(f"profile: no file {path}")
        files.append(path)
    return files


def _parse_override(item: str) -> DictConfig:
    if item.startswith("~"):  # Hydra's (and dvc exp run -S's) delete: ~models.lstm_next removes the variant
        return OmegaConf.from_dotlist([f"{item[1:].split('=', 1)[0]}=null"])
    if "=" not in item:
        raise ParamsError(f"override '{item}': expected dotted.key=value or ~dotted.key")
    return OmegaConf.from_dotlist([item])


def load_params(
    root: Path | str | None = None,
    overrides: Sequence[str] = (),
    profiles: Optional[Sequence[str]] = None,
) -> Params:
    """Load and validate ``root/params.yaml`` + profiles + ``dotted.key=value`` overrides.

    ``profiles`` are names of ``conf/*.yaml`` files (or paths) merged in order.  Stages
    call this with no profiles: a profiled run writes the merged file as its params.yaml
    (:func:`write_profiled_params`) so DVC tracks exactly what the stages read.
    """
    root = Path(root) if root is not None else Path.cwd()
    params_path = root / PARAMS_FILE
    if not params_path.exists():
        raise ParamsError(f"{params_path}: no params file")
    profiles = list(profiles or [])
    try:
        layers = [OmegaConf.load(params_path)]
        layers += [OmegaConf.load(f) for f in _profile_files(root, profiles)]
    except OmegaConfBaseException as exc:  # pragma: no cover - yaml errors
        raise ParamsError(f"{params_path}: {exc}") from exc
    layers += [_parse_override(o) for o in overrides]
    return _cap_workers(params_from_layers(layers))


def _cap_workers(params: "Params") -> "Params":
    """``collect/train/mpc.workers`` at most ``CUTTING_DYNAMICS_MAX_WORKERS`` when it is set (a
    scheduler's share of the cores, like ``OMP_NUM_THREADS``); the params otherwise."""
    value = os.environ.get(MAX_WORKERS_ENV, "")
    if not value:
        return params
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise ParamsError(f"{MAX_WORKERS_ENV}: must be an integer >= 1, got {value!r}")
    sections = {key: getattr(params, key) for key in WORKER_KEYS}
    capped = {key: dataclasses.replace(c, workers=min(c.workers, n)) for key, c in sections.items()}
    return dataclasses.replace(params, **capped)


def _dropped_models(cfg: Any) -> List[str]:
    """The variants a merged config sets to ``null`` (removed, e.g. by conf/paper.yaml)."""
    return [name for name, m in (cfg.get("models") or {}).items() if m is None]


def _without_models(layer: Any, names: Sequence[str]) -> Any:
    """A copy of a config layer without the model variants ``names``."""
    layer = OmegaConf.create(layer) if isinstance(layer, dict) else layer.copy()
    models = layer.get("models")
    for name in names:
        if models is not None and name in models:
            del models[name]
    return layer


def params_from_layers(layers: Sequence[Any]) -> Params:
    """Merge config layers (dicts or DictConfigs) onto the schema and validate."""
    schema = OmegaConf.structured(Params)
    try:
        raw = OmegaConf.merge(*[OmegaConf.create(l) if isinstance(l, dict) else l for l in layers])
        for name, c in (raw.get("classes") or {}).items():
            if c is None or "material" not in c:
                raise ParamsError(f"classes.{name}.material: the class has no material constants")
        # a layer's `models.<name>: null` removes that variant (e.g. conf/paper.yaml)
        dropped = _dropped_models(raw)
        if dropped:
            layers = [_without_models(l, dropped) for l in layers]
        merged = OmegaConf.merge(schema, *layers)
        params: Params = OmegaConf.to_object(merged)  # type: ignore[assignment]
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "params"
        msg = str(exc).splitlines()[0]
        raise ParamsError(f"{key}: {msg}") from exc
    _walk(params, "")
    _check_rules(params)
    return params


def split_totals(params: "Params") -> Dict[str, int]:
    """Simulated trials per split, summed over the classes' own ``trials`` (the one place
    they are counted: adding a class is one block under ``classes:``)."""
    return {key: sum(getattr(c.trials, key) for c in params.classes.values()) for key in ("train", "val")}


def to_dict(obj: Any) -> Any:
    """A plain-dict copy of a params (sub)tree, for metadata and JSON."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [to_dict(v) for v in obj]
    return obj


def write_profiled_params(root: Path | str, profiles: Sequence[str], dest: Path | str) -> Params:
    """Validate ``root/params.yaml`` + profiles and write the merged YAML to ``dest``."""
    root = Path(root)
    params = load_params(root, profiles=profiles)
    layers = [OmegaConf.load(root / PARAMS_FILE)] + [OmegaConf.load(f) for f in _profile_files(root, profiles)]
    merged = OmegaConf.merge(*layers)
    merged = _without_models(merged, _dropped_models(merged))  # what load_params removed (dvc.yaml's foreach reads this file)
    Path(dest).write_text(OmegaConf.to_yaml(merged))
    return params
