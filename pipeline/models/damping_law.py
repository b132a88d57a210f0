"""The damping-law predictor: the physics prior of the velocity-resolved damping controller.

The controller commands ``u = Ka (f_s - f_r)`` every control step (Eq. (1),
:func:`pipeline.control.damping.damping_command`), and the knife edge moves with it:
``p_{n+1} = p_n + u_n dt``.  Predicting blocks therefore needs only the reference forces of
the predicted blocks and the sensed force, which is unknown in the future and -- the same
assumption as :func:`pipeline.models.rollout.rollout` -- **held at the last history block**
(every predicted block repeats its M steps of ``f_s``).

Timing (exactly that of the recorded trials and the simulator): the position recorded at
step ``n`` results from the commands of steps ``< n``.  A block's relative displacement
(:func:`pipeline.data.blocks.block_features`: positions minus the previous block's last
position) at step ``m`` is therefore ``dt`` times the sum of the commands from the last step
of the previous block up to step ``m - 1`` of this block:

    Δp_h[m] = dt * (u_{h-1}[M-1] + Σ_{j<m} u_h[j]),   u_h[j] = Ka (f_s_held[j] - f_r_h[j])

with ``u_{-1}[M-1]`` the last history step's command (its measured ``f_s`` and applied
``f_r``).  Computed in physical units (the :class:`~pipeline.data.normalize.Normalizer`
undone and re-applied) and returned normalized, like the learned models.  It knows nothing of
the material: it is the baseline a learned model must beat, and the model of the
damping-law MPC.
"""

from __future__ import annotations

import functools
from typing import Optional, Sequence, Tuple, Union

import torch

from pipeline.data.blocks import FEATURES
from pipeline.data.normalize import Normalizer

_DP, _FS, _FR = FEATURES["dp"], FEATURES["f_s"], FEATURES["f_r"]

Gain = Union[float, Sequence[float], torch.Tensor]


