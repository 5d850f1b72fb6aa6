"""Random shooting with policy proposals (paper §III-A, Algorithm 1).

Letters used in shape comments:
    B  envs (rows of the real observation batch)
    N  candidates (trajectories) per env
    R  model draws per candidate (1 unless a plan scores each candidate under several draws)
    M  B * R * N, the flat batch the networks and the on-board model see
    H  horizon; a rollout has H + 1 (state, action) pairs s_0..s_H, a_0..a_H
    S  observation dim, A action dim, Z the on-board model's state dim

Tensors are time-major: ``(H+1, B, N, ...)``, or ``(H+1, B, R*N, ...)`` with R > 1 draws. The only Python loop is
over the horizon.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch as th

from sb3_vsmbrl.dynamics.base import OnboardModel, is_int, is_real
from sb3_vsmbrl.scoring import Scorer, value_sum

# (M, S) observations, (M, A) standard normal noise -> ((M, A) sampled actions, (M, A) mean actions), both in
# [-1, 1]. The planner draws the noise, so that it decides which candidates share it. Noise None: only the mean
# action is read, so the sampled one need not be computed (return the mean in its place).
PolicyFn = Callable[[th.Tensor, th.Tensor | None], tuple[th.Tensor, th.Tensor]]
# (M, S), (M, A) -> (M,) state-action values
ValueFn = Callable[[th.Tensor, th.Tensor], th.Tensor]


class Rollout(NamedTuple):
    """N imagined trajectories per env, time-major. With R > 1 draws every field has R * N columns where N is written
    below: draw r of candidate n at column r * N + n. From ``shoot(..., last_step=False)`` (VSMBRL's value_sum plans
    outside training rollouts) the transition at t = H is a placeholder, not a model prediction: keep it out of any
    buffer."""

    obs: th.Tensor  # (H+1, B, N, S) s_t
    actions: th.Tensor  # (H+1, B, N, A) a_t ~ pi(. | s_t)
    next_obs: th.Tensor  # (H+1, B, N, S) s_{t+1} (at t = H, s_H itself when ``shoot`` ran with ``last_step=False``)
    rewards: th.Tensor  # (H+1, B, N) r(s_t, a_t); 0 where not ``ok`` (and at t = H with ``last_step=False``)
    q_values: th.Tensor  # (H+1, B, N) Q(s_t, a_t); 0 where not ``ok``
    terminated: th.Tensor  # (H+1, B, N) bool, the model says s_{t+1} is terminal
    alive: th.Tensor  # (H+1, B, N) 1 while no termination happened before step t
    ok: th.Tensor  # (H+1, B, N) bool, alive and every number of the step is finite
    #: False when ``shoot`` ran with ``last_step=False``: the transition at t = H is then a placeholder
    last_step: bool = True


class Plan(NamedTuple):
    actions: th.Tensor  # (B, A) first action of the best candidate (the policy's where every candidate is invalid)
    best: th.Tensor  # (B,) index of the chosen candidate: ``scores.argmax``, or with ``consensus`` or ``margin`` the
    # best eligible one (the mean one, candidate 0, where no other is eligible)
    scores: th.Tensor  # (B, N) -inf for invalid candidates; the mean over the R draws
    valid: th.Tensor  # (B, N) bool: finite through the whole (alive part of the) rollout
    fallback: th.Tensor  # (B,) bool: no valid candidate, the policy's own action was used
    policy_mean: th.Tensor  # (B, A) the policy's mean action at s_0, for diagnostics
    rollout: Rollout  # with R > 1 draws, (H+1, B, R * N, ...): draw r of candidate n at column r * N + n
    #: K: the scores read the rollout's first K + 1 steps (H, unless ``shoot`` ran with ``score_steps``)
    score_steps: int


def scorer_inputs(
    rewards: th.Tensor, q_values: th.Tensor, alive: th.Tensor, score_steps: int
) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
    """Time-major (H+1, B, M') rewards, Q-values and alive mask -> what a scorer reads: their first K + 1 steps
    (K = ``score_steps``), time last, (B, M', K+1) each."""
    r, q, a = (x[: score_steps + 1].permute(1, 2, 0) for x in (rewards, q_values, alive))
    return r, q, a


def _draw(generator: th.Generator | None, like: th.Tensor, *shape: int) -> th.Tensor:
    return th.randn(shape, generator=generator, device=like.device, dtype=th.float32)


def _rows(noise: th.Tensor, B: int, N: int) -> th.Tensor:
    """(T, B', N', D) draws with B' in {1, B} and N' in {1, N} -> (T, G, D), one draw per contiguous group of M / G
    rows at each of the T steps.

    Rows are env-major (row b*N + n), so a draw shared by the N candidates of an env covers a contiguous group.
    """
    T, Bp, Np, D = noise.shape
    if Np == 1:
        return noise.expand(T, B, 1, D).reshape(T, B, D) if Bp != 1 else noise.reshape(T, 1, D)
    return noise.expand(T, B, N, D).reshape(T, B * N, D)


def shoot(
    obs: th.Tensor,
    model: OnboardModel,
    policy_fn: PolicyFn,
    value_fn: ValueFn,
    scorer: Scorer,
    n_candidates: int,
    horizon: int,
    gamma: float,
    generator: th.Generator | None = None,
    include_mean: bool = False,
    *,
    action_dim: int,
    common_noise: bool = True,
    batch_invariant: bool = False,
    draws: int = 1,
    consensus: bool = False,
    margin: float = 0.0,
    spread_fn: ValueFn | None = None,
    last_step: bool = True,
    score_steps: int | None = None,
    proposal_scale: float = 1.0,
) -> Plan:
    """Shoot ``n_candidates`` trajectories of ``horizon`` steps from each row of ``obs`` and pick the best.

    Every action is proposed by ``policy_fn`` at the imagined state; the model is stepped H + 1 times so that
    every pair (s_t, a_t), t = 0..H, has its predicted reward (the last step's next state is kept for the
    imagined buffer only), H times with ``last_step=False``. ``value_fn`` is called once, after the loop, on all
    (H + 1) M pairs. A candidate with any non-finite number on its live part scores -inf; an env whose candidates
    are all invalid gets the policy's own first action.

    Noise. Candidates differ in the first action a_0, drawn independently per candidate. With ``common_noise``
    (common random numbers), the policy noise of a_1..a_H and the model's draws (its ``noise_dim`` normals per
    step: which member, which aleatoric sample) are shared by the N candidates of an env, so their scores differ
    through a_0 and what follows from it, not through luck later on: the argmax picks a first action rather than
    a lucky draw. Without it every candidate draws its own noise at every step.

    :param obs: (B, S) real observations, on the device of the networks, in the env's dtype: the model's ``reset``
        sees them as they are (the simulator decodes float64 states exactly), the networks get float32.
    :param include_mean: candidate 0 takes the policy's mean first action (deterministic predict); with
        ``common_noise`` every candidate then follows the mean policy from step 1 on (no noise left to share),
        without it candidate 0 follows the mean at every step and the others sample.
    :param action_dim: A
    :param common_noise: share the noise of steps 1..H and the model's draws among an env's candidates
    :param batch_invariant: draw the noise for one env and share it among all B envs, so a row's plan does not
        depend on the other rows of the batch (deterministic predict)
    :param draws: R, rollouts per candidate: every candidate keeps its a_0 and is rolled out under R independent
        draws of everything after it (policy noise of a_1..a_H, the model's draws); its score is the mean over
        draws, and it is valid only if valid under every draw. 1 is the paper's single rollout
    :param consensus: with ``include_mean``, a candidate other than the policy's mean (candidate 0) is eligible only
        if it scores higher than candidate 0 under every one of the R draws; the best eligible one is taken, else
        the mean action (any valid candidate where the mean one is invalid). The planner then overrides its policy
        only where every draw of the model's uncertainty agrees that it should
    :param margin: kappa >= 0; with kappa > 0, a candidate other than candidate 0 (the policy's mean one with
        ``include_mean``, else the policy's own first sample, the action the policy alone would take) is
        eligible only if its score beats candidate 0's by more than kappa * (U_n + U_0) / 2, where U_n is the
        candidate's value uncertainty summed as eq. 6 sums its values: sum_t gamma^t alive_t spread(s_t, a_t) (the
        mean over the R draws). Eligibility otherwise works as with ``consensus`` (both may be on). The planner then
        overrides its policy only by more than the critics themselves are unsure of. U is in value_sum's unit; with
        a reward scorer the gaps are not (use it with value_sum)
    :param spread_fn: (M, S), (M, A) -> (M,) the value's uncertainty at each pair, >= 0 (VSMBRL: the twin critics'
        range, max - min); needed when ``margin > 0``, read only then
    :param last_step: step the model at t = H as well, for the reward r_H and the next state s_{H+1} that the
        reward scorers and the imagined buffer read. False saves that step for a scorer of Q-values alone
        (value_sum: eq. 6 needs s_0..s_H): the rollout's last transition then holds s_H as its next state, reward 0
        and no termination
    :param score_steps: K <= H: candidates are scored, checked for validity and compared on their first K + 1 pairs
        s_0..s_K alone, as if the plan had horizon K, and the steps after them only extend the rollout (longer
        imagined trajectories for the imagined buffer); None scores all H + 1
    :param proposal_scale: c >= 0, the width of the first-action proposals: a_0 = tanh(mu + c sigma eps) with the
        policy's mean mu and std sigma at s_0 (c = 1, the paper: a_0 drawn from the policy itself; c < 1 keeps the
        candidates nearer the policy's mean action; 0 makes every candidate's a_0 the mean action). The noise
        drawn is the same for every c
    """
    B, N, H, A = obs.shape[0], n_candidates, horizon, action_dim
    if score_steps is not None and (not is_int(score_steps) or not 0 <= score_steps <= horizon):
        raise ValueError(f"score_steps must be None or an integer in [0, horizon={horizon}], got {score_steps!r}")
    K = H if score_steps is None else int(score_steps)
    Bn, Nc, R = 1 if batch_invariant else B, 1 if common_noise else N, draws
    if not is_int(R) or R < 1:
        raise ValueError(f"draws must be an integer >= 1, got {draws!r}")
    R = int(R)
    if consensus and not include_mean:
        raise ValueError("consensus=True needs include_mean=True: it compares every candidate with the policy's mean one")
    if not is_real(margin) or not 0.0 <= margin < float("inf"):
        raise ValueError(f"margin must be a finite number >= 0, got {margin!r}")
    if not is_real(proposal_scale) or not 0.0 <= proposal_scale < float("inf"):
        raise ValueError(f"proposal_scale must be a finite number >= 0, got {proposal_scale!r}")
    if margin != 0.0 and spread_fn is None:
        raise ValueError(f"margin={margin!r} needs spread_fn: the value uncertainty the margin is measured in")
    D = model.noise_dim
    # With R == 1 the draws have the shapes (and so the numbers) of a single rollout.
    eps0 = _draw(generator, obs, Bn, 1, N, A)  # (B', 1, N, A) a_0 noise, per candidate, shared by its draws
    if proposal_scale != 1.0:
        eps0 = eps0 * proposal_scale  # a_0 ~ tanh(mu + c sigma eps): the policy's Gaussian, c times as wide
    eps = _draw(generator, obs, H, Bn, R, Nc, A)  # (H, B', R, N', A) noise of a_1..a_H
    model_noise = _draw(generator, obs, H + 1, Bn, R, Nc, D) if D > 0 else None  # (H+1, B', R, N', D)
    E = B * R  # pseudo-envs: (env, draw) pairs, each with its N candidates in contiguous rows
    s0 = obs.unsqueeze(1).expand(B, R * N, obs.shape[1]).reshape(E * N, -1)  # (M, S), rows (b*R + r)*N + n: env b,
    # draw r, candidate n
    state = model.reset(s0)  # (M, Z)
    s = s0.to(th.float32)  # (M, S)
    # (M, 1) the rows of candidate 0, which take the policy's mean action (read with include_mean only)
    mean_row = (th.arange(E * N, device=obs.device) % N == 0).unsqueeze(1) if include_mean else None
    # Each step's rows of noise, laid out once for the whole horizon (views of one tensor each).
    first = eps0.unsqueeze(0).expand(1, Bn, R, N, A)
    policy_noise = th.cat([first, eps.expand(H, Bn, R, N, A)]).expand(H + 1, B, R, N, A).reshape(H + 1, E * N, A).unbind(0)
    step_noise: list[th.Tensor | None] = [None] * (H + 1)
    if model_noise is not None:
        # (H+1, B', R, N', D) -> (H+1, G, D); R == 1 keeps B' == 1 as one group (one draw for the whole batch)
        grouped = (
            _rows(model_noise[:, :, 0], B, N)
            if R == 1
            else _rows(model_noise.expand(H + 1, B, R, Nc, D).reshape(H + 1, E, Nc, D), E, N)
        )
        step_noise = list(grouped.unbind(0))
    steps: list[tuple[th.Tensor, ...]] = []
    policy_first = policy_mean = None
    for t in range(H + 1):
        mean_only = include_mean and common_noise and t > 0  # the mean policy continues every candidate
        sampled, mean = policy_fn(s, None if mean_only else policy_noise[t])  # (M, A) each
        if mean_only:
            a = mean  # so the candidates differ by a_0 alone
        else:
            a = sampled if mean_row is None else th.where(mean_row, mean, sampled)  # (M, A)
        if policy_first is None:
            policy_first = a.reshape(B, R * N, -1)[:, 0]  # (B, A) the policy's own action at s_0
            policy_mean = mean.reshape(B, R * N, -1)[:, 0]  # (B, A)
        if t == H and not last_step:
            no_reward = th.zeros(s.shape[0], dtype=th.float32, device=s.device)
            steps.append((s, a, s, no_reward, th.zeros_like(no_reward, dtype=th.bool)))
            break
        out = model.step(state, a, step_noise[t])
        steps.append((s, a, out.obs, out.reward, out.terminated))
        s, state = out.obs, out.state

    obs_t, act_t, next_t, rew_t, term_t = (
        th.stack(x).reshape(horizon + 1, B, R * N, *x[0].shape[1:]) for x in zip(*steps, strict=True)
    )
    # No step needs a Q-value to go on, so the critic scores all (H+1) * M pairs at once: one pass over its weights.
    q_t = value_fn(obs_t.reshape(-1, obs_t.shape[-1]), act_t.reshape(-1, A)).reshape(rew_t.shape)  # (H+1, B, R*N)
    # alive_t[t] = 1 while none of steps 0..t-1 terminated
    alive_t = th.cat([th.ones_like(rew_t[:1]), (~term_t[:-1]).to(rew_t.dtype).cumprod(dim=0)])  # (H+1, B, R*N)
    # Checked once on the stacked rollout rather than inside the loop, on one tensor: fewer, larger ops.
    numbers = th.cat([next_t, act_t, rew_t.unsqueeze(-1), q_t.unsqueeze(-1)], dim=-1)  # (H+1, B, R*N, S + A + 2)
    finite = th.isfinite(numbers).all(-1)  # (H+1, B, R*N)
    ok_t = (alive_t > 0) & finite  # (H+1, B, R*N)
    # A candidate is invalid if any step of its (scored) live part is non-finite; dead steps do not matter.
    valid_draws = (ok_t | (alive_t == 0))[: K + 1].all(dim=0).reshape(B, R, N)  # (B, R, N)
    rewards = th.where(ok_t, rew_t, 0.0)  # (H+1, B, R*N)
    q_values = th.where(ok_t, q_t, 0.0)  # (H+1, B, R*N)
    scored = scorer_inputs(rewards, q_values, alive_t, K)  # 3 x (B, R*N, K+1)
    draw_scores = scorer(*scored, gamma)
    draw_scores = draw_scores.reshape(B, R, N)  # (B, R, N)
    valid_draws = valid_draws & th.isfinite(draw_scores)
    valid = valid_draws.all(dim=1)  # (B, N)
    scores = th.where(valid, draw_scores.mean(dim=1), -th.inf)  # (B, N)
    if consensus or margin > 0:
        wins = th.ones_like(valid)  # (B, N)
        if consensus:
            wins &= (draw_scores > draw_scores[:, :, :1]).all(dim=1)  # beats the mean candidate under every draw
        if margin > 0:
            assert spread_fn is not None
            spread_t = spread_fn(obs_t.reshape(-1, obs_t.shape[-1]), act_t.reshape(-1, A)).reshape(rew_t.shape)
            spread_t = th.where(ok_t, spread_t, 0.0)[: K + 1].permute(1, 2, 0)  # (B, R*N, K+1)
            # U (B, N): the uncertainty of each candidate's score, weighted as value_sum weighs its Q-values
            spread = value_sum(scored[0], spread_t, scored[2], gamma)
            spread = spread.reshape(B, R, N).mean(dim=1)
            wins &= scores - scores[:, :1] > margin * 0.5 * (spread + spread[:, :1])
        wins[:, 0] = True
        # Where candidate 0 itself is invalid, there is nothing to beat: every valid candidate is eligible.
        eligible = valid & (wins | ~valid[:, :1])  # (B, N)
        best = th.where(eligible, scores, -th.inf).argmax(dim=1)  # (B,)
    else:
        best = scores.argmax(dim=1)  # (B,)
    fallback = ~valid.any(dim=1)  # (B,)
    chosen = act_t[0, :, :N].gather(1, best.view(B, 1, 1).expand(B, 1, A)).squeeze(1)  # (B, A)
    assert policy_first is not None and policy_mean is not None
    actions = th.where(fallback.unsqueeze(1), policy_first, chosen)
    rollout = Rollout(obs_t, act_t, next_t, rewards, q_values, term_t, alive_t, ok_t, last_step)
    return Plan(actions, best, scores, valid, fallback, policy_mean, rollout, K)
