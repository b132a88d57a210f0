"""Models (sizes from M), saving/loading with the seed layout, and BlockWindows."""

import numpy as np
import pytest
import torch

from conftest import make_blocks_dir
from pipeline.data.datasets import BlocksFormatError, BlockWindows, window_loader, window_starts
from pipeline.models import build_model, list_seeds, load_model, save_model
from pipeline.models.io import ModelFormatError


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("M", [10, 4])
def test_forward_shapes_follow_block_size(arch, M):
    model = build_model(arch, M)
    y, state = model(torch.randn(3, 5, 9 * M))
    assert y.shape == (3, 5, 3 * M)
    y2, _ = model(torch.randn(3, 1, 9 * M), state)
    assert y2.shape == (3, 1, 3 * M)


def test_paper_sizes():
    lstm = build_model("lstm", 10)
    assert lstm.input_layer.in_features == lstm.input_layer.out_features == 90
    assert (lstm.lstm.hidden_size, lstm.lstm.num_layers) == (9, 2)
    assert lstm.output_layer.out_features == 30
    rnn = build_model("rnn", 10)
    fc = [m for m in rnn.modules() if isinstance(m, torch.nn.Linear)]
    assert len(fc) == 6
    assert (rnn.rnn.hidden_size, rnn.rnn.num_layers) == (30, 2)
    assert fc[0].in_features == 90 and fc[-1].out_features == 30
    assert set(rnn.param_groups()) == {"encoder", "transition", "decoder"}
    # the groups partition the parameters
    assert sum(len(g) for g in rnn.param_groups().values()) == len(list(rnn.parameters()))


def test_unknown_arch():
    with pytest.raises(ValueError, match="arch"):
        build_model("gru", 10)


def _info(seed):
    return {"name": "lstm", "label": "LSTM", "seed": seed, "history_blocks": 5}


def test_save_load_seed_layout(tmp_path):
    x = torch.randn(2, 3, 90)
    models = {}
    for seed in (3, 1):
        torch.manual_seed(seed)
        models[seed] = build_model("lstm", 10)
        save_model(tmp_path / "lstm" / f"seed{seed}", models[seed], _info(seed))
    assert list_seeds(tmp_path / "lstm") == [1, 3]
    first, info = load_model(tmp_path / "lstm")
    assert info["seed"] == 1 and info["arch"] == "lstm" and info["M"] == 10
    assert not first.training
    torch.testing.assert_close(first(x)[0], models[1](x)[0])
    m3, info3 = load_model(tmp_path / "lstm" / "seed3")
    assert info3["seed"] == 3
    torch.testing.assert_close(m3(x)[0], models[3](x)[0])
    m3b, _ = load_model(tmp_path / "lstm" / "seed3" / "model.pt")
    torch.testing.assert_close(m3b(x)[0], models[3](x)[0])


def test_load_errors_name_the_path(tmp_path):
    with pytest.raises(ModelFormatError, match=str(tmp_path)):
        load_model(tmp_path)
    bad = tmp_path / "seed0" / "model.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"not a model")
    with pytest.raises(ModelFormatError, match="model.pt"):
        load_model(tmp_path / "seed0")
    with pytest.raises(ValueError, match="info lacks"):
        save_model(tmp_path / "x", build_model("rnn", 10), {"name": "rnn"})


def test_window_starts_stay_inside_trials():
    starts, trial = window_starts(np.array([0, 5, 5, 9, 12]), 3)
    assert starts.tolist() == [0, 1, 2, 5, 6, 9]
    assert trial.tolist() == [0, 0, 0, 2, 2, 3]


def test_block_windows_items_and_batches(tmp_path):
    d = make_blocks_dir(tmp_path, trials={"train": 3, "val": 1, "test": 1}, blocks_per_trial=12, block_size=4)
    z = np.load(d / "train.npz")
    ds = BlockWindows(d / "train.npz", history=3, horizon=2)
    assert len(ds) == 3 * (12 - 5 + 1)
    h, f, c = ds[9]  # second trial, second window
    np.testing.assert_array_equal(h.numpy(), z["blocks"][13:16])
    np.testing.assert_array_equal(f.numpy(), z["blocks"][16:18])
    assert ds.classes[int(c)] == z["trial_class"][1]
    hb, fb, cb = ds[[0, 9, 23]]
    assert hb.shape == (3, 3, 4, 9) and fb.shape == (3, 2, 4, 9) and cb.shape == (3,)
    torch.testing.assert_close(hb[1], h)
    batches = list(window_loader(ds, 10, shuffle_seed=0))
    assert [len(b[0]) for b in batches] == [10, 10, 4]
    seen = torch.cat([b[0] for b in batches])
    assert not torch.equal(seen, ds[list(range(len(ds)))][0])  # shuffled
    assert len(BlockWindows(d / "train.npz", 3, 2, max_samples=5)) == 5
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_block_windows_errors(tmp_path):
    with pytest.raises(BlocksFormatError, match="nothere.npz"):
        BlockWindows(tmp_path / "nothere.npz", 5, 5)
    np.savez(tmp_path / "bad.npz", blocks=np.zeros((10, 4, 9), np.float32), trial_start=np.array([0, 4]),
             trial_class=np.array(["a"]))
    with pytest.raises(BlocksFormatError, match="bad.npz.*trial_start"):
        BlockWindows(tmp_path / "bad.npz", 2, 2)
    np.savez(tmp_path / "nokeys.npz", blocks=np.zeros((10, 4, 9), np.float32))
    with pytest.raises(BlocksFormatError, match="missing trial_start"):
        BlockWindows(tmp_path / "nokeys.npz", 2, 2)


@pytest.mark.parametrize("arch", ["lstm", "rnn"])
def test_single_block_step_equals_the_sequence_layer(arch):
    """The T = 1 fast path (per-layer cells) computes what nn.LSTM / nn.RNN compute."""
    torch.manual_seed(0)
    model = build_model(arch, 10)
    x = torch.randn(7, 4, 90)
    _, state = model(x[:, :3], None)
    y_fast, s_fast = model(x[:, 3:], state)  # T = 1 with a state: the cell path
    z = model.input_layer(x[:, 3:]).tanh() if arch == "lstm" else model.encoder(x[:, 3:])
    seq_layer = model.lstm if arch == "lstm" else model.rnn
    h_ref, s_ref = seq_layer(z, state)
    out = model.output_layer if arch == "lstm" else model.decoder
    torch.testing.assert_close(y_fast, out(h_ref), rtol=1e-5, atol=1e-6)
    for a, b in zip(s_fast if arch == "lstm" else [s_fast], s_ref if arch == "lstm" else [s_ref]):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    # gradients flow through the fast path (training uses it in every recursive step)
    y_fast.sum().backward()
    assert all(p.grad is not None for p in seq_layer.parameters())


def test_unreadable_blocks_file_is_named(tmp_path):
    bad = tmp_path / "val.npz"
    bad.write_bytes(b"not a zip archive")
    with pytest.raises(BlocksFormatError, match=r"val\.npz: not a readable blocks file"):
        BlockWindows(bad, history=2, horizon=2)
