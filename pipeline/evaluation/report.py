"""``reports/``: the paper's tables and figures, written from this run's metrics and plots.

Inputs (all relative to the project root; any that is missing is reported as "not run",
never filled in):

* ``metrics/evaluate/<name>.json`` + ``plots/evaluate/<name>.csv`` for every model of
  ``params.models`` and the ``const_velocity`` and ``damping_law`` baselines (Table II,
  Fig. 3; per regime ``tracking`` / ``exploration`` and the ranking Spearman when present);
* ``metrics/embedding.json`` + ``plots/embedding.png`` (Fig. 2);
* ``metrics/mpc/<name>.json`` + ``plots/mpc/<name>/trajectories.csv`` for every model and the
  ``tracking`` baseline (Table I, Fig. 4), the ``damping_law`` MPC and the ``oracle``;
  ``metrics/mpc/push.json`` (the constant-push ladder: ``best_force.<class>``,
  ``by_force.<F>.<class>``) for the best constant push per class; the closed-loop targets
  of issue #13 are checked from these files (:func:`target_checks`);
* ``data/blocks/meta.json`` (data sizes).

Outputs: ``reports/report.md``, ``reports/mse_vs_horizon.png`` (+ ``mse_vs_horizon_<regime>.png``
when the curves have per-regime columns), ``reports/embedding.png``,
``reports/sawing_<class>.png`` and ``reports/<model>_<class>.gif`` (from ``plots/mpc/<model>/<class>.gif``)
for each of ``report.sawing_classes``.  The report holds no
time stamp: the same inputs give byte-identical files.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from pipeline.atomic import atomic_write_text
from pipeline.config import Params, ParamsError, variant_pairing
from pipeline.evaluation import figures

NOT_RUN = "not run"
MISSING_VALUE = "n/a"  # the file exists but holds no value (e.g. no unseen trials)
EVAL_BASELINE = ("const_velocity", "Constant velocity (baseline)")
DAMPING_BASELINE = ("damping_law", "Damping law (baseline)")
# the law given what the paper pairing gives a model: block h integrates block h-1's f_r
LAGGED_BASELINE = ("damping_law_lagged", "Damping law with f_r one block late (baseline)")
IDENTIFIED_BASELINE = ("damping_law_identified", "Damping law, Ka and lag identified: LSTM-DL's prior (baseline)")
REGIMES = ("tracking", "exploration")
RANKING_ROLES = ("seen", "unseen", "total")
MPC_BASELINE = ("tracking", "Tracking controller (baseline)")
PAPER_VARIANTS = ("rnn", "lstm", "lstm_c", "lstm_lr_c")  # the paper's Table II; others are ours
PAPER_BEST = "lstm_lr_c"  # the paper's best predictor
MPC_EXTRA = (("damping_law", "Damping-law MPC (no learning)"),
             ("damping_law_identified", "Identified damping-law MPC: LSTM-DL's prior (no learning)"),
             ("oracle", "Oracle (simulator-scored planner)"))
PUSH_FILE = ("push", "Best constant push (per class)")
PACKAGES = ("torch", "lightning", "pybullet", "dvc", "optuna")
MPC_METRICS = (
    ("success_rate", "Success rate (0-1)"),
    ("mean_cost", "Mean cost"),
    ("time_to_cut_s", "Time to cut (s)"),
    ("saw_amplitude_mm", "Sawing amplitude (mm)"),
    ("saw_reversals", "Sawing reversals per trial"),
    ("lateral_travel_per_mm", "Lateral travel per mm cut"),
)
# issue #13's closed-loop targets (what the default run must show; checked, never assumed)
TARGET_SUCCESS = 0.9  # every class, every learned variant
TARGET_REVERSALS_STIFF = 3.0  # mean saw_reversals per trial on the stiff classes ...
TARGET_REVERSALS_RATIO = 2.0  # ... and at least this times the soft classes' mean
TARGET_BEATS_DAMPING_LAW = 2  # stiff classes with success above the damping-law MPC
TARGET_COST_FRACTION = 7 / 9  # classes with a mean cost below the tracking controller's
TRAJECTORY_COLUMNS = ("class", "trial", "t", "p_y", "p_z")
CURVE_COLUMNS = ("horizon", "horizon_s", "mse_mm2")
MSE_DEFINITION = (
    "The error is on the relative displacements of the blocks, denormalized with the training "
    "statistics. Test MSE: mean over the windows of L + H blocks, the H predicted blocks and their "
    "M x 3 entries; *Total* pools the windows of both groups. MSE vs horizon: per block (not "
    "cumulative), the error of the h-th predicted block of one recursive rollout, on the same "
    "validation windows for every h."
)
TEST_KEY = re.compile(r"^test_mse_h(\d+)_mm2$")


class ReportError(ValueError):
    """An input file of the report is malformed; the message names the file."""


# --------------------------------------------------------------------------- formatting
def fmt(x: Any) -> str:
    """A number with 4 significant digits (the report's one number format)."""
    if x is None:
        return MISSING_VALUE
    if isinstance(x, bool):
        return str(x).lower()
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, (float, np.floating)):
        return f"{float(x):.4g}"
    return str(x)


def fmt_mean_std(mean: Any, std: Any) -> str:
    if mean is None:
        return MISSING_VALUE
    return fmt(mean) if std is None else f"{fmt(mean)} ± {fmt(std)}"


