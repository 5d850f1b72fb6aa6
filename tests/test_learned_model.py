"""Regression tests of the learned on-board model's bugs: VecNormalize, optimize_memory_usage, env kwargs."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.envs.termination import inverted_pendulum_v5


def test_termination_reads_raw_observations_under_vecnormalize(tiny):
    seen = []

    def recording(obs, actions, next_obs):
        seen.append(next_obs.clone())
        return inverted_pendulum_v5(obs, actions, next_obs)

    env = VecNormalize(make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0), norm_reward=False)
    model = VSMBRL("MlpPolicy", env, seed=0, termination_fn=recording, **tiny).learn(200)
    model.predict(env.normalize_obs(np.zeros((1, 4), dtype=np.float32)))  # every plan hands over the current stats
    assert model.dynamics_model.obs_normalization is not None
    mean, std = model.dynamics_model.obs_normalization
    np.testing.assert_allclose(mean.numpy(), env.obs_rms.mean, rtol=1e-5)
    np.testing.assert_allclose(std.numpy(), np.sqrt(env.obs_rms.var + env.epsilon), rtol=1e-5)
    # The planner's next states, seen by the termination function, are in raw units: the pole angle of a live
    # InvertedPendulum is within 0.2 rad, where normalised values spread over several units.
    raw = th.cat(seen[-50:])
    assert raw[:, 1].abs().median() < 0.2
    # And the rate of imagined terminations stays near the real one, not the ~90% of normalised inputs.
    rate = float(inverted_pendulum_v5(raw, None, raw).float().mean())
    assert rate < 0.5


def test_an_agent_loaded_without_its_vecnormalize_env_plans_as_with_it(tiny, tmp_path):
    """rl_zoo3.enjoy loads the zip without an env and feeds it normalised observations: the termination functions
    must still un-normalise them with the training env's statistics, which the zip keeps."""
    env = VecNormalize(make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0), norm_reward=False)
    model = VSMBRL("MlpPolicy", env, seed=0, **tiny).learn(200)
    model.save(tmp_path / "agent.zip")
    env.training = False
    with_env = VSMBRL.load(tmp_path / "agent.zip", env=env)
    alone = VSMBRL.load(tmp_path / "agent.zip")
    obs = env.normalize_obs(np.random.default_rng(0).normal(0.0, 0.05, size=(16, 4)).astype(np.float32))
    np.testing.assert_array_equal(alone.predict(obs, deterministic=True)[0], with_env.predict(obs, deterministic=True)[0])
    for loaded in (alone, with_env):
        mean, std = loaded.dynamics_model.obs_normalization
        np.testing.assert_allclose(mean.numpy(), env.obs_rms.mean, rtol=1e-5)
        np.testing.assert_allclose(std.numpy(), np.sqrt(env.obs_rms.var + env.epsilon), rtol=1e-5)
    # An env attached without VecNormalize means raw observations, whatever the zip holds.
    raw = VSMBRL.load(tmp_path / "agent.zip", env=make_vec_env("InvertedPendulum-v5", n_envs=1, seed=0))
    raw.predict(obs[:1], deterministic=True)
    assert raw.dynamics_model.obs_normalization is None


def test_optimize_memory_usage_gives_the_model_true_pairs(tiny):
    """With optimize_memory_usage, observations[t + 1] is the next episode's reset at every episode end: the model
    must train only on true (s, s') pairs, which are exactly those of a buffer that stores next observations."""
    captured = {}

    def run(optimize):
        env = make_vec_env("Pendulum-v1", n_envs=1, seed=0, env_kwargs=dict(max_episode_steps=25))
        model = VSMBRL(
            "MlpPolicy",
            env,
            seed=0,
            optimize_memory_usage=optimize,
            replay_buffer_kwargs=dict(handle_timeout_termination=False),
            **{**tiny, "dynamics_kwargs": {**tiny["dynamics_kwargs"], "max_train_samples": None}},
        )
        fit = model.dynamics_model.fit_arrays

        def spy(obs, actions, next_obs, rewards):
            captured[optimize] = np.concatenate([obs, actions, next_obs], axis=1)
            return fit(obs, actions, next_obs, rewards)

        model.dynamics_model.fit_arrays = spy
        model.learn(110)

    run(False)
    run(True)
    true_pairs = {tuple(np.round(row, 5)) for row in captured[False]}
    pairs = [tuple(np.round(row, 5)) for row in captured[True]]
    assert len(pairs) > 50 and all(p in true_pairs for p in pairs)
    assert len(pairs) < len(true_pairs)  # the episode ends were left out


