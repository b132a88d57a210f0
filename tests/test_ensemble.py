"""The seeds of a variant trained at once: the fused rollout's gradients equal autograd's, a
member's numbers do not depend on its ensemble, each member sees its own shuffle, and each
seed's DVCLive logger gets only its own metrics."""

import copy

import pytest
import torch

from pipeline.data.datasets import EnsembleBatches, EpochShuffle
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.fused import model_weights
from pipeline.models.module import member_losses
from pipeline.models.optimizer import Adam
from pipeline.models.registry import build_model
from pipeline.models.rollout import rollout

M = 4


def _members(arch, n, dtype=torch.float64, pairing="paper"):
    out = []
    for seed in range(n):
        torch.manual_seed(seed)
        m = build_model(arch, M, pairing=pairing)
        if arch == "lstm_dl":  # its output layer starts at zero: give the residual a gradient path
            torch.nn.init.normal_(m.output_layer.weight, std=0.3)
        out.append(m.to(dtype))
    return out


def _batch(E, B, L, H, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(E, B, L, M, 9, generator=g, dtype=dtype),
            torch.randn(E, B, H, M, 9, generator=g, dtype=dtype))


@pytest.mark.parametrize("arch,pairing", [("lstm", "paper"), ("lstm_dl", "paper"), ("rnn", "paper"),
                                          ("lstm", "next"), ("rnn", "next")])
@pytest.mark.parametrize("L,H", [(2, 1), (3, 4)])
def test_rollout_and_gradients_equal_autograd(arch, pairing, L, H):
    members = _members(arch, 3, pairing=pairing)
    history, future = _batch(3, 5, L, H)
    ref_losses = torch.stack([
        ((rollout(m, history[e], future[e, ..., 6:9]) - future[e, ..., :3]) ** 2).mean()
        for e, m in enumerate(members)])
    ref_losses.sum().backward()

    ens = SeedEnsemble([copy.deepcopy(m) for m in members])
    assert ens.fused
    losses = member_losses(ens, history, future)
    torch.testing.assert_close(losses, ref_losses.detach(), rtol=1e-12, atol=1e-14)
    losses.sum().backward()
    if ens.fused:  # member e's slice of each stacked parameter against its own model's gradient
        for e, m in enumerate(members):
            for w, stacked in zip(model_weights(m), ens.weights):
                torch.testing.assert_close(stacked.grad[e], w.grad, rtol=1e-10, atol=1e-13)


def test_unfused_models_train_through_autograd():
    members = [build_model("rnn", M).double() for _ in range(2)]
    for m in members:  # a recurrence the fused rollout does not compute
        m.rnn = torch.nn.RNN(m.rnn.input_size, m.rnn.hidden_size, m.rnn.num_layers, nonlinearity="relu",
                             batch_first=True).double()
    history, future = _batch(2, 5, 3, 2)
    ref = torch.stack([((rollout(m, history[e], future[e, ..., 6:9]) - future[e, ..., :3]) ** 2).mean()
                       for e, m in enumerate(members)])
    ens = SeedEnsemble(members)
    assert not ens.fused and ens.members() == members
    torch.testing.assert_close(member_losses(ens, history, future), ref)