def table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> List[str]:
    """A markdown table as lines."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return lines


def flatten(d: Any, prefix: str = "") -> Dict[str, Any]:
    """Nested dict -> ``{dotted.key: value}`` in sorted key order."""
    out: Dict[str, Any] = {}
    if isinstance(d, dict):
        for k in sorted(d, key=str):
            out.update(flatten(d[k], f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = d
    return out


# --------------------------------------------------------------------------- reading
def read_json(path: Path) -> Optional[dict]:
    """The JSON object in ``path``, or None if the file does not exist."""
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object")
    return data


def read_csv(path: Path, required: Sequence[str], numeric: Sequence[str] = ()) -> Optional[Dict[str, List[str]]]:
    """Columns of a CSV file as lists of strings, or None if the file does not exist.
    ``numeric`` columns (and every ``mse_mm2*`` one) must parse as numbers."""
    if not path.exists():
        return None
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = list(reader.fieldnames or [])
        missing = [c for c in required if c not in fields]
        if missing:
            raise ReportError(f"{path}: missing columns {missing}")
        rows = list(reader)
    cols = {c: [r[c] for r in rows] for c in fields}
    for c in fields:
        if c in numeric or c.startswith("mse_mm2"):
            try:
                [float(x) for x in cols[c]]
            except (TypeError, ValueError) as exc:
                raise ReportError(f"{path}: column '{c}' is not numeric ({exc})") from exc
    return cols


@dataclass
class Variant:
    """What the run wrote for one model (or baseline)."""

    name: str
    label: str
    evaluate: Optional[dict] = None
    curve: Optional[Dict[str, List[str]]] = None
    mpc: Optional[dict] = None
    trajectories: Optional[Dict[str, List[str]]] = None
    is_baseline: bool = False
    pairing: str = "paper"  # the model's f_r pairing (config.variant_pairing)


@dataclass
class RunFiles:
    """Everything the report reads, loaded and checked before anything is written."""

    variants: List[Variant]
    eval_baseline: Variant
    mpc_baseline: Variant
    embedding: Optional[dict]
    embedding_png: Optional[Path]
    blocks_meta: Optional[dict]
    test_horizon: Optional[int] = None
    damping_baseline: Optional[Variant] = None
    lagged_baseline: Optional[Variant] = None
    identified_baseline: Optional[Variant] = None
    mpc_extra: List[Variant] = None  # type: ignore[assignment]  # damping-law MPC, oracle
    push: Optional[dict] = None  # metrics/mpc/push.json
    velocity_lag: Optional[dict] = None  # metrics/velocity_lag.json (the velocity_lag stage)
    gifs: Dict[Tuple[str, str], Path] = field(default_factory=dict)  # (model, class) -> plots/mpc/<model>/<class>.gif


def _test_horizon(variants: Sequence[Variant]) -> Optional[int]:
    """The H of the ``test_mse_h<H>_mm2`` key, which must agree across all evaluate files."""
    found: Dict[int, List[str]] = {}
    for v in variants:
        if v.evaluate is None:
            continue
        hs = [int(m.group(1)) for k in v.evaluate if (m := TEST_KEY.match(k))]
        if len(hs) != 1:
            raise ReportError(f"metrics/evaluate/{v.name}.json: expected one test_mse_h<H>_mm2 key, got {hs}")
        found.setdefault(hs[0], []).append(v.name)
    if len(found) > 1:
        raise ReportError(f"metrics/evaluate: files disagree on the test horizon: {found}; re-run evaluate")
    return next(iter(found), None)


def load_run(params: Params, root: Path | str) -> RunFiles:
    """Read every input the report uses (missing files stay None)."""
    root = Path(root)
    for c in params.report.sawing_classes:
        if c not in params.classes:
            raise ParamsError(f"report.sawing_classes: '{c}' is not a key of classes")

    def variant(name: str, label: str, baseline: bool = False) -> Variant:
        return Variant(
            name=name,
            label=label,
            evaluate=read_json(root / "metrics" / "evaluate" / f"{name}.json"),
            curve=read_csv(root / "plots" / "evaluate" / f"{name}.csv", CURVE_COLUMNS, CURVE_COLUMNS),
            mpc=read_json(root / "metrics" / "mpc" / f"{name}.json"),
            trajectories=read_csv(root / "plots" / "mpc" / name / "trajectories.csv", TRAJECTORY_COLUMNS,
                                  TRAJECTORY_COLUMNS[2:]),
            is_baseline=baseline,
        )

    variants = [variant(n, m.label or n) for n, m in params.models.items()]
    for v in variants:
        v.pairing = variant_pairing(params, v.name)
    eval_baseline = variant(*EVAL_BASELINE, baseline=True)
    mpc_baseline = variant(*MPC_BASELINE, baseline=True)
    mpc_extra = [variant(n, label, baseline=True) for n, label in MPC_EXTRA]
    for v in variants + [mpc_baseline] + mpc_extra:
        if v.mpc is not None and not isinstance(v.mpc.get("overall"), dict):
            raise ReportError(f"metrics/mpc/{v.name}.json: no 'overall' object")
    push = read_json(root / "metrics" / "mpc" / f"{PUSH_FILE[0]}.json")
    if push is not None and not (isinstance(push.get("best_force"), dict) and isinstance(push.get("by_force"), dict)):
        raise ReportError(f"metrics/mpc/{PUSH_FILE[0]}.json: needs 'best_force' and 'by_force' objects")
    png = root / "plots" / "embedding.png"
    run = RunFiles(
        variants=variants,
        eval_baseline=eval_baseline,
        mpc_baseline=mpc_baseline,
        embedding=read_json(root / "metrics" / "embedding.json"),
        embedding_png=png if png.exists() else None,
        blocks_meta=read_json(root / "data" / "blocks" / "meta.json"),
        mpc_extra=mpc_extra,
        push=push,
        gifs={(v.name, c): root / "plots" / "mpc" / v.name / f"{c}.gif" for v in variants + [mpc_baseline]
              for c in params.report.sawing_classes if (root / "plots" / "mpc" / v.name / f"{c}.gif").exists()},
    )
    run.damping_baseline = variant(*DAMPING_BASELINE, baseline=True)
    run.lagged_baseline = variant(*LAGGED_BASELINE, baseline=True)
    run.identified_baseline = variant(*IDENTIFIED_BASELINE, baseline=True)
    run.velocity_lag = read_json(root / "metrics" / "velocity_lag.json")
    if run.velocity_lag is not None and not all(isinstance(run.velocity_lag.get(k), (int, float))
                                                for k in ("velocity_lag", "time_constant_ms", "fit_windows")):
        raise ReportError("metrics/velocity_lag.json: needs numbers velocity_lag, time_constant_ms and fit_windows")
    run.test_horizon = _test_horizon(variants + [eval_baseline, *_physics_baselines(run)])
    return run


def _physics_baselines(run: RunFiles) -> List[Variant]:
    """The damping-law baselines the run has: the trial's Ka, f_r one block late, identified."""
    return [b for b in (run.damping_baseline, run.lagged_baseline, run.identified_baseline) if b]


def _eval_rows(run: RunFiles) -> List[Variant]:
    """The learned variants and the prediction baselines, in table order."""
    return run.variants + [run.eval_baseline] + _physics_baselines(run)


