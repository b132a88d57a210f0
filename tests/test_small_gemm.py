"""csrc/small_gemm.cpp: the rollouts' small products in one loop give ATen's bits (torch.bmm,
torch.baddbmm, torch.addmm) for the shapes the training step and the MPC's decision use, and
for odd ones; where the loop would not, ATen's call runs (the same function either way)."""

import platform
import shutil
from pathlib import Path

import pytest
import torch

from pipeline.models import native

pytestmark = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                reason="no C++ compiler: no C++ loops")

M = 10  # the paper's block: 9M = 90 inputs, LSTM hidden 9 (4H = 36 gates), RNN hidden 30
# (m, k, n): a step's products at batch 64, the history's at L B = 320, the MPC's at K = 25
# and 1000 candidates, a partial last batch (37), a batch of 1 (a matrix-vector product)
SHAPES = [(36, 9, 64), (9, 36, 64), (36, 90, 64), (90, 36, 64), (90, 30, 64), (30, 90, 64), (90, 90, 320),
          (36, 90, 256), (36, 9, 25), (90, 39, 25), (36, 9, 1000), (36, 9, 37), (30, 30, 5), (36, 9, 1)]


def _measured_kind_of_cpu() -> bool:
    """An AMD x86-64 with AVX-512, where MKL's order was measured (another vendor's MKL
    kernels may order the sums otherwise: then the check leaves the products to ATen)."""
    cpuinfo = Path("/proc/cpuinfo")
    text = cpuinfo.read_text() if cpuinfo.exists() else ""
    return platform.machine() == "x86_64" and "AuthenticAMD" in text and " avx512f" in text


@pytest.fixture(scope="module")
def ext():
    e = native.extension()
    assert e is not None, "the C++ rollout loops did not build"
    return e


def _operands(m: int, k: int, n: int, E: int = 3, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(E, m, k, generator=g), torch.randn(E, k, n, generator=g),
            torch.randn(E, m, n, generator=g), torch.randn(E, m, 1, generator=g))


@pytest.mark.parametrize("m,k,n", SHAPES)
def test_batched_products_are_aten_s_bits(ext, m, k, n):
    A, B, C, bias = _operands(m, k, n)
    assert torch.equal(ext.small_bmm(A, B), torch.bmm(A, B))
    assert torch.equal(ext.small_baddbmm(C, A, B), torch.baddbmm(C, A, B))
    assert torch.equal(ext.small_baddbmm(bias, A, B), torch.baddbmm(bias, A, B))


@pytest.mark.parametrize("m,k,n", SHAPES)
def test_matrix_products_are_aten_s_bits(ext, m, k, n):
    A, B, C, bias = (t[0] for t in _operands(m, k, n, seed=1))
    assert torch.equal(ext.small_addmm(C, A, B), torch.addmm(C, A, B))
    assert torch.equal(ext.small_addmm(bias, A, B), torch.addmm(bias, A, B))


def test_layouts_the_loop_does_not_take_go_to_aten(ext):
    """A transposed weight, a sliced activation, a float64 product: ATen's call, its result."""
    A, B, C, bias = _operands(36, 9, 64, seed=2)
    At = A.transpose(1, 2).contiguous().transpose(1, 2)  # the same values, column-major
    assert torch.equal(ext.small_baddbmm(bias, At, B), torch.baddbmm(bias, At, B))
    wide = torch.randn(3, 9, 80)
    assert torch.equal(ext.small_bmm(A, wide[:, :, :64]), torch.bmm(A, wide[:, :, :64]))
    assert torch.equal(ext.small_bmm(A.double(), B.double()), torch.bmm(A.double(), B.double()))


@pytest.mark.skipif(not _measured_kind_of_cpu() or not torch.backends.mkl.is_available(),
                    reason="the loop is AVX-512 and reproduces MKL's order as measured on AMD; elsewhere the "
                           "check may leave the products to ATen")
def test_the_loop_runs_for_the_rollouts_shapes_here(ext):
    """On this kind of machine the loop passes its check for the products of a training step
    (batched over the seeds) and of a decision (matrices): else each is ATen's call, the same
    bits and none of the time saved.  The check is per shape: where MKL sums in another order
    the loop stays out (a matrix-vector product is gemv; a tiny one ATen's own loop)."""
    for m, k, n in [(36, 9, 64), (9, 36, 64), (36, 90, 64), (90, 36, 64), (90, 30, 64), (30, 90, 64),
                    (90, 90, 320), (36, 90, 256), (36, 9, 37)]:
        for add in ("none", "full", "column"):
            assert ext.small_gemm_runs(m, k, n, add, True), (m, k, n, add)
    for m, k, n in [(36, 9, 25), (90, 39, 25), (36, 9, 1000), (90, 39, 1000)]:
        for add in ("full", "column"):
            assert ext.small_gemm_runs(m, k, n, add, False), (m, k, n, add)
    assert not ext.small_gemm_runs(36, 9, 1, "column", False)


def test_the_switch_turns_the_loop_off(ext, monkeypatch):
    A, B, C, bias = _operands(36, 9, 64, seed=3)
    monkeypatch.setenv("CUTTING_DYNAMICS_NO_SMALL_GEMM", "1")
    assert not ext.small_gemm_runs(36, 9, 64, "column", True)
    assert torch.equal(ext.small_baddbmm(bias, A, B), torch.baddbmm(bias, A, B))
