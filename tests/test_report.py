"""The report stage on small generated metrics/plots: the tables carry exactly the numbers of
the files, missing inputs say "not run", and the output is byte-reproducible."""

import json
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.evaluation import report as rp

CLASSES = ["banana", "cake", "eggplant", "cheese"]


@pytest.fixture
def params():
    return load_params(PROJECT_ROOT, profiles=["test"], overrides=["train.seeds=[0,1]"])


def _write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def make_run(root: Path, rng: np.random.Generator, skip_eval=("lstm_c",), skip_mpc=("rnn",)) -> Dict[str, dict]:
    """Generated metrics and plots in the formats of the evaluate / mpc / preprocess stages."""
    truth: Dict[str, dict] = {"eval": {}, "mpc": {}, "curve": {}}
    names = ["rnn", "lstm", "lstm_c", "lstm_lr_c", "const_velocity"]
    for name in names:
        if name in skip_eval:
            continue
        curve = np.sort(rng.uniform(0.01, 2.0, 4))
        std = rng.uniform(0, 0.01, 4)
        test = {"seen": float(rng.uniform(0.1, 1)), "unseen": float(rng.uniform(0.1, 1)), "total": float(rng.uniform(0.1, 1))}
        m = {"test_mse_h2_mm2": test, "val_mse_by_horizon_mm2": curve.tolist(), "unit": "mm^2",
             "seeds": [0, 1], "horizon_error": "per block"}
        rows = ["horizon,horizon_s,mse_mm2" + (",mse_mm2_std" if name != "const_velocity" else "")]
        for h in range(4):
            rows.append(f"{h + 1},{0.05 * (h + 1):.2f},{float(curve[h])!r}" + (f",{float(std[h])!r}" if name != "const_velocity" else ""))
        if name == "const_velocity":
            m["seeds"] = []
        else:
            m["test_mse_h2_mm2_std"] = {k: v / 10 for k, v in test.items()}
        _write(root / "metrics" / "evaluate" / f"{name}.json", json.dumps(m))
        _write(root / "plots" / "evaluate" / f"{name}.csv", "\n".join(rows) + "\n")
        truth["eval"][name] = m
        truth["curve"][name] = curve
    for name in ["rnn", "lstm", "lstm_c", "lstm_lr_c", "tracking"]:
        if name in skip_mpc:
            continue

        def entry():
            return {"success_rate": float(rng.uniform()), "mean_cost": float(rng.uniform(0, 5)),
                    "time_to_cut_s": float(rng.uniform(2, 30)), "saw_amplitude_mm": float(rng.uniform(0, 20)),
                    "trials": 5}

        m = {"overall": entry(), "classes": {c: entry() for c in CLASSES if not (name == "lstm" and c == "cheese")}}
        _write(root / "metrics" / "mpc" / f"{name}.json", json.dumps(m))
        truth["mpc"][name] = m
        lines = ["class,trial,t,p_y,p_z,f_r_y,f_r_z"]
        for c in ("cake", "eggplant", "banana"):
            for trial in (1, 0):
                for k in range(20):
                    lines.append(f"{c},{trial},{k * 0.05:.2f},{0.01 * np.sin(k / 3):.5f},{0.04 - 0.002 * k:.4f},1.0,5.0")
        _write(root / "plots" / "mpc" / name / "trajectories.csv", "\n".join(lines) + "\n")
    _write(root / "metrics" / "embedding.json", json.dumps({"d1_silhouette": -0.05, "d2_silhouette": 0.31, "trials": 6}))
    _write(root / "metrics" / "velocity_lag.json",
           json.dumps({"velocity_lag": 0.2851, "time_constant_ms": 3.984, "fit_windows": 20000}))
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(1, 1))
    fig.savefig(root / "plots" / "embedding.png", metadata={"Software": None})
    plt.close(fig)
    _write(root / "data" / "blocks" / "meta.json", json.dumps({"block_size": 10, "splits": {"train": {"trials": 6}}}))
    return truth


def parse_tables(md: str) -> List[List[List[str]]]:
    """Every markdown table as a list of rows (header first, separator dropped)."""
    tables, current = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= {"-"} for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    if current:
        tables.append(current)
    return tables