def package_versions() -> Dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


# --------------------------------------------------------------------------- sections
def _meta_value(v: Any) -> str:
    if isinstance(v, list):
        if all(isinstance(x, (str, int, float)) for x in v):
            return ", ".join(fmt(x) for x in v) if v else "none"
        return f"{len(v)} entries"
    return fmt(v)


def _params_section(params: Params, run: RunFiles, versions: Dict[str, str]) -> List[str]:
    lines = ["## Run parameters", ""]
    lines += [f"- `seed`: {params.seed}", f"- `train.seeds`: {list(params.train.seeds)}"]
    t = params.train
    lines += [
        f"- training: horizon H = {t.horizon} blocks, {t.epochs_per_horizon} epochs per curriculum "
        f"horizon, {t.final_epochs} at the last, batch size {t.batch_size}, "
        f"max_train_samples {t.max_train_samples or 'all'}",
        f"- evaluation: MSE vs horizon 1..{params.evaluate.max_horizon} blocks (validation), "
        f"test H = {params.evaluate.test_horizon} blocks; history L = {params.preprocess.history_blocks} "
        f"blocks of M = {params.preprocess.block_size} steps",
        "",
        "Data (`data/blocks/meta.json`):",
        "",
    ]
    if run.blocks_meta is None:
        lines += [f"data/blocks/meta.json: {NOT_RUN}"]
    else:
        lines += table(["key", "value"], [(k, _meta_value(v)) for k, v in flatten(run.blocks_meta).items()])
    lines += ["", "Model hyper-parameters (`params.models`):", ""]
    rows = []
    for name, m in params.models.items():
        stages = "; ".join(f"lr {fmt(s.lr)}, wd {fmt(s.weight_decay)}, {s.epochs} ep" for s in m.stages)
        rows.append((m.label or name, f"`{name}`", m.arch, fmt(m.lr), fmt(m.weight_decay),
                     fmt(m.gamma) if m.gamma is not None else "-", "yes" if m.curriculum else "no",
                     stages or "-"))
    lines += table(["Model", "key", "arch", "lr", "weight decay", "γ", "curriculum", "stages"], rows)
    lines += ["", "Packages:", ""]
    lines += table(["package", "version"], sorted(versions.items()))
    return lines + [""]


def _seeds_note(ev: dict) -> str:
    seeds = ev.get("seeds") or []
    return f"{len(seeds)}" if seeds else "-"


def _prediction_section(run: RunFiles) -> List[str]:
    h = run.test_horizon
    lines = ["## Open-loop prediction (Table II)", ""]
    if h is None:
        return lines + [f"metrics/evaluate: {NOT_RUN}", ""]
    key = f"test_mse_h{h}_mm2"
    lines += [
        f"Test-split MSE of the relative displacements over H = {h} predicted blocks, in mm^2 "
        "(mean ± sample std over seeds where several).",
        "",
    ]
    rows = []
    for v in _eval_rows(run):
        if v.evaluate is None:
            rows.append((v.label, NOT_RUN, NOT_RUN, NOT_RUN, "-"))
            continue
        mean, std = v.evaluate[key], v.evaluate.get(f"{key}_std") or {}
        rows.append((v.label, *(fmt_mean_std(mean.get(p), std.get(p)) for p in ("seen", "unseen", "total")),
                     _seeds_note(v.evaluate)))
    lines += table(["Model", "Seen (mm^2)", "Unseen (mm^2)", "Total (mm^2)", "seeds"], rows)
    lines += ["", MSE_DEFINITION, ""]
    lag = run.velocity_lag
    lines += [f"The identified damping law's velocity lag (LSTM-DL's prior; metrics/velocity_lag.json): "
              f"c = {fmt(lag['velocity_lag'])}, tau = -dt / ln c = {fmt(lag['time_constant_ms'])} ms, "
              f"fitted on {int(lag['fit_windows'])} training windows." if lag is not None
              else f"metrics/velocity_lag.json: {NOT_RUN}", ""]
    lines += _regime_tables(run, h)
    lines += _gain_table(run)
    lines += _ranking_table(run)
    lines += _prediction_targets_section(run)
    return lines


def _regime_tables(run: RunFiles, h: int) -> List[str]:
    """Test MSE per regime and role at h = 1 and h = H (all axes, then Z alone)."""
    rows_v = [v for v in _eval_rows(run) if v.evaluate is not None and "test_mse_mm2" in v.evaluate]
    if not rows_v:
        return []
    lines = ["Per regime (`tracking`: the tracking controller, whose f_r is feedback of the positions; "
             "`exploration`: f_r held per block, the MPC's regime), on the windows of L + H blocks: "
             f"h1 = the first predicted block, h{h} = the mean over the {h} blocks (mm^2).", ""]
    header = ["Model"] + [f"{r} {ro} {hk}" for r in REGIMES for ro in ("seen", "unseen") for hk in ("h1", f"h{h}")]
    for key, title in (("test_mse_mm2", "All axes"), ("test_mse_z_mm2", "Z alone")):
        rows = []
        for v in rows_v:
            t, sd = v.evaluate.get(key) or {}, v.evaluate.get(f"{key}_std") or {}
            cells = []
            for r in REGIMES:
                for ro in ("seen", "unseen"):
                    for hk in ("h1", f"h{h}"):
                        cell = ((t.get(r) or {}).get(ro) or {}).get(hk)
                        std = ((sd.get(r) or {}).get(ro) or {}).get(hk)
                        cells.append(fmt_mean_std(cell, std))
            rows.append([v.label] + cells)
        lines += [f"{title}:", ""] + table(header, rows) + [""]
    nexts = [v.label for v in rows_v if v.pairing == "next"]
    if nexts:  # f_r_{k+1} of a tracking trial is the controller's feedback of p_{k+1}
        lines += [f"{', '.join(nexts)}: the `next` pairing (the force of the predicted block is an input). "
                  "On tracking trials that force is the controller's feedback of the positions it predicts, "
                  "so its tracking columns measure a leak, not the dynamics: judge it on the exploration "
                  "columns.", ""]
    return lines


