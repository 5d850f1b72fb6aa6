"""Faults injected at every place a non-finite number can enter: observations, rewards, model outputs, weights.

Whatever happens, nothing non-finite reaches the env, the replay buffer or D1: the user gets a clear error, or a
counted fallback to the policy's own action.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_vsmbrl import VSMBRL


class FaultyEnv(gym.Wrapper):
    """Pendulum that returns a non-finite observation or reward at one step, and records every action it gets."""

    def __init__(self, at: int, what: str, value: float = np.nan):
        super().__init__(gym.make("Pendulum-v1"))
        self.at, self.what, self.value, self.t = at, what, value, 0
        self.actions: list[np.ndarray] = []

    def step(self, action):
        self.actions.append(np.asarray(action))
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.t += 1
        if self.t == self.at:
            if self.what == "obs":
                obs = np.full_like(obs, self.value)
            else:
                reward = self.value
        return obs, reward, terminated, truncated, info


def _no_non_finite_anywhere(model, env=None):
    rb = model.replay_buffer
    n = rb.buffer_size if rb.full else rb.pos
    for x in (rb.observations[:n], rb.next_observations[:n], rb.actions[:n], rb.rewards[:n]):
        assert np.isfinite(x).all()
    d1 = model.imagined_buffer
    k = d1.size()
    for x in (d1.observations, d1.actions, d1.next_observations, d1.rewards, d1.dones):
        assert th.isfinite(x[:k]).all()
    if env is not None:
        assert all(np.isfinite(a).all() for a in env.actions)


@pytest.mark.parametrize("what", ["obs", "reward"])
@pytest.mark.parametrize("value", [np.nan, np.inf])
@pytest.mark.parametrize("at", [30, 150])  # before learning_starts (random actions) and while planning
def test_non_finite_env_data_is_refused_before_the_buffer(tiny, what, value, at):
    env = FaultyEnv(at, what, value)
    model = VSMBRL("MlpPolicy", env, seed=0, env_id="Pendulum-v1", **tiny)
    with pytest.raises(ValueError, match=f"non-finite {'observation' if what == 'obs' else 'reward'}"):
        model.learn(220)
    _no_non_finite_anywhere(model, env)
    assert model.replay_buffer.pos == at - 1  # every step before the fault is kept, the faulty one is not


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_observation_to_predict_is_a_clear_error(tiny, value):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    assert model.dynamics_model.ready()
    obs = np.array([[0.1, 0.9, value]], dtype=np.float32)
    for deterministic in (True, False):
        with pytest.raises(ValueError, match="observation"):
            model.predict(obs, deterministic=deterministic)
    # A model that is not ready yet (SAC's own policy acts) refuses it too.
    fresh = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    with pytest.raises(ValueError, match="observation"):
        fresh.predict(obs)


def _poison(module: th.nn.Module) -> None:
    with th.no_grad():
        next(module.parameters()).fill_(np.nan)


def test_nan_actor_weights_never_send_nan_to_the_env(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    _poison(model.actor)
    obs = np.array([[0.1, 0.9, -0.4]], dtype=np.float32)
    with pytest.raises(ValueError, match="not finite"):
        model.predict(obs, deterministic=True)


def test_nan_critic_weights_fall_back_to_the_policy_and_are_counted(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    _poison(model.critic)
    obs = np.array([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]], dtype=np.float32)
    before = model.plan_stats["fallbacks"]
    with pytest.warns(UserWarning, match="policy's own action"):
        actions, _ = model.predict(obs, deterministic=True)
    assert np.isfinite(actions).all() and model.plan_stats["fallbacks"] == before + 2
    expected, _ = model.policy.predict(obs, deterministic=True)
    np.testing.assert_allclose(actions, expected, atol=1e-5)  # the policy's own (mean) action


def test_nan_model_weights_fall_back_and_keep_d1_clean(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny, "model_train_freq": 10**6}).learn(150)
    assert model.dynamics_model.ready()
    # A weight every prediction goes through (the log-variance bounds come first in parameters(), and mean
    # predictions, the default, never read them).
    with th.no_grad():
        model.dynamics_model.ensemble.hidden[0].weight.fill_(np.nan)
    model.dynamics_model.ensemble._elite_cache.invalidate()
    size = model.imagined_buffer.size()
    with pytest.warns(UserWarning, match="policy's own action"):
        model.learn(40, reset_num_timesteps=False)
    _no_non_finite_anywhere(model)
    assert model.imagined_buffer.size() == size  # nothing of the poisoned model's rollouts entered D1
    assert model.plan_stats["fallbacks"] >= 40


def test_a_scoring_that_always_returns_nan_warns_once(tiny, recwarn):
    def nan_scores(rewards, q_values, alive, gamma):
        return th.full(rewards.shape[:-1], th.nan)

    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, scoring=nan_scores, **tiny).learn(200)
    ours = [w for w in recwarn if "policy's own action" in str(w.message)]
    assert len(ours) == 1
    assert model.plan_stats["fallbacks"] == model.plan_stats["calls"] > 50
    _no_non_finite_anywhere(model)
