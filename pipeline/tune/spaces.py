"""Search spaces for the Optuna studies, read from ``conf/tune/<kind>.yaml``.

A space file holds the study settings and the distributions, keyed by params dotted keys
(``{model}`` stands for the variant's name)::

    direction: minimize
    n_trials: 20                      # default of --n-trials
    sampler: {n_startup_trials: 5}    # TPESampler options (seed comes from --seed)
    pruner: {type: median, n_startup_trials: 3, n_warmup_steps: 1}
    budget: {train.final_epochs: 5}   # overrides applied to every trial (its cost)
    objective: {failure_penalty: 2.0} # kind-specific objective settings
    space:
      models.{model}.lr: {type: float, low: 1.0e-5, high: 1.0e-2, log: true}
    arch:                             # replaces ``space`` for models of this arch
      rnn: {models.{model}.stages.0.lr: {...}}

Everything is checked on load against the real params (the key must exist, low and high
must pass the schema's bounds) so a malformed file fails with one message naming the file
and the entry before any study is created.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import optuna
import yaml
from omegaconf import Container, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.config import Params, ParamsError, load_params, to_dict
from pipeline.tune.export import format_value

KINDS = ("train", "mpc", "calibrate")
OBJECTIVE_KEYS = {"train": {}, "mpc": {"failure_penalty": 1.0}, "calibrate": {}}  # key -> minimum
TYPES = ("float", "int", "categorical")
PRUNERS = ("median", "percentile", "successive_halving", "hyperband", "none")
TOP_KEYS = {"direction", "n_trials", "sampler", "pruner", "budget", "objective", "space", "arch"}
ENTRY_KEYS = {"type", "low", "high", "log", "step", "choices", "if_set"}


class SpaceError(ValueError):
    """A search-space file is malformed; the message names the file and the entry."""


@dataclass(frozen=True)
class Dimension:
    """One tuned params key and its distribution."""

    key: str  # params dotted key, e.g. models.lstm_lr_c.lr or models.rnn.stages.0.lr
    type: str
    low: Optional[float] = None
    high: Optional[float] = None
    log: bool = False
    step: Optional[float] = None
    choices: Tuple[Any, ...] = ()

    def suggest(self, trial: optuna.Trial) -> Any:
        """Draw this key's value for ``trial`` (the Optuna param name is the dotted key)."""
        if self.type == "float":
            return trial.suggest_float(self.key, self.low, self.high, log=self.log, step=self.step)
        if self.type == "int":
            return trial.suggest_int(self.key, int(self.low), int(self.high), log=self.log,
                                     step=int(self.step or 1))
        return trial.suggest_categorical(self.key, list(self.choices))

    def bounds(self) -> List[Any]:
        """The extreme values, checked against the params schema on load."""
        if self.type == "categorical":
            return list(self.choices)
        if self.type == "int":
            return [int(self.low), int(self.high)]
        return [float(self.low), float(self.high)]


@dataclass
class Space:
    """A validated search space for one study (one kind, one model)."""

    kind: str
    model: str
    path: Path
    direction: str
    n_trials: int
    dimensions: List[Dimension]
    budget: Dict[str, Any] = field(default_factory=dict)
    sampler: Dict[str, Any] = field(default_factory=dict)
    pruner: Dict[str, Any] = field(default_factory=lambda: {"type": "median"})
    objective: Dict[str, Any] = field(default_factory=dict)

    def budget_overrides(self) -> List[str]:
        return [f"{k}={format_value(v)}" for k, v in self.budget.items()]

    def make_sampler(self, seed: Optional[int]) -> optuna.samplers.TPESampler:
        return optuna.samplers.TPESampler(seed=seed, **self.sampler)

    def make_pruner(self) -> optuna.pruners.BasePruner:
        opts = dict(self.pruner)
        kind = opts.pop("type", "median")
        if kind == "none":
            return optuna.pruners.NopPruner()
        cls = {
            "median": optuna.pruners.MedianPruner,
            "percentile": optuna.pruners.PercentilePruner,
            "successive_halving": optuna.pruners.SuccessiveHalvingPruner,
            "hyperband": optuna.pruners.HyperbandPruner,
        }[kind]
        return cls(**opts)


def default_space_file(root: Path, kind: str) -> Path:
    return Path(root) / "conf" / "tune" / f"{kind}.yaml"


_ABSENT = object()