def _gain_table(run: RunFiles) -> List[str]:
    """Tracking, seen classes, h1, per trial gain of the test split (``test_mse_by_ka_mm2``)."""
    rows_v = [v for v in _eval_rows(run) if v.evaluate is not None and v.evaluate.get("test_mse_by_ka_mm2")]
    if not rows_v:
        return []
    def cells(v: Variant, which: str) -> Dict[str, Any]:
        return ((v.evaluate.get(which) or {}).get("tracking") or {}).get("seen") or {}
    gains = sorted({g for v in rows_v for g in cells(v, "test_mse_by_ka_mm2")}, key=lambda g: float(g.split("=")[1]))
    if not gains:
        return []
    lines = ["Per trial gain Ka (tracking, seen classes, h1, mm^2): the test trials run the class "
             "gains at each `collect.test_ka`; the damping laws are given the trial's Ka, a learned "
             "model has to infer it from the history.", ""]
    rows = []
    for v in rows_v:
        t, sd = cells(v, "test_mse_by_ka_mm2"), cells(v, "test_mse_by_ka_mm2_std")
        rows.append([v.label] + [fmt_mean_std((t.get(g) or {}).get("h1"), (sd.get(g) or {}).get("h1")) for g in gains])
    return lines + table(["Model"] + [g.replace("ka=", "Ka = ") for g in gains], rows) + [""]


def _ranking_table(run: RunFiles) -> List[str]:
    rows_v = [v for v in _eval_rows(run) if v.evaluate is not None and "ranking_spearman" in v.evaluate]
    if not rows_v:
        return []
    lines = ["Ranking of the MPC's candidates: Spearman correlation between the model's and the "
             "simulator's costs of the same candidates at decision states of the test exploration "
             "trials, mean over states (1 = the physics' order).", ""]
    rows = []
    for v in rows_v:
        r, sd = v.evaluate["ranking_spearman"], v.evaluate.get("ranking_spearman_std") or {}
        rows.append([v.label] + [fmt_mean_std(r.get(k), sd.get(k)) for k in RANKING_ROLES] + [fmt(r.get("skipped"))])
    return lines + table(["Model", "Seen", "Unseen", "Total", "states skipped"], rows) + [""]


def _curve_arrays(v: Variant, column: str = "mse_mm2") -> figures.Curve:
    c = v.curve
    assert c is not None
    std = np.asarray(c[f"{column}_std"], dtype=float) if f"{column}_std" in c else None
    return figures.Curve(v.label, np.asarray(c["horizon_s"], dtype=float), np.asarray(c[column], dtype=float),
                         std, dashed=v.is_baseline)


def _horizon_section(run: RunFiles, out_dir: Path) -> List[str]:
    lines = ["## MSE vs horizon (Fig. 3)", ""]
    with_curves = [v for v in _eval_rows(run) if v.curve is not None]
    missing = [v.label for v in _eval_rows(run) if v.curve is None]
    if not with_curves:
        return lines + [f"plots/evaluate: {NOT_RUN}", ""]
    curves = [_curve_arrays(v) for v in with_curves]
    figures.mse_vs_horizon(curves, out_dir / "mse_vs_horizon.png")
    lines += ["Validation split, per-block MSE of the relative displacements (mm^2) of the h-th "
              "predicted block.", "", "![MSE vs horizon](mse_vs_horizon.png)", ""]
    if missing:
        lines += [f"{NOT_RUN}: {', '.join(missing)}", ""]
    # the curve's numbers, so the figure can be checked against the table
    horizons = with_curves[0].curve["horizon"]
    seconds = with_curves[0].curve["horizon_s"]
    rows = []
    for i, (h, s) in enumerate(zip(horizons, seconds)):
        row = [h, fmt(float(s))]
        for v, c in zip(with_curves, curves):
            if i >= len(c.mse):
                row.append(MISSING_VALUE)
            else:
                row.append(fmt_mean_std(float(c.mse[i]), None if c.std is None else float(c.std[i])))
        rows.append(row)
    lines += table(["h (blocks)", "t (s)"] + [f"{v.label} (mm^2)" for v in with_curves], rows)
    lines += [""]
    for regime in REGIMES:
        col = f"mse_mm2_{regime}"
        have = [v for v in with_curves if col in v.curve and not np.all(np.isnan(np.asarray(v.curve[col], float)))]
        if not have:
            continue
        name = f"mse_vs_horizon_{regime}.png"
        figures.mse_vs_horizon([_curve_arrays(v, col) for v in have], out_dir / name)
        lines += [f"Validation windows of the {regime} trials only:", "", f"![MSE vs horizon, {regime}]({name})", ""]
        rows = [[h, fmt(float(s_))] + [fmt(float(v.curve[col][i])) for v in have]
                for i, (h, s_) in enumerate(zip(horizons, seconds))]
        lines += table(["h (blocks)", "t (s)"] + [f"{v.label} (mm^2)" for v in have], rows) + [""]
    return lines


def _embedding_section(run: RunFiles, out_dir: Path) -> List[str]:
    lines = ["## Embedding of D1 = {p, f_s} and D2 = {p, f_s, f_r} (Fig. 2)", ""]
    if run.embedding_png is not None:
        shutil.copyfile(run.embedding_png, out_dir / "embedding.png")
        lines += ["![t-SNE embedding](embedding.png)", ""]
    else:
        lines += [f"plots/embedding.png: {NOT_RUN}", ""]
    if run.embedding is None:
        return lines + [f"metrics/embedding.json: {NOT_RUN}", ""]
    sil = {k: v for k, v in flatten(run.embedding).items() if "silhouette" in k}
    if not sil:
        return lines + [f"metrics/embedding.json: no silhouette score ({NOT_RUN})", ""]
    lines += ["Silhouette score by class (higher = classes better separated):", ""]
    lines += table(["metric", "value"], [(k, fmt(v)) for k, v in sil.items()])
    return lines + [""]


def _mpc_classes(params: Params, variants: Sequence[Variant]) -> List[str]:
    present = {c for v in variants if v.mpc for c in (v.mpc.get("classes") or {})}
    ordered = [c for c in params.classes if c in present]
    return ordered + sorted(present - set(ordered))


def _cell(group: Optional[dict], key: str) -> str:
    """``mean ± std`` over seeds where the file has ``<key>_std``, else the value."""
    if group is None:
        return NOT_RUN
    return fmt_mean_std(group.get(key), group.get(f"{key}_std"))


