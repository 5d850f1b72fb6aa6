"""What VSMBRL counts and logs about its plans: the ``plan_stats`` counters and the ``planner/`` and ``dynamics/``
entries of SB3's logger, recorded for training rollouts.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
import torch as th

from sb3_vsmbrl.planning import Plan, scorer_inputs
from sb3_vsmbrl.scoring import SCORERS

#: The counters of ``VSMBRL.plan_stats``, all 0 at the start (a zip saved before a counter existed gets it at 0).
PLAN_STATS = ("calls", "invalid_candidates", "fallbacks", "deterministic_plans", "mean_overridden")


def _read(tensors: dict[str, th.Tensor]) -> dict[str, Any]:
    """Named 0-d tensors (of one dtype) -> their Python values, in one read of the device for all of them."""
    return dict(zip(tensors, th.stack(list(tensors.values())).tolist(), strict=True))


class PlanCounts:
    """The planner's counters (:data:`PLAN_STATS`, host ints), one plan at a time.

    ``calls`` and ``deterministic_plans`` are known on the host. The other three are sums over device tensors; with
    ``lazy=False`` (the CPU, where reading is free: the plans' tensors must be there) each plan's are counted at once
    on the host, otherwise they add up on the
    device and are read by :meth:`fold` (when the counters are read, at training's log dumps, at ``save``, and at
    least every ``fold_every`` plans), so a plan costs no read of the device besides its action.
    """

    def __init__(self, counts: dict[str, int], lazy: bool, fold_every: int = 1000) -> None:
        self.counts: dict[str, int] = {**dict.fromkeys(PLAN_STATS, 0), **counts}
        self.lazy = lazy
        self.fold_every = fold_every
        self._pending: th.Tensor | None = None  # (3,) int64 on the plans' device: invalid, fallbacks, overridden
        self._pending_plans = 0

    def add(self, plan: Plan, deterministic: bool) -> int:
        """Count one plan.

        :return: the fallbacks (envs where no candidate was finite and the policy's own action was used) read now:
            this plan's and those pending before it, 0 while they stay on the device
        """
        self.counts["calls"] += 1
        if deterministic:
            self.counts["deterministic_plans"] += int(plan.best.shape[0])
        if not self.lazy:  # the CPU: count on the host, where a small array costs less than tensor ops
            if deterministic:
                self.counts["mean_overridden"] += int(np.count_nonzero(plan.best.numpy()))
            valid = plan.valid.numpy()
            fallbacks = int(np.count_nonzero(plan.fallback.numpy()))
            self.counts["invalid_candidates"] += valid.size - int(np.count_nonzero(valid))
            self.counts["fallbacks"] += fallbacks
            return fallbacks  # (nothing is ever pending when not lazy)
        overridden = th.zeros((), dtype=th.long, device=plan.best.device)
        if deterministic:
            # How often the planner overrides the policy's own (mean) action, candidate 0 of a deterministic plan.
            overridden = (plan.best != 0).sum()
        counts = th.stack([(~plan.valid).sum(), plan.fallback.sum(), overridden])  # (3,)
        self._pending = counts if self._pending is None else self._pending + counts
        self._pending_plans += 1
        if self.lazy and self._pending_plans < self.fold_every:
            return 0
        return self.fold()

    def fold(self) -> int:
        """Read the pending counts into :attr:`counts` (one read of the device).

        :return: the fallbacks among them
        """
        if self._pending is None:
            return 0
        invalid, fallbacks, overridden = self._pending.tolist()
        self._pending, self._pending_plans = None, 0
        self.counts["invalid_candidates"] += invalid
        self.counts["fallbacks"] += fallbacks
        self.counts["mean_overridden"] += overridden
        return fallbacks


class LossWindow:
    """The mean of a training loss over the last ``window`` SAC updates, fed one train call at a time (the call's mean
    loss, its number of updates, and the SAC updates it stands for): a figure for an evaluation row that one
    minibatch's loss, noisy by a factor of ten from one update to the next, is not. A call is kept whole, so the mean
    may reach a little further back."""

    def __init__(self, window: int = 1000) -> None:
        self.window = window
        # (mean loss, updates, SAC updates spanned) per train call, oldest first
        self._calls: deque[tuple[float, int, int]] = deque()
        self._span = 0

    def add(self, mean: float, updates: int, span: int | None = None) -> None:
        """``span``: the SAC updates the call stands for (the window's unit); None: ``updates`` (the SAC loss)."""
        if updates <= 0:
            return
        span = updates if span is None else span
        self._calls.append((mean, updates, span))
        self._span += span
        while self._span - self._calls[0][2] >= self.window:
            self._span -= self._calls.popleft()[2]

    def mean(self) -> float | None:
        """None before the first update."""
        if not self._calls:
            return None
        return sum(mean * n for mean, n, _ in self._calls) / sum(n for _, n, _ in self._calls)


def log_plan(logger: Any, plan: Plan, elapsed: float, gamma: float, model_diagnostics: dict[str, float]) -> None:
    """Record one training rollout's plan: its time, scores, distance from the policy's mean action and the
    scorers' disagreement (averaged over the logging interval) and the on-board model's diagnostics. (The counters
    are recorded at each log dump, :func:`log_counts`.)"""
    logger.record("planner/active", 1.0)
    logger.record_mean("planner/time_ms", 1e3 * elapsed)
    n_valid = plan.valid.sum().to(plan.scores.dtype)
    score_mean = th.where(plan.valid, plan.scores, 0.0).sum() / n_valid  # over the valid candidates of every env
    score_std = (th.where(plan.valid, plan.scores - score_mean, 0.0).square().sum() / n_valid).sqrt()
    figures = {
        "action_gap": (plan.actions - plan.policy_mean).norm(dim=1).mean(),
        **{f"disagree_{key}": value for key, value in scorer_disagreement(plan, gamma).items()},
    }
    values = _read({"n_valid": n_valid, "score_mean": score_mean, "score_std": score_std, **figures})
    if values["n_valid"] > 0:
        logger.record_mean("planner/score_mean", values["score_mean"])
        logger.record_mean("planner/score_std", values["score_std"])
    for key in figures:
        logger.record_mean(f"planner/{key}", values[key])
    for key, figure in model_diagnostics.items():
        logger.record(f"dynamics/{key}", figure)


def log_counts(logger: Any, counts: dict[str, int]) -> None:
    """Record the counters (cumulative since the agent was made) as ``planner/<counter>``."""
    for key, count in counts.items():
        logger.record(f"planner/{key}", count)


def scorer_disagreement(plan: Plan, gamma: float) -> dict[str, th.Tensor]:
    """Share of envs where two of the built-in scorers would pick different candidates on the same rollouts (0-d
    tensors, read by the caller). With R > 1 draws per candidate, each scorer scores a candidate by the mean over its
    draws, as the plan did, on the steps the plan scored."""
    r = plan.rollout
    B, N = plan.scores.shape
    scored = scorer_inputs(r.rewards, r.q_values, r.alive, plan.score_steps)  # 3 x (B, R*N, K+1)
    neg_inf = th.full_like(plan.scores, -th.inf)
    picks = {
        name: th.where(plan.valid, fn(*scored, gamma).reshape(B, -1, N).mean(dim=1), neg_inf).argmax(dim=1)  # (B,)
        for name, fn in SCORERS.items()
    }
    names = list(SCORERS)
    return {f"{a}_vs_{b}": (picks[a] != picks[b]).float().mean() for i, a in enumerate(names) for b in names[i + 1 :]}
