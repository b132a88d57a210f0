"""``python -m pipeline.bench step``: the training step's arithmetic, counted and checked by hand."""

from __future__ import annotations

import json
import math

import pytest

from pipeline.bench import step as bench_step
from pipeline.config import PROJECT_ROOT, load_params
from pipeline.models import native
from pipeline.models.ensemble import ALIGNED_BATCH, SeedEnsemble
from pipeline.models.registry import build_model


def lstm_step_macs(L: int, H: int, M: int, hidden: int) -> int:
    """Multiply-adds of one window's fused LSTM step (1 encoder layer of 9M, 2 cells, a
    linear decoder to 3M; ``T = L + H - 1`` blocks through the cells, ``H - 1`` fed back),
    by hand from fused.py's products."""
    D, G, O, T, F = 9 * M, 4 * hidden, 3 * M, L + H - 1, H - 1
    cells = G * hidden * T + 2 * G * hidden * T  # cell 1's recurrent product, cell 2's two
    forward = (D * D * L + G * D * L  # the history's encoder and cell 1's input part, all L blocks at once
               + D * D * F + D * 3 * M * F + G * D * F  # the fed-back blocks: [0, f_s, f_r], W_dp Δp̂, cell 1's input
               + cells + O * hidden * H)  # the decoder on the H predicted blocks
    weight_grads = D * D * T + G * D * T + cells + O * hidden * H
    input_grads = G * D * T + cells + O * hidden * H + D * 3 * M * F  # no gradient for the data
    return forward + weight_grads + input_grads


def test_the_step_flops_are_the_hand_count_for_every_member_and_window() -> None:
    params = load_params(PROJECT_ROOT)
    L, H, M = params.preprocess.history_blocks, params.train.horizon, params.preprocess.block_size
    E, B = 2, 3
    ens = SeedEnsemble([build_model("lstm", M) for _ in range(E)])
    counted = bench_step.count_step(ens, *bench_step._batch(E, B, L, H, M, 0))
    hidden = ens._templates[0].hidden_size
    assert counted["flop"] == 2 * E * B * lstm_step_macs(L, H, M, hidden)
    assert all(w.grad is None for w in ens.parameters())  # counting leaves no gradient behind


@pytest.mark.parametrize("arch", bench_step.ARCHS)
def test_the_cpp_and_python_loops_dispatch_the_same_operators(arch: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """The C++ loops make the Python loops' calls (pipeline/models/native.py) when the LSTM
    cells and the small products are ATen's calls too, and fewer with lstm_cell.cpp's kernels;
    the stacked ensemble
    makes as many calls for E members and B windows as for one, at an aligned batch (a
    multiple of ensemble.ALIGNED_BATCH; any other runs member by member)."""
    if native.extension() is None:
        pytest.skip("no C++ build on this machine")
    M = 10
    big = SeedEnsemble([build_model(arch, M) for _ in range(3)])
    small = SeedEnsemble([build_model(arch, M)])
    batch = bench_step._batch(3, ALIGNED_BATCH, 5, 3, M, 0)
    cpp = bench_step.count_step(big, *batch)
    cpp_small = bench_step.count_step(small, *bench_step._batch(1, ALIGNED_BATCH // 2, 5, 3, M, 0))
    odd = bench_step.count_step(big, *bench_step._batch(3, 5, 5, 3, M, 0))
    assert odd["operator_calls"] > 3 * cpp_small["operator_calls"]  # member by member
    kernels = native.extension().lstm_cell_exact()
    monkeypatch.setenv(native.NO_SMALL_GEMM_ENV, "1")
    aten_products = bench_step.count_step(big, *batch)
    monkeypatch.setenv(native.NO_CELL_KERNELS_ENV, "1")
    aten_cells = bench_step.count_step(big, *batch)
    monkeypatch.setenv(native.DISABLE_ENV, "1")
    native.extension.cache_clear()
    try:
        python = bench_step.count_step(big, *batch)
    finally:
        monkeypatch.delenv(native.DISABLE_ENV)
        native.extension.cache_clear()
    assert aten_cells == python
    assert cpp["flop"] == aten_products["flop"] == python["flop"]
    if arch == "lstm" and kernels:
        assert aten_products["operator_calls"] < 0.7 * python["operator_calls"]
    else:
        assert aten_products == python
    # small_gemm.cpp's product allocates its result (one call) where ATen's product was one
    # call: as many calls either way; the loop saves what happens inside them (MKL's set-up,
    # baddbmm's copy of the added term)
    assert cpp == aten_products
    assert cpp_small["operator_calls"] == cpp["operator_calls"]
    assert cpp["flop"] == 6 * cpp_small["flop"]  # 3 members x 2 times the windows


def test_bench_step_reports_every_size_asked_and_the_default_batch(capsys: pytest.CaptureFixture) -> None:
    from pipeline.bench import __main__ as bench

    code = bench.main(["step", "--json", "--arch", "lstm", "--members", "1,2", "--batch-sizes", "2,4",
                       "--steps", "1", "--repeats", "1"])
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    batch = load_params(PROJECT_ROOT).train.batch_size
    a = r["archs"]["lstm"]
    assert set(r["archs"]) == {"lstm"} and set(a["members"]) == {"1", "2"}
    for m in a["members"].values():
        assert set(m["ms_per_step"]) == {"2", "4", str(batch)}
        assert all(t > 0 for t in m["ms_per_step"].values()) and math.isfinite(m["fixed_ms"])
    assert a["ms_per_member_step"] == a["members"]["1"]["ms_per_step"][str(batch)]
    assert a["mflop_per_member_step"] > 0 and 0 < a["arithmetic_share"] and r["gemm_gflops"] > 0
    assert r["cell_kernels"] == native.cell_kernels()
    for m in a["members"].values():  # the A/B of the cell kernels, at the training's batch
        if r["cell_kernels"]:
            assert m["cell_kernels_speedup"] == pytest.approx(m["ms_per_step_aten_cells"] / m["ms_per_step"][str(batch)])
        else:
            assert "cell_kernels_speedup" not in m
    assert r["small_gemm"] == native.small_products(batch)
    for m in a["members"].values():  # the A/B of the small-product loop, at the training's batch
        if r["small_gemm"]:
            assert m["small_gemm_speedup"] == pytest.approx(m["ms_per_step_aten_products"] / m["ms_per_step"][str(batch)])
        else:
            assert "small_gemm_speedup" not in m


def test_bench_step_refuses_bad_sizes(capsys: pytest.CaptureFixture) -> None:
    from pipeline.bench import __main__ as bench

    with pytest.raises(SystemExit) as exc:
        bench.main(["step", "--members", "0"])
    assert exc.value.code == 2
    assert "--members: expected integers >= 1, got '0'" in capsys.readouterr().err