def best_push(push: Optional[dict], class_name: str) -> Optional[dict]:
    """The best constant push of ``class_name`` from ``push.json`` (``best_force.<class>`` =
    ``{force_n, success_rate, time_to_cut_s}``): ``{force, success_rate, time_to_cut_s}``, or
    None when the ladder did not run that class."""
    if push is None or class_name not in push["best_force"]:
        return None
    best = push["best_force"][class_name]
    if not isinstance(best, dict) or "force_n" not in best:
        raise ReportError(f"metrics/mpc/push.json: best_force.{class_name} is not an object with force_n")
    return {"force": best["force_n"], "success_rate": best.get("success_rate"),
            "time_to_cut_s": best.get("time_to_cut_s")}


def _same_force(key: Any, force: Any) -> bool:
    try:
        return abs(float(key) - float(force)) < 1e-9
    except (TypeError, ValueError):
        return str(key) == str(force)


def _mpc_rows(run: RunFiles) -> List[Variant]:
    return run.variants + [run.mpc_baseline] + list(run.mpc_extra or [])


def _closed_loop_section(params: Params, run: RunFiles) -> List[str]:
    lines = ["## Closed loop (Table I)", ""]
    rows_v = _mpc_rows(run)
    if all(v.mpc is None for v in rows_v) and run.push is None:
        return lines + [f"metrics/mpc: {NOT_RUN}", ""]
    classes = _mpc_classes(params, rows_v)
    if run.push is not None:
        classes += [c for c in params.classes if c in run.push["best_force"] and c not in classes]
    # the paper marks the classes never seen in training with an asterisk
    header = [f"{c}*" if c in params.classes and params.classes[c].split == "unseen" else c for c in classes]
    lines += ["All controllers on the same trials (object sizes and seeds from `mpc.seed`). Learned models: "
              "mean ± std over the seeds of `train.seeds`; classes marked * are unseen in training. "
              "The oracle runs only in a slow profile (`mpc.oracle: true`).", ""]
    rows = []
    for v in rows_v:
        if v.mpc is None:
            rows.append([v.label] + [NOT_RUN] * (len(MPC_METRICS) + 1))
            continue
        o = v.mpc["overall"]
        rows.append([v.label, fmt(o.get("trials"))] + [_cell(o, k) for k, _ in MPC_METRICS])
    lines += table(["Model", "trials"] + [t for _, t in MPC_METRICS], rows)
    for key, title in MPC_METRICS:
        lines += ["", f"{title}, per class:", ""]
        rows = []
        for v in rows_v:
            if v.mpc is None:
                rows.append([v.label] + [NOT_RUN] * (len(classes) + 1))
                continue
            per = v.mpc.get("classes") or {}
            cells = [_cell(per[c], key) if c in per else NOT_RUN for c in classes]
            rows.append([v.label] + cells + [_cell(v.mpc["overall"], key)])
        if key in ("success_rate", "time_to_cut_s"):
            if run.push is None:
                rows.append([PUSH_FILE[1]] + [NOT_RUN] * (len(classes) + 1))
            else:
                pushes = [best_push(run.push, c) for c in classes]
                cells = [NOT_RUN if b is None else f"{fmt(b[key])} ({fmt(b['force'])} N)" for b in pushes]
                rows.append([PUSH_FILE[1]] + cells + [MISSING_VALUE])
        lines += table(["Model"] + header + ["overall"], rows)
    lines += ["", f"{MISSING_VALUE}: the metrics file holds no value (e.g. mean cost and time to cut "
              "when no trial of the class succeeded). Best constant push: the force of the push ladder "
              "with the highest success (then the shortest time) per class, in brackets."]
    lines += [""] + _targets_section(params, run)
    return lines + [""]


def _class_value(v: Variant, c: str, key: str) -> Optional[float]:
    if v.mpc is None:
        return None
    value = ((v.mpc.get("classes") or {}).get(c) or {}).get(key)
    return None if value is None else float(value)


def _check_adder(checks: List[Dict[str, Any]], v: Variant) -> Callable[[str, str, Optional[bool]], None]:
    """``add(target, measured, met)`` appending one of ``v``'s target checks to ``checks``."""
    def add(target: str, measured: str, met: Optional[bool]) -> None:
        checks.append({"model": v.label, "target": target, "measured": measured, "met": met})
    return add


