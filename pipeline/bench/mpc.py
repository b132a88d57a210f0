"""MPC decision latency on one core: ours (25 x 5 and 1000 x 5) against pytorch_mppi.

One decision = normalize the online history, score ``K`` candidate reference-force
sequences of ``H = 5`` blocks in one batch through the shared rollout and the Appendix
cost, pick the plan.  The model is the paper's LSTM architecture with **random weights**
(latency does not depend on the weights) and a fixed synthetic normalization; the history
is a random ``L x M x 9`` block sequence.  ``torch.set_num_threads(1)``.

The peer is ``pytorch_mppi.MPPI`` with the same model and the same cost: its dynamics
callback advances every sample by one block (the model step of the shared rollout: the
history's recurrent state encoded once and broadcast, the predicted ``Δp`` fed back, the
sensed force held), its running cost is :func:`pipeline.mpc.cost.cutting_cost` on that
block.  Before timing, the peer's predicted positions are checked against ours for the
same candidates (``peer_max_abs_diff_m``).  Ours runs the rollout's no-grad fast path (the
same function, regrouped: :mod:`pipeline.models.rollout`); the peer calls the model's
``forward`` one block at a time, as a pytorch_mppi user would.  ``ratio_to_pytorch_mppi`` is our MPPI
planner's decision time over pytorch_mppi's for the same ``K x H`` (< 1: ours is faster);
``decision_ms_*`` are for the configured planner (``mpc.planner``, the paper's shooting).
The three are timed in turn, decision by decision, so a shared machine's load changes
hit them alike (medians of ``--repeats``, a quarter of them at 1000 x 5).  Where
``csrc/lstm_cell.cpp``'s kernels run, the configured planner's decision is also timed, in
the same turns, with ATen's calls for the LSTM cells (``decision_ms_*_aten_cells``, the
same bits) and ``cell_kernels_speedup_*`` is that time over the kernels' time.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from typing import Any, Callable, Dict, Tuple

import numpy as np
import torch

from pipeline.config import PROJECT_ROOT, Params, load_params
from pipeline.mpc.cost import absolute_positions, cutting_cost
from pipeline.mpc.controller import ModelScorer
from pipeline.mpc.planner import make_planner
from pipeline.data.blocks import FEATURES
from pipeline.data.normalize import Normalizer
from pipeline.models import native
from pipeline.models.registry import build_model
from pipeline.models.rollout import rollout

P_LAST = np.array([0.50, 0.00, 0.76])  # a knife 3 cm above a board at 0.73 m
P_TABLE, P_CENTER = 0.73, 0.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--repeats", type=int, default=100, help="timed decisions per size (median reported)")
    parser.add_argument("--arch", default="lstm", help="model architecture (lstm | rnn)")
    parser.add_argument("--cpu-time", action="store_true",
                        help="time with the thread's CPU clock instead of the wall clock (a shared, loaded machine)")


def _setup(params: Params, arch: str) -> Tuple[torch.nn.Module, Normalizer, np.ndarray]:
    torch.manual_seed(0)
    M, L = params.preprocess.block_size, params.preprocess.history_blocks
    model = build_model(arch, M).eval()
    # synthetic statistics of the right magnitudes: Δp ~ 0.1 mm/step, forces ~ N
    norm = Normalizer(mean=np.zeros(9), std=np.array([1e-4, 1e-4, 1e-4, 1.0, 1.0, 2.0, 5.0, 5.0, 5.0]))
    rng = np.random.default_rng(0)
    history = np.concatenate(
        [rng.normal(0, 1e-4, (L, M, 3)), rng.normal(0, 1.0, (L, M, 3)), rng.normal(0, 5.0, (L, M, 3))], axis=-1
    )
    return model, norm, history


def _interleaved_median_ms(fns: Dict[str, Callable[[], object]], repeats: int, warmup: int = 5,
                           clock: Callable[[], float] = time.perf_counter) -> Dict[str, float]:
    """Median time (ms, by ``clock``) of each function, the functions called in turn
    (round-robin), so that a load change on a shared machine affects all of them alike."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: Dict[str, list] = {key: [] for key in fns}
    for _ in range(repeats):
        for key, fn in fns.items():
            t0 = clock()
            fn()
            times[key].append(clock() - t0)
    return {key: float(np.median(t) * 1000.0) for key, t in times.items()}


