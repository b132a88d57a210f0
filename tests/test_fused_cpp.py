"""The C++ build of the fused rollout (pipeline/models/fused_cpp.py) gives the same bits as
the Python loops of pipeline/models/fused.py: predictions, losses and every weight gradient,
for every fusable layout, with and without a prior, at H = 1 and H > 1."""

import shutil

import pytest
import torch

from pipeline.models import fused_cpp
from pipeline.models.ensemble import SeedEnsemble, _DirectContext
from pipeline.models.fused import Rollout
from pipeline.models.registry import build_model

M = 4

needs_compiler = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                    reason="no C++ compiler: the Python loops are the only path")


def _ensemble(arch: str, E: int, dtype: torch.dtype) -> SeedEnsemble:
    members = []
    for seed in range(E):
        torch.manual_seed(seed)
        m = build_model(arch, M)
        if arch == "lstm_dl":  # its output layer starts at zero: give the residual a gradient
            torch.nn.init.normal_(m.output_layer.weight, std=0.3)
        members.append(m.to(dtype))
    return SeedEnsemble(members)


def _run(ens: SeedEnsemble, history, future, cpp: bool, monkeypatch, loss: bool):
    if not cpp:
        monkeypatch.setattr(fused_cpp, "extension", lambda: None)
    E, B, H, _, _ = future.shape
    f_r, dp = future[..., 6:9], future[..., :3]
    target = dp.reshape(E, B, H, 3 * M).permute(0, 2, 3, 1) if loss else None
    ctx = _DirectContext()
    with torch.no_grad():
        out = ens._fused(history, f_r, target, None, ctx)
        grad = torch.ones_like(out) if loss else torch.randn(out.shape, generator=torch.Generator().manual_seed(5),
                                                                 dtype=out.dtype)
        grads = Rollout.backward(ctx, grad)[5:]
    monkeypatch.undo()
    return out, grads


@needs_compiler
def test_the_extension_builds():
    assert fused_cpp.extension() is not None, "the C++ rollout did not build (see the log's warning)"


@needs_compiler
@pytest.mark.parametrize("arch", ["lstm", "lstm_dl", "rnn"])
@pytest.mark.parametrize("L,H", [(2, 1), (3, 4)])
@pytest.mark.parametrize("loss", [True, False])
def test_cpp_equals_python_bit_for_bit(arch, L, H, loss, monkeypatch):
    assert fused_cpp.extension() is not None
    ens = _ensemble(arch, 2, torch.float32)
    g = torch.Generator().manual_seed(1)
    history, future = torch.randn(2, 6, L, M, 9, generator=g), torch.randn(2, 6, H, M, 9, generator=g)
    out_py, grads_py = _run(ens, history, future, False, monkeypatch, loss)
    out_cpp, grads_cpp = _run(ens, history, future, True, monkeypatch, loss)
    assert torch.equal(out_py, out_cpp)
    assert len(grads_py) == len(grads_cpp) == len(list(ens.weights))
    for a, b in zip(grads_py, grads_cpp):
        assert a.shape == b.shape and torch.equal(a, b)


def test_disabled_by_the_environment(monkeypatch):
    fused_cpp.extension.cache_clear()
    monkeypatch.setenv(fused_cpp.DISABLE_ENV, "1")
    try:
        assert fused_cpp.extension() is None
    finally:
        fused_cpp.extension.cache_clear()
