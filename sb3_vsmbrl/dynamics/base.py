"""The one interface every on-board model implements, and the only one the planner sees.

Letters: ``M`` rows (the planner passes B*N, envs times candidates), ``S`` obs dim, ``A`` action dim,
``Z`` the model's own state size (Z == S for a learned model that works on observations).
Actions are always in the policy's squashed space [-1, 1]; a model that needs env units rescales.
"""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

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
