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
- ``LSTM``: the paper's LSTM (:class:`pipeline.models.lstm.LSTMDynamics`, ``paper`` pairing:
  ``[Δp_k, f_s_k, f_r_k]``), whose output layer starts at zero, so an untrained model *is*
  the damping law; it learns what holding ``f_s`` misses.

The training statistics (``Normalizer``) and the control period are buffers of the model
(:meth:`set_normalizer`, called by training), saved with the weights.
"""

from __future__ import annotations

import torch
from torch import nn

from pipeline.data.blocks import FEATURES
from pipeline.data.normalize import Normalizer
from pipeline.models.damping_law import damping_law_dp
from pipeline.models.lstm import LSTMDynamics

_DP, _FS, _FR = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]
KA_RANGE = (1.0e-5, 1.0)  # m/(N s): the identified gain is clipped to this (a flat history says little)


def identify_ka(dp: torch.Tensor, f_s: torch.Tensor, f_r: torch.Tensor, dt: float) -> torch.Tensor:
    """Least-squares Ka per window from physical history blocks ``B x L x M x 3`` (L >= 2).

    Block ``i >= 1``: ``Δp_i[m] = Ka S_i[m]``, ``S_i[m] = dt (g_{i-1}[M-1] + Σ_{j<m} g_i[j])``,
    ``g = f_s - f_r``; ``Ka = Σ Δp S / Σ S²`` over blocks, steps and axes.  Returns ``B``.
    """
    g = f_s - f_r
    steps = torch.cat([g[:, :-1, -1:], g[:, 1:, :-1]], dim=2)  # B x (L-1) x M x 3
    S = dt * torch.cumsum(steps, dim=2)
    num = (dp[:, 1:] * S).sum(dim=(1, 2, 3))
    den = S.square().sum(dim=(1, 2, 3)).clamp_min(1e-30)
    return (num / den).clamp(*KA_RANGE)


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

    def set_normalizer(self, normalizer: Normalizer, dt: float) -> None:
        """Store the training statistics and the control period (before training)."""
        self.feature_mean.copy_(torch.as_tensor(normalizer.mean, dtype=torch.float64))
        self.feature_std.copy_(torch.as_tensor(normalizer.std, dtype=torch.float64))
        self.dt.fill_(float(dt))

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
        ka = identify_ka(phys[..., _DP], f_s, f_r, dt)  # B
        k = ka.unsqueeze(1).expand(-1, 3)  # B x 3
        u_prev = k * (f_s[:, -1, -1] - f_r[:, -1, -1])  # B x 3
        dp = damping_law_dp(f_s[:, -1], u_prev, self._phys(future_f_r, _FR), k, dt)
        return ((dp - self.feature_mean[_DP]) / self.feature_std[_DP]).to(history.dtype)
