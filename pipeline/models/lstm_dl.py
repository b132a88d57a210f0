"""``lstm_dl``: the damping law plus a learned residual (a structured variant beyond the paper).

In the velocity-resolved damping controller the knife moves with ``u = Ka (f_s - f_r)``; what
is unknown at decision time is how the sensed force ``f_s`` will evolve, and the gain ``Ka``
the data were recorded with.  This variant predicts

    Δp̂_h = DL_h(history, future_f_r; Ka_hat) + LSTM_h

- ``DL``: :func:`pipeline.models.damping_law.damping_law_dp` -- the recorded timing, the
  predicted blocks' own reference forces, ``f_s`` held at the last history block (the
  rollout's assumption).  The reference forces reach the prediction only through this
  known control law, never through the learned part.
- ``Ka_hat``: identified per window from the history alone, by least squares of the history's
  displacements on the integrated ``f_s - f_r`` (one gain for the three axes; the trials and
  the MPC use one Ka on every axis): no extra input, so the MPC, the evaluation and training
  call it through the same :func:`pipeline.models.rollout.rollout` as every variant.
- ``c``: the arm's velocity lag (``models.<name>.velocity_lag``): the knife's step follows
  the command through ``s_n = c s_{n-1} + (1 - c) dt u_{n-1}``
  (:func:`~pipeline.models.damping_law.lagged_steps`).  It belongs to the robot, not to the
  material, so it is one number per data set, fitted before training on the training windows
  (:func:`fit_velocity_lag`) and saved with the weights; ``c = 0`` is the law above.
- ``LSTM``: the paper's LSTM (:class:`pipeline.models.lstm.LSTMDynamics`, ``paper`` pairing:
  ``[Δp_k, f_s_k, f_r_k]``), whose output layer starts at zero, so an untrained model *is*
  the damping law; it learns what holding ``f_s`` misses.

The training statistics (``Normalizer``), the control period and ``c`` are buffers of the
model (:meth:`set_normalizer` and :meth:`set_lag`, called by training), saved with the weights.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Dict, Optional, Sequence

import torch
from torch import nn

from pipeline.data.blocks import FEATURES
from pipeline.data.datasets import BlockWindows
from pipeline.data.normalize import Normalizer
from pipeline.models.damping_law import damping_law_dp
from pipeline.models.lstm import LSTMDynamics

_DP, _FS, _FR = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]
KA_RANGE = (1.0e-5, 1.0)  # m/(N s): the identified gain is clipped to this (a flat history says little)
LAG_FIT_WINDOWS = 20000  # at most this many training windows (evenly spaced) fit the one-number lag
DEFAULT_VELOCITY_LAG = Path("metrics/velocity_lag.json")  # the velocity_lag stage's output, read by train, evaluate, mpc
LAG_MAX = 0.95  # c = exp(-dt / tau): tau <= 20 dt (0.1 s at 200 Hz); beyond, the knife would barely follow its command


def identify_ka(dp: torch.Tensor, f_s: torch.Tensor, f_r: torch.Tensor, dt: float,
                lag: float = 0.0) -> torch.Tensor:
    """Least-squares Ka per window from physical history blocks ``B x L x M x 3`` (L >= 2).

    Block ``i >= 1``: ``Δp_i[m] = Ka S_i[m]``, ``S_i[m] = dt (g_{i-1}[M-1] + Σ_{j<m} g_i[j])``,
    ``g = f_s - f_r``; ``Ka = Σ Δp S / Σ S²`` over blocks, steps and axes.  With a velocity
    lag ``c`` (:func:`~pipeline.models.damping_law.lagged_steps`) each step ``s_n`` less
    ``c s_{n-1}`` is ``(1 - c)`` times the commanded step, so ``Δp`` becomes its running sum of
    ``s_n - c s_{n-1}`` and ``S`` is scaled by ``1 - c``.  Returns ``B``.
    """
    g = f_s - f_r
    steps = torch.cat([g[:, :-1, -1:], g[:, 1:, :-1]], dim=2)  # B x (L-1) x M x 3
    S = dt * torch.cumsum(steps, dim=2)
    target = dp[:, 1:]
    if lag != 0.0:
        s = torch.diff(dp, dim=2, prepend=torch.zeros_like(dp[:, :, :1]))  # each step's displacement
        s_before = torch.cat([s[:, :-1, -1:], s[:, 1:, :-1]], dim=2)  # B x (L-1) x M x 3: s_{n-1}
        target = target - lag * torch.cumsum(s_before, dim=2)
        S = (1.0 - lag) * S
    num = (target * S).sum(dim=(1, 2, 3))
    den = S.square().sum(dim=(1, 2, 3)).clamp_min(1e-30)
    return (num / den).clamp(*KA_RANGE)


def fit_velocity_lag(model: "DampingResidualLSTM", history: torch.Tensor, future: torch.Tensor) -> float:
    """The arm's velocity lag ``c`` in ``[0, LAG_MAX]`` that minimizes the prior's multi-step
    MSE (normalized units, the training loss of an untrained model) on training windows
    ``B x L x M x 9`` / ``B x H x M x 9``: a grid of step 0.05, then golden-section search
    between the best point's neighbours.  The lag is the robot's, not the material's: one
    value for the data set, fitted on its training split.  Leaves ``model.lag`` at the result."""
    f_r, target = future[..., FEATURES["f_r"]].to(history.dtype), future[..., _DP]

    def loss(c: float) -> float:
        model.set_lag(c)
        with torch.no_grad():
            return float(torch.mean((model.prior(history, f_r) - target) ** 2))

    grid = [round(0.05 * i, 2) for i in range(int(round(LAG_MAX / 0.05)) + 1)]
    losses = [loss(c) for c in grid]
    best = min(range(len(grid)), key=losses.__getitem__)
    lo, hi = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
    ratio = (5 ** 0.5 - 1) / 2
    a, b = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    fa, fb = loss(a), loss(b)
    while hi - lo > 1e-4:
        if fa <= fb:
            hi, b, fb = b, a, fa
            a = hi - ratio * (hi - lo)
            fa = loss(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + ratio * (hi - lo)
            fb = loss(b)
    candidates = [(losses[best], grid[best]), (fa, a), (fb, b)]
    lag = round(min(candidates)[1], 4)
    model.set_lag(lag)
    return lag


def fit_lag_on_windows(models: Sequence["DampingResidualLSTM"], windows: BlockWindows) -> float:
    """:func:`fit_velocity_lag` once on (up to ``LAG_FIT_WINDOWS`` evenly spaced) training
    ``windows``, set in every model: the lag depends on the data, not on the seed, so every
    member of an ensemble and every worker count get the same number."""
    step = -(-len(windows) // LAG_FIT_WINDOWS)
    history, future, _ = windows.batch(torch.arange(0, len(windows), step))
    lag = fit_velocity_lag(models[0], history, future)
    for m in models:
        m.set_lag(lag)
    return lag


class DampingResidualLSTM(LSTMDynamics):
    """The damping law with an identified Ka plus the paper's LSTM as a residual."""

    arch = "lstm_dl"

    def __init__(self, block_size: int = 10, hidden_size: int = 9, num_layers: int = 2,
                 pairing: str = "paper") -> None:
        if pairing != "paper":
            raise ValueError("lstm_dl: the residual LSTM uses the paper pairing (the law gets the "
                             f"predicted blocks' f_r itself), got pairing '{pairing}'")
        super().__init__(block_size, hidden_size, num_layers, pairing)
        nn.init.zeros_(self.output_layer.weight)
        nn.init.zeros_(self.output_layer.bias)
        self.register_buffer("feature_mean", torch.zeros(9, dtype=torch.float64))
        self.register_buffer("feature_std", torch.ones(9, dtype=torch.float64))
        self.register_buffer("dt", torch.tensor(0.005, dtype=torch.float64))
        # the arm's velocity lag c of the prior (fit_velocity_lag); 0: the knife follows the command
        self.register_buffer("lag", torch.tensor(0.0, dtype=torch.float64))

    def set_normalizer(self, normalizer: Normalizer, dt: float) -> None:
        """Store the training statistics and the control period (before training)."""
        self.feature_mean.copy_(torch.as_tensor(normalizer.mean, dtype=torch.float64))
        self.feature_std.copy_(torch.as_tensor(normalizer.std, dtype=torch.float64))
        self.dt.fill_(float(dt))

    def set_lag(self, lag: float) -> None:
        """The prior's velocity lag ``c`` in ``[0, LAG_MAX]`` (:func:`fit_velocity_lag`)."""
        if not 0.0 <= lag <= LAG_MAX:
            raise ValueError(f"lstm_dl: the velocity lag must be in [0, {LAG_MAX}], got {lag}")
        self.lag.fill_(float(lag))

    def _phys(self, x: torch.Tensor, part: slice) -> torch.Tensor:
        return torch.addcmul(self.feature_mean[part], x.to(torch.float64), self.feature_std[part])

    def prior(self, history: torch.Tensor, future_f_r: torch.Tensor) -> torch.Tensor:
        """The damping-law part: ``B x L x M x 9`` history, ``K x H x M x 3`` future f_r
        (normalized) -> ``K x H x M x 3`` normalized Δp."""
        if history.shape[1] < 2:
            raise ValueError("lstm_dl: identifying Ka needs at least 2 history blocks (preprocess.history_blocks)")
        dt = float(self.dt)
        phys = self._phys(history, slice(None))  # all features at once: one conversion
        f_s, f_r = phys[..., _FS], phys[..., _FR]
        lag, dp_hist = float(self.lag), phys[..., _DP]
        ka = identify_ka(dp_hist, f_s, f_r, dt, lag)  # B
        k = ka.unsqueeze(1).expand(-1, 3)  # B x 3
        u_prev = k * (f_s[:, -1, -1] - f_r[:, -1, -1])  # B x 3
        step_prev = dp_hist[:, -1, -1] - dp_hist[:, -1, -2]  # B x 3: the last measured step
        dp = damping_law_dp(f_s[:, -1], u_prev, self._phys(future_f_r, _FR), k, dt, lag, step_prev)
        return ((dp - self.feature_mean[_DP]) / self.feature_std[_DP]).to(history.dtype)


