"""Adam's fused kernel where the torch build has it: the same update rule in one kernel per step instead of a
Python loop over the parameter tensors (no change to the algorithm; float rounding may differ)."""

from __future__ import annotations

from functools import cache

import torch as th


@cache
def _fused_adam_supported(device: str) -> bool:
    try:
        param = th.zeros(1, device=device, requires_grad=True)
        param.grad = th.zeros_like(param)
        th.optim.Adam([param], fused=True).step()
    except (RuntimeError, TypeError, ValueError):
        return False
    return True


def fused_adam_supported(device: th.device | str) -> bool:
    """Whether Adam(fused=True) runs on ``device`` (CPU from torch 2.4, CUDA earlier)."""
    return _fused_adam_supported(th.device(device).type)
