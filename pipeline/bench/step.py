"""Training step cost: fused forward + backward vs batch and ensemble size, and its arithmetic.

Times :meth:`SeedEnsemble.backward_losses` (the training rollout's forward and hand-written
backward: the C++ loops when they are built, else the Python ones) of the paper-size model
on random normalized batches, ``E`` members x ``B`` windows, ``L = preprocess.history_blocks``,
``H = train.horizon``, one thread; each figure is the fastest of ``--repeats`` runs of
``--steps`` steps, every configuration timed in turn within each repeat (a load change on a
shared machine hits them alike).  The optimizer step is not in it (Adam is ~0.2-0.5 ms
more; ``bench train`` times the whole loop).

What the step is made of, one member at ``B = train.batch_size``:

- ``mflop_per_member_step``: the matrix products' floating-point operations
  (``torch.utils.flop_counter``; the elementwise ones are a few per cent more), and
  ``operator_calls``: how many operators the step dispatches (each a call into ATen, whose
  composite ones make further calls inside);
- ``gemm_gflops``: this machine's rate for the step's largest product (``torch.bmm`` of the
  encoder's ``9M x 9M`` weights on the history's ``L B`` columns);
- ``arithmetic_share`` = (FLOPs / that rate) / step time: the part of a step its arithmetic
  would take at that rate.  The rest is the per-call cost of many small operations
  (dispatch, setting up each elementwise loop, allocation);
- per ``E``, a least-squares line over the batch sizes up to ``train.batch_size``:
  ``fixed_ms`` (per step, whatever the batch) and ``per_window_us`` (one more window in
  each member's batch);
- for the LSTM, when ``csrc/lstm_cell.cpp``'s kernels run here, the same steps at
  ``train.batch_size`` with them off (``CUTTING_DYNAMICS_NO_CELL_KERNELS``, ATen's calls for
  the cells: the same bits), timed in turn with the rest: ``ms_per_step_aten_cells`` and
  ``cell_kernels_speedup`` (that time over the kernels' time), per ``E``;
- when ``csrc/small_gemm.cpp``'s loop runs here, the same steps at ``train.batch_size`` with
  ATen's calls for the small products (``CUTTING_DYNAMICS_NO_SMALL_GEMM``: the same bits),
  timed in turn with the rest: ``ms_per_step_aten_products`` and ``small_gemm_speedup``, per
  ``E`` and arch.
"""

from __future__ import annotations

import argparse
import time
from typing import Any, Callable, Dict, List, Sequence

import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode

from pipeline.config import PROJECT_ROOT, load_params
from pipeline.models import native
from pipeline.models.ensemble import SeedEnsemble
from pipeline.models.registry import build_model

ARCHS = ("lstm", "rnn")  # the fused training rollout's two layouts (lstm_dl is the LSTM plus a prior)


def _ints(text: str) -> List[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1, got {text!r}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arch", choices=ARCHS, action="append",
                        help="architecture (repeat for several; default: both)")
    parser.add_argument("--members", type=_ints, default=[1, 2, 3], help="ensemble sizes E (default 1,2,3)")
    parser.add_argument("--batch-sizes", type=_ints, default=[16, 64, 256],
                        help="windows per member B (default 16,64,256; train.batch_size is added; an ensemble "
                             "runs a B that is not a multiple of 16 member by member)")
    parser.add_argument("--steps", type=int, default=40, help="steps per timed run (default 40)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure, the fastest kept (default 5)")


def _batch(E: int, B: int, L: int, H: int, M: int, seed: int) -> tuple:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(E, B, L, M, 9, generator=g), torch.randn(E, B, H, M, 9, generator=g)


def _timer(call: Callable[[], Any], reps: int) -> Callable[[], float]:
    """A timed run of ``reps`` calls of ``call`` -> seconds per call."""
    def timed() -> float:
        t0 = time.perf_counter()
        for _ in range(reps):
            call()
        return (time.perf_counter() - t0) / reps
    return timed


def _stepper(ens: SeedEnsemble, history: torch.Tensor, future: torch.Tensor, steps: int) -> Callable[[], float]:
    """A timed run of ``steps`` training steps -> seconds per step (after a warm-up: the
    allocator's caches, the C++ build's first call)."""
    for _ in range(3):
        ens.backward_losses(history, future)
    return _timer(lambda: ens.backward_losses(history, future), steps)