def test_env_kwargs_the_termination_does_not_model_warn():
    with pytest.warns(UserWarning, match="healthy_z_range"):
        VSMBRL("MlpPolicy", gym.make("Hopper-v5", healthy_z_range=(0.5, 2.0)), policy_kwargs=dict(net_arch=[8]))
    # An observation layout the built-in function cannot read is an error at construction, not at the first plan.
    with pytest.warns(UserWarning, match="exclude_current_positions"), pytest.raises(ValueError, match="termination_fn"):
        VSMBRL("MlpPolicy", gym.make("Hopper-v5", exclude_current_positions_from_observation=False))
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        VSMBRL("MlpPolicy", gym.make("Hopper-v5", healthy_reward=3.0), policy_kwargs=dict(net_arch=[8]))


def test_deterministic_actions_do_not_depend_on_batch_mates(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    obs = np.array([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0], [-0.6, 0.8, 1.0]], dtype=np.float32)
    batch = model.predict(obs, deterministic=True)[0]
    for i in range(3):
        np.testing.assert_allclose(model.predict(obs[i], deterministic=True)[0], batch[i], atol=1e-6)


def test_loss_window_is_the_mean_over_the_last_updates():
    from sb3_vsmbrl.vsmbrl.diagnostics import LossWindow

    window = LossWindow(4)
    assert window.mean() is None
    window.add(10.0, 0)  # a call without updates adds nothing
    assert window.mean() is None
    window.add(1.0, 1)
    window.add(3.0, 2)  # calls weigh by their updates: (1 + 3 + 3) / 3
    assert window.mean() == 7.0 / 3.0
    window.add(5.0, 1)
    window.add(7.0, 1)  # 5 updates: the oldest call (1 update) leaves, the last 4 stay
    assert window.mean() == (3.0 * 2 + 5.0 + 7.0) / 4
    window.add(9.0, 3)  # whole calls leave while at least 4 updates stay: 3.0's two and 5.0's one
    assert window.mean() == (7.0 + 9.0 * 3) / 4
    window.add(2.0, 8)  # a call larger than the window is the window
    assert window.mean() == 2.0
    # A call may weigh other updates than the SAC updates it spans (the imagined ones): the window counts the span.
    spans = LossWindow(4)
    spans.add(1.0, 3, span=2)
    spans.add(5.0, 1, span=2)  # span 4: the first call leaves only when 4 remain without it
    assert spans.mean() == (3.0 + 5.0) / 4
    spans.add(9.0, 6, span=2)  # span 6: the first call leaves
    assert spans.mean() == (5.0 + 9.0 * 6) / 7


def test_training_diagnostics_losses_are_means_over_the_last_updates(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    seen: list[tuple[float, float]] = []
    train = model.train

    def recording_train(gradient_steps: int, batch_size: int = 64) -> None:
        train(gradient_steps, batch_size)
        values = model.logger.name_to_value
        seen.append((values["train/critic_loss"], values.get("train/imagined_critic_loss", float("nan"))))
        values.pop("train/imagined_critic_loss", None)  # absent from the next call unless it runs imagined updates

    model.train = recording_train  # type: ignore[method-assign]
    model.learn(200)
    d = model.training_diagnostics()
    real = [r for r, _ in seen]
    imagined = [i for _, i in seen if np.isfinite(i)]
    assert len(real) == 200 - tiny["learning_starts"] and imagined  # one gradient step per env step, all in the window
    np.testing.assert_allclose(d["critic_loss"], np.mean(real), rtol=1e-9)
    # no warm-up: every call makes N imagined updates, so the window's mean is the calls' mean
    np.testing.assert_allclose(d["imagined_critic_loss"], np.mean(imagined), rtol=1e-9)


def test_training_diagnostics_report_what_explains_a_run(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny, "imagined_warmup": 200}).learn(200)
    d = model.training_diagnostics()
    assert np.isfinite([d["critic_loss"], d["imagined_critic_loss"], d["model_val_mse"]]).all()
    # The warm-up ramps the imagined updates: 200 - 96 steps after the first fit of 200 -> about half of N = 3.
    assert d["imagined_updates_per_step"] == round(3 * (200 - 96) / 200)
    model.predict(np.zeros((2, 3), dtype=np.float32), deterministic=True)
    d = model.training_diagnostics()
    assert d["deterministic_plans"] == 2 and 0 <= d["mean_overridden"] <= 2