def target_checks(params: Params, run: RunFiles) -> List[Dict[str, Any]]:
    """Issue #13's targets for every learned variant, computed from the metrics files.

    Each check: ``{"model", "target", "measured", "met"}`` with ``met`` None when an input
    did not run.  Stiff and soft classes are ``report.stiff_classes`` / ``soft_classes``.
    """
    stiff, soft = list(params.report.stiff_classes), list(params.report.soft_classes)
    damping = next((v for v in run.mpc_extra or [] if v.name == MPC_EXTRA[0][0]), None)
    checks: List[Dict[str, Any]] = []
    for v in run.variants:
        add = _check_adder(checks, v)
        if v.mpc is None:
            add("all targets", NOT_RUN, None)
            continue
        classes = [c for c in params.classes if c in (v.mpc.get("classes") or {})]
        sr = {c: _class_value(v, c, "success_rate") for c in classes}
        low = [f"{c} {fmt(x)}" for c, x in sr.items() if x is None or x < TARGET_SUCCESS]
        add(f"success >= {fmt(TARGET_SUCCESS)} on every class",
            "all classes met" if not low else "short: " + ", ".join(low), not low and bool(classes))
        # stiff classes: above the best constant push, and above the damping-law MPC on some
        if run.push is None:
            add("stiff classes: success > best constant push", f"push.json {NOT_RUN}", None)
        else:
            cells, status = [], []
            for c in stiff:
                b, x = best_push(run.push, c), sr.get(c)
                if b is None or x is None or b["success_rate"] is None:
                    cells.append(f"{c} {NOT_RUN}")
                    status.append(None)
                else:
                    cells.append(f"{c} {fmt(x)} vs {fmt(b['success_rate'])}")
                    status.append(x > b["success_rate"])
            ok = False if False in status else (None if None in status else True)
            add("stiff classes: success > best constant push (every one)", "; ".join(cells), ok)
        if damping is None or damping.mpc is None:
            add(f"success > damping-law MPC on >= {TARGET_BEATS_DAMPING_LAW} stiff classes",
                f"damping_law {NOT_RUN}", None)
        else:
            pairs = [(c, sr.get(c), _class_value(damping, c, "success_rate")) for c in stiff]
            wins = [c for c, x, d in pairs if x is not None and d is not None and x > d]
            add(f"success > damping-law MPC on >= {TARGET_BEATS_DAMPING_LAW} stiff classes",
                f"{len(wins)} of {len(stiff)} (" + "; ".join(f"{c} {fmt(x)} vs {fmt(d)}" for c, x, d in pairs) + ")",
                len(wins) >= TARGET_BEATS_DAMPING_LAW)
        rev_stiff = [x for c in stiff if (x := _class_value(v, c, "saw_reversals")) is not None]
        rev_soft = [x for c in soft if (x := _class_value(v, c, "saw_reversals")) is not None]
        if rev_stiff and rev_soft:
            ms, mo = float(np.mean(rev_stiff)), float(np.mean(rev_soft))
            add(f"saw_reversals: stiff mean >= {fmt(TARGET_REVERSALS_STIFF)} and >= "
                f"{fmt(TARGET_REVERSALS_RATIO)} x soft mean", f"stiff {fmt(ms)}, soft {fmt(mo)}",
                ms >= TARGET_REVERSALS_STIFF and ms >= TARGET_REVERSALS_RATIO * mo)
        else:
            add("saw_reversals on stiff vs soft classes", NOT_RUN, None)
        if run.mpc_baseline.mpc is None:
            add("mean cost < tracking controller", f"tracking {NOT_RUN}", None)
        else:
            pairs = [(c, _class_value(v, c, "mean_cost"), _class_value(run.mpc_baseline, c, "mean_cost"))
                     for c in classes]
            better = [c for c, x, t in pairs if x is not None and t is not None and x < t]
            need = int(np.ceil(TARGET_COST_FRACTION * len(classes) - 1e-9))
            add(f"mean cost < tracking on >= {need} of {len(classes)} classes",
                f"{len(better)} of {len(classes)}", len(better) >= need)
    return checks


def _targets_section(params: Params, run: RunFiles) -> List[str]:
    checks = target_checks(params, run)
    if not checks:
        return []
    lines = ["### Targets (issue #13)", "",
             f"Stiff classes: {', '.join(params.report.stiff_classes)}; soft classes: "
             f"{', '.join(params.report.soft_classes)} (`report.stiff_classes` / `report.soft_classes`). "
             "Computed from the metrics above; *short* = the run falls short of the target.", ""]
    return lines + _checks_table(checks) + [""]


def _checks_table(checks: List[Dict[str, Any]]) -> List[str]:
    """A targets table: one row per ``{"model", "target", "measured", "met"}`` check."""
    verdict = {True: "met", False: "**short**", None: NOT_RUN}
    return table(["Model", "target", "measured", "verdict"],
                 [(c["model"], c["target"], c["measured"], verdict[c["met"]]) for c in checks])


def _push_section(params: Params, push: Optional[dict]) -> List[str]:
    """The constant-push ladder (``metrics/mpc/push.json``): success rate per force and class,
    the stiff classes (``report.stiff_classes``, a push should fail) and the soft ones."""
    lines = ["## Constant push baseline (no model, no sawing)", ""]
    if push is None:
        return lines + [f"metrics/mpc/push.json: {NOT_RUN}", ""]
    by_force = push.get("by_force")
    if not isinstance(by_force, dict) or not by_force:
        raise ReportError("metrics/mpc/push.json: no 'by_force' object")
    stiff, soft = params.report.stiff_classes, params.report.soft_classes
    present = {c for row in by_force.values() for c in row}
    classes = [c for c in list(stiff) + list(soft) if c in present]
    classes += [c for c in params.classes if c in present and c not in classes]
    mark = lambda c: f"{c} (stiff)" if c in stiff else f"{c} (soft)" if c in soft else c  # noqa: E731
    lines += ["f_r = (X set-point stiffness, 0, F) held with Ka = mpc.ka on the MPC's trials: success rate "
              "(time to cut, s) per force F and class. A push should fail on the stiff classes and cut the "
              "soft ones; the learned model's MPC has to find out that the stiff ones need sawing.", ""]
    rows = []
    for key in sorted(by_force, key=float):
        row = by_force[key]
        cells = []
        for c in classes:
            m = row.get(c)
            cells.append(NOT_RUN if m is None else f"{fmt(m.get('success_rate'))} ({fmt(m.get('time_to_cut_s'))})")
        rows.append([f"{key} N"] + cells)
    best = push.get("best_force") or {}
    rows.append(["best"] + [f"{fmt(best[c].get('force_n'))} N: {fmt(best[c].get('success_rate'))}" if c in best
                            else NOT_RUN for c in classes])
    lines += table(["F"] + [mark(c) for c in classes], rows)
    return lines + [""]


def _trial_sort_key(value: str) -> tuple:
    try:
        return (0, float(value), value)
    except ValueError:
        return (1, 0.0, value)


def first_trial(traj: Dict[str, List[str]], class_name: str) -> Optional[figures.Trajectory]:
    """The first trial (lowest trial id) of ``class_name`` in a trajectories table, time-sorted."""
    idx = [i for i, c in enumerate(traj["class"]) if c == class_name]
    if not idx:
        return None
    trial = min((traj["trial"][i] for i in idx), key=_trial_sort_key)
    rows = [i for i in idx if traj["trial"][i] == trial]
    t = np.asarray([traj["t"][i] for i in rows], dtype=float)
    order = np.argsort(t, kind="stable")
    col = lambda k: np.asarray([traj[k][i] for i in rows], dtype=float)[order]  # noqa: E731
    return figures.Trajectory("", t[order], col("p_y"), col("p_z"))


def _gif_lines(run: RunFiles, cls: str, out_dir: Path) -> List[str]:
    """The closed-loop GIFs of ``cls`` (first trial; knife, cross-section, force), one per model."""
    shown = []
    for v in run.variants + [run.mpc_baseline]:
        gif = run.gifs.get((v.name, cls))
        if gif is not None:
            shutil.copyfile(gif, out_dir / f"{v.name}_{cls}.gif")
            shown.append(f"![{v.label}: {cls}]({v.name}_{cls}.gif)")
    if not shown:
        return []
    return [f"{cls}, first trial as an animation (blade plane: knife, object cross-section with the cut part "
            "shaded light, reference force f_r): " + ", ".join(v.label for v in run.variants + [run.mpc_baseline]
                                                           if (v.name, cls) in run.gifs) + ".", "",
            " ".join(shown), ""]


