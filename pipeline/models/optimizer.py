"""The training's optimizer: ``torch.optim.Adam`` (``foreach=True``) with its update in one
C++ loop per parameter (``csrc/adam.cpp``), the same bits.

Why: at the paper's sizes an optimizer step costs about a fifth of a training epoch, and
nearly all of it is overhead: torch's foreach calls fall back on CPU to one ATen kernel per
tensor (about ten per parameter), plus the step's Python bookkeeping.  :class:`Adam` is
``torch.optim.Adam`` (its arguments, ``state_dict`` and checkpoints are torch's) whose
:meth:`~Adam.step` calls the loop where it applies: a float32, contiguous CPU parameter group
of the plain algorithm (no ``amsgrad``, ``maximize``, ``capturable``, ``differentiable``,
``fused`` or decoupled weight decay, float ``lr`` and betas).  Anything else takes torch's own
step.  The loop is checked once per process against ``torch.optim.Adam`` itself
(:func:`kernel_exact`: several steps, with and without weight decay, lengths with and without
a vector remainder); where any bit differs (another CPU, another torch), torch's step runs.
``CUTTING_DYNAMICS_NO_ADAM_KERNEL=1`` turns the loop off (read at each step: the benchmarks'
A/B).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from typing import Any, Callable, Dict, List, Optional

import torch

from pipeline.models import native

log = logging.getLogger(__name__)

NO_ADAM_KERNEL_ENV = "CUTTING_DYNAMICS_NO_ADAM_KERNEL"
_PLAIN = {"amsgrad": False, "maximize": False, "capturable": False, "differentiable": False, "fused": None}


class Adam(torch.optim.Adam):
    """``torch.optim.Adam`` whose step runs ``csrc/adam.cpp``'s loop where it gives torch's bits."""

    def step(self, closure: Optional[Callable[[], Any]] = None) -> Any:  # type: ignore[override]
        ext = _kernel()
        if ext is None or not all(_plain(group) for group in self.param_groups):
            return super().step(closure)
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        with torch.no_grad():
            # the loop checks a group's tensors before it writes any (float32, dense, contiguous, CPU)
            rest = [group for group in self.param_groups if not _loop(ext, group, self._lists(group))]
        if rest:  # the groups the loop did not take: torch's step on them alone
            groups, self.param_groups = self.param_groups, rest
            try:
                super().step()
            finally:
                self.param_groups = groups
        return loss

    def _lists(self, group: Dict[str, Any]) -> List[List[torch.Tensor]]:
        """``(params, grads, exp_avgs, exp_avg_sqs, steps)`` of the group's parameters with a
        gradient, the state made as torch's ``_init_group`` makes it."""
        params, grads, avgs, sqs, steps = [], [], [], [], []
        state = self.state
        for p in group["params"]:
            g = p.grad
            if g is None:
                continue
            st = state[p]
            if not st:
                st["step"] = torch.tensor(0.0, dtype=torch.float32)
                st["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                st["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
            params.append(p)
            grads.append(g)
            avgs.append(st["exp_avg"])
            sqs.append(st["exp_avg_sq"])
            steps.append(st["step"])
        return [params, grads, avgs, sqs, steps]


def _loop(ext: Any, group: Dict[str, Any], tensors: List[List[torch.Tensor]]) -> bool:
    beta1, beta2 = group["betas"]
    return bool(ext.adam_step(*tensors, float(group["lr"]), float(beta1), float(beta2),
                              float(group["weight_decay"]), float(group["eps"])))


def _plain(group: Dict[str, Any]) -> bool:
    """The group runs torch's plain foreach algorithm with Python-number hyper-parameters."""
    if not group.get("foreach") or group.get("decoupled_weight_decay", False):
        return False
    if any(group.get(k, v) != v for k, v in _PLAIN.items()):
        return False
    return all(isinstance(x, (int, float))
               for x in (group["lr"], *group["betas"], group["weight_decay"], group["eps"]))


def torch_adam() -> contextlib.AbstractContextManager:
    """Inside the block :class:`Adam` takes torch's step (the same bits: the benchmarks' A/B)."""
    return native.env_switch(NO_ADAM_KERNEL_ENV)


def _kernel() -> Any:
    if os.environ.get(NO_ADAM_KERNEL_ENV, "") not in ("", "0"):
        return None
    return native.extension() if kernel_exact() else None


@functools.lru_cache(maxsize=None)
def kernel_exact() -> bool:
    """Whether ``csrc/adam.cpp``'s loop gives ``torch.optim.Adam``'s bits here (then it runs):
    both optimizers take the same steps on the same random parameters and gradients (lengths
    1 to 8 100: vector bodies and remainders; weight decay off and on; a lerp weight above 0.5),
    and every parameter and state must be bit-equal."""
    ext = native.extension()
    if ext is None:
        return False
    gen = torch.Generator().manual_seed(0)
    sizes = ((1,), (7,), (8,), (9,), (17,), (36, 9), (90, 90), (1000,))
    for lr, betas, wd in ((1e-3, (0.9, 0.999), 0.0), (3e-3, (0.9, 0.999), 1e-2), (1e-2, (0.3, 0.9), 1e-4)):
        ref = [torch.randn(s, generator=gen) for s in sizes]
        ours = [p.clone() for p in ref]
        opt_ref = torch.optim.Adam(ref, lr=lr, betas=betas, weight_decay=wd, foreach=True)
        opt_ours = Adam(ours, lr=lr, betas=betas, weight_decay=wd, foreach=True)  # its loop, called directly
        for _ in range(3):
            for a, b in zip(ref, ours):
                a.grad = torch.randn(a.shape, generator=gen) * 10.0 ** float(torch.randint(-4, 2, (), generator=gen))
                b.grad = a.grad.clone()
            opt_ref.step()
            with torch.no_grad():
                if not _loop(ext, opt_ours.param_groups[0], opt_ours._lists(opt_ours.param_groups[0])):
                    return False
        for a, b in zip(ref, ours):
            sa, sb = opt_ref.state[a], opt_ours.state[b]
            if not all(_same_bits(x, y) for x, y in ((a, b), (sa["exp_avg"], sb["exp_avg"]),
                                                      (sa["exp_avg_sq"], sb["exp_avg_sq"]), (sa["step"], sb["step"]))):
                log.info("csrc/adam.cpp: not torch's bits here; torch.optim.Adam's step runs")
                return False
    return True


def _same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a.shape == b.shape and torch.equal(a.detach().view(torch.int32), b.detach().view(torch.int32))