def find_table(md: str, first_header: str, contains: str) -> Dict[str, List[str]]:
    for t in parse_tables(md):
        if t[0][0] == first_header and any(contains in h for h in t[0]):
            return {"header": t[0], **{row[0]: row[1:] for row in t[1:]}}
    raise AssertionError(f"no table with {first_header!r} / {contains!r}")


def num(cell: str) -> float:
    return float(cell.split("±")[0])


def test_tables_carry_the_numbers_of_the_files(tmp_path, params):
    truth = make_run(tmp_path, np.random.default_rng(0))
    md = rp.write_report(params, tmp_path, "reports").read_text()
    labels = {n: m.label for n, m in params.models.items()}

    assert ("The identified damping law's velocity lag (LSTM-DL's prior; metrics/velocity_lag.json): "
            "c = 0.2851, tau = -dt / ln c = 3.984 ms, fitted on 20000 training windows.") in md
    t2 = find_table(md, "Model", "Seen (mm^2)")
    for name, m in truth["eval"].items():
        label = labels.get(name, rp.EVAL_BASELINE[1])
        row = t2[label]
        for i, part in enumerate(("seen", "unseen", "total")):
            assert num(row[i]) == pytest.approx(m["test_mse_h2_mm2"][part], rel=1e-3)
            if name != "const_velocity":
                assert float(row[i].split("±")[1]) == pytest.approx(m["test_mse_h2_mm2_std"][part], rel=1e-3)
            else:
                assert "±" not in row[i]
    assert t2[labels["lstm_c"]][:3] == ["not run"] * 3  # missing file: not invented
    # the order of the rows is the params order, baseline last
    table_rows = [r[0] for r in [t for t in parse_tables(md) if "Seen (mm^2)" in t[0]][0][1:]]
    baselines = [rp.EVAL_BASELINE, rp.DAMPING_BASELINE, rp.LAGGED_BASELINE, rp.IDENTIFIED_BASELINE]
    assert table_rows == [labels[n] for n in params.models] + [label for _, label in baselines]

    curve = find_table(md, "h (blocks)", "(mm^2)")
    col = curve["header"].index(f"{labels['lstm_lr_c']} (mm^2)") - 1
    assert [num(curve[str(h)][col]) for h in range(1, 5)] == pytest.approx(truth["curve"]["lstm_lr_c"], rel=1e-3)

    overall = find_table(md, "Model", "trials")
    cost = find_table(md, "Model", "overall")  # first per-class table: success rate
    for name, m in truth["mpc"].items():
        label = labels.get(name, rp.MPC_BASELINE[1])
        assert num(overall[label][2]) == pytest.approx(m["overall"]["mean_cost"], rel=1e-3)
        assert num(overall[label][1]) == pytest.approx(m["overall"]["success_rate"], rel=1e-3)
        for c, v in m["classes"].items():
            col = cost["header"].index(c + ("*" if c == "cheese" else "")) - 1
            assert num(cost[label][col]) == pytest.approx(v["success_rate"], rel=1e-3)
    assert overall[labels["rnn"]] == ["not run"] * (len(rp.MPC_METRICS) + 1)
    assert cost[labels["lstm"]][cost["header"].index("cheese*") - 1] == "not run"
    # per-class tables list the classes in params order, unseen ones marked
    assert cost["header"][1:] == ["banana", "cake", "eggplant", "cheese*", "overall"]

    emb = find_table(md, "metric", "value")
    assert num(emb["d1_silhouette"][0]) == pytest.approx(-0.05) and num(emb["d2_silhouette"][0]) == pytest.approx(0.31)

    for f in ("mse_vs_horizon.png", "embedding.png", "sawing_cake.png", "sawing_eggplant.png"):
        assert (tmp_path / "reports" / f).stat().st_size > 0, f
    assert (tmp_path / "reports" / "embedding.png").read_bytes() == (tmp_path / "plots" / "embedding.png").read_bytes()
    assert "`train.seeds`: [0, 1]" in md and "| torch |" in md and "splits.train.trials" in md
    assert "mm^2" in md


