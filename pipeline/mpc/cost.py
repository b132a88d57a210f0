"""The paper's MPC cost (Appendix), the one implementation used by every planner and by
the closed-loop report's mean cost.

For a horizon of ``H`` blocks of ``M`` steps, per candidate::

    C = c_cut Σ_k max(0, p^z_k - p_table)^2 + c_cut_linear Σ_k max(0, p^z_k - p_table)
      + c_saw Σ_k max(0, |p^y_k - p_center| - d + ε)^2
      + c_v   Σ_k ||v_k||^2

``p_k`` are the absolute knife-edge positions of block ``k`` and ``v_k`` the reference
force (Y, Z) commanded over that block.  A block has M positions: the position terms of
block ``k`` are the **mean over its M steps**, so the sums run over blocks as in the paper
and the weights do not change meaning with M.  Units are SI (m, N); ``docs/mpc.md``
explains the default weights' scales.

The cut term counts only the height *above* the board: the knife cannot go below it, so
on every physically possible trajectory this is the paper's ``(p^z - p_table)^2``; it
differs only on predictions that pass through the board, which an imperfect model makes
near the end of a cut and which the two-sided term would punish by braking short of the
board (measured on a test double: the two-sided term stalled 0.3 mm above the board).
The squared term's gradient vanishes at the board, so near the end of a cut a millimetre
of descent is worth almost nothing against any effort; the linear term ``c_cut_linear``
(per metre) keeps the value of a millimetre the same at every height (``c_cut_linear =
0`` gives the paper's cost).

The sawing term is zero while the knife stays inside ``|p_y - p_center| < d - ε`` and
quadratic beyond: it does not ask for sawing, it bounds it, so the planner saws only when
the model predicts that lateral motion helps the cut term.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import torch

from pipeline.config import CostConfig


def absolute_positions(dp: torch.Tensor, p_last: Optional[torch.Tensor]) -> torch.Tensor:
    """Absolute positions from relative block displacements (the block transform inverted).

    Block ``k``'s displacements are relative to block ``k-1``'s last position, so block
    ``k``'s positions are ``p_last + Σ_{j<k} Δp_j[-1] + Δp_k``.

    Args:
        dp: ``K x H x M x 3`` displacements in metres (denormalized).
        p_last: ``3`` or ``K x 3``, the last measured absolute position (metres); ``None``:
            positions relative to it (``p_last = 0``, one addition fewer on the MPC's path).

    Returns:
        ``K x H x M x 3`` absolute positions.
    """
    if dp.dim() != 4 or dp.shape[-1] != 3:
        raise ValueError(f"absolute_positions: dp must be K x H x M x 3, got {tuple(dp.shape)}")
    last = dp[:, :, -1]  # K x H x 3
    base = torch.cumsum(last, dim=1) - last  # K x H x 3: Σ_{j<k} Δp_j[-1]
    if p_last is not None:
        base = p_last.reshape(-1, 1, 3).to(dp.dtype) + base
    return base.unsqueeze(2) + dp


def position_offsets(p: torch.Tensor, p_table: float, p_center: float) -> torch.Tensor:
    """What the position terms read of the positions ``p: K x H x M x 3`` (m): per step
    ``[..., 0] = p_y - p_center`` and ``[..., 1] = p_z - p_table`` (``K x H x M x 2``, m)."""
    if p.dim() != 4 or p.shape[-1] != 3:
        raise ValueError(f"cost: positions must be K x H x M x 3, got {tuple(p.shape)}")
    return p[..., 1:] - p.new_tensor((p_center, p_table))


def step_excess(q: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """The position terms' arguments from the offsets ``q: K x H x M x 2`` of
    :func:`position_offsets`, **in place**: ``[..., 0]`` the sawing excess
    ``max(0, |p_y - p_center| - d + eps)``, ``[..., 1]`` the height above the board
    ``max(0, p_z - p_table)``."""
    if q.dim() != 4 or q.shape[-1] != 2:
        raise ValueError(f"cost: offsets must be K x H x M x 2, got {tuple(q.shape)}")
    q[..., 0].abs_().sub_(cfg.d).add_(cfg.eps)
    return q.clamp_(min=0.0)


def _check_forces(q: torch.Tensor, f_r: torch.Tensor) -> None:
    if f_r.dim() != 3 or f_r.shape[-1] != 2 or f_r.shape[:2] != q.shape[:2]:
        raise ValueError(
            f"cost: f_r must be K x H x 2 matching positions {tuple(q.shape[:2])}, got {tuple(f_r.shape)}"
        )


def cost_terms(
    p: torch.Tensor, f_r: torch.Tensor, p_table: float, p_center: float, cfg: CostConfig
) -> Dict[str, torch.Tensor]:
    """The three weighted terms of the Appendix cost, each ``K``.

    Args:
        p: ``K x H x M x 3`` absolute knife-edge positions (m).
        f_r: ``K x H x 2`` reference force (Y, Z) per block (N), the decision ``v``.
        p_table: height of the board surface (m), the cut term's target.
        p_center: the sawing centre on Y (m).
        cfg: weights ``c_cut, c_cut_linear, c_saw, c_v`` and the sawing band ``d, eps``.

    Returns:
        ``{"cut": K, "saw": K, "effort": K}``.
    """
    e = step_excess(position_offsets(p, p_table, p_center), cfg)
    _check_forces(e, f_r)
    M = p.shape[2]
    saw, height = e[..., 0], e[..., 1]  # K x H x M each
    cut = (height * cfg.c_cut + cfg.c_cut_linear).mul_(height).sum(dim=(1, 2)).div_(M)
    return {"cut": cut, "saw": saw.square().sum(dim=(1, 2)).mul_(cfg.c_saw / M),
            "effort": f_r.square().sum(dim=(1, 2)).mul_(cfg.c_v)}


_WEIGHTS: Dict[Tuple[Any, ...], Tuple[torch.Tensor, torch.Tensor]] = {}


def _position_weights(cfg: CostConfig, M: int, dtype: torch.dtype) -> Tuple[torch.Tensor, torch.Tensor]:
    """``a = (c_saw, c_cut) / M`` and ``b = (0, c_cut_linear) / M`` (each ``2``), made once
    per weights, ``M``, dtype and grad mode (a tensor made under ``torch.inference_mode()``
    cannot be saved for a backward pass)."""
    key = (cfg.c_saw, cfg.c_cut, cfg.c_cut_linear, M, dtype, torch.is_inference_mode_enabled())
    w = _WEIGHTS.get(key)
    if w is None:
        if len(_WEIGHTS) >= 64:
            _WEIGHTS.clear()
        w = _WEIGHTS[key] = (torch.tensor((cfg.c_saw / M, cfg.c_cut / M), dtype=dtype),
                             torch.tensor((0.0, cfg.c_cut_linear / M), dtype=dtype))
    return w


def offsets_cost(q: torch.Tensor, f_r: torch.Tensor, cfg: CostConfig) -> torch.Tensor:
    """:func:`cutting_cost` from the offsets ``q: K x H x M x 2`` of :func:`position_offsets`
    (overwritten) and ``f_r: K x H x 2`` -> ``K``: the two position terms in one pass,
    ``Σ_{h,m} e (a e + b) / M`` over the excess ``e`` of :func:`step_excess` with
    ``a = (c_saw, c_cut)``, ``b = (0, c_cut_linear)`` (one reduction instead of four)."""
    e = step_excess(q, cfg)
    _check_forces(e, f_r)
    a, b = _position_weights(cfg, e.shape[2], e.dtype)
    position = torch.addcmul(b, e, a).mul_(e).sum(dim=(1, 2, 3))  # K
    return position.add_(f_r.square().sum(dim=(1, 2)), alpha=cfg.c_v)


def cutting_cost(
    p: torch.Tensor, f_r: torch.Tensor, p_table: float, p_center: float, cfg: CostConfig
) -> torch.Tensor:
    """The Appendix cost per candidate: ``K x H x M x 3`` positions, ``K x H x 2`` forces -> ``K``
    (:func:`cost_terms` summed, computed by :func:`offsets_cost`)."""
    return offsets_cost(position_offsets(p, p_table, p_center), f_r, cfg)


def offsets_readout(dp_mean: torch.Tensor, dp_std: torch.Tensor, H: int, M: int) -> Tuple[torch.Tensor, torch.Tensor]:
    """The offsets of :func:`position_offsets` (targets 0, positions relative to the last
    measured one) as a linear map of the flattened normalized displacements:
    ``q = dp_n.reshape(K, H*M*3) @ R + r``, ``R: (H M 3) x (H M 2)``, ``r: H M 2``.

    Built by running the basis vectors through the denormalization and
    :func:`absolute_positions` (in float64), so the map is that code's; a caller subtracts
    its targets from ``r`` (the MPC hands it to the rollout, which folds it into the model's
    last layer: :func:`pipeline.models.rollout.rollout`'s ``readout``)."""
    n = H * M * 3
    x = torch.cat([torch.zeros(1, n, dtype=torch.float64), torch.eye(n, dtype=torch.float64)]).reshape(n + 1, H, M, 3)
    p = absolute_positions(x * dp_std.double() + dp_mean.double(), None)[..., 1:].reshape(n + 1, H * M * 2)
    return (p[1:] - p[:1]).float(), p[0].float()
