"""The C++ build of the rollout loops (``csrc/``), compiled once per machine by
:func:`torch.utils.cpp_extension.load` (needs a C++ compiler and ninja, the ``ninja``
package): :class:`pipeline.models.fused.Rollout`'s forward and backward (the training step)
and :class:`pipeline.models.lstm.LSTMDynamics`' inference fast path (the history's
wavefront and the recursive steps: every MPC decision).

Why: at the paper's sizes a training step or a decision is bound by the number of tensor
operations, and from Python each costs the interpreter's and the binding's overhead on top
of ATen's.  The C++ functions make the same ATen calls in the same order on the same
tensors, except the LSTM cell's elementwise update and its backward (``csrc/lstm_cell.cpp``:
one loop each instead of about a dozen ATen calls, 703 -> 379 calls per training step),
whose kernels reproduce ATen's own (SLEEF's exp in the sigmoid at the dispatched vector
width, MKL VML's tanh, FMA in addcmul where ATen's kernels have it) and are checked against
ATen once per process: where they differ (another CPU family, a torch without MKL) the ATen
calls run.  So every path gives the same bits (``tests/test_native.py``) and no file depends
on which ran.  The small products of each recurrent step (``bmm`` / ``baddbmm`` of a layer's
weights on a step's activations in training, ``addmm`` in a decision's recursive steps) are
``csrc/small_gemm.cpp``'s register-blocked loop, which sums each element in MKL's order at
these sizes (over k in order, one FMA per term, then the added term) and is checked against
ATen once per shape: −9 % of a training step (``bench step``).  The build also holds
``csrc/adam.cpp``, the training optimizer's update in one loop per parameter
(:mod:`pipeline.models.optimizer`, checked against ``torch.optim.Adam``).  Without a
compiler, or with ``CUTTING_DYNAMICS_NO_CPP=1``, the Python loops run;
with ``CUTTING_DYNAMICS_NO_CELL_KERNELS=1`` the C++ loops make ATen's calls for the cells too, with
``CUTTING_DYNAMICS_NO_SMALL_GEMM=1`` for the products.

The build lives in ``TORCH_EXTENSIONS_DIR`` (default ``~/.cache/torch_extensions``) under a
name made from the sources' hash, compiled from a copy of them there: every clone and run
directory with the same sources shares one build, and a changed source gets its own.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import logging
import os
import shutil
import sys
from pathlib import Path
from types import ModuleType
from typing import Iterator, List, Optional

log = logging.getLogger(__name__)

CODE_DEPS = ("csrc",)  # pipeline.dvcgen: the sources compiled here are code of every stage that imports this
CSRC = Path(__file__).with_name("csrc")
SOURCES = ("loops.h", "lstm_cell.cpp", "small_gemm.cpp", "fused_rollout.cpp", "lstm_fast.cpp", "adam.cpp", "bindings.cpp")
DISABLE_ENV = "CUTTING_DYNAMICS_NO_CPP"
NO_CELL_KERNELS_ENV = "CUTTING_DYNAMICS_NO_CELL_KERNELS"  # read by csrc/lstm_cell.cpp at each rollout
NO_SMALL_GEMM_ENV = "CUTTING_DYNAMICS_NO_SMALL_GEMM"  # read by csrc/small_gemm.cpp at each product


@contextlib.contextmanager
def env_switch(name: str) -> Iterator[None]:
    """Inside the block the environment variable ``name`` is ``1`` (a kernel's off switch,
    read at each call), then put back as it was."""
    old = os.environ.get(name)
    os.environ[name] = "1"
    try:
        yield
    finally:
        if old is None:
            del os.environ[name]
        else:
            os.environ[name] = old


def aten_cells() -> contextlib.AbstractContextManager:
    """Inside the block the C++ loops make ATen's calls for the LSTM cells instead of
    ``csrc/lstm_cell.cpp``'s kernels (the same bits: the benchmarks' A/B of the kernels)."""
    return env_switch(NO_CELL_KERNELS_ENV)


def aten_products() -> contextlib.AbstractContextManager:
    """Inside the block the C++ loops make ATen's calls for the rollouts' small products
    instead of ``csrc/small_gemm.cpp``'s loop (the same bits: the benchmarks' A/B of the loop)."""
    return env_switch(NO_SMALL_GEMM_ENV)


def small_products(batch: int = 64) -> bool:
    """Whether ``csrc/small_gemm.cpp``'s loop computes a training step's recurrent product
    here: a paper-size LSTM layer's ``W_hh h`` (3 seeds' ``36 x 9`` weights) on ``batch``
    windows (built, AVX-512, MKL's bits)."""
    ext = extension()
    return ext is not None and bool(ext.small_gemm_runs(36, 9, batch, "full", True))


def cell_kernels() -> bool:
    """Whether ``csrc/lstm_cell.cpp``'s kernels run here (built, and equal to ATen's bits)."""
    ext = extension()
    return ext is not None and bool(ext.lstm_cell_exact())


def _ninja_on_path() -> None:
    """The ``ninja`` wheel's binary on ``PATH`` when no system ninja is (torch looks it up there)."""
    if shutil.which("ninja"):
        return
    try:
        import ninja
    except ImportError:
        return
    os.environ["PATH"] = ninja.BIN_DIR + os.pathsep + os.environ.get("PATH", "")


def _staged_sources(root: Path, digest: str) -> List[str]:
    """The sources copied once into ``root/src-<digest>`` (written to a temporary name, then
    renamed: a concurrent process sees all of them or none)."""
    src = root / f"src-{digest}"
    if not src.is_dir():
        tmp = root / f"src-{digest}.{os.getpid()}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for name in SOURCES:
            shutil.copy2(CSRC / name, tmp / name)
        try:
            tmp.rename(src)
        except OSError:  # another process staged it first
            shutil.rmtree(tmp, ignore_errors=True)
    return [str(src / name) for name in SOURCES if name.endswith(".cpp")]


@functools.lru_cache(maxsize=None)
def extension() -> Optional[ModuleType]:
    """The compiled module (``forward``, ``backward``, ``lstm_wavefront``,
    ``lstm_fast_steps``), or None: then the Python loops run (the same numbers, slower)."""
    if os.environ.get(DISABLE_ENV, "") not in ("", "0"):
        return None
    _ninja_on_path()
    try:
        from torch.utils.cpp_extension import get_default_build_root, load

        digest = hashlib.sha256(b"".join((CSRC / n).read_bytes() for n in SOURCES)).hexdigest()[:16]
        name = f"cutting_dynamics_loops_{digest}"
        root = Path(os.environ.get("TORCH_EXTENSIONS_DIR") or get_default_build_root()) / \
            f"py{sys.version_info.major}{sys.version_info.minor}_cpu"
        build = root / name
        build.mkdir(parents=True, exist_ok=True)
        sources = _staged_sources(root, digest)
        log.info("rollout loops: loading the C++ build %s (compiled once per machine)", name)
        # torch's own lock is a file that a process killed mid-compile leaves behind (every
        # later load would wait for it forever); a kernel lock dies with its process, and
        # whoever holds it knows that a leftover file is stale
        with open(root / f"{name}.flock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            (build / "lock").unlink(missing_ok=True)
            return load(name=name, sources=sources, extra_cflags=["-O2", "-ffp-contract=off"], build_directory=str(build),
                        verbose=False)
    except Exception as exc:  # no compiler, no ninja, a read-only cache: the Python loops do the same
        first = str(exc).splitlines()[0] if str(exc) else ""
        log.warning("rollout loops: no C++ build (%s: %s); using the Python loops (same numbers, slower)",
                    type(exc).__name__, first)
        return None