@pytest.mark.parametrize("arch", ["lstm", "rnn", "lstm_dl"])
@pytest.mark.parametrize("B", [16, 13, 7])
def test_member_results_do_not_depend_on_the_ensemble(arch, B):
    """Bit for bit: the seeds' grouping into processes must not change the files.  At the
    training's one thread (train.num_threads): with more, ATen splits a reduction such as a
    bias gradient's sum by the tensor's size, so a member's last bits follow its ensemble.
    An odd batch (an epoch's last, partial batch: 43 windows for LSTM-next's default data)
    puts a member's slice of the stacked activations at an address MKL rounds differently."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _member_results_do_not_depend_on_the_ensemble(arch, B)
    finally:
        torch.set_num_threads(threads)


def _member_results_do_not_depend_on_the_ensemble(arch, B):
    members = _members(arch, 3, torch.float32)
    history, future = _batch(3, B, 5, 5, torch.float32)

    def run(idx):
        ens = SeedEnsemble([copy.deepcopy(members[i]) for i in idx])
        opt = Adam(ens.parameters(), lr=1e-3, weight_decay=1e-4, foreach=True)
        for _ in range(3):
            opt.zero_grad()
            member_losses(ens, history[idx], future[idx]).sum().backward()
            opt.step()
        return {i: [p.detach().clone() for p in m.parameters()] for i, m in zip(idx, ens.members())}

    together, alone, pair = run([0, 1, 2]), run([1]), run([2, 0])
    for i, w in [(1, alone[1]), (2, pair[2]), (0, pair[0])]:
        assert all(torch.equal(a, b) for a, b in zip(together[i], w)), i


def test_member_state_round_trip_and_param_groups():
    ens = SeedEnsemble(_members("lstm", 2, torch.float32))
    state = ens.member_state(1)
    with torch.no_grad():
        for p in ens.parameters():
            p.add_(1.0)
    ens.load_member_state(1, state)
    moved, restored = ens.members()
    fresh = _members("lstm", 2, torch.float32)
    assert all(torch.equal(a + 1.0, b) for a, b in zip(fresh[0].parameters(), moved.parameters()))
    assert all(torch.equal(a, b) for a, b in zip(fresh[1].parameters(), restored.parameters()))
    groups = ens.param_groups()
    assert set(groups) == {"encoder", "transition", "decoder"}
    assert sum(len(v) for v in groups.values()) == len(list(ens.parameters()))
    with pytest.raises(ValueError, match="same arch and sizes"):
        SeedEnsemble([build_model("lstm", M), build_model("lstm", M + 1)])
    a, b = build_model("lstm_dl", M), build_model("lstm_dl", M)
    b.feature_std.fill_(2.0)  # a member trained on other statistics
    with pytest.raises(ValueError, match="buffers"):
        SeedEnsemble([a, b])


def test_ensemble_batches_are_each_seeds_own_shuffle():
    n, B, seeds = 23, 5, [4, 0, 9]
    sampler = EnsembleBatches(n, seeds, B)
    for epoch in (0, 3):
        sampler.set_epoch(epoch)
        batches = list(sampler)
        assert len(batches) == len(sampler) == 5 and batches[-1].shape == (3, 3)
        for e, seed in enumerate(seeds):
            single = EpochShuffle(n, seed)
            single.set_epoch(epoch)
            assert torch.cat([b[e] for b in batches]).tolist() == list(single)


def test_seed_logger_keeps_its_own_and_shared_metrics(tmp_path):
    from pipeline.models.train import SeedLogger, StageLive

    got = {}

    class Probe(SeedLogger):
        def __init__(self, seed):
            super().__init__(seed, experiment=StageLive(dir=str(tmp_path / f"s{seed}"), save_dvc_exp=False,
                                                        dvcyaml=None, report=None))

    for seed in (3, 13):
        logger = Probe(seed)
        logger.log_metrics({"seed3/val_loss": 1.0, "seed13/val_loss": 2.0, "lr": 0.1, "epoch": 0}, step=0)
        got[seed] = (tmp_path / f"s{seed}" / "plots" / "metrics").rglob("*.tsv")
        names = sorted(p.relative_to(tmp_path / f"s{seed}" / "plots" / "metrics").as_posix() for p in got[seed])
        assert names == ["epoch.tsv", "lr.tsv", "val/loss.tsv"], names
        value = (tmp_path / f"s{seed}" / "plots" / "metrics" / "val" / "loss.tsv").read_text().splitlines()[1]
        assert value.split("\t")[-1] == ("1.0" if seed == 3 else "2.0")


def test_window_prior_equals_the_prior_of_any_batch(blocks_dir):
    """lstm_dl's prior computed once per window is, bit for bit, the prior of every batch and
    of every shorter horizon, so training with it gives the same losses as computing it."""
    from pipeline.data.datasets import AnnotatedWindows, BlockWindows, window_loader
    from pipeline.data.normalize import Normalizer

    windows = BlockWindows(blocks_dir / "train.npz", 3, 4)
    members = []
    for seed in range(2):
        torch.manual_seed(seed)
        m = build_model("lstm_dl", windows.block_size)
        torch.nn.init.normal_(m.output_layer.weight, std=0.3)
        m.set_normalizer(Normalizer.load(blocks_dir / "stats.json"), 0.005)
        members.append(m)
    ens = SeedEnsemble(members)
    prior = ens.window_prior(windows, chunk=7)  # chunks unlike the batches
    assert prior.shape == (len(windows), 4, windows.block_size, 3)
    assert SeedEnsemble(_members("lstm", 2)).window_prior(windows) is None
    loader = window_loader(AnnotatedWindows(windows, prior), 5, ensemble_seeds=[0, 1])
    loader.batch_sampler.set_epoch(1)
    for history, future, _, rows in loader:
        E, B = history.shape[:2]
        for h in (4, 2):
            f_r = future[:, :, :h, :, 6:9]
            direct = members[0].prior(history.reshape(E * B, *history.shape[2:]), f_r.reshape(E * B, *f_r.shape[2:]))
            assert torch.equal(direct.reshape(E, B, h, -1, 3), rows[:, :, :h])
            assert torch.equal(member_losses(ens, history, future[:, :, :h], rows),
                               member_losses(ens, history, future[:, :, :h]))
    with pytest.raises(ValueError, match="rows for"):
        AnnotatedWindows(windows, prior[1:])


@pytest.mark.parametrize("arch", ["lstm", "lstm_dl", "rnn"])
def test_backward_losses_equal_autograd_bit_for_bit(arch):
    """Training's direct call of the fused backward gives autograd's losses and gradients
    exactly, and no gradient to a frozen parameter group (the RNN's stages)."""
    members = _members(arch, 2, torch.float32)
    history, future = _batch(2, 7, 3, 4, torch.float32)
    ref, direct = SeedEnsemble(copy.deepcopy(members)), SeedEnsemble(copy.deepcopy(members))
    for ens in (ref, direct):
        for p in ens.param_groups()["encoder"]:
            p.requires_grad_(False)
    losses = member_losses(ref, history, future)
    losses.sum().backward()
    got = direct.backward_losses(history, future)
    assert torch.equal(got, losses.detach()) and not got.requires_grad
    for a, b in zip(ref.weights, direct.weights):
        assert (a.grad is None) == (b.grad is None) == (not a.requires_grad)
        assert a.grad is None or torch.equal(a.grad, b.grad)


def test_rollout_with_a_precomputed_prior_is_the_same(blocks_dir):
    """Validation passes the window_prior rows to rollout: the same predictions, bit for bit."""
    from pipeline.data.datasets import BlockWindows
    from pipeline.data.normalize import Normalizer

    windows = BlockWindows(blocks_dir / "val.npz", 3, 4)
    m = build_model("lstm_dl", windows.block_size)
    torch.nn.init.normal_(m.output_layer.weight, std=0.3)
    m.set_normalizer(Normalizer.load(blocks_dir / "stats.json"), 0.005)
    prior = SeedEnsemble([m]).window_prior(windows)
    idx = torch.arange(3, len(windows), 2)
    history, future, _ = windows.batch(idx)
    with torch.no_grad():
        for h in (4, 2):
            f_r = future[:, :h, :, 6:9]
            assert torch.equal(rollout(m, history, f_r, prior[idx]), rollout(m, history, f_r))