def ka_tensor(ka: Gain, batch: Sequence[int], dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """``ka`` as an ``N x 3`` tensor (N = 1 or a batch size in ``batch``).

    Accepted: a number (every axis, every sample); a list/tuple of 3 numbers (per axis);
    a tensor of shape ``()`` (scalar), ``(N,)`` (one gain per sample, every axis) or
    ``(N, 3)`` (per sample and axis), with ``N`` 1 or one of ``batch``.  A per-axis gain
    common to all samples as a tensor is ``(1, 3)``.
    """
    if isinstance(ka, torch.Tensor):
        k = ka.to(dtype)
        if k.dim() == 0:
            k = k.reshape(1, 1).expand(1, 3)
        elif k.dim() == 1:
            k = k.unsqueeze(1).expand(-1, 3)
        elif k.dim() != 2 or k.shape[1] != 3:
            raise ValueError(f"ka: expected a tensor (), (N,) or (N, 3), got {tuple(ka.shape)}")
    elif isinstance(ka, (int, float)):
        k = torch.full((1, 3), float(ka), dtype=dtype)
    else:
        vals = [float(v) for v in ka]
        if len(vals) != 3:
            raise ValueError(f"ka: a sequence must give the 3 axes, got {len(vals)} values")
        k = torch.tensor([vals], dtype=dtype)
    if k.shape[0] != 1 and k.shape[0] not in tuple(batch):
        raise ValueError(f"ka: {k.shape[0]} gains for a batch of {tuple(batch)}")
    if not torch.all(torch.isfinite(k)) or torch.any(k <= 0):
        raise ValueError(f"ka: the admittance gains must be finite and > 0, got {k.tolist()}")
    return k


def damping_law_dp(f_s_held: torch.Tensor, u_prev: torch.Tensor, f_r: torch.Tensor,
                   ka: torch.Tensor, dt: float, lag: float = 0.0,
                   step_prev: Optional[torch.Tensor] = None) -> torch.Tensor:
    """The integration in physical units.

    Args:
        f_s_held: ``B x M x 3`` sensed force held over every predicted block (N).
        u_prev: ``(1, B or K) x 3`` the command of the last step before the predicted blocks (m/s).
        f_r: ``K x H x M x 3`` reference forces of the predicted blocks (N), K == B or B == 1.
        ka: ``N x 3`` admittance gains (N = 1, B or K), m/(N s).
        dt: control period (s).
        lag: ``c`` of a first-order velocity lag (:func:`lagged_steps`); 0 (the default): the
            knife moves with the command at once, the law above.
        step_prev: ``(1, B or K) x 3`` the last measured step's displacement (m), needed when
            ``lag > 0``.

    Returns:
        ``K x H x M x 3`` relative displacements (m).
    """
    K, H, M, _ = f_r.shape
    k = ka.reshape(-1, 1, 1, 3)
    u = k * (f_s_held.unsqueeze(1) - f_r)  # K x H x M x 3, the predicted steps' commands
    # command of the step before each block: the previous block's last step (history for h = 0)
    before = torch.cat([u_prev.expand(K, 3).unsqueeze(1), u[:, :-1, -1]], dim=1)  # K x H x 3
    steps = torch.cat([before.unsqueeze(2), u[:, :, :-1]], dim=2)  # K x H x M x 3
    if lag == 0.0:
        return dt * torch.cumsum(steps, dim=2)
    if step_prev is None:
        raise ValueError("damping_law_dp: a velocity lag needs the last measured step (step_prev)")
    return torch.cumsum(lagged_steps(dt * steps, step_prev, lag), dim=2)


def lagged_steps(commanded: torch.Tensor, step_prev: torch.Tensor, lag: float) -> torch.Tensor:
    """The steps of a knife whose velocity lags the command by a first-order filter:
    ``s_n = c s_{n-1} + (1 - c) d_n`` (``c = exp(-dt / tau)``, tau the arm's velocity-loop
    time constant), from the commanded steps ``d = dt u`` ``K x H x M x 3`` and the last
    measured step ``s_{-1}`` ``(1 or K) x 3`` (m); returns ``K x H x M x 3`` steps (m).

    Closed form ``s_n = c^{n+1} s_{-1} + (1 - c) sum_{j<=n} c^{n-j} d_j``: one ``HM x HM``
    matrix product instead of a loop over the ``H M`` steps."""
    K, H, M, _ = commanded.shape
    forced_gain, free_gain = _lag_filter(H * M, float(lag))
    forced = torch.einsum("nj,kjd->knd", forced_gain, commanded.reshape(K, H * M, 3))
    free = free_gain.view(1, -1, 1) * step_prev.reshape(-1, 1, 3)
    return (forced + free).reshape(K, H, M, 3)


@functools.lru_cache(maxsize=16)
def _lag_filter(steps: int, lag: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(1 - c) c^{n-j}`` (``steps x steps``, lower triangular) and ``c^{n+1}`` (``steps``):
    the same for every call of a run (the MPC calls :func:`lagged_steps` at every decision),
    so built once; callers only read them."""
    n = torch.arange(steps, dtype=torch.float64)
    c = torch.tensor(lag, dtype=torch.float64)
    power = n.unsqueeze(1) - n.unsqueeze(0)  # n - j
    decay = torch.where(power >= 0, c ** power.clamp_min(0), torch.zeros((), dtype=torch.float64))
    return (1.0 - c) * decay, c ** (n + 1)


class DampingLawPredictor:
    """``predictor(history, future_f_r, ka) -> Δp̂``, normalized in and out.

    Args:
        normalizer: the training :class:`Normalizer` of the blocks.
        dt: control period (s), ``1 / sim.control_hz``.

    Call:
        history: ``B x L x M x 9`` normalized blocks ``[Δp, f_s, f_r]``;
        future_f_r: ``K x H x M x 3`` normalized reference forces of the predicted blocks
            (``K == B`` or ``B == 1``, as :func:`~pipeline.models.rollout.rollout`);
        ka: the admittance gain, see :func:`ka_tensor` (scalar, per axis, per sample);
        returns ``K x H x M x 3`` normalized predicted displacements.
    """

    def __init__(self, normalizer: Normalizer, dt: float) -> None:
        if not dt > 0:
            raise ValueError(f"dt: the control period must be > 0, got {dt}")
        self.dt = float(dt)
        self.mean = torch.as_tensor(normalizer.mean, dtype=torch.float64)
        self.std = torch.as_tensor(normalizer.std, dtype=torch.float64)

    def _phys(self, x: torch.Tensor, part: slice) -> torch.Tensor:
        return x.to(torch.float64) * self.std[part] + self.mean[part]

    def __call__(self, history: torch.Tensor, future_f_r: torch.Tensor, ka: Gain) -> torch.Tensor:
        if history.dim() != 4 or history.shape[-1] != 9:
            raise ValueError(f"DampingLawPredictor: history must be B x L x M x 9, got {tuple(history.shape)}")
        if future_f_r.dim() != 4 or future_f_r.shape[-1] != 3:
            raise ValueError(f"DampingLawPredictor: future_f_r must be K x H x M x 3, got {tuple(future_f_r.shape)}")
        B, _, M, _ = history.shape
        K = future_f_r.shape[0]
        if future_f_r.shape[2] != M:
            raise ValueError(f"DampingLawPredictor: block size {future_f_r.shape[2]} != history's {M}")
        if B != K and B != 1:
            raise ValueError(f"DampingLawPredictor: history batch {B} must be 1 or equal the candidates K={K}")
        k = ka_tensor(ka, (B, K))
        last = history[:, -1]  # B x M x 9
        f_s_held = self._phys(last[..., _FS], _FS)  # B x M x 3
        f_r_last = self._phys(last[:, -1, _FR], _FR)  # B x 3
        u_prev = k * (f_s_held[:, -1] - f_r_last)  # (1, B or K) x 3: the last measured step's command
        dp = damping_law_dp(f_s_held, u_prev, self._phys(future_f_r, _FR), k, self.dt)
        return ((dp - self.mean[_DP]) / self.std[_DP]).to(history.dtype)