def test_same_inputs_give_byte_identical_reports(tmp_path, params):
    make_run(tmp_path, np.random.default_rng(1))
    rp.write_report(params, tmp_path, "reports")
    first = {p.name: p.read_bytes() for p in (tmp_path / "reports").iterdir()}
    rp.write_report(params, tmp_path, "reports")
    second = {p.name: p.read_bytes() for p in (tmp_path / "reports").iterdir()}
    assert first == second and len(first) == 5


def test_missing_inputs_are_reported_as_not_run(tmp_path, params):
    md = rp.write_report(params, tmp_path, "reports").read_text()
    for what in ("metrics/evaluate: not run", "plots/evaluate: not run", "plots/embedding.png: not run",
                 "metrics/embedding.json: not run", "metrics/mpc: not run", "cake: not run",
                 "eggplant: not run", "data/blocks/meta.json: not run"):
        assert what in md, what
    assert sorted(p.name for p in (tmp_path / "reports").iterdir()) == ["report.md"]
    # nothing invented: no result table at all before the run's parameters
    assert parse_tables(md.split("## Run parameters")[0]) == []


def test_bad_inputs_are_refused_naming_the_file(tmp_path, params):
    make_run(tmp_path, np.random.default_rng(2))
    (tmp_path / "metrics" / "evaluate" / "lstm.json").write_text("{not json")
    with pytest.raises(rp.ReportError, match="lstm.json"):
        rp.write_report(params, tmp_path, "reports")
    assert not (tmp_path / "reports").exists()  # checked before anything is written
    make_run(tmp_path, np.random.default_rng(2))
    (tmp_path / "metrics" / "evaluate" / "rnn.json").write_text(json.dumps({"test_mse_h5_mm2": {}}))
    with pytest.raises(rp.ReportError, match="test horizon"):
        rp.write_report(params, tmp_path, "reports")
    (tmp_path / "metrics" / "evaluate" / "rnn.json").unlink()
    (tmp_path / "metrics" / "velocity_lag.json").write_text(json.dumps({"velocity_lag": "0.3"}))
    with pytest.raises(rp.ReportError, match="metrics/velocity_lag.json: needs numbers"):
        rp.write_report(params, tmp_path, "reports")
    (tmp_path / "metrics" / "velocity_lag.json").unlink()
    (tmp_path / "plots" / "mpc" / "lstm" / "trajectories.csv").write_text("class,t\ncake,0\n")
    with pytest.raises(rp.ReportError, match="trajectories.csv"):
        rp.write_report(params, tmp_path, "reports")
    bad = load_params(PROJECT_ROOT, profiles=["test"], overrides=["report.sawing_classes=[tomato]"])
    with pytest.raises(ParamsError, match="report.sawing_classes"):
        rp.write_report(bad, tmp_path, "reports")


def test_report_reads_what_the_evaluate_stage_writes(tmp_path, params):
    from conftest import make_blocks_dir
    from pipeline.evaluation.horizon import evaluate_variant

    blocks = make_blocks_dir(tmp_path / "data", blocks_per_trial=20)
    m = evaluate_variant(params, "const_velocity", blocks, tmp_path / "models",
                         tmp_path / "metrics" / "evaluate" / "const_velocity.json",
                         tmp_path / "plots" / "evaluate" / "const_velocity.csv")
    md = rp.write_report(params, tmp_path, "reports").read_text()
    key = f"test_mse_h{params.evaluate.test_horizon}_mm2"
    row = find_table(md, "Model", "Seen (mm^2)")[rp.EVAL_BASELINE[1]]
    assert [num(c) for c in row[:3]] == pytest.approx([m[key][p] for p in ("seen", "unseen", "total")], rel=1e-3)
    curve = find_table(md, "h (blocks)", "(mm^2)")
    assert [num(curve[str(h)][1]) for h in range(1, params.evaluate.max_horizon + 1)] == pytest.approx(
        m["val_mse_by_horizon_mm2"], rel=1e-3)
    assert (tmp_path / "reports" / "mse_vs_horizon.png").exists()