def identified_damping_law(normalizer: Normalizer, dt: float, train_windows: Optional[BlockWindows] = None,
                           lag: Optional[float] = None, block_size: Optional[int] = None) -> DampingResidualLSTM:
    """LSTM-DL's prior alone, as a model: the damping law with Ka identified per window from
    its history and the arm's velocity lag ``lag`` (the ``velocity_lag`` stage's), or, without
    it, fitted on ``train_windows`` (its residual is zero: an untrained ``lstm_dl``), in eval
    mode.  The physics-only predictor of the evaluation and the MPC
    (``damping_law_identified``).  ``block_size`` defaults to ``train_windows``'."""
    if lag is None and train_windows is None:
        raise ValueError("identified_damping_law: needs the velocity lag or the training windows to fit it on")
    model = DampingResidualLSTM(block_size=block_size or train_windows.block_size)
    model.set_normalizer(normalizer, dt)
    if lag is None:
        fit_lag_on_windows([model], train_windows)
    else:
        model.set_lag(lag)
    return model.eval()


def velocity_lag_record(lag: float, dt: float, windows: int) -> Dict[str, float]:
    """The ``velocity_lag`` stage's metrics: ``velocity_lag`` (c), ``time_constant_ms``
    (``tau = -dt / ln c``; 0 for c = 0) and the number of training windows it was fitted on."""
    tau = -dt / math.log(lag) * 1000.0 if lag > 0.0 else 0.0
    return {"velocity_lag": float(lag), "time_constant_ms": round(tau, 3), "fit_windows": int(windows)}


