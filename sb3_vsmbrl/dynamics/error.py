"""The on-board model's open-loop error on real trajectories.

From the real states of the newest rows of the replay buffer, the model is stepped k = 1..K times with the actions
that were actually taken, and its k-th state is compared with the real one. This is the error an imagined rollout
of k steps carries (the ensemble's one-step held-out error does not show how it compounds), measured on data the
model has not been fitted on when it is taken just before a refit. ``VSMBRL(imagined_error_bound=...)`` sets the
imagined horizon with it.

Letters: ``T`` rows of the buffer used, ``E`` envs (its columns), ``M = T * E`` segments, ``K`` steps, ``S`` obs dim,
``A`` action dim.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th

from sb3_vsmbrl.dynamics.base import OnboardModel, next_observations, normalising_std

#: Fewer valid segments than this at a step leave its error unmeasured (NaN).
MIN_SEGMENTS = 10


class Segments(NamedTuple):
    """Real trajectory pieces of up to K steps, one starting at every row used."""

    obs: np.ndarray  # (M, S) s_0, in the agent's observation space
    actions: np.ndarray  # (M, K, A) the actions taken, in [-1, 1]
    targets: np.ndarray  # (M, K, S) the real s_1..s_K
    valid: np.ndarray  # (M, K) bool: step k is inside the episode and the rows used
    scale: np.ndarray  # (S,) per-dim std of the stored observations (1 where a dim is nearly constant)


def recent_segments(replay_buffer: Any, n_rows: int, n_steps: int, vec_normalize_env: Any = None) -> Segments | None:
    """Segments starting at each of the newest ``n_rows`` rows of SB3's replay buffer, in every env's column.

    A segment runs on through the next rows of its column while its episode lasts and the rows are among the
    ``n_rows`` newest (so with ``n_rows`` rows since the last refit, the model has been fitted on none of it).

    :return: None when there are no rows to use
    """
    size = replay_buffer.buffer_size if replay_buffer.full else replay_buffer.pos
    omu = bool(replay_buffer.optimize_memory_usage)
    # With optimize_memory_usage, the next observation of a row is the row after it, which must not be the oldest one.
    T = min(int(n_rows), size - 1 if omu else size)
    if T < 1 or n_steps < 1:
        return None
    K, E = int(n_steps), replay_buffer.n_envs
    rows = (replay_buffer.pos - T + np.arange(T)) % replay_buffer.buffer_size  # (T,) oldest first
    obs = replay_buffer.observations[rows].astype(np.float64)  # (T, E, S)
    next_obs = next_observations(replay_buffer, rows).astype(np.float64)  # (T, E, S)
    actions = replay_buffer.actions[rows].reshape(T, E, -1)  # (T, E, A)
    dones = replay_buffer.dones[rows].reshape(T, E) != 0  # (T, E)
    obs, next_obs = obs.reshape(T, E, -1), next_obs.reshape(T, E, -1)
    # the scale: the newest 100 000 rows at most
    kept = (replay_buffer.pos - min(size, 100_000) + np.arange(min(size, 100_000))) % replay_buffer.buffer_size
    stored = replay_buffer.observations[kept].reshape(-1, obs.shape[-1]).astype(np.float64)
    if vec_normalize_env is not None:
        obs, next_obs = vec_normalize_env.normalize_obs(obs), vec_normalize_env.normalize_obs(next_obs)
        stored = vec_normalize_env.normalize_obs(stored)
    scale = normalising_std(th.as_tensor(stored)).numpy()  # (S,)
    # ends[r] = episode ends among rows before r (exclusive prefix count), per column: (T + 1, E)
    ends = np.concatenate([np.zeros((1, E)), np.cumsum(dones, axis=0)]).astype(np.int64)
    i, j = np.arange(T)[:, None], np.arange(K)[None, :]
    r = np.minimum(i + j, T - 1)  # (T, K) the row of step j + 1 (clipped where outside; masked below)
    # Step j + 1 reads row i + j: no episode may end in rows i..i+j-1, and with optimize_memory_usage not in row
    # i + j either (its next observation would be the next episode's first).
    last = np.minimum(i + j + (1 if omu else 0), T)  # (T, K)
    valid = (i + j < T)[:, :, None] & (ends[last] - ends[i] == 0)  # (T, K, E)
    return Segments(
        obs=obs.reshape(T * E, -1),
        actions=actions[r].transpose(0, 2, 1, 3).reshape(T * E, K, -1),
        targets=next_obs[r].transpose(0, 2, 1, 3).reshape(T * E, K, -1),
        valid=valid.transpose(0, 2, 1).reshape(T * E, K),
        scale=scale,
    )


def open_loop_error(model: OnboardModel, segments: Segments, generator: th.Generator, device: th.device | str) -> np.ndarray:
    """(K,) the median over valid segments of the RMS over dims of (model state - real state) / scale after k steps
    of the recorded actions, k = 1..K; NaN where fewer than :data:`MIN_SEGMENTS` segments are valid, inf where the
    model's prediction is not finite.

    Each row draws its own noise from ``generator`` at every step (for the ensemble: its own elite), as the rows
    of an imagined rollout do, and nothing is drawn from torch's global generator.
    """
    M, K, _ = segments.actions.shape
    with th.no_grad():
        state = model.reset(th.as_tensor(segments.obs, device=device))  # (M, Z)
        actions = th.as_tensor(segments.actions, dtype=th.float32, device=device)  # (M, K, A)
        targets = th.as_tensor(segments.targets, dtype=th.float32, device=device)  # (M, K, S)
        scale = th.as_tensor(segments.scale, dtype=th.float32, device=device)  # (S,)
        errors = []
        for k in range(K):
            noise = None
            if model.noise_dim > 0:
                noise = th.randn(M, model.noise_dim, generator=generator, device=device)  # (M, noise_dim)
            step = model.step(state, actions[:, k], noise)
            state = step.state
            sq = (((step.obs.to(th.float32) - targets[:, k]) / scale) ** 2).mean(dim=-1)  # (M,)
            errors.append(th.where(th.isfinite(sq), sq, th.inf).sqrt())
        err = th.stack(errors, dim=1).cpu().numpy()  # (M, K), one read of the device
    err = np.where(segments.valid, err, np.nan)
    counts = segments.valid.sum(axis=0)  # (K,)
    out = np.full(K, np.nan)
    for col in np.flatnonzero(counts >= MIN_SEGMENTS).tolist():
        out[col] = np.median(err[segments.valid[:, col], col])
    return out


def error_horizon(errors: np.ndarray, bound: float, low: int, high: int) -> int:
    """The largest h in [low, high] whose open-loop errors after low + 1..h steps (``errors[k - 1]`` after k) are all
    measured and at most ``bound``; ``low`` where the first of them is not."""
    h = low
    for k in range(low + 1, high + 1):
        if k > len(errors) or not errors[k - 1] <= bound:  # NaN (unmeasured) stops too
            break
        h = k
    return h
