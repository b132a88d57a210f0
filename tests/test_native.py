"""The C++ build of the rollout loops (pipeline/models/native.py) gives the same bits as the
Python loops: the fused training rollout (pipeline/models/fused.py: predictions, losses and
every weight gradient, for every fusable layout, with and without a prior, at H = 1 and
H > 1) and the LSTM's inference fast path (pipeline/models/lstm.py: the MPC's decision, both
pairings, a batch-1 and a batch-K history)."""

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline.models import native, rollout as rollout_module
from pipeline.models.ensemble import SeedEnsemble, _DirectContext
from pipeline.models.fused import Rollout
from pipeline.models.registry import build_model
from pipeline.models.rollout import rollout

M = 4

needs_compiler = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                    reason="no C++ compiler: the Python loops are the only path")


def _ensemble(arch: str, E: int, dtype: torch.dtype, blocks: int = M) -> SeedEnsemble:
    members = []
    for seed in range(E):
        torch.manual_seed(seed)
        m = build_model(arch, blocks)
        if arch == "lstm_dl":  # its output layer starts at zero: give the residual a gradient
            torch.nn.init.normal_(m.output_layer.weight, std=0.3)
        members.append(m.to(dtype))
    return SeedEnsemble(members)


def _python_only(monkeypatch) -> None:
    monkeypatch.setattr(native, "extension", lambda: None)


def _train_step(ens: SeedEnsemble, history, future, loss: bool):
    E, B, H, blocks, _ = future.shape
    f_r, dp = future[..., 6:9], future[..., :3]
    target = dp.reshape(E, B, H, 3 * blocks).permute(0, 2, 3, 1) if loss else None
    ctx = _DirectContext()
    with torch.no_grad():
        out = ens._fused(history, f_r, target, None, ctx)
        grad = torch.ones_like(out) if loss else torch.randn(out.shape, generator=torch.Generator().manual_seed(5),
                                                                 dtype=out.dtype)
        grads = Rollout.backward(ctx, grad)[5:]
    return out, grads


def _assert_cpp_equals_python(ens: SeedEnsemble, history, future, loss: bool, monkeypatch) -> None:
    """One training step through the C++ loops, then through the Python loops: the same
    predictions (or losses) and every weight gradient, bit for bit."""
    assert native.extension() is not None
    out_cpp, grads_cpp = _train_step(ens, history, future, loss)
    _python_only(monkeypatch)
    out_py, grads_py = _train_step(ens, history, future, loss)
    assert torch.equal(out_py, out_cpp)
    assert len(grads_py) == len(grads_cpp) == len(list(ens.weights))
    for a, b in zip(grads_py, grads_cpp):
        assert a.shape == b.shape and torch.equal(a, b)


@needs_compiler
def test_the_extension_builds():
    assert native.extension() is not None, "the C++ rollout loops did not build (see the log's warning)"


@needs_compiler
@pytest.mark.parametrize("arch", ["lstm", "lstm_dl", "rnn"])
@pytest.mark.parametrize("L,H", [(2, 1), (3, 4)])
@pytest.mark.parametrize("loss", [True, False])
def test_training_rollout_cpp_equals_python_bit_for_bit(arch, L, H, loss, monkeypatch):
    ens = _ensemble(arch, 2, torch.float32)
    g = torch.Generator().manual_seed(1)
    history, future = torch.randn(2, 6, L, M, 9, generator=g), torch.randn(2, 6, H, M, 9, generator=g)
    _assert_cpp_equals_python(ens, history, future, loss, monkeypatch)


@needs_compiler
@pytest.mark.parametrize("arch", ["lstm", "rnn"])
@pytest.mark.parametrize("B", [64, 22])
def test_training_rollout_at_the_papers_sizes_cpp_equals_python(arch, B, monkeypatch):
    """M = 10, L = H = 5, 3 seeds, the batch and a partial last batch: the sizes at which
    small_gemm.cpp's loop and the cell kernels run in training on full column blocks and vectors
    (the test above's M = 4 and B = 6 reach only their masked and scalar remainders)."""
    ens = _ensemble(arch, 3, torch.float32, blocks=10)
    g = torch.Generator().manual_seed(2)
    history, future = torch.randn(3, B, 5, 10, 9, generator=g), torch.randn(3, B, 5, 10, 9, generator=g)
    _assert_cpp_equals_python(ens, history, future, True, monkeypatch)


@needs_compiler
@pytest.mark.parametrize("pairing", ["paper", "next"])
@pytest.mark.parametrize("B,L,held", [(1, 5, True), (1, 1, True), (7, 3, False)])
@pytest.mark.parametrize("readout", [False, True])
def test_lstm_fast_path_cpp_equals_python_bit_for_bit(pairing, B, L, held, readout, monkeypatch):
    assert native.extension() is not None
    torch.manual_seed(3)
    model = build_model("lstm", M, pairing=pairing).eval()
    K, H = 7, 5
    g = torch.Generator().manual_seed(2)
    history = torch.randn(B, L, M, 9, generator=g)
    f_r = torch.randn(K, H, 1, 3, generator=g)
    future = f_r.expand(K, H, M, 3) if held else torch.randn(K, H, M, 3, generator=g)
    R = (torch.randn(H * 3 * M, 6, generator=g), torch.randn(6, generator=g)) if readout else None

    def predict():
        rollout_module._HISTORY = None  # each path encodes the history itself
        with torch.inference_mode():
            return [rollout(model, history, future, readout=R).clone() for _ in range(2)]

    cpp = predict()
    _python_only(monkeypatch)
    py = predict()
    for a, b in zip(cpp, py):
        assert torch.equal(a, b)