def _record_imagined_updates(model: VSMBRL) -> list[tuple[int, int, int]]:
    """A list that fills, at each call of ``model._train_critic_imagined``, with (env step, updates asked, D1 size)."""
    calls = []
    train_imagined = model._train_critic_imagined

    def record(n_updates: int, batch_size: int) -> float | None:
        calls.append((model.num_timesteps, n_updates, model.imagined_buffer.size()))
        return train_imagined(n_updates, batch_size)

    model._train_critic_imagined = record  # type: ignore[method-assign]
    return calls


def test_the_simulators_imagined_updates_wait_for_model_learning_starts_without_a_warmup(tiny):
    # The simulator plans (and fills D1) from learning_starts = 64; its imagined updates start at its first "fit",
    # model_learning_starts = 96, also with imagined_warmup=0 (no ramp), as the README and the docstring say.
    settings = {k: v for k, v in tiny.items() if k != "dynamics_kwargs"}
    model = VSMBRL("MlpPolicy", "InvertedPendulum-v5", dynamics="simulator", seed=0, **settings)
    calls = _record_imagined_updates(model)
    model.learn(150)
    assert [n for t, n, _ in calls if t < 96] == [0] * (96 - 65) and calls[30][2] > 0  # D1 fills before 96
    assert [n for t, n, _ in calls if t >= 96] == [3] * (150 - 96 + 1)


def test_imagined_updates_stop_at_imagined_updates_until_while_d1_fills_on(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, imagined_updates_until=150, **tiny)
    calls = _record_imagined_updates(model)
    model.learn(200)
    # One SAC gradient step per env step; from the first fit (step 96) N = 3 imagined updates each, none from 150 on.
    assert [n for t, n, _ in calls if 96 <= t < 150] == [3] * (150 - 96)
    assert [n for t, n, _ in calls if t >= 150] == [0] * (200 - 150 + 1)
    sizes = [size for t, _, size in calls if t >= 150]
    assert sizes[-1] > sizes[0]  # the planner still fills D1
    model.save(tmp_path / "m.zip")
    assert VSMBRL.load(tmp_path / "m.zip").imagined_updates_until == 150


def test_a_plan_without_its_last_model_step_never_reaches_d1(tiny):
    """Outside a training rollout a value_sum plan leaves out the model step at t = H: its rollout says so, and D1
    refuses it rather than store the placeholder transition."""
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    obs = th.tensor([[0.1, 0.9, -0.4]])
    plan = model.plan(obs)
    assert not plan.rollout.last_step
    size = model.imagined_buffer.size()
    with pytest.raises(ValueError, match="placeholder"):
        model._store_imagined(plan)
    assert model.imagined_buffer.size() == size
    model._collecting = True
    try:
        assert model.plan(obs).rollout.last_step  # a training rollout's plan keeps the step
    finally:
        model._collecting = False


def test_a_saved_agent_keeps_its_ensemble_settings_when_a_default_changes(tiny, tmp_path, monkeypatch):
    """The zip records every ensemble setting, the defaults too: a release that changes a default (as
    ``aleatoric_noise`` changed once) does not change how a saved agent plans once loaded."""
    import inspect

    from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics

    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    assert model.dynamics_kwargs["aleatoric_noise"] is False and model.dynamics_kwargs["n_members"] == 3
    assert set(model.dynamics_kwargs) == set(inspect.signature(EnsembleDynamics).parameters) - {
        "obs_dim", "action_dim", "termination_fn", "device"
    }  # fmt: skip
    model.save(tmp_path / "m")
    names = list(inspect.signature(EnsembleDynamics).parameters)[4:]  # the settings after the fixed arguments
    defaults = dict(zip(names, EnsembleDynamics.__init__.__defaults__[1:], strict=True))
    changed = {**defaults, "aleatoric_noise": True}
    monkeypatch.setattr(EnsembleDynamics.__init__, "__defaults__", ("cpu", *changed.values()))
    assert VSMBRL("MlpPolicy", "Pendulum-v1", **tiny).dynamics_model.aleatoric_noise  # a new agent: the new default
    loaded = VSMBRL.load(tmp_path / "m")
    assert loaded.dynamics_model.aleatoric_noise is False  # the saved agent: its own
    assert loaded.dynamics_kwargs == model.dynamics_kwargs