def test_regime_and_ranking_tables_carry_the_numbers(tmp_path, params):
    make_run(tmp_path, np.random.default_rng(1))
    path = tmp_path / "metrics" / "evaluate" / "lstm.json"
    m = json.loads(path.read_text())
    table = {r: {ro: {"h1": 0.1 + i + 0.01 * j, "h2": 0.2 + i + 0.01 * j} for j, ro in enumerate(("seen", "unseen", "total"))}
             for i, r in enumerate(("tracking", "exploration"))}
    m["test_mse_mm2"], m["test_mse_z_mm2"] = table, table
    m["ranking_spearman"] = {"seen": 0.81, "unseen": 0.62, "total": 0.7, "skipped": 1}
    path.write_text(json.dumps(m))
    rows = ["horizon,horizon_s,mse_mm2,mse_mm2_tracking,mse_mm2_exploration"]
    rows += [f"{h},{0.05 * h:.2f},{0.1 * h},{0.05 * h},{0.3 * h}" for h in range(1, 5)]
    _write(tmp_path / "plots" / "evaluate" / "lstm.csv", "\n".join(rows) + "\n")
    md = rp.write_report(params, tmp_path, "reports").read_text()
    label = params.models["lstm"].label
    regime = find_table(md, "Model", "exploration seen h1")
    assert num(regime[label][4]) == pytest.approx(1.1) and num(regime[label][7]) == pytest.approx(1.21)
    rank = find_table(md, "Model", "states skipped")
    assert [num(x) for x in rank[label][:3]] == [0.81, 0.62, 0.7] and rank[label][3] == "1"
    assert (tmp_path / "reports" / "mse_vs_horizon_exploration.png").exists()
    assert "mse_vs_horizon_exploration.png" in md
def _mpc_file(root: Path, name: str, classes: Dict[str, dict]) -> None:
    _write(root / "metrics" / "mpc" / f"{name}.json",
           json.dumps({"overall": {"success_rate": 1.0, "trials": 5}, "classes": classes}))


def test_closed_loop_targets_are_computed_from_the_files(tmp_path):
    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "report.stiff_classes=[eggplant,potato]", "report.soft_classes=[cake]"])
    c = lambda sr, cost, rev: {"success_rate": sr, "mean_cost": cost, "saw_reversals": rev}  # noqa: E731
    _mpc_file(tmp_path, "lstm_lr_c", {"cake": c(1.0, 1.0, 1.0), "eggplant": c(1.0, 2.0, 4.0), "potato": c(0.8, 3.0, 3.0)})
    _mpc_file(tmp_path, "lstm", {"cake": c(1.0, 9.0, 2.0), "eggplant": c(0.9, 9.0, 3.0), "potato": c(0.9, 9.0, 3.0)})
    _mpc_file(tmp_path, "tracking", {"cake": c(1.0, 5.0, 0.0), "eggplant": c(1.0, 5.0, 0.0), "potato": c(1.0, 1.0, 0.0)})
    _mpc_file(tmp_path, "damping_law", {"cake": c(1.0, 1.0, 0.0), "eggplant": c(0.6, 1.0, 0.0), "potato": c(0.6, 1.0, 0.0)})
    _write(tmp_path / "metrics" / "mpc" / "push.json", json.dumps({
        "best_force": {"cake": {"force_n": 4.0, "success_rate": 1.0, "time_to_cut_s": 1.0},
                       "eggplant": {"force_n": 12.0, "success_rate": 0.6, "time_to_cut_s": 3.0},
                       "potato": {"force_n": 12.0, "success_rate": 0.8, "time_to_cut_s": 3.0}},
        "by_force": {"4.0": {"cake": {"success_rate": 1.0, "time_to_cut_s": 1.0}},
                     "12.0": {"eggplant": {"success_rate": 0.6, "time_to_cut_s": 3.0},
                              "potato": {"success_rate": 0.8, "time_to_cut_s": 3.0}}}}))
    run = rp.load_run(params, tmp_path)
    checks = rp.target_checks(params, run)

    def check(model: str, word: str) -> dict:
        return next(ch for ch in checks if ch["model"] == model and word in ch["target"])

    lr = params.models["lstm_lr_c"].label
    lstm = params.models["lstm"].label
    assert check(lr, "every class")["met"] is False and "potato 0.8" in check(lr, "every class")["measured"]
    assert check(lstm, "every class")["met"] is True
    push = check(lr, "push")
    assert push["met"] is False and "potato 0.8 vs 0.8" in push["measured"]  # not strictly higher
    assert check(lr, "damping")["met"] is True and check(lr, "damping")["measured"].startswith("2 of 2")
    assert check(lr, "saw_reversals")["met"] is True and check(lr, "saw_reversals")["measured"] == "stiff 3.5, soft 1"
    assert check(lstm, "saw_reversals")["met"] is False  # 3 >= 3 but not >= 2 x 2
    cost = check(lr, "cost")
    assert cost["target"] == "mean cost < tracking on >= 3 of 3 classes" and cost["measured"] == "2 of 3"
    assert cost["met"] is False
    rnn = [ch for ch in rp.target_checks(params, run) if ch["model"] == params.models["rnn"].label]
    assert [ch["met"] for ch in rnn] == [None]  # not run: no verdict
    md = rp.write_report(params, tmp_path, "reports").read_text()
    assert "### Targets (issue #13)" in md and "**short**" in md
    table = find_table(md, "Model", "overall")  # success rate per class, with the best push row
    assert table[rp.PUSH_FILE[1]][table["header"].index("eggplant") - 1] == "0.6 (12 N)"