def _switched(switch: Callable[[], Any], timed: Callable[[], float]) -> Callable[[], float]:
    """``timed`` inside ``switch()`` (native.aten_cells or native.aten_products: the C++ loops
    read the switch at each rollout / product)."""
    def run_once() -> float:
        with switch():
            return timed()
    return run_once


def fastest(cases: Dict[Any, Callable[[], float]], repeats: int) -> Dict[Any, float]:
    """The fastest of ``repeats`` runs of each case, the cases run in turn (a load change on a
    shared machine hits all of them alike)."""
    best = {k: float("inf") for k in cases}
    for _ in range(repeats):
        for k, run_once in cases.items():
            best[k] = min(best[k], run_once())
    return best


class _OperatorCount(TorchDispatchMode):
    """Counts the operators that reach the dispatcher (from Python or the C++ loops alike)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[no-untyped-def]
        self.calls += 1
        return func(*args, **(kwargs or {}))


def count_step(ens: SeedEnsemble, history: torch.Tensor, future: torch.Tensor) -> Dict[str, float]:
    """``{"flop": ..., "operator_calls": ...}`` of one :meth:`SeedEnsemble.backward_losses`:
    the matrix products' floating-point operations (``torch.utils.flop_counter``) and the
    number of operators dispatched (as the step runs, so without the products
    ``csrc/small_gemm.cpp`` computes).  The FLOPs are counted with ATen's calls for every
    product: the counter sees ATen's products only, and the arithmetic is the same either way."""
    ens.backward_losses(history, future)
    flops = FlopCounterMode(display=False)
    with native.aten_products(), flops:
        ens.backward_losses(history, future)
    count = _OperatorCount()
    with count:
        ens.backward_losses(history, future)
    for w in ens.parameters():
        w.grad = None
    return {"flop": float(flops.get_total_flops()), "operator_calls": float(count.calls)}


def gemm_case(m: int, k: int, n: int, seconds: float = 0.2) -> Callable[[], float]:
    """A timed run of ``torch.bmm`` of ``1 x m x k`` by ``1 x k x n`` (~``seconds``) ->
    seconds per product."""
    a, b = torch.randn(1, m, k), torch.randn(1, k, n)
    torch.bmm(a, b)
    t0 = time.perf_counter()
    torch.bmm(a, b)
    reps = max(10, int(seconds / max(time.perf_counter() - t0, 1e-7)))
    return _timer(lambda: torch.bmm(a, b), reps)


def _line(xs: Sequence[float], ys: Sequence[float]) -> tuple:
    """Least-squares ``y = a + b x``: ``(a, b)`` (one point: ``(y, 0)``)."""
    if len(xs) < 2:
        return float(ys[0]), 0.0
    b, a = np.polyfit(np.asarray(xs, float), np.asarray(ys, float), 1)
    return float(a), float(b)