def test_load_merges_dynamics_kwargs_into_the_saved_ones(tiny, tmp_path):
    """A ``dynamics_kwargs`` given at load changes the keys it names and keeps the others, the ensemble's sizes that
    its saved weights need among them (SB3 would replace the whole dict, and the weights would not fit)."""
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    loaded = VSMBRL.load(tmp_path / "m", dynamics_kwargs=dict(aleatoric_noise=True))
    assert loaded.dynamics_kwargs == {**model.dynamics_kwargs, "aleatoric_noise": True}
    assert loaded.dynamics_model.aleatoric_noise is True and loaded.dynamics_model.ensemble.n_members == 3
    obs = th.zeros(2, 3)
    for name, value in model.dynamics_model.ensemble.state_dict().items():
        assert th.equal(loaded.dynamics_model.ensemble.state_dict()[name], value)
    assert loaded.plan(obs, deterministic=True).actions.shape == (2, 1)


def margin_choice(model, plan, kappa=1.0):
    """(B,) the candidate a plan with margin kappa takes, from its own rollout: another than candidate 0 only where it
    wins by more than kappa times the twin critics' disagreement, summed over its rollout as eq. 6 sums its values."""
    from sb3_vsmbrl.scoring import value_sum

    r = plan.rollout
    q1, q2 = (q.squeeze(-1) for q in model.critic(r.obs.reshape(-1, 3), r.actions.reshape(-1, 1)))
    spread = th.where(r.ok, (q1 - q2).abs().reshape(r.ok.shape), 0.0)  # (H+1, B, N)
    u = value_sum(spread, spread.permute(1, 2, 0), r.alive.permute(1, 2, 0), model.gamma)  # (B, N)
    eligible = plan.scores - plan.scores[:, :1] > kappa * 0.5 * (u + u[:, :1])
    eligible[:, 0] = True
    return th.where(eligible, plan.scores, -th.inf).argmax(dim=1)


