"""The C++ build of :class:`pipeline.models.fused.Rollout`'s forward and backward
(``csrc/fused_rollout.cpp``), compiled once per machine by
:func:`torch.utils.cpp_extension.load` (``TORCH_EXTENSIONS_DIR``, default
``~/.cache/torch_extensions``; it needs a C++ compiler and ninja, the ``ninja`` package).

At the paper's sizes a training step is bound by the number of tensor operations, and from
Python each costs the interpreter's and the binding's overhead on top of ATen's.  The C++
functions make the same ATen calls in the same order, so they give the same bits
(``tests/test_fused_cpp.py``) and the files do not depend on which path ran.  Without a
compiler, or with ``CUTTING_DYNAMICS_NO_CPP=1``, the Python loops of ``fused.py`` run.
"""

from __future__ import annotations

import functools
import logging
import os
import shutil
from pathlib import Path
from types import ModuleType
from typing import Optional

log = logging.getLogger(__name__)

SOURCE = Path(__file__).with_name("csrc") / "fused_rollout.cpp"
DISABLE_ENV = "CUTTING_DYNAMICS_NO_CPP"


def _ninja_on_path() -> None:
    """The ``ninja`` wheel's binary on ``PATH`` when no system ninja is (torch looks it up there)."""
    if shutil.which("ninja"):
        return
    try:
        import ninja
    except ImportError:
        return
    os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


@functools.lru_cache(maxsize=None)
def extension() -> Optional[ModuleType]:
    """The compiled module (``forward``, ``backward``), or None (then ``fused.py``'s Python
    loops run: the same numbers, slower)."""
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return None
    _ninja_on_path()
    try:
        from torch.utils.cpp_extension import load

        log.info("fused rollout: loading the C++ build of %s (compiled once per machine)", SOURCE.name)
        return load(name="cutting_dynamics_fused_rollout", sources=[str(SOURCE)], extra_cflags=["-O2"],
                    verbose=False)
    except Exception as exc:  # no compiler, no ninja, a read-only cache: the Python loops do the same
        log.warning("fused rollout: no C++ build (%s: %s); using the Python loops (same numbers, slower)",
                    type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")
        return None