def test_stiff_and_soft_classes_are_validated():
    with pytest.raises(ParamsError, match="report.stiff_classes"):
        load_params(PROJECT_ROOT, profiles=["test"], overrides=["report.stiff_classes=[durian]"])
    with pytest.raises(ParamsError, match="report.soft_classes"):
        load_params(PROJECT_ROOT, profiles=["test"], overrides=["report.soft_classes=[eggplant]"])


def test_paper_claims_are_computed_from_the_files(tmp_path, params):
    """The claims table follows the numbers: make LSTM-lr-c the best everywhere and the
    curves monotone, then break each claim and see its verdict flip."""
    make_run(tmp_path, np.random.default_rng(3), skip_eval=())
    names = ["rnn", "lstm", "lstm_c", "lstm_lr_c", "const_velocity"]

    def set_mse(name, value, curve=None):
        path = tmp_path / "metrics" / "evaluate" / f"{name}.json"
        m = json.loads(path.read_text())
        m["test_mse_mm2"] = {r: {ro: {"h1": value, "h5": 2 * value} for ro in ("seen", "unseen", "total")}
                             for r in ("tracking", "exploration")}
        if curve is not None:
            m["val_mse_by_horizon_mm2"] = curve
        path.write_text(json.dumps(m))

    for i, name in enumerate(names):  # lstm_lr_c 0.4 is the best variant, constant velocity 0.9 the worst
        set_mse(name, {"lstm_lr_c": 0.4, "const_velocity": 0.9}.get(name, 0.5 + 0.01 * i), [0.1, 0.2, 0.3])

    def verdicts():
        return {claim: ok for claim, ok, _ in rp.claim_checks(rp.load_run(params, tmp_path))}

    v = verdicts()
    assert v["LSTM-lr-c predicts best of the paper's variants (Table II)"] is True
    assert v["The paper's variants predict better than Constant velocity"] is True
    assert v["The validation error grows with the horizon (Fig. 3)"] is True
    assert v["D2 separates the classes (silhouette > 0) and better than D1 (Fig. 2)"] is True  # -0.05 / 0.31
    assert v["The paper's variants predict better than Damping law"] is None  # no damping-law file
    set_mse("lstm", 0.3, [0.2, 0.1, 0.3])  # LSTM now best, and its curve dips
    set_mse("const_velocity", 0.35)  # beats every variant but LSTM
    v = verdicts()
    assert v["LSTM-lr-c predicts best of the paper's variants (Table II)"] is False
    assert v["The validation error grows with the horizon (Fig. 3)"] is False
    assert v["The paper's variants predict better than Constant velocity"] is False
    md = rp.write_report(params, tmp_path, "reports").read_text()
    assert "## The paper's claims in this run" in md and "**does not reproduce**" in md
    assert "better in 8 of 32" in md  # LSTM's 8 cells only