def test_critic_margin_changes_deterministic_plans_only_and_load_switches_it_on(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    margin = VSMBRL.load(tmp_path / "m", critic_margin=1.0)
    assert margin.critic_margin == 1.0
    obs = th.randn(64, 3, generator=th.Generator().manual_seed(0))
    margin._train_generator.set_state(model._train_generator.get_state())
    a, b = model.plan(obs), margin.plan(obs)  # training plans: unchanged
    assert th.equal(a.actions, b.actions) and th.equal(a.scores, b.scores)
    plain, plan = model.plan(obs, deterministic=True), margin.plan(obs, deterministic=True)
    assert th.equal(plain.scores, plan.scores)  # the same candidates and scores; candidate 0: the mean action
    assert th.equal(plan.best, margin_choice(margin, plan))
    assert (plan.best == 0).sum() > (plain.best == 0).sum()  # it keeps the policy's mean action more often


def test_train_critic_margin_changes_training_plans_only(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    margin = VSMBRL.load(tmp_path / "m", train_critic_margin=1.0)
    assert margin.train_critic_margin == 1.0 and margin.critic_margin == 0.0
    obs = th.randn(64, 3, generator=th.Generator().manual_seed(0))
    plain, plan = model.plan(obs, deterministic=True), margin.plan(obs, deterministic=True)  # unchanged
    assert th.equal(plain.actions, plan.actions) and th.equal(plain.best, plan.best)
    margin._train_generator.set_state(model._train_generator.get_state())
    plain, plan = model.plan(obs), margin.plan(obs)
    assert th.equal(plain.scores, plan.scores)  # the same candidates and scores
    # The reference is candidate 0, the policy's own first sample: the action SAC alone would take.
    expected = margin_choice(margin, plan)
    assert th.equal(plan.best, expected)
    assert th.equal(plan.actions, plan.rollout.actions[0, th.arange(64), expected])
    assert (plan.best == 0).sum() > (plain.best == 0).sum()  # it keeps the policy's sample more often


def test_consensus_draws_change_deterministic_plans_only_and_load_switches_them_on(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    consensus = VSMBRL.load(tmp_path / "m", consensus_draws=4)
    assert consensus.consensus_draws == 4
    obs = th.tensor([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]])
    # Training plans draw from the training generator: the same numbers either way.
    consensus._train_generator.set_state(model._train_generator.get_state())
    a, b = model.plan(obs), consensus.plan(obs)
    assert th.equal(a.actions, b.actions) and th.equal(a.scores, b.scores)
    # Deterministic plans roll each of the N candidates out under 4 draws and keep the policy's mean action unless
    # a candidate beats it under all of them.
    plan = consensus.plan(obs, deterministic=True)
    assert plan.rollout.obs.shape[2] == 4 * tiny["n_trajectories"]
    r = plan.rollout
    from sb3_vsmbrl.scoring import value_sum

    per_draw = value_sum(r.rewards.permute(1, 2, 0), r.q_values.permute(1, 2, 0), r.alive.permute(1, 2, 0), model.gamma)
    per_draw = per_draw.reshape(2, 4, tiny["n_trajectories"])  # (B, R, N)
    for row, best in enumerate(plan.best.tolist()):
        assert best == 0 or (per_draw[row, :, best] > per_draw[row, :, 0]).all()


def test_eval_n_trajectories_widens_deterministic_plans_only(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    wide = VSMBRL.load(tmp_path / "m", eval_n_trajectories=7)
    obs = th.tensor([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]])
    assert wide.plan(obs, deterministic=True).scores.shape == (2, 7)
    wide._train_generator.set_state(model._train_generator.get_state())
    a, b = model.plan(obs), wide.plan(obs)  # training plans keep n_trajectories and draw the same numbers
    assert b.scores.shape == (2, tiny["n_trajectories"]) and th.equal(a.actions, b.actions)
    assert wide.n_imagined_updates(1) == model.n_imagined_updates(1)
    with pytest.raises(ValueError, match="eval_n_trajectories"):
        VSMBRL.load(tmp_path / "m", eval_n_trajectories=0)


def test_eval_proposal_scale_narrows_deterministic_plans_only(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    obs = th.tensor([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]])
    at_mean = VSMBRL.load(tmp_path / "m", eval_proposal_scale=0.0).plan(obs, deterministic=True)
    # c = 0: every candidate's first action is the policy's mean action, so the plan takes it
    first = at_mean.rollout.actions[0]  # (B, N, A)
    assert th.allclose(first, at_mean.policy_mean.unsqueeze(1).expand_as(first), atol=1e-6)
    assert th.allclose(at_mean.actions, at_mean.policy_mean, atol=1e-6)
    half = VSMBRL.load(tmp_path / "m", eval_proposal_scale=0.5)
    full = model.plan(obs, deterministic=True)
    narrow = half.plan(obs, deterministic=True)
    # the same draws, half as far from the mean before the squashing: |atanh(a_0) - mu| halves
    mu = th.atanh(full.policy_mean.clamp(-0.999999, 0.999999)).unsqueeze(1)
    wide_gap = th.atanh(full.rollout.actions[0].clamp(-0.999999, 0.999999)) - mu
    narrow_gap = th.atanh(narrow.rollout.actions[0].clamp(-0.999999, 0.999999)) - mu
    assert th.allclose(narrow_gap, 0.5 * wide_gap, atol=1e-3)
    half._train_generator.set_state(model._train_generator.get_state())
    a, b = model.plan(obs), half.plan(obs)  # training plans keep the policy's own width
    assert th.equal(a.actions, b.actions)
    with pytest.raises(ValueError, match="eval_proposal_scale"):
        VSMBRL.load(tmp_path / "m", eval_proposal_scale=-1.0)


def test_eval_horizon_lengthens_deterministic_plans_only(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    model.save(tmp_path / "m")
    far = VSMBRL.load(tmp_path / "m", eval_horizon=5)
    obs = th.tensor([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]])
    plan = far.plan(obs, deterministic=True)
    assert plan.rollout.obs.shape[:3] == (6, 2, tiny["n_trajectories"])  # H + 1 = 6 (state, action) pairs
    # The same deterministic plan as a model loaded with horizon=5: eval_horizon only picks the plan's H.
    same = VSMBRL.load(tmp_path / "m", horizon=5).plan(obs, deterministic=True)
    assert th.equal(plan.actions, same.actions) and th.equal(plan.scores, same.scores)
    far._train_generator.set_state(model._train_generator.get_state())
    a, b = model.plan(obs), far.plan(obs)  # training plans keep horizon and draw the same numbers
    assert b.rollout.obs.shape[0] == tiny["horizon"] + 1 and th.equal(a.actions, b.actions)
    assert th.equal(a.rollout.next_obs, b.rollout.next_obs)
    # H = 0 scores Q(s_0, a_0) alone; the saved setting is kept by a later save.
    assert VSMBRL.load(tmp_path / "m", eval_horizon=0).plan(obs, deterministic=True).rollout.obs.shape[0] == 1
    far.save(tmp_path / "far")
    assert VSMBRL.load(tmp_path / "far").eval_horizon == 5
    with pytest.raises(ValueError, match="eval_horizon"):
        VSMBRL.load(tmp_path / "m", eval_horizon=-1)
    # A numpy integer is kept as a Python int, so that the zip's JSON holds a number (also from a load override).
    assert type(VSMBRL("MlpPolicy", "Pendulum-v1", eval_horizon=np.int64(3), **tiny).eval_horizon) is int
    assert type(VSMBRL.load(tmp_path / "m", eval_horizon=np.int64(3)).eval_horizon) is int


def test_imagined_horizon_lengthens_the_training_rollouts_for_d1_only(tiny, tmp_path):
    H = tiny["horizon"]
    base = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    long = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, imagined_horizon=H + 2, **tiny).learn(200)
    assert long.rollout_horizon == H + 2 and base.rollout_horizon == H
    # the same number of planned steps (the model is ready at the same step), each giving N (H + 3) transitions
    assert long.imagined_buffer.size() * (H + 1) == base.imagined_buffer.size() * (H + 3) > 0
    obs = th.tensor([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]])
    long._collecting = True  # as in a training rollout
    plan = long.plan(obs)
    assert plan.rollout.obs.shape[0] == H + 3 and plan.score_steps == H  # scored and chosen as an H-step plan
    assert long.plan(obs, deterministic=True).rollout.obs.shape[0] == H + 1  # evaluation plans keep horizon
    long._collecting = False
    assert long.plan(obs).rollout.obs.shape[0] == H + 1  # so does a stochastic predict outside training
    long.save(tmp_path / "m")
    assert VSMBRL.load(tmp_path / "m").imagined_horizon == H + 2
    assert VSMBRL.load(tmp_path / "m", imagined_horizon=None).rollout_horizon == H
    with pytest.raises(ValueError, match=r"imagined_horizon must be None or an integer >= 2 \(horizon\)"):
        VSMBRL.load(tmp_path / "m", imagined_horizon=H - 1)
    assert type(VSMBRL("MlpPolicy", "Pendulum-v1", imagined_horizon=np.int64(3), **tiny).imagined_horizon) is int


