"""The paper's block transform (Eq. "block" and "relative displacement").

Per 5 ms step the features are [dp (3), f_s (3), f_r (3)].  Steps are grouped into
non-overlapping blocks of M steps; the positions of block b are made relative to the last
position of block b-1 (block 0: relative to the trial's first position).  A trailing
partial block is dropped.  This is the one implementation, used by ``preprocess`` offline
and by the MPC online.
"""

from __future__ import annotations

import numpy as np

N_FEATURES = 9
FEATURES = {"dp": slice(0, 3), "f_s": slice(3, 6), "f_r": slice(6, 9)}


def block_features(p: np.ndarray, f_s: np.ndarray, f_r: np.ndarray, block_size: int) -> np.ndarray:
    """(N, 3) x 3 arrays -> (N // M, M, 9) blocks of [dp, f_s, f_r], dp relative to the
    previous block's last position."""
    if block_size < 1:
        raise ValueError(f"block_size: must be >= 1, got {block_size}")
    for name, a in (("p", p), ("f_s", f_s), ("f_r", f_r)):
        if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] != p.shape[0]:
            raise ValueError(f"{name}: expected shape ({p.shape[0]}, 3) like p, got {a.shape}")
    n_blocks = p.shape[0] // block_size
    n = n_blocks * block_size
    P = p[:n].reshape(n_blocks, block_size, 3)
    ref = np.empty((n_blocks, 1, 3), dtype=p.dtype)
    if n_blocks:
        ref[0, 0] = p[0]
        ref[1:, 0] = P[:-1, -1]
    dp = P - ref
    return np.concatenate(
        [dp, f_s[:n].reshape(n_blocks, block_size, 3), f_r[:n].reshape(n_blocks, block_size, 3)],
        axis=-1,
    )
