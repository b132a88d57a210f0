"""``python -m pipeline.bench mpc``: every figure it reports, and the A/B of the LSTM cell kernels."""

import json

import pytest

from pipeline.models import native


def test_bench_mpc_reports_both_sizes_the_peer_and_the_cell_kernels(capsys: pytest.CaptureFixture) -> None:
    from pipeline.bench import __main__ as bench

    assert bench.main(["mpc", "--json", "--repeats", "10"]) == 0
    r = json.loads(capsys.readouterr().out)
    for size in ("25x5", "1000x5"):
        assert r[f"decision_ms_{size}"] > 0 and r[f"ours_mppi_ms_{size}"] > 0 and r[f"pytorch_mppi_ms_{size}"] > 0
        assert r[f"peer_max_abs_diff_m_{size}"] < 1e-4  # the peer predicts what the shared rollout does
    assert r["ratio_to_pytorch_mppi"] == pytest.approx(r["ours_mppi_ms_25x5"] / r["pytorch_mppi_ms_25x5"])
    assert r["cell_kernels"] == native.cell_kernels()
    if r["cell_kernels"]:
        for size in ("25x5", "1000x5"):
            assert r[f"cell_kernels_speedup_{size}"] == pytest.approx(
                r[f"decision_ms_{size}_aten_cells"] / r[f"decision_ms_{size}"])
    else:
        assert not any(key.startswith("cell_kernels_speedup") for key in r)
