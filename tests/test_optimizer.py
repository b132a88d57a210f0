"""pipeline/models/optimizer.py: Adam with csrc/adam.cpp's loop gives torch.optim.Adam's bits
(parameters and state, with and without weight decay, on the stacked weights of a training
ensemble), keeps torch's state_dict, bumps the parameters' versions, and takes torch's step
for what the loop does not cover."""

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from pipeline.models import native, optimizer
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.module import DynamicsModule
from pipeline.models.optimizer import Adam, torch_adam
from pipeline.models.registry import build_model

needs_loop = pytest.mark.skipif(shutil.which("c++") is None and shutil.which("g++") is None,
                                reason="no C++ compiler: torch's step is the only path")


def _bits(t: torch.Tensor) -> torch.Tensor:
    t = t.detach()
    return t.view(torch.int32) if t.dtype == torch.float32 else t.view(torch.int64)


def _same(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(_bits(a), _bits(b))


def _ensemble(E: int = 2) -> SeedEnsemble:
    members = []
    for seed in range(E):
        torch.manual_seed(seed)
        members.append(build_model("lstm", 4))
    return SeedEnsemble(members)


def _train(ens: SeedEnsemble, make_opt, steps: int = 4) -> torch.optim.Optimizer:
    """``steps`` Adam steps on the ensemble's real gradients (the same batches every call)."""
    opt = make_opt(ens.parameters())
    gen = torch.Generator().manual_seed(3)
    for _ in range(steps):
        history = torch.randn(ens.size, 8, 3, 4, 9, generator=gen)
        future = torch.randn(ens.size, 8, 2, 4, 9, generator=gen)
        opt.zero_grad(set_to_none=True)
        ens.backward_losses(history, future)
        opt.step()
    return opt


def _assert_same_run(a: SeedEnsemble, opt_a, b: SeedEnsemble, opt_b) -> None:
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        assert _same(p, q), name
        sa, sb = opt_a.state[p], opt_b.state[q]
        assert sa.keys() == sb.keys() == {"step", "exp_avg", "exp_avg_sq"}
        for key in sa:
            assert _same(sa[key], sb[key]), (name, key)


@needs_loop
@pytest.mark.skipif(platform.machine() != "x86_64" or not torch.backends.mkl.is_available(),
                    reason="adam.cpp reproduces ATen's kernels of x86-64 with MKL (its sqrt is MKL's)")
def test_the_loop_runs_on_this_kind_of_machine():
    """The loop passes its check against torch.optim.Adam here (else torch's step runs: the
    same bits, but the tests below would not test the loop)."""
    assert optimizer.kernel_exact()
    assert optimizer._kernel() is not None


@pytest.mark.parametrize("weight_decay", [0.0, 3e-4])
def test_the_training_optimizer_is_torchs_adam_bit_for_bit(weight_decay):
    ours, ref = _ensemble(), _ensemble()
    opt_ours = _train(ours, lambda ps: Adam(ps, lr=1e-3, weight_decay=weight_decay, foreach=True))
    opt_ref = _train(ref, lambda ps: torch.optim.Adam(ps, lr=1e-3, weight_decay=weight_decay, foreach=True))
    _assert_same_run(ours, opt_ours, ref, opt_ref)
    assert float(opt_ours.state[next(ours.parameters())]["step"]) == 4.0


def test_the_module_trains_with_it():
    module = DynamicsModule(_ensemble(1), lr=1e-3, weight_decay=1e-4, max_horizon=2)
    assert type(module.configure_optimizers()) is Adam


@needs_loop
def test_the_loop_is_what_runs_and_the_switch_turns_it_off(monkeypatch):
    calls = []
    ext = native.extension()

    class Counting:  # the extension, its adam_step counted
        def adam_step(self, *args):
            calls.append(1)
            return ext.adam_step(*args)

        def __getattr__(self, name):
            return getattr(ext, name)

    if not optimizer.kernel_exact():
        pytest.skip("the loop does not give torch's bits here")
    monkeypatch.setattr(optimizer.native, "extension", lambda: Counting())
    ens = _ensemble(1)
    _train(ens, lambda ps: Adam(ps, lr=1e-3, foreach=True), steps=2)
    assert len(calls) == 2
    with torch_adam():
        _train(ens, lambda ps: Adam(ps, lr=1e-3, foreach=True), steps=2)
    assert len(calls) == 2 and os.environ.get(optimizer.NO_ADAM_KERNEL_ENV) is None


def test_a_state_dict_moves_between_it_and_torch():
    """A checkpoint of either optimizer resumes in the other with the same bits (Lightning's
    checkpoints hold torch's state_dict)."""
    a, b = _ensemble(), _ensemble()
    opt_a = _train(a, lambda ps: Adam(ps, lr=1e-3, weight_decay=1e-4, foreach=True), steps=2)
    opt_b = _train(b, lambda ps: torch.optim.Adam(ps, lr=1e-3, weight_decay=1e-4, foreach=True), steps=2)
    ta, tb = torch.optim.Adam(a.parameters(), lr=1e-3, weight_decay=1e-4, foreach=True), \
        Adam(b.parameters(), lr=1e-3, weight_decay=1e-4, foreach=True)
    ta.load_state_dict(opt_a.state_dict())
    tb.load_state_dict(opt_b.state_dict())
    gen = torch.Generator().manual_seed(9)
    for _ in range(2):
        history, future = torch.randn(2, 8, 3, 4, 9, generator=gen), torch.randn(2, 8, 2, 4, 9, generator=gen)
        for ens, opt in ((a, ta), (b, tb)):
            opt.zero_grad(set_to_none=True)
            ens.backward_losses(history, future)
            opt.step()
    _assert_same_run(a, ta, b, tb)


def test_a_step_bumps_the_parameters_versions():
    """The rollout caches inference weights by (data_ptr, _version): an update must show."""
    ens = _ensemble(1)
    opt = _train(ens, lambda ps: Adam(ps, lr=1e-3, foreach=True), steps=1)
    before = [p._version for p in ens.parameters()]
    for p in ens.parameters():
        p.grad = torch.ones_like(p)
    opt.step()
    assert all(p._version > v for p, v in zip(ens.parameters(), before))


@pytest.mark.parametrize("case", ["float64", "amsgrad", "mixed_groups", "closure"])
def test_what_the_loop_does_not_take_is_torchs_step(case):
    def params(dtype=torch.float32):
        gen = torch.Generator().manual_seed(1)
        return [torch.randn(5, 3, generator=gen, dtype=dtype).requires_grad_(), torch.randn(7, generator=gen,
                                                                                           dtype=dtype).requires_grad_()]

    def build(cls, ps):
        if case == "amsgrad":
            return cls(ps, lr=1e-2, amsgrad=True, foreach=True)
        if case == "mixed_groups":  # a float32 group (the loop) and a float64 one (torch's step)
            return cls([{"params": ps[:1]}, {"params": [ps[1].detach().double().requires_grad_()]}], lr=1e-2,
                       weight_decay=1e-3, foreach=True)
        return cls(ps, lr=1e-2, foreach=True)

    dtype = torch.float64 if case == "float64" else torch.float32
    runs = []
    for cls in (Adam, torch.optim.Adam):
        ps = params(dtype)
        opt = build(cls, ps)
        for k in range(3):
            def closure():
                opt.zero_grad()
                loss = sum((p * (k + 1.0)).square().sum() for group in opt.param_groups for p in group["params"])
                loss.backward()
                return loss

            if case == "closure":
                loss = opt.step(closure)
                assert loss is not None
            else:
                closure()
                opt.step()
        runs.append([p for group in opt.param_groups for p in group["params"]])
    for p, q in zip(*runs):
        assert _same(p, q)


@needs_loop
@pytest.mark.skipif(platform.machine() != "x86_64", reason="ATEN_CPU_CAPABILITY's x86 levels")
@pytest.mark.parametrize("capability", ["default", "avx2"])
def test_the_loop_follows_a_lower_cpu_capability(capability):
    """ATen's DEFAULT kernels round fmadd twice, its AVX2 ones once: the tests above pass there."""
    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "ATEN_CPU_CAPABILITY": capability}
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(Path(__file__)),
                          "-k", "bit_for_bit or runs_on_this_kind or moves_between"], cwd=root, env=env,
                         capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert "4 passed" in run.stdout, run.stdout[-2000:]


@needs_loop
def test_the_check_catches_a_loop_one_rounding_off(monkeypatch):
    """kernel_exact() must reject a loop whose result is off by one ulp in one element (a
    multiply-add rounded twice, say): the loop is only used where it passed."""
    ext = native.extension()

    class OffByOne:
        def adam_step(self, params, *rest):
            ok = ext.adam_step(params, *rest)
            p = params[-1].view(-1)
            p[-1] = torch.nextafter(p[-1], torch.tensor(float("inf")))
            return ok

    monkeypatch.setattr(optimizer.native, "extension", lambda: OffByOne())
    optimizer.kernel_exact.cache_clear()
    try:
        assert not optimizer.kernel_exact()
        assert optimizer._kernel() is None
    finally:
        optimizer.kernel_exact.cache_clear()