def lookup(tree: Any, key: str) -> Any:
    """The value at a dotted key (integer parts index lists, ``OmegaConf.select``) as plain
    data; KeyError if absent."""
    try:
        node = OmegaConf.select(OmegaConf.create(tree), key, default=_ABSENT)
    except OmegaConfBaseException:
        node = _ABSENT
    if node is _ABSENT:
        raise KeyError(key)
    return OmegaConf.to_container(node) if isinstance(node, Container) else node


def to_overrides(values: Mapping[str, Any], base: Params) -> List[str]:
    """``load_params`` overrides that set ``values`` (dotted key -> value) on ``base``.

    OmegaConf's dotlist cannot index into a list (``stages.0.lr`` would become a dict), so
    a key inside a list is applied to a copy of the base list and the whole list is
    overridden.
    """
    plain: List[str] = []
    lists: Dict[str, list] = {}
    tree = to_dict(base)
    for key, value in values.items():
        parts = key.split(".")
        idx = next((i for i, p in enumerate(parts) if p.isdigit()), None)
        if idx is None:
            plain.append(f"{key}={format_value(value)}")
            continue
        prefix = ".".join(parts[:idx])
        lst = lists.setdefault(prefix, OmegaConf.create(lookup(tree, prefix)))  # a copy
        OmegaConf.update(lst, ".".join(parts[idx:]), value, merge=False)
    plain += [f"{prefix}={format_value(OmegaConf.to_container(lst))}" for prefix, lst in lists.items()]
    return plain


def load_space(path: Path, kind: str, model: str, base: Params, root: Path,
               base_overrides: Sequence[str] = (), profiles: Sequence[str] = ()) -> Space:
    """Read and validate the space file ``path`` for ``kind`` and ``model`` against ``base``.

    Raises :class:`SpaceError` naming the file and the entry.
    """
    path = Path(path)
    if not path.exists():
        raise SpaceError(f"{path}: no search-space file")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise SpaceError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(raw, dict):
        raise SpaceError(f"{path}: expected a mapping at the top level")
    unknown = set(raw) - TOP_KEYS
    if unknown:
        raise SpaceError(f"{path}: unknown top-level key(s) {sorted(unknown)}; expected {sorted(TOP_KEYS)}")

    direction = raw.get("direction", "minimize")
    if direction not in ("minimize", "maximize"):
        raise SpaceError(f"{path}: direction: '{direction}' is not minimize or maximize")
    n_trials = raw.get("n_trials", 20)
    if not isinstance(n_trials, int) or isinstance(n_trials, bool) or n_trials < 1:
        raise SpaceError(f"{path}: n_trials: must be an integer >= 1, got {n_trials!r}")

    arch = base.models[model].arch if model in base.models else None
    entries = (raw.get("arch") or {}).get(arch) if arch else None
    if entries is None:
        entries = raw.get("space")
    if not isinstance(entries, dict) or not entries:
        raise SpaceError(f"{path}: space: no parameters to tune (for arch '{arch}')")

    tree = to_dict(base)
    dims: List[Dimension] = []
    wheres: Dict[str, str] = {}
    for raw_key, spec in entries.items():
        key = str(raw_key).replace("{model}", model).replace("{object}", model)  # calibrate: the object class
        where = f"{path}: space entry '{raw_key}'"
        dim = _parse_entry(where, key, spec)
        try:
            current = lookup(tree, key)
        except KeyError:
            raise SpaceError(f"{where}: '{key}' is not a params key") from None
        if current is None and spec.get("if_set"):
            continue  # e.g. gamma for a variant without learning-rate decay
        if isinstance(current, (dict, list)):
            raise SpaceError(f"{where}: '{key}' is a section, not a value")
        dims.append(dim)
        wheres[key] = where
    if not dims:
        raise SpaceError(f"{path}: space: every entry was skipped (if_set) for model '{model}'")

    budget = raw.get("budget") or {}
    if not isinstance(budget, dict):
        raise SpaceError(f"{path}: budget: expected a mapping of params dotted keys to values")
    for key in budget:
        try:
            lookup(tree, str(key))
        except KeyError:
            raise SpaceError(f"{path}: budget entry '{key}': not a params key") from None
    space = Space(kind=kind, model=model, path=path, direction=direction, n_trials=n_trials,
                  dimensions=dims, budget={str(k): v for k, v in budget.items()},
                  sampler=dict(raw.get("sampler") or {}), pruner=dict(raw.get("pruner") or {"type": "median"}),
                  objective=dict(raw.get("objective") or {}))
    try:
        load_params(root, overrides=list(base_overrides) + space.budget_overrides(), profiles=list(profiles))
    except ParamsError as exc:
        raise SpaceError(f"{path}: budget: {exc}") from None
    _check_bounds(space, wheres, base, root, base_overrides, profiles)
    for key, value in space.objective.items():
        if key not in OBJECTIVE_KEYS[kind]:
            raise SpaceError(f"{path}: objective.{key}: not a setting of the {kind} objective "
                             f"(have: {', '.join(OBJECTIVE_KEYS[kind]) or 'none'})")
        low = OBJECTIVE_KEYS[kind][key]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value < low:
            raise SpaceError(f"{path}: objective.{key}: must be a number >= {low}, got {value!r}")
    kind_ = space.pruner.get("type", "median")
    if kind_ not in PRUNERS:
        raise SpaceError(f"{path}: pruner.type: '{kind_}' is not one of {', '.join(PRUNERS)}")
    for what, make in (("pruner", space.make_pruner), ("sampler", lambda: space.make_sampler(None))):
        try:
            make()
        except (TypeError, ValueError) as exc:
            raise SpaceError(f"{path}: {what}: {exc}") from None
    return space


