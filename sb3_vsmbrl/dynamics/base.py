"""The one interface every on-board model implements, and the only one the planner sees.

Letters: ``M`` rows (the planner passes B*R*N: envs times model draws, 1 unless it asks for more, times
candidates), ``S`` obs dim, ``A`` action dim, ``Z`` the model's own state size (Z == S for a learned model that works
on observations).
Actions are always in the policy's squashed space [-1, 1]; a model that needs env units rescales.
"""

from __future__ import annotations

import abc
import difflib
import inspect
import numbers
from collections.abc import Iterable
from typing import Any, NamedTuple

import numpy as np
import torch as th


class ModelStep(NamedTuple):
    """One imagined step for M rows."""

    state: th.Tensor  # (M, Z) the model's state after the step
    obs: th.Tensor  # (M, S) the observation the agent would see after the step
    reward: th.Tensor  # (M,)
    terminated: th.Tensor  # (M,) bool


class OnboardModel(abc.ABC):
    """An on-board model f̂ that the planner rolls out.

    ``reset`` turns observations into the model's state (identity for a learned model; the full MuJoCo
    state for the exact simulator), ``step`` advances that state. Both are batched over rows and must not
    keep per-call state, so the planner stays a pure function of its inputs.
    """

    @abc.abstractmethod
    def reset(self, obs: th.Tensor) -> th.Tensor:
        """(M, S) observations, in the env's dtype (often float64) -> (M, Z) model states."""

    #: Standard normal draws a step consumes per row (0 for a deterministic model). The planner draws them, so it
    #: decides which rows share them (common random numbers across candidates).
    noise_dim: int = 0

    @abc.abstractmethod
    def step(self, state: th.Tensor, actions: th.Tensor, noise: th.Tensor | None = None) -> ModelStep:
        """(M, Z) states and (M, A) actions in [-1, 1] -> the next step.

        ``noise``: (G, noise_dim) standard normal draws, G dividing M; rows are split into G equal contiguous
        groups and group g uses ``noise[g]``. None lets a stochastic model draw its own, independently per row.
        """

    def ready(self) -> bool:
        """Whether the planner may use the model yet (a learned model must be trained first)."""
        return True

    def fit(self, replay_buffer: Any, logger: Any = None, vec_normalize_env: Any = None) -> None:  # noqa: B027
        """Update the model from real transitions (D2). Exact models have nothing to learn."""

    def diagnostics(self) -> dict[str, float]:
        """Counters worth logging (e.g. lossy observations); recorded under ``dynamics/``."""
        return {}

    def check_env(self, env: Any) -> None:  # noqa: B027
        """Refuse a training env (a VecEnv, or a gym env) the model cannot plan for; the agent calls it on
        ``set_env``. A learned model plans for any env."""

    #: Attributes holding the model's learned state (``nn.Module`` or optimizer objects), saved in the agent's zip
    #: by their ``state_dict``; an exact model has none.
    saved_state: tuple[str, ...] = ()

    #: ``dynamics_kwargs`` keys that set the shapes of the saved state: a loaded agent keeps its saved values.
    shape_kwargs: tuple[str, ...] = ()

    def set_obs_normalization(self, stats: tuple[th.Tensor, th.Tensor] | None) -> None:  # noqa: B027
        """The training env's VecNormalize observation ``(mean, std)``, each (S,), or None for raw observations;
        the agent calls it before every plan. A model that reads observations in the env's own units (a learned
        one's termination functions) un-normalises with it; one that refuses VecNormalize ignores it."""

    def plan_next_from_env(self, env: Any, obs: Any) -> None:  # noqa: B027
        """Offer the training VecEnv's own state for the next :meth:`reset`, whose observations will be ``obs``
        (B, S), each repeated once per candidate; the agent calls it before every planning call of ``learn``. A model
        that plans from observations alone ignores it."""


def normalising_std(x: th.Tensor) -> th.Tensor:
    """(n, d) -> (d,) standard deviations for normalising, 1 where a column is (nearly) constant.

    A column that is constant in the data (a contact force that is 0 until a joint hits its limit, say) must not be
    divided by a tiny std: the first non-zero value would become a huge input, target or error.
    """
    std = x.std(0, unbiased=False)
    return th.where(std < 1e-4, th.ones_like(std), std)


def next_observations(replay_buffer: Any, rows: np.ndarray, envs: Any = slice(None)) -> np.ndarray:
    """The next observations of rows ``rows`` (env columns ``envs``) of SB3's replay buffer: the stored ones, or with
    ``optimize_memory_usage`` the row after each, which is the next observation only within an episode and not at
    the ring's oldest row (the caller masks those)."""
    if replay_buffer.optimize_memory_usage:
        return replay_buffer.observations[(rows + 1) % replay_buffer.buffer_size, envs]
    return replay_buffer.next_observations[rows, envs]


def is_int(value: Any) -> bool:
    """An integer setting (numpy integers count; a bool does not)."""
    return not isinstance(value, bool) and isinstance(value, (int, np.integer))


def is_real(value: Any) -> bool:
    """A real-number setting (NumPy's scalars count; a bool does not: ``True`` is not a learning rate)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def did_you_mean(names: Iterable[str], known: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` naming the closest of ``known`` to each of ``names`` that has one, or ``""``."""
    options = sorted(known)
    matches = [close[0] for name in names if (close := difflib.get_close_matches(name, options, n=1))]
    return f" (did you mean {', '.join(repr(m) for m in matches)}?)" if matches else ""


def unknown_arguments(cls: type, kwargs: dict[str, Any], fixed: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """The keys of ``kwargs`` that ``cls``'s constructor does not take, and the ones it takes (less ``fixed``)."""
    allowed = [name for name in inspect.signature(cls).parameters if name not in fixed]
    return sorted(set(kwargs) - set(allowed)), allowed


def resolved_kwargs(cls: type, kwargs: dict[str, Any], fixed: tuple[str, ...]) -> dict[str, Any]:
    """``kwargs`` completed with the constructor defaults of ``cls`` for every argument it does not set (less
    ``fixed`` and arguments without a default), in the constructor's order."""
    defaults = {
        name: p.default
        for name, p in inspect.signature(cls).parameters.items()
        if name not in fixed and p.default is not inspect.Parameter.empty
    }
    return {**defaults, **kwargs}


def check_kwargs(cls: type, kwargs: dict[str, Any], fixed: tuple[str, ...], hint: str = "") -> None:
    """Unknown ``dynamics_kwargs`` keys are an error naming the keys the chosen model takes.

    :param fixed: the constructor arguments the agent passes itself, which ``dynamics_kwargs`` may not set
    :param hint: appended to the error
    """
    unknown, allowed = unknown_arguments(cls, kwargs, fixed)
    if unknown:
        guess = did_you_mean(unknown, allowed)
        raise ValueError(f"dynamics_kwargs: {unknown} are not settings of {cls.__name__}{guess}; it takes {allowed}{hint}")
