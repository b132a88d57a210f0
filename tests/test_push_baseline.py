"""The constant-push baseline (stage ``mpc_push``) on the test profile."""

import json

import pytest

from pipeline.config import PROJECT_ROOT, ParamsError, load_params
from pipeline.evaluation.closed_loop import plan_trials, push_forces, run_push_stage


def test_push_forces_add_the_top_of_the_fz_box():
    params = load_params(PROJECT_ROOT, profiles=["test"], overrides=["mpc.push.forces=[4.0, 8.0]",
                                                                       "mpc.sampling.fz=[0.0, 18.0]"])
    assert push_forces(params) == [4.0, 8.0, 18.0]
    top = load_params(PROJECT_ROOT).mpc.sampling.fz[1]
    assert push_forces(load_params(PROJECT_ROOT)) == sorted({4.0, 8.0, 12.0, 16.0, 20.0, top})  # with the top of the f_z box


def test_push_stage_writes_the_ladder(tmp_path):
    params = load_params(PROJECT_ROOT, profiles=["test"],
                         overrides=["mpc.push.forces=[6.0]", "mpc.sampling.fz=[0.0, 12.0]"])
    metrics = run_push_stage(params, root=tmp_path)
    written = json.loads((tmp_path / "metrics" / "mpc" / "push.json").read_text())
    assert written == json.loads(json.dumps(metrics))
    assert written["forces"] == [6.0, 12.0]
    assert set(written["by_force"]) == {"6", "12"}
    classes = {s.class_name for s in plan_trials(params)}
    for row in written["by_force"].values():
        assert set(row) == classes
        for m in row.values():
            assert 0.0 <= m["success_rate"] <= 1.0 and m["trials"] == params.mpc.trials_per_class
            assert (m["time_to_cut_s"] is None) == (m["success_rate"] == 0.0)
    # The best force of a class is one of the ladder's, with that force's success rate.
    for c, best in written["best_force"].items():
        assert best["success_rate"] == written["by_force"][f"{best['force_n']:g}"][c]["success_rate"]
    assert (tmp_path / "plots" / "mpc" / "push" / "trials.json").exists()
    # The soft cake cuts within the test profile's 3 s at 12 N.
    assert written["by_force"]["12"]["cake"]["success_rate"] == 1.0


def test_report_class_lists_are_validated():
    with pytest.raises(ParamsError, match="report.stiff_classes"):
        load_params(PROJECT_ROOT, overrides=["report.stiff_classes=[tomato]"])
    with pytest.raises(ParamsError, match="report.soft_classes"):
        load_params(PROJECT_ROOT, overrides=["report.soft_classes=[tomato]"])


def test_report_push_table():
    from pipeline.evaluation.report import NOT_RUN, _push_section

    params = load_params(PROJECT_ROOT)
    assert NOT_RUN in "\n".join(_push_section(params, None))
    push = {"by_force": {"4": {"cake": {"success_rate": 1.0, "time_to_cut_s": 7.5, "trials": 5},
                                "eggplant": {"success_rate": 0.0, "time_to_cut_s": None, "trials": 5}},
                         "20": {"cake": {"success_rate": 1.0, "time_to_cut_s": 1.4, "trials": 5},
                                "eggplant": {"success_rate": 0.2, "time_to_cut_s": 30.0, "trials": 5}}},
            "best_force": {"cake": {"force_n": 20.0, "success_rate": 1.0, "time_to_cut_s": 1.4},
                           "eggplant": {"force_n": 20.0, "success_rate": 0.2, "time_to_cut_s": 30.0}}}
    text = "\n".join(_push_section(params, push))
    assert "eggplant (stiff)" in text and "cake (soft)" in text
    rows = [line for line in text.splitlines() if line.startswith("| 4 N") or line.startswith("| 20 N")]
    assert len(rows) == 2 and rows[0].startswith("| 4 N") and rows[1].startswith("| 20 N")  # numeric order
    assert "0.2 (30" in rows[1] and "20 N: 1" in text


def test_a_stalled_push_ends_early_with_the_same_trajectory():
    """A pepper under a 4 N push stops descending at the skin: with the stall rule the trial
    ends there as ``stalled`` (the last ``stall_s`` descended less than ``stall_mm``); without
    it the same trial runs on to the timeout along the same trajectory."""
    from pipeline.evaluation.closed_loop import TrialRunner

    def run(stall_s):
        params = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
            "mpc.timeout_s=4.0", f"mpc.push.stall_s={stall_s}", "mpc.push.stall_mm=0.1"])
        spec = next(s for s in plan_trials(params) if s.class_name == "pepper")
        runner = TrialRunner(params, "push", None, push_force=4.0)
        try:
            return runner.run(spec)
        finally:
            runner.close()

    stalled, full = run(1.0), run(0.0)
    assert stalled.outcome == "stalled" and full.outcome == "timeout" and full.time_s == pytest.approx(4.0)
    assert 1.0 < stalled.time_s < 4.0 and stalled.time_to_cut_s is None
    n, window = len(stalled.p_z), 200  # 1 s at 200 Hz
    assert stalled.p_z[n - 1 - window] - stalled.p_z[-1] < 1e-4 <= (stalled.p_z[:n - 1 - window]
                                                                  - stalled.p_z[window:n - 1]).min()
    assert (stalled.p_z == full.p_z[:n]).all() and (stalled.f_r_z == full.f_r_z[:n]).all()
