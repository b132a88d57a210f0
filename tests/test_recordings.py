"""Import of real recordings: parsing, alignment + 200 Hz resampling, gaps, descriptions, errors.

All input files are written here in the published format (never read from /work/shared).
"""

import logging

import numpy as np
import pytest

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.data.preprocess import preprocess, trials_dir_for
from pipeline.data.recordings import RecordingFormatError, import_recordings, read_descriptions
from pipeline.data.trial import load_trial, trial_paths
from pipeline.recordings.__main__ import main as cli

T0 = 1_588_764_819_000_000_000  # ns, like the real stamps
HEADERS = {
    "positions": "%time,field.header.seq,field.header.stamp,field.header.frame_id,field.vector.x,field.vector.y,field.vector.z",
    "f_ref": "%time,field.header.seq,field.header.stamp,field.header.frame_id,field.vector.x,field.vector.y,field.vector.z",
    "forces": "%time,field.header.seq,field.header.stamp,field.header.frame_id,field.wrench.force.x,"
              "field.wrench.force.y,field.wrench.force.z,field.wrench.torque.x,field.wrench.torque.y,field.wrench.torque.z",
    "trajectory": "%time,field.data",
}


def signal(name, t):
    """Test signals linear in t, so linear interpolation reproduces them exactly."""
    if name == "positions":
        return np.stack([0.5 + 0.001 * t, -0.2 + 0.01 * t, 0.21 - 0.004 * t], axis=1)
    if name == "forces":
        return np.stack([0.01 * t, -0.5 + 0.2 * t, 0.4 + 1.5 * t, 0 * t, 0 * t, 0 * t], axis=1)
    if name == "f_ref":
        return np.stack([-0.2 + 0 * t, -30.0 + 2.0 * t, 24.0 - 1.0 * t], axis=1)
    raise KeyError(name)


def stamps(rng, start_s, end_s, gap=None):
    """Irregular stamps (~170-330 Hz, jitter) in [start, end] s; ``gap=(a, b)`` leaves a hole."""
    t, out = start_s, []
    while t < end_s:
        out.append(t)
        t += rng.uniform(0.003, 0.006)
    out = np.array(out)
    if gap is not None:
        out = out[(out < gap[0]) | (out > gap[1])]
    return out


def write_folder(root, rel, rng, duration=3.0, gap=None, offsets=(0.0, 0.002, 0.004)):
    """One trial folder; the three measured topics start at different times (unaligned)."""
    folder = root / rel
    folder.mkdir(parents=True)
    for name, off in zip(("positions", "forces", "f_ref"), offsets):
        t = stamps(rng, off, duration + off, gap if name == "forces" else None)
        v = signal(name, t)
        lines = [HEADERS[name]]
        for i, (ti, row) in enumerate(zip(t, v)):
            ns = T0 + int(round(ti * 1e9))
            lines.append(",".join([str(ns), str(i), str(ns - 100), ""] + [repr(float(x)) for x in row]))
        (folder / f"{name}.txt").write_text("\n".join(lines) + "\n\n")  # trailing blank line, as real files
    # the sawing set-point: a new value every 0.5 s, first published at 0.3 s
    ts = np.arange(0.3, duration, 0.5)
    lines = [HEADERS["trajectory"]] + [f"{T0 + int(round(x * 1e9))},{-0.2 + 0.01 * k}" for k, x in enumerate(ts)]
    (folder / "trajectory.txt").write_text("\n".join(lines) + "\n")
    return folder


