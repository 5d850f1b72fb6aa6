"""Trajectory scoring functions (paper §III).

Every scorer is a pure function ``scorer(rewards, q_values, alive, gamma) -> scores`` on tensors of shape
``(..., H+1)``: ``rewards[..., t] = r(s_t, a_t)`` as predicted by the on-board model,
``q_values[..., t] = Q(s_t, a_t)`` from SAC's critic, ``alive[..., t] = 1`` while no termination happened
before step ``t`` (the step that terminates still counts; later ones do not). ``scores`` has shape ``(...)``.
A user callable with the same signature can be passed as ``VSMBRL(scoring=...)``.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable

import torch as th

Scorer = Callable[[th.Tensor, th.Tensor, th.Tensor, float], th.Tensor]


def _discounts(like: th.Tensor, gamma: float) -> th.Tensor:
    """(H+1,) gamma^t, on the device and dtype of ``like`` (made once per length, gamma, device and dtype: a plan
    scores with the same ones every time)."""
    return _discount_table(like.shape[-1], float(gamma), like.device, like.dtype)


@functools.lru_cache(maxsize=64)
def _discount_table(length: int, gamma: float, device: th.device, dtype: th.dtype) -> th.Tensor:
    # An ordinary tensor even when first asked for inside inference mode, so that autograd may use it later; no
    # caller writes to it.
    with th.inference_mode(False):
        steps = th.arange(length, device=device, dtype=dtype)
        return th.pow(th.as_tensor(gamma, device=device, dtype=dtype), steps)


def value_sum(rewards: th.Tensor, q_values: th.Tensor, alive: th.Tensor, gamma: float) -> th.Tensor:
    """Paper eq. 6: S = sum_{t=0}^{H} gamma^t Q(s_t, a_t)."""
    return (_discounts(q_values, gamma) * alive * q_values).sum(-1)


def reward_sum(rewards: th.Tensor, q_values: th.Tensor, alive: th.Tensor, gamma: float) -> th.Tensor:
    """Classic MPC baseline: S = sum_{t=0}^{H} gamma^t r(s_t, a_t)."""
    return (_discounts(rewards, gamma) * alive * rewards).sum(-1)


def reward_value(rewards: th.Tensor, q_values: th.Tensor, alive: th.Tensor, gamma: float) -> th.Tensor:
    """Rewards plus a terminal value: S = sum_{t=0}^{H-1} gamma^t r_t + gamma^H Q(s_H, a_H)."""
    discounts = _discounts(rewards, gamma) * alive
    return (discounts[..., :-1] * rewards[..., :-1]).sum(-1) + discounts[..., -1] * q_values[..., -1]


SCORERS: dict[str, Scorer] = {"value_sum": value_sum, "reward_sum": reward_sum, "reward_value": reward_value}


def reads_rewards(scorer: Scorer) -> bool:
    """Whether ``scorer`` may read the rewards, r_H included: all but value_sum (eq. 6 reads Q-values alone), so a
    plan for value_sum needs no model step at t = H (:func:`sb3_vsmbrl.planning.shoot`'s ``last_step``)."""
    return scorer is not value_sum


def get_scorer(scoring: str | Scorer) -> Scorer:
    """Resolve ``scoring`` (a name from :data:`SCORERS` or a callable) and check a callable's signature.

    :raises ValueError: naming ``scoring`` and the allowed values.
    """
    if isinstance(scoring, str):
        if scoring not in SCORERS:
            raise ValueError(f"scoring={scoring!r} is unknown: use one of {sorted(SCORERS)} or a callable")
        return SCORERS[scoring]
    if not callable(scoring):
        raise ValueError(f"scoring must be one of {sorted(SCORERS)} or a callable, got {type(scoring).__name__}")
    try:
        inspect.signature(scoring).bind(None, None, None, None)
    except (TypeError, ValueError) as error:
        raise ValueError(
            "scoring callable must have the signature (rewards, q_values, alive, gamma) -> scores; " f"binding failed: {error}"
        ) from error
    # Calls on known shapes catch callables that bind but reduce the wrong axis, or only work for one horizon.
    for shape in ((2, 3, 5), (1, 4, 1), (3, 2, 9)):
        probe = th.zeros(shape)
        try:
            out = scoring(probe, probe, th.ones_like(probe), 0.9)
        except Exception as error:
            raise ValueError(f"scoring callable failed on tensors of shape {shape}: {error!r}") from error
        if not isinstance(out, th.Tensor) or tuple(out.shape) != shape[:-1]:
            got = tuple(out.shape) if isinstance(out, th.Tensor) else type(out).__name__
            raise ValueError(
                f"scoring callable must map (..., H+1) tensors to (...) scores: {shape} gave {got}, not {shape[:-1]}"
            )
    return scoring