def _sawing_section(params: Params, run: RunFiles, out_dir: Path) -> List[str]:
    lines = ["## Sawing trajectories (Fig. 4)", ""]
    rows_v = _mpc_rows(run)
    for cls in params.report.sawing_classes:
        trajs, missing = [], []
        for v in rows_v:
            tr = first_trial(v.trajectories, cls) if v.trajectories is not None else None
            if tr is None:
                missing.append(v.label)
                continue
            tr.label, tr.dashed = v.label, v.is_baseline
            trajs.append(tr)
        if not trajs:
            lines += [f"{cls}: {NOT_RUN}", ""]
            continue
        name = f"sawing_{cls}.png"
        figures.sawing_trajectories(cls, trajs, out_dir / name)
        lines += [f"{cls} (first trial of each model): p_y relative to the sawing centre, p_z above the board.",
                  "", f"![sawing {cls}]({name})", ""]
        lines += _gif_lines(run, cls, out_dir)
        if missing:
            lines += [f"{NOT_RUN}: {', '.join(missing)}", ""]
    return lines


def _mse(v: Variant, regime: str, role: str, h: str) -> Optional[float]:
    cell = ((v.evaluate or {}).get("test_mse_mm2", {}).get(regime, {}).get(role, {}) or {}).get(h)
    return None if cell is None else float(cell)


def _dips(curve: Optional[Sequence[float]]) -> List[str]:
    """Where an MSE-vs-horizon curve falls from one block to the next: ``["h1 a > h2 b", ...]``."""
    c = list(curve or [])
    return [f"h{i + 1} {fmt(c[i])} > h{i + 2} {fmt(c[i + 1])}" for i in range(len(c) - 1) if c[i + 1] < c[i]]


def _growth_curve(v: Variant) -> Tuple[Optional[Sequence[float]], str]:
    """The validation MSE-vs-horizon curve a variant's growth is judged on, and which windows
    it covers ("" = all): a ``next``-pairing variant's on the exploration windows alone, as its
    other targets, since on tracking windows its force input is the feedback of its target."""
    ev = v.evaluate or {}
    if v.pairing == "next" and (ev.get("val_mse_by_regime_mm2") or {}).get("exploration"):
        return ev["val_mse_by_regime_mm2"]["exploration"], "exploration"
    return ev.get("val_mse_by_horizon_mm2"), ""


def best_by_validation(run: RunFiles) -> Optional[Variant]:
    """The learned variant of lowest validation MSE over the first ``test_horizon`` blocks
    (the validation split holds seen classes only: the unseen ones choose nothing)."""
    H = run.test_horizon or 1
    scored = [(sum(c[:H]) / len(c[:H]), v) for v in run.variants
              if v.evaluate is not None and (c := v.evaluate.get("val_mse_by_horizon_mm2"))]
    return min(scored, key=lambda sv: sv[0])[1] if scored else None


def prediction_target_checks(run: RunFiles) -> List[Dict[str, Any]]:
    """Issue #12's prediction targets for every learned variant, from the evaluate files:
    better than constant velocity and the damping law at h1 and hH on seen and unseen classes
    (in both regimes; a ``next``-pairing variant in the exploration regime only, where its
    force input is not feedback), the validation MSE growing with the horizon, and the ranking
    Spearman >= 0.8 seen / 0.6 unseen (asked of :func:`best_by_validation` and LSTM-lr-c,
    so the other variants have no ranking check).  Each check:
    ``{"model", "target", "measured", "met"}``, ``met`` None when an input did not run."""
    hk = f"h{run.test_horizon}"
    bases = [b for b in (run.eval_baseline, run.damping_baseline) if b is not None and b.evaluate is not None]
    ranked = {PAPER_BEST} | ({best.name} if (best := best_by_validation(run)) is not None else set())
    checks: List[Dict[str, Any]] = []
    for v in run.variants:
        add = _check_adder(checks, v)
        if v.evaluate is None:
            add("all targets", NOT_RUN, None)
            continue
        regimes = ("exploration",) if v.pairing == "next" else REGIMES
        cells = [(r, ro, h) for r in regimes for ro in ("seen", "unseen") for h in ("h1", hk)
                 if _mse(v, r, ro, h) is not None and all(_mse(b, r, ro, h) is not None for b in bases)]
        lost = [f"{'/'.join(c)} vs {b.label.replace(' (baseline)', '')}" for c in cells for b in bases
                if not _mse(v, *c) < _mse(b, *c)]
        add(f"better than {' and '.join(b.label.replace(' (baseline)', '') for b in bases)} at h1 and {hk}, "
            f"seen and unseen, {'/'.join(regimes)}",
            f"{len(cells) * len(bases) - len(lost)} of {len(cells) * len(bases)}" + (f"; short: {'; '.join(lost)}"
                                                                                  if lost else ""),
            (not lost) if cells and bases else None)
        curve, judged_on = _growth_curve(v)
        dips = _dips(curve)
        # per regime too: a dip only in tracking is the feedback in the future f_r (block h-1's
        # f_r, an input from h = 2 on, carries p_{h-1})
        by_regime = v.evaluate.get("val_mse_by_regime_mm2") or {}
        regime_text = "; ".join(f"{r}: {', '.join(_dips(by_regime[r])) or 'monotone'}"
                                for r in REGIMES if by_regime.get(r))
        add("validation MSE grows with the horizon" + (f" ({judged_on} windows)" if judged_on else ""),
            f"{'; '.join(dips) or 'monotone'}" + (f" (per regime: {regime_text})" if regime_text else ""),
            None if not curve else not dips)
        if v.name not in ranked:  # asked of these two only; the ranking table shows every variant
            continue
        r = v.evaluate.get("ranking_spearman") or {}
        seen, unseen = r.get("seen"), r.get("unseen")
        add("ranking Spearman >= 0.8 seen, >= 0.6 unseen (asked of the best variant by validation MSE, "
            "and of LSTM-lr-c)",
            f"seen {fmt(seen)}, unseen {fmt(unseen)}",
            None if seen is None or unseen is None else bool(seen >= 0.8 and unseen >= 0.6))
    return checks