def fit_split_velocity_lag(blocks_dir: Path | str, history: int, horizon: int, dt: float) -> Dict[str, float]:
    """The data set's velocity lag: :func:`fit_lag_on_windows` on the training split of
    ``blocks_dir`` (windows of ``history`` + ``horizon`` blocks), as :func:`velocity_lag_record`."""
    blocks_dir = Path(blocks_dir)
    windows = BlockWindows(blocks_dir / "train.npz", history, horizon)
    if len(windows) == 0:
        raise ValueError(f"{blocks_dir / 'train.npz'}: no window of {history} + {horizon} blocks to fit the velocity lag on")
    model = identified_damping_law(Normalizer.load(blocks_dir / "stats.json"), dt, windows)
    return velocity_lag_record(float(model.lag), dt, min(len(windows), LAG_FIT_WINDOWS))


def read_velocity_lag(path: Path | str) -> float:
    """``velocity_lag`` of the ``velocity_lag`` stage's file, checked; the error names the file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no fitted velocity lag (run the velocity_lag stage: dvc repro velocity_lag)")
    try:
        lag = float(json.loads(path.read_text())["velocity_lag"])
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a velocity-lag file ({type(exc).__name__}: {exc})") from exc
    if not 0.0 <= lag <= LAG_MAX:
        raise ValueError(f"{path}: velocity_lag must be in [0, {LAG_MAX}], got {lag}")
    return lag