class PeerDynamics:
    """pytorch_mppi adaptor: state ``K x 6M`` = [block positions M x 3 (m, relative to
    ``p_last``), normalized Δp M x 3]; the model's recurrent state lives here, reset at
    ``t == 0`` from the history encoded once (the rollout's pairing of block ``i`` with
    block ``i+1``'s reference force)."""

    def __init__(self, model, scorer: ModelScorer, K: int) -> None:
        self.model, self.scorer, self.K = model, scorer, K
        self.M = scorer.M
        dp_, fs_, fr_ = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]
        h = scorer.history  # 1 x L x M x 9 normalized
        self.last_dp = h[:, -1, :, dp_]  # 1 x M x 3
        self.f_s = h[:, -1, :, fs_].expand(K, self.M, 3)
        L = h.shape[1]
        self.past_state = None
        if L > 1:
            past = torch.cat([h[:, :-1, :, :6], h[:, 1:, :, fr_]], dim=-1).reshape(1, L - 1, 9 * self.M)
            with torch.inference_mode():
                _, self.past_state = model(past, None)
        self.state = None
        self.fr = torch.empty(K, self.M, 3)

    def __call__(self, x: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        K, M, s = x.shape[0], self.M, self.scorer
        if t == 0:
            self.state = self.model.expand_state(self.past_state, K)
            dp = self.last_dp.expand(K, M, 3)
        else:
            dp = x[:, 3 * M:].reshape(K, M, 3)
        fr = self.fr[:K]
        fr[..., 0] = (s.f_r_x - s.fr_mean[0]) / s.fr_std[0]
        fr[..., 1:] = ((u - s.fr_mean[1:]) / s.fr_std[1:]).unsqueeze(1)
        inp = torch.cat([dp, self.f_s[:K], fr], dim=-1).reshape(K, 1, 9 * M)
        y, self.state = self.model(inp, self.state)
        dp_next = y.reshape(K, M, 3)
        origin = x[:, 3 * (M - 1):3 * M] if t else torch.zeros(K, 3)
        pos = origin.unsqueeze(1) + dp_next * s.dp_std + s.dp_mean  # K x M x 3
        return torch.cat([pos.reshape(K, 3 * M), dp_next.reshape(K, 3 * M)], dim=1)


def _peer(params: Params, model, scorer: ModelScorer, K: int, H: int):
    from pytorch_mppi import MPPI

    cfg = params.mpc
    M = scorer.M
    dyn = PeerDynamics(model, scorer, K)
    table = P_TABLE - float(scorer.p_last[2])
    centre = P_CENTER - float(scorer.p_last[1])

    def running_cost(x: torch.Tensor, u: torch.Tensor, t: int) -> torch.Tensor:
        pos = x[:, : 3 * M].reshape(-1, 1, M, 3)
        return cutting_cost(pos, u.reshape(-1, 1, 2), table, centre, cfg.cost)

    s = cfg.sampling
    mppi = MPPI(
        dyn, running_cost, nx=6 * M, noise_sigma=torch.diag(torch.tensor(s.noise_std) ** 2),
        num_samples=K, horizon=H, lambda_=cfg.mppi_lambda,
        u_min=torch.tensor([s.fy[0], s.fz[0]]), u_max=torch.tensor([s.fy[1], s.fz[1]]),
        step_dependent_dynamics=True,
    )
    return mppi, dyn


def _check_peer(params: Params, model, scorer: ModelScorer, K: int, H: int) -> float:
    """Max |Δposition| (m) between the peer's per-block stepping and the shared rollout."""
    g = torch.Generator().manual_seed(7)
    cand = torch.rand(K, H, 2, generator=g) * 10
    with torch.inference_mode():
        dp = rollout(model, scorer.history, scorer.future_forces(cand)) * scorer.dp_std + scorer.dp_mean
        ours = absolute_positions(dp, torch.zeros(3))
        dyn = PeerDynamics(model, scorer, K)
        x = torch.zeros(K, 6 * scorer.M)
        peer = []
        for t in range(H):
            x = dyn(x, cand[:, t], t)
            peer.append(x[:, : 3 * scorer.M].reshape(K, scorer.M, 3))
    return float((torch.stack(peer, dim=1) - ours).abs().max())


def run(args: argparse.Namespace) -> Dict[str, Any]:
    torch.set_num_threads(1)
    params = load_params(PROJECT_ROOT)
    repeats = int(getattr(args, "repeats", 100))
    model, norm, history = _setup(params, getattr(args, "arch", "lstm"))
    cpu = bool(getattr(args, "cpu_time", False))
    clock = time.thread_time if cpu else time.perf_counter
    kernels = native.cell_kernels() and getattr(args, "arch", "lstm") == "lstm"
    result: Dict[str, Any] = {"threads": 1, "arch": getattr(args, "arch", "lstm"), "random_weights": True,
                              "clock": "thread_cpu" if cpu else "wall"}
    for K in (25, 1000):
        H = 5
        cfg = dataclasses.replace(params.mpc, n_candidates=K, horizon=H)
        p = dataclasses.replace(params, mpc=cfg)
        scorer = ModelScorer(model, norm, p)
        scorer.p_table, scorer.p_center = P_TABLE, P_CENTER
        n = max(10, repeats if K <= 100 else repeats // 4)
        fns: Dict[str, Callable[[], object]] = {}
        for kind in (params.mpc.planner, "mppi"):
            planner = make_planner(cfg, seed=0, kind=kind)

            def decide(planner=planner) -> object:
                with torch.inference_mode():
                    scorer.set_decision(history, P_LAST, 0.0)
                    return planner.plan(scorer)

            key = f"decision_ms_{K}x{H}" if kind == params.mpc.planner else f"ours_mppi_ms_{K}x{H}"
            fns[key] = decide
            if kind == params.mpc.planner and kernels:  # the same decision with ATen's calls for the cells

                def decide_aten_cells(decide=decide) -> object:
                    with native.aten_cells():
                        return decide()

                fns[f"decision_ms_{K}x{H}_aten_cells"] = decide_aten_cells
        scorer.set_decision(history, P_LAST, 0.0)
        result[f"peer_max_abs_diff_m_{K}x{H}"] = _check_peer(p, model, scorer, K, H)
        mppi, _ = _peer(p, model, scorer, K, H)
        x0 = torch.zeros(6 * scorer.M)

        def peer_decide(mppi=mppi) -> object:
            with torch.inference_mode():
                scorer.set_decision(history, P_LAST, 0.0)
                return mppi.command(x0)

        fns[f"pytorch_mppi_ms_{K}x{H}"] = peer_decide
        result.update(_interleaved_median_ms(fns, n, clock=clock))
    result["ratio_to_pytorch_mppi"] = result["ours_mppi_ms_25x5"] / result["pytorch_mppi_ms_25x5"]
    result["ratio_to_pytorch_mppi_1000x5"] = result["ours_mppi_ms_1000x5"] / result["pytorch_mppi_ms_1000x5"]
    result["budget_ms"] = 1000.0 / params.sim.control_hz * params.preprocess.block_size
    result["cell_kernels"] = kernels
    for size in ("25x5", "1000x5"):
        if f"decision_ms_{size}_aten_cells" in result:
            result[f"cell_kernels_speedup_{size}"] = result[f"decision_ms_{size}_aten_cells"] / result[f"decision_ms_{size}"]
    return result


def describe(r: Dict[str, Any]) -> str:
    return "\n".join([
        f"MPC decision latency, 1 thread, {r['arch']} with random weights (median, {r['clock']} clock):",
        f"  25 x 5   : {r['decision_ms_25x5']:.3f} ms (target <= 0.5 ms)   our MPPI {r['ours_mppi_ms_25x5']:.3f} ms"
        f"   pytorch_mppi {r['pytorch_mppi_ms_25x5']:.3f} ms",
        f"  1000 x 5 : {r['decision_ms_1000x5']:.3f} ms   our MPPI {r['ours_mppi_ms_1000x5']:.3f} ms"
        f"   pytorch_mppi {r['pytorch_mppi_ms_1000x5']:.3f} ms",
        f"  ratio ours/pytorch_mppi (MPPI, same model and cost): {r['ratio_to_pytorch_mppi']:.2f} at 25 x 5, "
        f"{r['ratio_to_pytorch_mppi_1000x5']:.2f} at 1000 x 5 (target <= 0.5)",
        f"  peer vs shared rollout, max |Δp|: {r['peer_max_abs_diff_m_25x5']:.2e} m; "
        f"real-time budget {r['budget_ms']:.0f} ms",
    ] + ([f"  with ATen's calls for the LSTM cells: 25 x 5 {r['decision_ms_25x5_aten_cells']:.3f} ms, 1000 x 5 "
          f"{r['decision_ms_1000x5_aten_cells']:.3f} ms (the cell kernels: x{r['cell_kernels_speedup_25x5']:.2f}, "
          f"x{r['cell_kernels_speedup_1000x5']:.2f})"] if "cell_kernels_speedup_25x5" in r else []))