def _prediction_targets_section(run: RunFiles) -> List[str]:
    checks = prediction_target_checks(run)
    if not checks or run.test_horizon is None:
        return []
    return ["### Targets (issue #12)", "",
            "Computed from the metrics above; *short* = the run falls short of the target.", "",
            *_checks_table(checks), ""]


def claim_checks(run: RunFiles) -> List[Tuple[str, Optional[bool], str]]:
    """The paper's claims that this run can test, each ``(claim, reproduces, evidence)``
    computed from the run's files (None: the files needed are missing)."""
    paper = [v for v in run.variants if v.name in PAPER_VARIANTS and v.evaluate is not None]
    cells = [(r, ro, h) for r in REGIMES for ro in ("seen", "unseen") for h in ("h1", "h5")]
    cells = [c for c in cells if paper and all(_mse(v, *c) is not None for v in paper)]
    out: List[Tuple[str, Optional[bool], str]] = []
    # Table II: LSTM-lr-c is the best predictor
    best = {c: min(paper, key=lambda v: _mse(v, *c)) for c in cells}
    lost = [f"{'/'.join(c)}: {best[c].label}" for c in cells if best[c].name != PAPER_BEST]
    out.append(("LSTM-lr-c predicts best of the paper's variants (Table II)",
                None if not cells else not lost,
                "best in every cell" if cells and not lost else "; ".join(lost) or "no test MSE per regime"))
    # the learned models beat the baselines
    for base in (run.eval_baseline, run.damping_baseline, run.lagged_baseline, run.identified_baseline):
        if base is None:
            continue
        claim = f"The paper's variants predict better than {base.label.replace(' (baseline)', '')}"
        if base.evaluate is None or not cells:
            out.append((claim, None, "not run"))
            continue
        won = {v.label: [c for c in cells if _mse(v, *c) < _mse(base, *c)] for v in paper}
        n_won = sum(len(w) for w in won.values())
        detail = "; ".join(f"{label} {len(w)} of {len(cells)}" + (f" ({', '.join('/'.join(c) for c in w)})"
                                                                  if 0 < len(w) < len(cells) else "")
                           for label, w in won.items())
        out.append((claim, n_won == len(paper) * len(cells),
                    f"better in {n_won} of {len(paper) * len(cells)} (variant, regime/role/horizon) cells: {detail}"))
    # Fig. 3: the error grows with the horizon
    dips = []
    for v in run.variants:
        curve, judged_on = _growth_curve(v)
        dips += [f"{v.label}{f' ({judged_on})' if judged_on else ''} {d}" for d in _dips(curve)]
    out.append(("The validation error grows with the horizon (Fig. 3)",
                None if not any((v.evaluate or {}).get("val_mse_by_horizon_mm2") for v in run.variants) else not dips,
                "; ".join(dips) or "monotone for every variant"))
    # Fig. 2: D2 = {p, f_s, f_r} separates the classes better than D1 = {p, f_s}
    emb = run.embedding or {}
    d1, d2 = emb.get("d1_silhouette"), emb.get("d2_silhouette")
    out.append(("D2 separates the classes (silhouette > 0) and better than D1 (Fig. 2)",
                None if d1 is None or d2 is None else bool(d2 > max(d1, 0.0)),
                "not run" if d1 is None or d2 is None else f"silhouette D1 {fmt(d1)}, D2 {fmt(d2)}"))
    # Table I: the learned MPC cuts faster than the tracking controller
    track = (run.mpc_baseline.mpc or {}).get("overall", {}).get("time_to_cut_s")
    for v in run.variants:
        if v.name != PAPER_BEST:
            continue
        t = (v.mpc or {}).get("overall", {}).get("time_to_cut_s")
        out.append(("The MPC with LSTM-lr-c cuts faster than the tracking controller (Table I)",
                    None if t is None or track is None else bool(t < track),
                    "not run" if t is None or track is None else f"{fmt(t)} s against {fmt(track)} s"))
    return out


def _claims_section(run: RunFiles) -> List[str]:
    checks = claim_checks(run)
    rows = [(claim, "reproduces" if ok else "**does not reproduce**", evidence)
            for claim, ok, evidence in checks if ok is not None]
    untested = [claim for claim, ok, _ in checks if ok is None]
    lines = ["## The paper's claims in this run", ""]
    if rows:
        lines += ["Each row is computed from this run's files (test MSE per regime, role and horizon; the "
                  "validation MSE by horizon; the embedding; the closed loop).", "",
                  *table(("Claim", "verdict", "evidence"), rows), ""]
    if untested:  # the files a claim needs are missing (their sections say which)
        lines += [f"Not testable with this run's files: {'; '.join(untested)}.", ""]
    return lines


# --------------------------------------------------------------------------- the report
def write_report(params: Params, root: Path | str = ".", out_dir: Path | str = "reports") -> Path:
    """Write ``reports/`` from the run's files under ``root``; returns the markdown path."""
    root = Path(root)
    out_dir = Path(out_dir)
    if not out_dir.is_absolute():
        out_dir = root / out_dir
    run = load_run(params, root)  # every input read and checked before anything is written
    if out_dir.exists():
        shutil.rmtree(out_dir)  # no stale figure from an earlier run
    out_dir.mkdir(parents=True)
    lines = ["# cutting-dynamics: results of this run", "",
             "Every number and figure below is read from this run's `metrics/` and `plots/`; "
             f"inputs that do not exist are marked \"{NOT_RUN}\".", ""]
    # the paper's order: embedding (Fig. 2), MSE vs horizon (Fig. 3), test MSE (Table II),
    # closed loop (Table I, Fig. 4)
    lines += _claims_section(run)
    lines += _embedding_section(run, out_dir)
    lines += _horizon_section(run, out_dir)
    lines += _prediction_section(run)
    lines += _closed_loop_section(params, run)
    lines += _push_section(params, run.push)
    lines += _sawing_section(params, run, out_dir)
    lines += _params_section(params, run, package_versions())
    md = out_dir / "report.md"
    atomic_write_text(md, "\n".join(lines).rstrip("\n") + "\n")
    return md