def _check_bounds(space: Space, wheres: Mapping[str, str], base: Params, root: Path,
                  base_overrides: Sequence[str], profiles: Sequence[str]) -> None:
    """Every extreme value must pass the params schema (bounds and cross-key rules),
    through the real loader: all lows at once, all highs at once (categorical choices by
    index); only on a failure is each entry tried alone, to name it."""
    extremes = [d.bounds() for d in space.dimensions]
    for i in range(max(len(e) for e in extremes)):
        values = {d.key: e[min(i, len(e) - 1)] for d, e in zip(space.dimensions, extremes)}
        try:
            load_params(root, overrides=list(base_overrides) + space.budget_overrides()
                        + to_overrides(values, base), profiles=list(profiles))
            continue
        except ParamsError as exc:
            combined = exc
        for key, value in values.items():
            try:
                load_params(root, overrides=list(base_overrides) + space.budget_overrides()
                            + to_overrides({key: value}, base), profiles=list(profiles))
            except ParamsError as exc:
                raise SpaceError(f"{wheres[key]}: value {value!r} is not valid params: {exc}") from None
        raise SpaceError(f"{space.path}: space: the values {values} together are not valid params: {combined}")


def _parse_entry(where: str, key: str, spec: Any) -> Dimension:
    if not isinstance(spec, dict):
        raise SpaceError(f"{where}: expected a mapping like {{type: float, low: .., high: ..}}")
    unknown = set(spec) - ENTRY_KEYS
    if unknown:
        raise SpaceError(f"{where}: unknown field(s) {sorted(unknown)}; expected {sorted(ENTRY_KEYS)}")
    kind = spec.get("type")
    if kind not in TYPES:
        raise SpaceError(f"{where}: type '{kind}' is not one of {', '.join(TYPES)}")
    if kind == "categorical":
        choices = spec.get("choices")
        if not isinstance(choices, list) or not choices:
            raise SpaceError(f"{where}: a categorical entry needs a non-empty 'choices' list")
        return Dimension(key=key, type=kind, choices=tuple(choices))
    low, high = _number(spec.get("low")), _number(spec.get("high"))
    for name, v in (("low", low), ("high", high)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise SpaceError(f"{where}: '{name}' must be a finite number, got {v!r}")
        if kind == "int" and not float(v).is_integer():
            raise SpaceError(f"{where}: '{name}' must be an integer for type int, got {v!r}")
    if low >= high:
        raise SpaceError(f"{where}: low ({low}) must be below high ({high})")
    log = bool(spec.get("log", False))
    if log and low <= 0:
        raise SpaceError(f"{where}: a log-scale range needs low > 0, got {low}")
    step = spec.get("step")
    if step is not None and (log or isinstance(step, bool) or not isinstance(step, (int, float)) or step <= 0):
        raise SpaceError(f"{where}: 'step' must be a positive number and cannot be combined with log")
    return Dimension(key=key, type=kind, low=low, high=high, log=log, step=step)


def _number(value: Any) -> Any:
    """PyYAML reads ``1e-5`` (no dot) as a string; accept it as the number it means."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value