@needs_compiler
@pytest.mark.skipif(platform.machine() != "x86_64" or not torch.backends.mkl.is_available(),
                    reason="lstm_cell.cpp reproduces ATen's kernels of x86-64 with MKL only")
def test_the_cell_kernels_run_on_this_kind_of_machine():
    """lstm_cell.cpp's one-loop cell updates pass their check against ATen here (else the C++
    loops make ATen's calls: the same bits, but the tests above would not test the kernels)."""
    assert native.extension().lstm_cell_exact()


@needs_compiler
@pytest.mark.skipif(platform.machine() != "x86_64", reason="ATEN_CPU_CAPABILITY's x86 levels")
@pytest.mark.parametrize("capability", ["default", "avx2"])
def test_the_cell_kernels_follow_a_lower_cpu_capability(capability):
    """ATen rounds differently at another capability (DEFAULT: no FMA in addcmul and a scalar
    sigmoid; AVX2: 16-float blocks): the bit-for-bit tests above pass there too."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(Path(__file__)),
                          "-k", "bit_for_bit or run_on_this_kind"], cwd=root, env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "failed" not in run.stdout


def test_disabled_by_the_environment(monkeypatch):
    native.extension.cache_clear()
    monkeypatch.setenv(native.DISABLE_ENV, "1")
    try:
        assert native.extension() is None
    finally:
        native.extension.cache_clear()


@needs_compiler
@pytest.mark.parametrize("name", ["lstm_c", "rnn", "lstm_dl"])
def test_a_trained_variant_is_the_same_bytes_either_way(tmp_path, blocks_dir, monkeypatch, name):
    """train_variant with the C++ loops and with the Python loops: the same weights and curve."""
    from pipeline.config import PROJECT_ROOT, load_params
    from pipeline.models.train import train_variant

    params = load_params(PROJECT_ROOT, profiles=["test"])
    assert native.extension() is not None
    cpp = train_variant(params, name, blocks_dir, tmp_path / "cpp", seed=0, cache_dir=tmp_path / "c1")
    _python_only(monkeypatch)
    py = train_variant(params, name, blocks_dir, tmp_path / "py", seed=0, cache_dir=tmp_path / "c2")
    assert cpp["curve"] == py["curve"] and cpp["val_loss"] == py["val_loss"]
    a = torch.load(tmp_path / "cpp" / "model.pt", weights_only=False)
    b = torch.load(tmp_path / "py" / "model.pt", weights_only=False)
    state_a, state_b = a["state_dict"], b["state_dict"]
    assert state_a.keys() == state_b.keys()
    for k in state_a:
        assert torch.equal(state_a[k], state_b[k]), k


@needs_compiler
def test_a_lock_left_by_a_killed_build_does_not_block(tmp_path, monkeypatch):
    """A compile killed mid-way leaves torch's lock file behind: the next load goes on."""
    import os

    import torch.utils.cpp_extension as cpp_extension

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    calls = []
    monkeypatch.setattr(cpp_extension, "load", lambda **kw: calls.append(kw) or "module")
    native.extension.cache_clear()
    try:
        assert native.extension() == "module"
        build = calls[0]["build_directory"]
        open(os.path.join(build, "lock"), "w").close()  # what a killed compile leaves
        native.extension.cache_clear()
        assert native.extension() == "module" and not os.path.exists(os.path.join(build, "lock"))
        assert all(os.path.exists(src) for src in calls[1]["sources"])  # the sources staged once, complete
    finally:
        native.extension.cache_clear()


@needs_compiler
def test_a_sigmoid_that_aten_splits_over_threads_stays_bit_for_bit(monkeypatch):
    """From 32 768 floats on ATen splits a sigmoid over its threads, at places that move the
    vector blocks' remainders: the C++ loops then make ATen's calls (lstm_cell.cpp,
    exact_for), and a wide MPC decision on 4 threads is still the Python loops' bits."""
    torch.manual_seed(4)
    model = build_model("lstm", M).eval()
    K, H = 1500, 3  # the gates' sigmoid: 3 x 9 x 1500 = 40 500 floats
    g = torch.Generator().manual_seed(6)
    history = torch.randn(1, 3, M, 9, generator=g)
    future = torch.randn(K, H, M, 3, generator=g)
    threads = torch.get_num_threads()
    torch.set_num_threads(4)
    try:
        def predict():
            rollout_module._HISTORY = None
            with torch.inference_mode():
                return rollout(model, history, future).clone()

        cpp = predict()
        _python_only(monkeypatch)
        py = predict()
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(cpp, py)