def run(args: argparse.Namespace) -> Dict[str, Any]:
    params = load_params(PROJECT_ROOT)
    L, H, M = params.preprocess.history_blocks, params.train.horizon, params.preprocess.block_size
    batch = int(params.train.batch_size)
    steps, repeats = int(getattr(args, "steps", 40)), int(getattr(args, "repeats", 5))
    if steps < 1 or repeats < 1:
        raise ValueError(f"--steps and --repeats: must be >= 1, got {steps} and {repeats}")
    archs = list(getattr(args, "arch", None) or ARCHS)
    members = sorted(set(getattr(args, "members", [1, 2, 3])))
    sizes = sorted(set(getattr(args, "batch_sizes", [16, 64, 256])) | {batch})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    kernels = native.cell_kernels()
    products = native.small_products(batch)
    try:
        counts: Dict[str, Dict[str, float]] = {}
        cases: Dict[Any, Callable[[], float]] = {"gemm": gemm_case(9 * M, 9 * M, L * batch)}
        for arch in archs:
            torch.manual_seed(0)
            counts[arch] = count_step(SeedEnsemble([build_model(arch, M)]), *_batch(1, batch, L, H, M, 0))
            for E in sorted(set(members) | {1}):  # E = 1 at the training's batch: the arithmetic's share
                torch.manual_seed(0)
                ens = SeedEnsemble([build_model(arch, M) for _ in range(E)])
                for B in sizes if E in members else [batch]:
                    cases[(arch, E, B)] = _stepper(ens, *_batch(E, B, L, H, M, B), steps)
                if arch == "lstm" and kernels and E in members:
                    cases[(arch, E, "aten_cells")] = _switched(
                        native.aten_cells, _stepper(ens, *_batch(E, batch, L, H, M, batch), steps))
                if products and E in members:
                    cases[(arch, E, "aten_products")] = _switched(
                        native.aten_products, _stepper(ens, *_batch(E, batch, L, H, M, batch), steps))
        best = fastest(cases, repeats)
    finally:
        torch.set_num_threads(threads)
    rate = 2.0 * (9 * M) ** 2 * L * batch / best["gemm"] / 1e9
    result: Dict[str, Any] = {
        "history_blocks": L, "horizon": H, "block_size": M, "batch_size": batch, "threads": 1,
        "steps": steps, "repeats": repeats, "cpp_loops": native.extension() is not None,
        "cell_kernels": kernels, "small_gemm": products,
        "gemm_gflops": rate, "archs": {},
    }
    for arch in archs:
        step_ms = 1e3 * best[(arch, 1, batch)]
        per: Dict[str, Any] = {
            "mflop_per_member_step": counts[arch]["flop"] / 1e6,
            "operator_calls": int(counts[arch]["operator_calls"]),
            "ms_per_member_step": step_ms,
            "arithmetic_share": (counts[arch]["flop"] / (rate * 1e9)) / (step_ms / 1e3),
            "members": {},
        }
        # the line over the batch sizes up to the training's (above it the caches add a
        # per-window cost of their own: a line through B = 256 bends)
        fit = [B for B in sizes if B <= batch] if sum(B <= batch for B in sizes) >= 2 else sizes
        for E in members:
            ms = {B: 1e3 * best[(arch, E, B)] for B in sizes}
            fixed, slope = _line(fit, [ms[B] for B in fit])
            per["members"][str(E)] = {"ms_per_step": {str(B): ms[B] for B in sizes},
                                      "fixed_ms": fixed, "per_window_us": 1e3 * slope}
            if (arch, E, "aten_cells") in best:
                aten = 1e3 * best[(arch, E, "aten_cells")]
                per["members"][str(E)].update(ms_per_step_aten_cells=aten, cell_kernels_speedup=aten / ms[batch])
            if (arch, E, "aten_products") in best:
                aten = 1e3 * best[(arch, E, "aten_products")]
                per["members"][str(E)].update(ms_per_step_aten_products=aten, small_gemm_speedup=aten / ms[batch])
        result["archs"][arch] = per
    return result


def describe(r: Dict[str, Any]) -> str:
    lines = [f"training step (fused forward + backward, L={r['history_blocks']}, H={r['horizon']}, "
             f"M={r['block_size']}, 1 thread, {'C++' if r['cpp_loops'] else 'Python'} loops"
             f"{', cell kernels' if r.get('cell_kernels') else ''}"
             f"{', small-product loop' if r.get('small_gemm') else ''}); "
             f"bmm of the largest product: {r['gemm_gflops']:.0f} GFLOP/s"]
    for arch, a in r["archs"].items():
        lines.append(f"  {arch}: {a['mflop_per_member_step']:.1f} MFLOP and {a['operator_calls']} operator calls per "
                     f"member-step at batch {r['batch_size']}: {a['ms_per_member_step']:.2f} ms, of which the "
                     f"arithmetic at that rate {100 * a['arithmetic_share']:.0f} %")
        for E, m in a["members"].items():
            times = ", ".join(f"B={B} {m['ms_per_step'][B]:.2f}" for B in sorted(m["ms_per_step"], key=int))
            lines.append(f"    E={E}: {times} ms per step; fixed {m['fixed_ms']:.2f} ms + "
                         f"{m['per_window_us']:.1f} us per window")
            if "cell_kernels_speedup" in m:
                lines.append(f"      B={r['batch_size']} with ATen's calls for the cells: {m['ms_per_step_aten_cells']:.2f} ms "
                             f"(the cell kernels: x{m['cell_kernels_speedup']:.2f})")
            if "small_gemm_speedup" in m:
                lines.append(f"      B={r['batch_size']} with ATen's calls for the small products: "
                             f"{m['ms_per_step_aten_products']:.2f} ms (the loop: x{m['small_gemm_speedup']:.2f})")
    return "\n".join(lines)
