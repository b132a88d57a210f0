"""Seeds derived from names: one 31-bit seed per (base seed, purpose, class, index, ...)."""

from __future__ import annotations

import hashlib


def stable_seed(*parts: object) -> int:
    """A 31-bit seed from its parts, identical across processes and Python versions."""
    digest = hashlib.sha256(":".join(str(p) for p in parts).encode()).hexdigest()
    return int(digest[:8], 16) & 0x7FFFFFFF