@pytest.fixture()
def src(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "src"
    write_folder(root, "06_05/06", rng)
    write_folder(root, "06_05/12", rng, duration=4.0, gap=(1.5, 1.58))  # an 80 ms hole in forces
    write_folder(root, "12_05/25", rng)  # no descriptions row
    (root / "descriptions.csv").write_bytes(
        "Folder name;Ka;Duration (s);Sawing range (m);Repetitions;Z decrements (m);Object\r\n"
        "06_05/06;0,005;2;0,03;1;0,02;carrot\r\n"
        "06_05/12;0,01;3;0,04;2;0,01;Potato\r\n".encode())
    return root


def test_import_aligns_and_resamples_onto_a_uniform_200hz_grid(src, tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        summary = import_recordings(src, tmp_path / "out")
    files = [p.relative_to(tmp_path / "out").as_posix() for p in trial_paths(tmp_path / "out")]
    assert files == ["carrot/06_05_06.npz", "potato/06_05_12_s1.npz", "potato/06_05_12_s2.npz",
                     "unknown/12_05_25.npz"]
    tr = load_trial(tmp_path / "out" / "carrot" / "06_05_06.npz")
    np.testing.assert_allclose(np.diff(tr.t), 0.005, atol=1e-12)
    assert tr.t[0] == 0.0
    # common span: starts at the latest first stamp (f_ref, offset 4 ms), ends inside all topics
    start = tr.meta["start_ns"]
    abs_t = (start - T0) * 1e-9 + tr.t
    assert abs_t[0] >= 0.004 and abs_t[-1] <= 3.0
    assert 2.9 < tr.t[-1] < 3.0
    # linear signals are reproduced exactly at the grid times
    np.testing.assert_allclose(tr.p, signal("positions", abs_t), atol=1e-9)
    np.testing.assert_allclose(tr.f_s, signal("forces", abs_t)[:, :3], atol=1e-9)
    np.testing.assert_allclose(tr.f_r, signal("f_ref", abs_t), atol=1e-9)
    # p_d: Y held from the last set-point (NaN before the first at 0.3 s), X and Z NaN
    assert np.isnan(tr.p_d[:, [0, 2]]).all()
    before = abs_t < 0.3
    assert np.isnan(tr.p_d[before, 1]).all()
    k = np.floor((abs_t[~before] - 0.3) / 0.5 + 1e-9)
    np.testing.assert_allclose(tr.p_d[~before, 1], -0.2 + 0.01 * k, atol=1e-12)
    # meta from the descriptions row (decimal commas)
    m = tr.meta
    assert m["class"] == "carrot" and m["source"] == "recording" and m["folder"] == "06_05/06"
    assert m["ka"] == 0.005 and m["sawing_range_m"] == 0.03 and m["z_decrement_m"] == 0.02
    assert m["repetitions"] == 1 and m["duration_s"] == 2.0
    assert 2.5 < m["max_gap_ms"] < 7.0
    # warnings: the folder without a row, and every trial's largest gap
    assert "12_05/25" in caplog.text and "unknown" in caplog.text
    assert "largest gap" in caplog.text
    text = summary.text()
    assert "carrot" in text and "potato" in text and "unknown" in text


def test_a_long_gap_splits_the_trial(src, tmp_path):
    import_recordings(src, tmp_path / "out")
    s1 = load_trial(tmp_path / "out" / "potato" / "06_05_12_s1.npz")
    s2 = load_trial(tmp_path / "out" / "potato" / "06_05_12_s2.npz")
    assert s1.meta["segments"] == 2 and s1.meta["class"] == "potato"
    end1 = (s1.meta["start_ns"] - T0) * 1e-9 + s1.t[-1]
    start2 = (s2.meta["start_ns"] - T0) * 1e-9
    assert end1 < 1.5 and start2 > 1.58  # no sample is interpolated across the hole
    assert s1.meta["max_gap_ms"] < 50 and s2.meta["max_gap_ms"] < 50
    # a threshold above the hole keeps one trial and reports the gap
    summary = import_recordings(src, tmp_path / "out2", max_gap_s=0.2)
    one = [it.trial for it in summary.trials if it.trial.meta["folder"] == "06_05/12"]
    assert len(one) == 1 and one[0].meta["max_gap_ms"] > 79
    # segments shorter than min_segment_s are dropped
    summary = import_recordings(src, tmp_path / "out3", min_segment_s=2.0)
    assert summary.dropped == ["06_05_12_s1"]


def test_a_folder_without_set_point_imports_and_other_topics_are_ignored(src, tmp_path, caplog):
    """The published campaign's folders also hold ``velocities.txt`` and some Ka far below the
    shared ones (1e-4); a folder missing ``trajectory.txt`` still gives its measured signals."""
    folder = src / "06_05" / "06"
    (folder / "trajectory.txt").unlink()
    (folder / "velocities.txt").write_text("not,a,topic,we,read\n1,2\n")
    desc = src / "descriptions.csv"
    desc.write_bytes(desc.read_bytes().replace(b"06_05/06;0,005;", b"06_05/06;0,0001;"))
    with caplog.at_level(logging.WARNING):
        import_recordings(src, tmp_path / "out")
    tr = load_trial(tmp_path / "out" / "carrot" / "06_05_06.npz")
    assert "06_05/06: no trajectory.txt" in caplog.text.replace("\\", "/")
    assert np.isnan(tr.p_d).all() and "no trajectory.txt" in tr.meta["p_d"]
    assert tr.meta["ka"] == 1e-4
    abs_t = (tr.meta["start_ns"] - T0) * 1e-9 + tr.t
    np.testing.assert_allclose(tr.p, signal("positions", abs_t), atol=1e-9)
    np.testing.assert_allclose(tr.f_r, signal("f_ref", abs_t), atol=1e-9)


def test_descriptions_parse_decimal_commas(src):
    d = read_descriptions(src / "descriptions.csv")
    assert set(d) == {"06_05/06", "06_05/12"}
    assert d["06_05/12"].ka == 0.01 and d["06_05/12"].object == "potato" and d["06_05/12"].repetitions == 2


def _corrupt(path, lineno, text):
    lines = path.read_text().split("\n")
    lines[lineno - 1] = text
    path.write_text("\n".join(lines))


def test_non_numeric_field_stops_with_path_and_line(src, tmp_path):
    f = src / "06_05" / "12" / "forces.txt"
    _corrupt(f, 7, f"{T0 + 30_000_000},6,{T0},,0.1,zero,0.3,0,0,0")
    with pytest.raises(RecordingFormatError, match=r"06_05/12/forces\.txt:7: field\.wrench\.force\.y 'zero'"):
        import_recordings(src, tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing written, not even the good folders


def test_wrong_column_count_and_bad_header_stop_with_path_and_line(src, tmp_path):
    f = src / "06_05" / "06" / "positions.txt"
    good = f.read_text()
    _corrupt(f, 4, f"{T0 + 10_000_000},3,{T0},,0.5,-0.2")
    with pytest.raises(RecordingFormatError, match=r"06_05/06/positions\.txt:4: 6 columns, the header has 7"):
        import_recordings(src, tmp_path / "out")
    f.write_text(good.replace("%time", "time", 1))
    with pytest.raises(RecordingFormatError, match=r"positions\.txt:1: bad header"):
        import_recordings(src, tmp_path / "out")
    f.write_text(good.replace("field.vector.z", "field.vector.w", 1))
    with pytest.raises(RecordingFormatError, match=r"positions\.txt:1: bad header: no column\(s\) field\.vector\.z"):
        import_recordings(src, tmp_path / "out")
    d = src / "descriptions.csv"
    d.write_text(d.read_text().replace("0,01;3;", "0,01;three;"))
    f.write_text(good)
    with pytest.raises(RecordingFormatError, match=r"descriptions\.csv:3: Duration \(s\) 'three'"):
        import_recordings(src, tmp_path / "out")


def test_non_increasing_stamps_stop_with_path_and_line(src, tmp_path):
    f = src / "06_05" / "06" / "f_ref.txt"
    lines = f.read_text().split("\n")
    lines[9] = lines[7]  # line 10 repeats line 8's stamp
    f.write_text("\n".join(lines))
    with pytest.raises(RecordingFormatError, match=r"f_ref\.txt:10: %time does not increase"):
        import_recordings(src, tmp_path / "out")


def test_cli_prints_a_summary_and_fails_cleanly(src, tmp_path, capsys):
    assert cli(["import", str(src), str(tmp_path / "out"), "-q"]) == 0
    out = capsys.readouterr().out
    assert "carrot" in out and "total" in out and "largest gap" in out
    assert cli(["import", str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err == f"error: {tmp_path / 'missing'}: recordings directory not found\n"


def test_imported_recordings_preprocess_with_roles_from_params(src, tmp_path):
    import_recordings(src, tmp_path / "data" / "recordings")
    p = load_params(PROJECT_ROOT, profiles=["test"], overrides=[
        "preprocess.source=recordings", "models.lstm_next=null",  # recordings have no exploration trials
        "preprocess.recordings.roles={carrot: seen, potato: unseen}", "preprocess.recordings.val_fraction=0.0"])
    res = preprocess(p, trials_dir_for(p, tmp_path), tmp_path / "blocks")
    assert res.splits["train"].trial_id.tolist() == ["06_05_06"]
    assert sorted(res.splits["test"].trial_id.tolist()) == ["06_05_12_s1", "06_05_12_s2"]
    assert res.meta["source"] == "recordings" and res.splits["val"].n_trials == 0
    assert set(res.splits["test"].trial_role.tolist()) == {"unseen"}
