"""Closed-form planner tests: a 1-D linear model s' = s + a, fixed candidate actions, a known critic."""

import numpy as np
import pytest
import torch as th

from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel
from sb3_vsmbrl.planning import shoot
from sb3_vsmbrl.scoring import reward_sum, reward_value, value_sum

CANDIDATES = th.tensor([-1.0, -0.5, 0.0, 0.5, 1.0])  # candidate n always plays CANDIDATES[n]


class LinearModel(OnboardModel):
    """s' = s + a, r = -|s - target|, terminated when s' > limit; optionally NaN on chosen candidates."""

    def __init__(self, target=1.0, limit=np.inf, nan_candidates=(), n=5):
        self.target, self.limit, self.nan_candidates, self.n = target, limit, nan_candidates, n

    def reset(self, obs):
        return obs

    def step(self, state, actions, noise=None):
        nxt = state + actions
        reward = -(state[:, 0] - self.target).abs()
        if self.nan_candidates:
            bad = th.zeros(state.shape[0], dtype=th.bool)
            for c in self.nan_candidates:
                bad[c :: self.n] = True
            nxt = th.where(bad[:, None], th.full_like(nxt, th.nan), nxt)
        return ModelStep(nxt, nxt, reward, nxt[:, 0] > self.limit)


def fixed_policy(obs, noise):
    """Candidate n of every env samples CANDIDATES[n]; the mean action is 0.25."""
    sampled = CANDIDATES.repeat(obs.shape[0] // len(CANDIDATES)).unsqueeze(1)
    return sampled, th.full_like(sampled, 0.25)


def critic(obs, actions):
    return -((obs[:, 0] + actions[:, 0] - 0.3) ** 2)


def expected_scores(s0, H, gamma, limit=np.inf):
    """Python-loop reference for every candidate and scorer."""
    out = {"value_sum": [], "reward_sum": [], "reward_value": []}
    for c in CANDIDATES.tolist():
        s, alive, vs, rs, rv = s0, 1.0, 0.0, 0.0, 0.0
        for t in range(H + 1):
            q, r = -((s + c - 0.3) ** 2), -abs(s - 1.0)
            vs += alive * gamma**t * q
            rs += alive * gamma**t * r
            rv += alive * gamma**t * (r if t < H else q)
            s = s + c
            alive *= 0.0 if s > limit else 1.0
        out["value_sum"].append(vs)
        out["reward_sum"].append(rs)
        out["reward_value"].append(rv)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("scorer", [value_sum, reward_sum, reward_value])
@pytest.mark.parametrize("H", [0, 1, 3])
def test_exact_scores_and_argmax(scorer, H):
    gamma, s0 = 0.9, th.tensor([[0.0], [0.6]])  # two envs, planned together
    plan = shoot(s0, LinearModel(), fixed_policy, critic, scorer, len(CANDIDATES), H, gamma, action_dim=1)
    for b in range(2):
        ref = expected_scores(s0[b, 0].item(), H, gamma)[scorer.__name__]
        np.testing.assert_allclose(plan.scores[b].numpy(), ref, rtol=1e-5, atol=1e-5)
        assert plan.best[b].item() == int(np.argmax(ref))
        assert plan.actions[b, 0].item() == CANDIDATES[int(np.argmax(ref))].item()
    assert plan.rollout.obs.shape == (H + 1, 2, len(CANDIDATES), 1)
    assert not plan.fallback.any()


def test_scorers_disagree_where_the_closed_form_says():
    # From s0 = 0 with H = 3: value_sum keeps s + a near 0.3 (a = 0), reward_sum runs to the target 1 (a = 0.5).
    ref = expected_scores(0.0, 3, 0.9)
    picks = {}
    for scorer in (value_sum, reward_sum):
        plan = shoot(th.zeros(1, 1), LinearModel(), fixed_policy, critic, scorer, len(CANDIDATES), 3, 0.9, action_dim=1)
        picks[scorer.__name__] = plan.best.item()
        assert picks[scorer.__name__] == int(np.argmax(ref[scorer.__name__]))
    assert picks["value_sum"] != picks["reward_sum"]


def test_termination_masks_terms_after_the_terminal_step():
    limit, H, gamma = 1.2, 3, 0.9
    plan = shoot(
        th.zeros(1, 1), LinearModel(limit=limit), fixed_policy, critic, value_sum, len(CANDIDATES), H, gamma, action_dim=1
    )
    ref = expected_scores(0.0, H, gamma, limit=limit)["value_sum"]
    np.testing.assert_allclose(plan.scores[0].numpy(), ref, rtol=1e-5, atol=1e-5)
    # Candidate a = 1: s_1 = 1, s_2 = 2 > limit, so steps 0..1 live, steps 2..3 dead.
    np.testing.assert_array_equal(plan.rollout.alive[:, 0, 4].numpy(), [1, 1, 0, 0])
    np.testing.assert_array_equal(plan.rollout.ok[:, 0, 4].numpy(), [True, True, False, False])


def test_nan_candidates_score_minus_inf_and_all_invalid_falls_back():
    plan = shoot(th.zeros(2, 1), LinearModel(nan_candidates=(2,)), fixed_policy, critic, value_sum, 5, 2, 0.9, action_dim=1)
    assert th.isneginf(plan.scores[:, 2]).all() and th.isfinite(plan.scores[:, [0, 1, 3, 4]]).all()
    assert not plan.valid[:, 2].any() and not plan.fallback.any()
    # No NaN escapes into what D1 would store.
    assert th.isfinite(plan.rollout.next_obs[plan.rollout.ok]).all()

    every = LinearModel(nan_candidates=tuple(range(5)))
    plan = shoot(th.zeros(2, 1), every, fixed_policy, critic, value_sum, 5, 2, 0.9, include_mean=True, action_dim=1)
    assert plan.fallback.all() and th.isneginf(plan.scores).all()
    assert th.equal(plan.actions, th.full((2, 1), 0.25))  # the policy's own (mean) action
    assert th.isfinite(plan.actions).all()


class CountingModel(LinearModel):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.steps = 0

    def step(self, state, actions, noise=None):
        self.steps += 1
        return super().step(state, actions, noise)


@pytest.mark.parametrize("H", [0, 1, 3])
def test_without_the_last_step_value_sum_scores_the_same_on_h_model_steps(H):
    """Eq. 6 reads s_0..s_H: the model step at t = H only serves r_H and s_{H+1}. Leaving it out changes no score,
    and the rollout's last transition is the documented placeholder (s_H, reward 0, not terminated)."""
    s0, limit = th.tensor([[0.0], [0.6]]), 1.2
    full_model, short_model = CountingModel(limit=limit), CountingModel(limit=limit)
    args = (fixed_policy, critic, value_sum, len(CANDIDATES), H, 0.9)
    full = shoot(s0, full_model, *args, action_dim=1, include_mean=True)
    short = shoot(s0, short_model, *args, action_dim=1, include_mean=True, last_step=False)
    assert (full_model.steps, short_model.steps) == (H + 1, H)
    assert th.equal(full.scores, short.scores) and th.equal(full.best, short.best) and th.equal(full.actions, short.actions)
    assert th.equal(full.rollout.alive, short.rollout.alive) and th.equal(full.rollout.q_values, short.rollout.q_values)
    assert th.equal(short.rollout.next_obs[-1], short.rollout.obs[-1])
    assert (short.rollout.rewards[-1] == 0).all() and not short.rollout.terminated[-1].any()
    assert th.equal(full.rollout.next_obs[:-1], short.rollout.next_obs[:-1])
    assert full.rollout.last_step and not short.rollout.last_step  # the flag that keeps the placeholder out of D1


@pytest.mark.parametrize("scorer", [value_sum, reward_sum, reward_value])
@pytest.mark.parametrize("K", [0, 1, 3])
def test_score_steps_scores_a_longer_rollout_on_its_first_steps(scorer, K):
    """shoot(H=5, score_steps=K) scores and picks as shoot(H=K) does, and its rollout holds all 6 steps (for D1)."""
    s0, H, gamma = th.tensor([[0.0], [0.6]]), 5, 0.9
    args = (fixed_policy, critic, scorer, len(CANDIDATES))
    short = shoot(s0, LinearModel(), *args, K, gamma, action_dim=1)
    long = shoot(s0, LinearModel(), *args, H, gamma, action_dim=1, score_steps=K)
    for b in range(2):
        ref = expected_scores(s0[b, 0].item(), K, gamma)[scorer.__name__]
        np.testing.assert_allclose(long.scores[b].numpy(), ref, rtol=1e-5)
    assert th.equal(long.scores, short.scores) and th.equal(long.best, short.best) and th.equal(long.actions, short.actions)
    assert long.rollout.obs.shape == (H + 1, 2, len(CANDIDATES), 1) and long.rollout.last_step
    assert th.equal(long.rollout.next_obs[: K + 1], short.rollout.next_obs)
    assert (long.score_steps, short.score_steps) == (K, K)
    assert shoot(s0, LinearModel(), *args, H, gamma, action_dim=1).score_steps == H  # None: every step


def test_score_steps_validity_reads_the_scored_steps_and_is_checked():
    class LateNaN(LinearModel):
        """NaN next states for candidate 1 from the third step on (t = 2)."""

        def __init__(self):
            super().__init__()
            self.t = 0

        def step(self, state, actions, noise=None):
            out = super().step(state, actions, noise)
            self.t += 1
            if self.t >= 3:
                bad = th.zeros(state.shape[0], dtype=th.bool)
                bad[1::5] = True
                nan = th.where(bad[:, None], th.nan, out.obs)
                out = ModelStep(nan, nan, out.reward, out.terminated)
            return out

    args = (fixed_policy, critic, value_sum, len(CANDIDATES), 4, 0.9)
    scored_past_it = shoot(th.zeros(1, 1), LateNaN(), *args, action_dim=1)
    scored_before_it = shoot(th.zeros(1, 1), LateNaN(), *args, action_dim=1, score_steps=1)
    assert not scored_past_it.valid[0, 1] and scored_before_it.valid[0, 1]
    # D1 still takes only the finite steps of it
    assert not scored_before_it.rollout.ok[2:, 0, 1].any() and scored_before_it.rollout.ok[:2, 0, 1].all()
    for bad in (-1, 5, 1.5, True):
        with pytest.raises(ValueError, match="score_steps"):
            shoot(th.zeros(1, 1), LinearModel(), *args, action_dim=1, score_steps=bad)


@pytest.mark.parametrize("common", [True, False])
def test_include_mean_makes_candidate_zero_the_mean_policy(common):
    args = (th.zeros(3, 1), LinearModel(), fixed_policy, critic, value_sum, 5, 2, 0.9)
    plan = shoot(*args, include_mean=True, action_dim=1, common_noise=common)
    assert (plan.rollout.actions[:, :, 0] == 0.25).all()
    assert (plan.rollout.actions[0, :, 1:] == CANDIDATES[1:].view(1, 4, 1)).all()  # the other first actions sampled
    if common:  # then every candidate continues with the mean policy: they differ by a_0 alone
        assert (plan.rollout.actions[1:] == 0.25).all()
    else:
        assert (plan.rollout.actions[1:, :, 1:] == CANDIDATES[1:].view(1, 1, 4, 1)).all()
    assert th.equal(plan.policy_mean, th.full((3, 1), 0.25))  # the mean at s_0, reported for diagnostics


def test_model_reset_sees_raw_float64_observations_and_networks_float32():
    seen = {}

    class Recording(LinearModel):
        def reset(self, obs):
            seen["reset"] = obs.dtype
            return obs.float()

    def policy(obs, noise):
        seen["policy"] = obs.dtype
        return fixed_policy(obs, noise)

    plan = shoot(th.zeros(2, 1, dtype=th.float64), Recording(), policy, critic, value_sum, 5, 1, 0.9, action_dim=1)
    assert seen == {"reset": th.float64, "policy": th.float32}
    assert plan.rollout.obs.dtype == th.float32 and plan.actions.dtype == th.float32


class NoisyModel(LinearModel):
    """s' = s + a + the step's first noise draw: shows which rows got which model draw."""

    noise_dim = 1

    def step(self, state, actions, noise=None):
        out = super().step(state, actions)
        shift = noise.repeat_interleave(state.shape[0] // noise.shape[0], dim=0)  # (M, 1)
        return ModelStep(out.state + shift, out.obs + shift, out.reward, out.terminated)


def noise_policy(obs, noise):
    """The sampled action is the noise itself, so the rollout shows the planner's noise layout."""
    return noise, th.zeros_like(noise)


@pytest.mark.parametrize("common", [True, False])
def test_common_noise_shares_every_draw_but_the_first_action(common):
    B, N, H = 2, 4, 3
    gen = th.Generator().manual_seed(0)
    plan = shoot(
        th.zeros(B, 1), NoisyModel(), noise_policy, critic, value_sum, N, H, 0.9, gen, action_dim=1, common_noise=common
    )
    acts = plan.rollout.actions[..., 0]  # (H+1, B, N)
    assert (acts[0] != acts[0, :, :1]).any(dim=1).all()  # first actions differ between candidates
    same_later = (acts[1:] == acts[1:, :, :1]).all()
    # The model's draw: next_obs - obs - action is the shift it was given.
    shift = (plan.rollout.next_obs - plan.rollout.obs - plan.rollout.actions)[..., 0]  # (H+1, B, N)
    same_model = th.allclose(shift, shift[:, :, :1].expand_as(shift), atol=1e-6)
    assert same_later == common and same_model == common
    assert not th.allclose(shift[:, 0], shift[:, 1])  # envs draw their own noise in training


def test_batch_invariant_plans_do_not_depend_on_the_other_rows():
    s0 = th.tensor([[0.0], [0.6], [-0.3]])
    args = (NoisyModel(), noise_policy, critic, value_sum, 4, 3, 0.9)
    alone = shoot(s0[1:2], *args, th.Generator().manual_seed(3), action_dim=1, batch_invariant=True)
    batch = shoot(s0, *args, th.Generator().manual_seed(3), action_dim=1, batch_invariant=True)
    assert th.equal(alone.scores[0], batch.scores[1]) and th.equal(alone.actions[0], batch.actions[1])


class RewardNoiseModel(LinearModel):
    """r = a * z with z the step's model draw: a candidate's score under a draw is its action times that draw."""

    noise_dim = 1

    def step(self, state, actions, noise=None):
        z = noise.repeat_interleave(state.shape[0] // noise.shape[0], dim=0)[:, 0]  # (M,)
        return ModelStep(state + actions, state + actions, actions[:, 0] * z, th.zeros(state.shape[0], dtype=th.bool))


def zero_mean_policy(obs, noise):
    """Candidate n samples CANDIDATES[n]; the mean action is 0, which earns 0 under every draw."""
    sampled, _ = fixed_policy(obs, noise)
    return sampled, th.zeros_like(sampled)


@pytest.mark.parametrize("consensus", [False, True])
def test_draws_score_by_the_mean_and_consensus_needs_every_draw(consensus):
    B, N, R = 64, len(CANDIDATES), 4
    plan = shoot(
        th.zeros(B, 1), RewardNoiseModel(), zero_mean_policy, critic, reward_sum, N, 0, 0.9,
        th.Generator().manual_seed(0), include_mean=True, action_dim=1, draws=R, consensus=consensus,
    )  # fmt: skip
    assert plan.rollout.rewards.shape == (1, B, R * N)
    actions = th.cat([th.zeros(1), CANDIDATES[1:]])  # candidate 0 plays the mean action
    z = plan.rollout.rewards[0].reshape(B, R, N)[:, :, -1]  # (B, R) the draws, read off the candidate playing 1.0
    per_draw = actions.view(1, 1, N) * z.unsqueeze(2)  # (B, R, N) closed form
    assert th.allclose(plan.rollout.rewards[0].reshape(B, R, N), per_draw)
    assert th.allclose(plan.scores, per_draw.mean(dim=1))
    if consensus:
        wins = (per_draw > 0).all(dim=1)  # beats candidate 0's 0 under every draw
        wins[:, 0] = True
        expected = th.where(wins, per_draw.mean(dim=1), -th.inf).argmax(dim=1)
        # Both outcomes occur: envs whose draws agree in sign get a non-mean candidate, the others the mean action.
        assert (expected == 0).any() and (expected != 0).any()
    else:
        expected = per_draw.mean(dim=1).argmax(dim=1)
    assert th.equal(plan.best, expected)
    assert th.equal(plan.actions[:, 0], actions[expected])


def test_draws_and_consensus_are_checked():
    args = (th.zeros(1, 1), NoisyModel(), noise_policy, critic, value_sum, 4, 1, 0.9)
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="draws"):
            shoot(*args, action_dim=1, draws=bad)
    assert shoot(*args, action_dim=1, draws=np.int64(2)).rollout.obs.shape == (2, 1, 8, 1)  # numpy integers count
    with pytest.raises(ValueError, match="include_mean"):
        shoot(*args, action_dim=1, draws=2, consensus=True)


def abs_action_spread(obs, actions):
    """The value uncertainty at a pair is |a|: candidate n's U is |a_0| + 0.25 (gamma + ... + gamma^H)."""
    return actions[:, 0].abs()


@pytest.mark.parametrize("include_mean", [True, False])
@pytest.mark.parametrize("case", ["none", "some", "all"])
def test_margin_takes_another_candidate_only_by_more_than_the_spread(case, include_mean):
    """Candidate 0 is the reference: the policy's mean action in a deterministic plan, its own first sample in a
    training plan (``train_critic_margin``). ``case``: how many envs the margin keeps on candidate 0."""
    margin = {"none": 0.0, "some": 0.3 if include_mean else 8.0, "all": 100.0}[case]
    s0 = th.tensor([[0.0], [0.6], [-0.3], [-1.5]])
    H, gamma = 2, 0.9
    args = (s0, LinearModel(), fixed_policy, critic, value_sum, 5, H, gamma)
    plan = shoot(*args, include_mean=include_mean, action_dim=1, margin=margin, spread_fn=abs_action_spread)
    plain = shoot(*args, include_mean=include_mean, action_dim=1)
    assert th.equal(plan.scores, plain.scores)  # the margin changes which candidate is taken, not the scores
    reference = 0.25 if include_mean else CANDIDATES[0].item()  # candidate 0's first action
    first = th.cat([th.tensor([reference]), CANDIDATES[1:]]).abs()  # (N,) |a_0| of each candidate
    # (N,) U_n, closed form: every later action is the mean 0.25 with a mean, the candidate's own sample without
    later = 0.25 * th.ones(5) if include_mean else CANDIDATES.abs()
    spread = first + later * (gamma + gamma**2)
    eligible = plain.scores - plain.scores[:, :1] > margin * 0.5 * (spread + spread[0])  # (B, N)
    eligible[:, 0] = True
    expected = th.where(eligible, plain.scores, -th.inf).argmax(dim=1)
    assert th.equal(plan.best, expected)
    if case == "none":
        assert th.equal(plan.best, plain.scores.argmax(dim=1))
    elif case == "some":  # both outcomes: some envs keep candidate 0's action, others take one that wins enough
        assert (expected == 0).any() and (expected != 0).any() and not th.equal(expected, plain.best)
    else:
        assert (plan.best == 0).all() and th.equal(plan.actions, th.full((4, 1), reference))


@pytest.mark.parametrize("scale", [0.0, 0.25, 1.0, 3.0])
def test_proposal_scale_widens_the_first_action_noise_alone(scale):
    B, N, H = 2, 4, 2
    args = (th.zeros(B, 1), NoisyModel(), noise_policy, critic, value_sum, N, H, 0.9)

    def run(c):
        return shoot(*args, th.Generator().manual_seed(0), action_dim=1, common_noise=False, proposal_scale=c)

    base, scaled = run(1.0), run(scale)
    # noise_policy samples its noise: a_0 is the drawn noise times c, every later draw is the same numbers.
    assert th.allclose(scaled.rollout.actions[0], scale * base.rollout.actions[0])
    assert th.equal(scaled.rollout.actions[1:], base.rollout.actions[1:])
    with pytest.raises(ValueError, match="proposal_scale"):
        run(-0.5)
    for bad in (float("nan"), float("inf"), True):
        with pytest.raises(ValueError, match="proposal_scale"):
            run(bad)


def test_margin_is_checked():
    args = (th.zeros(1, 1), LinearModel(), fixed_policy, critic, value_sum, 5, 1, 0.9)
    for bad in (-0.1, float("nan"), float("inf"), True, "1"):
        with pytest.raises(ValueError, match="margin"):
            shoot(*args, include_mean=True, action_dim=1, margin=bad, spread_fn=abs_action_spread)
    for include_mean in (True, False):
        with pytest.raises(ValueError, match="spread_fn"):
            shoot(*args, include_mean=include_mean, action_dim=1, margin=1.0)
    # A NumPy scalar is a number (a margin read from a config or an array); a bool is not.
    for good in (np.float32(0.5), np.int64(1)):
        plan = shoot(*args, include_mean=True, action_dim=1, margin=good, spread_fn=abs_action_spread)
        assert plan.actions.shape == (1, 1)
    with pytest.raises(ValueError, match="margin"):
        shoot(*args, include_mean=True, action_dim=1, margin=np.bool_(True), spread_fn=abs_action_spread)


class RecordingLogger:
    def __init__(self):
        self.means, self.values = {}, {}

    def record_mean(self, key, value):
        self.means.setdefault(key, []).append(value)

    def record(self, key, value, exclude=None):
        self.values[key] = value


@pytest.mark.parametrize("nan_candidates", [(), (1, 4), (0, 1, 2, 3, 4)])
def test_plan_counters_and_logs_match_the_rollout(nan_candidates):
    from sb3_vsmbrl.vsmbrl.diagnostics import PlanCounts, log_counts, log_plan

    gamma, s0 = 0.9, th.tensor([[0.0], [0.6]])
    plan = shoot(s0, LinearModel(nan_candidates=nan_candidates), fixed_policy, critic, value_sum, 5, 3, gamma, action_dim=1)
    counts = PlanCounts({}, lazy=False)
    fallbacks = counts.add(plan, deterministic=True)
    stats = counts.counts
    n_invalid = 2 * len(nan_candidates)
    assert fallbacks == (2 if len(nan_candidates) == 5 else 0)
    assert stats == {
        "calls": 1,
        "invalid_candidates": n_invalid,
        "fallbacks": fallbacks,
        "deterministic_plans": 2,
        "mean_overridden": int((plan.best != 0).sum()),
    }
    logger = RecordingLogger()
    log_plan(logger, plan, 0.002, gamma, {"val_mse": 0.5})
    log_counts(logger, stats)
    valid = np.array([s for row in plan.scores.tolist() for s in row if np.isfinite(s)])
    if len(valid):
        assert logger.means["planner/score_mean"] == [pytest.approx(valid.mean(), rel=1e-5)]
        assert logger.means["planner/score_std"] == [pytest.approx(valid.std(), rel=1e-5, abs=1e-6)]
    else:
        assert "planner/score_mean" not in logger.means and "planner/score_std" not in logger.means
    gap = (plan.actions - plan.policy_mean).norm(dim=1).mean().item()
    assert logger.means["planner/action_gap"] == [pytest.approx(gap)]
    assert logger.means["planner/time_ms"] == [pytest.approx(2.0)]
    assert {k for k in logger.means if k.startswith("planner/disagree_")} == {
        "planner/disagree_value_sum_vs_reward_sum",
        "planner/disagree_value_sum_vs_reward_value",
        "planner/disagree_reward_sum_vs_reward_value",
    }
    assert all(0.0 <= v[0] <= 1.0 for k, v in logger.means.items() if "disagree" in k)
    assert logger.values["planner/invalid_candidates"] == n_invalid and logger.values["dynamics/val_mse"] == 0.5


@pytest.mark.parametrize("nan_candidates", [(), (1, 4), (0, 1, 2, 3, 4)])
def test_lazy_plan_counts_add_up_on_the_device_and_equal_the_eager_ones(nan_candidates):
    from sb3_vsmbrl.vsmbrl.diagnostics import PlanCounts

    s0 = th.tensor([[0.0], [0.6]])
    plans = [
        shoot(s0 * k, LinearModel(nan_candidates=nan_candidates), fixed_policy, critic, value_sum, 5, 3, 0.9, action_dim=1)
        for k in range(1, 6)
    ]
    eager, lazy = PlanCounts({}, lazy=False), PlanCounts({"calls": 7}, lazy=True, fold_every=3)
    eager_fallbacks = sum(eager.add(plan, deterministic=i % 2 == 0) for i, plan in enumerate(plans))
    lazy_fallbacks = [lazy.add(plan, deterministic=i % 2 == 0) for i, plan in enumerate(plans)]
    # Nothing is read before the third plan; the third reads the three pending plans' counts at once.
    assert lazy_fallbacks[:2] == [0, 0] and lazy.counts["fallbacks"] == (6 if len(nan_candidates) == 5 else 0)
    assert lazy.counts["calls"] == 7 + 5 and lazy.counts["deterministic_plans"] == 6  # host counts: at once
    lazy_fallbacks.append(lazy.fold())
    assert sum(lazy_fallbacks) == eager_fallbacks and lazy.fold() == 0
    assert {**lazy.counts, "calls": lazy.counts["calls"] - 7} == eager.counts


@pytest.mark.parametrize("draws", [1, 3])
def test_scorer_disagreement_reads_plans_with_draws(draws):
    from sb3_vsmbrl.vsmbrl.diagnostics import scorer_disagreement

    B, N = 16, len(CANDIDATES)
    plan = shoot(
        th.zeros(B, 1), RewardNoiseModel(), zero_mean_policy, critic, value_sum, N, 1, 0.9,
        th.Generator().manual_seed(0), include_mean=True, action_dim=1, draws=draws,
    )  # fmt: skip
    shares = scorer_disagreement(plan, 0.9)
    r = plan.rollout
    args = (r.rewards.permute(1, 2, 0), r.q_values.permute(1, 2, 0), r.alive.permute(1, 2, 0), 0.9)
    picks = {f.__name__: f(*args).reshape(B, draws, N).mean(dim=1).argmax(dim=1) for f in (value_sum, reward_sum)}
    assert th.equal(shares["value_sum_vs_reward_sum"], (picks["value_sum"] != picks["reward_sum"]).float().mean())
    assert set(shares) == {"value_sum_vs_reward_sum", "value_sum_vs_reward_value", "reward_sum_vs_reward_value"}