def test_prediction_targets_are_computed_from_the_files(tmp_path, params):
    """Issue #12's targets follow the numbers; a next-pairing variant is judged on the
    exploration cells only (its tracking cells measure the tracking controller's feedback)."""
    make_run(tmp_path, np.random.default_rng(4), skip_eval=())
    hk = f"h{params.evaluate.test_horizon}"

    def set_eval(name, tracking, exploration, curve=(0.001, 0.002, 0.003), ranking=(0.9, 0.7)):
        src = tmp_path / "metrics" / "evaluate" / "lstm.json"
        m = json.loads(src.read_text())
        m["test_mse_mm2"] = {r: {ro: {"h1": v, hk: 2 * v} for ro in ("seen", "unseen", "total")}
                             for r, v in (("tracking", tracking), ("exploration", exploration))}
        m["val_mse_by_horizon_mm2"] = list(curve)
        m["ranking_spearman"] = {"seen": ranking[0], "unseen": ranking[1], "total": 0.8, "skipped": 0}
        _write(tmp_path / "metrics" / "evaluate" / f"{name}.json", json.dumps(m))

    set_eval("const_velocity", 0.9, 0.9)
    set_eval("damping_law", 0.3, 0.3)
    set_eval("lstm", 0.2, 0.2)
    set_eval("lstm_next", 5.0, 0.25, curve=(0.01, 0.02, 0.03), ranking=(0.85, 0.65))

    def verdicts(name):
        label = params.models[name].label
        return [c["met"] for c in rp.prediction_target_checks(rp.load_run(params, tmp_path)) if c["model"] == label]

    # the ranking target is asked of the best variant by validation MSE (lstm) and of LSTM-lr-c
    assert rp.best_by_validation(rp.load_run(params, tmp_path)).name == "lstm"
    assert verdicts("lstm") == [True, True, True]
    assert verdicts("lstm_next") == [True, True]  # its 5.0 tracking cells are not counted; no ranking check
    assert len(verdicts("lstm_lr_c")) == 3 and len(verdicts("rnn")) == 2
    set_eval("lstm", 0.2, 0.35, curve=(0.002, 0.001, 0.003), ranking=(0.9, 0.5))  # loses on exploration, dips, ranks badly
    assert verdicts("lstm") == [False, False, False]
    set_eval("lstm_next", 0.1, 0.31, curve=(0.0005, 0.001, 0.002))  # worse than the damping law where judged; the best
    assert rp.best_by_validation(rp.load_run(params, tmp_path)).name == "lstm_next"
    assert verdicts("lstm_next")[0] is False and len(verdicts("lstm_next")) == 3 and len(verdicts("lstm")) == 2
    md = rp.write_report(params, tmp_path, "reports").read_text()
    assert "### Targets (issue #12)" in md and "exploration/seen/h1 vs Damping law" in md
    # a next-pairing variant's growth is judged on its exploration windows: a dip on the tracking
    # ones (its leak) does not count, a dip on the exploration ones does
    path = tmp_path / "metrics" / "evaluate" / "lstm_next.json"
    m = json.loads(path.read_text())
    m["val_mse_by_horizon_mm2"] = [0.03, 0.02, 0.04]
    m["val_mse_by_regime_mm2"] = {"tracking": [0.05, 0.03, 0.06], "exploration": [0.01, 0.02, 0.03]}
    _write(path, json.dumps(m))
    growth = [c for c in rp.prediction_target_checks(rp.load_run(params, tmp_path))
              if c["model"] == "LSTM-next" and c["target"].startswith("validation MSE grows")]
    assert [c["met"] for c in growth] == [True] and "(exploration windows)" in growth[0]["target"]
    growth_claim = "The validation error grows with the horizon (Fig. 3)"
    assert "LSTM-next" not in {c: t for c, _, t in rp.claim_checks(rp.load_run(params, tmp_path))}[growth_claim]
    m["val_mse_by_regime_mm2"]["exploration"] = [0.02, 0.01, 0.03]
    _write(path, json.dumps(m))
    assert [c["met"] for c in rp.prediction_target_checks(rp.load_run(params, tmp_path))
            if c["model"] == "LSTM-next" and c["target"].startswith("validation MSE grows")] == [False]
    checks = {claim: (ok, text) for claim, ok, text in rp.claim_checks(rp.load_run(params, tmp_path))}
    assert checks[growth_claim][0] is False and "LSTM-next (exploration) h1" in checks[growth_claim][1]