@pytest.mark.parametrize("scoring", ["value_sum", "reward_sum"])
def test_value_sum_steps_the_model_h_times_outside_training_rollouts(tiny, scoring):
    """A value_sum plan that feeds no D1 leaves out the model step at t = H; training rollouts and the reward
    scorers keep it (D1 gets N (H + 1) transitions per plan)."""
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, scoring=scoring, **tiny).learn(200)
    dynamics, calls = model.dynamics_model, []
    original = dynamics.step
    dynamics.step = lambda *args: calls.append(1) or original(*args)
    obs = np.array([[0.1, 0.9, -0.4]], dtype=np.float32)
    for deterministic in (True, False):
        calls.clear()
        model.predict(obs, deterministic=deterministic)
        assert len(calls) == tiny["horizon"] + (scoring != "value_sum")
    before = model.imagined_buffer.size()
    calls.clear()
    model.learn(1, reset_num_timesteps=False)
    assert len(calls) == tiny["horizon"] + 1
    assert model.imagined_buffer.size() - before == tiny["n_trajectories"] * (tiny["horizon"] + 1)


def test_nll_beta_reaches_the_ensemble_and_the_zip(tiny, tmp_path):
    """The default ensemble trains with beta-NLL (beta = 1); ``dynamics_kwargs=dict(nll_beta=0.0)`` restores the plain
    NLL past the first fit, a saved agent keeps it, and ``load`` can change it."""
    assert VSMBRL("MlpPolicy", "Pendulum-v1", **tiny).dynamics_model.nll_beta == 1.0
    settings = {**tiny, "dynamics_kwargs": {**tiny["dynamics_kwargs"], "nll_beta": 0.0}}
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **settings).learn(200)
    assert model.dynamics_model.ready() and np.isfinite(model.dynamics_model.last_losses["train_loss"])
    model.save(tmp_path / "m")
    loaded = VSMBRL.load(tmp_path / "m")
    assert loaded.dynamics_kwargs["nll_beta"] == 0.0 and loaded.dynamics_model.nll_beta == 0.0
    again = VSMBRL.load(tmp_path / "m", dynamics_kwargs={"nll_beta": 0.5})  # merged into the saved settings
    assert again.dynamics_model.nll_beta == 0.5 and again.dynamics_model.ready()
    assert again.dynamics_kwargs == {**loaded.dynamics_kwargs, "nll_beta": 0.5}
    with pytest.raises(ValueError, match="nll_beta"):
        VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "dynamics_kwargs": {"nll_beta": 2.0}})
