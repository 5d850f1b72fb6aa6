"""Each termination function against the real v5 env's `terminated` on real rollouts."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_vsmbrl.envs.termination import get_termination_fn, hopper_v5, never_terminates, walker2d_v5

ENV_IDS = ["Hopper-v5", "Walker2d-v5", "Ant-v5", "Humanoid-v5", "InvertedPendulum-v5", "InvertedDoublePendulum-v5"]


def rollouts(env_id, n_steps, seed=0):
    env = gym.make(env_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    rows = []
    for i in range(n_steps):
        # Random actions, alternating with full-scale bang-bang ones that topple the body in other ways.
        action = (
            env.action_space.sample() if i % 2 else np.sign(rng.normal(size=env.action_space.shape)) * env.action_space.high
        )
        nxt, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, nxt, terminated))
        obs = nxt
        if terminated or truncated:
            obs, _ = env.reset(seed=int(rng.integers(1 << 30)))
    env.close()
    obs, act, nxt, term = (np.array(x) for x in zip(*rows, strict=True))
    return th.tensor(obs, dtype=th.float32), th.tensor(act, dtype=th.float32), th.tensor(nxt, dtype=th.float32), term


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_termination_matches_env(env_id):
    obs, act, nxt, terminated = rollouts(env_id, 600)
    predicted = get_termination_fn(env_id)(obs, act, nxt).numpy()
    if env_id == "InvertedDoublePendulum-v5":
        # The env reads the tip's height from the kinematics of its last sub-step, up to about 3e-5 from the height
        # of the state it returns: right at the limit the two may differ. Everywhere else they agree.
        sin1, sin2, cos1, cos2 = nxt[:, 1:5].double().T
        tip = 0.6 * cos1 + 0.6 * (cos1 * cos2 - sin1 * sin2)
        clear = ((tip - 1.0).abs() > 1e-4).numpy()
        assert clear.mean() > 0.95
        predicted, terminated = predicted[clear], terminated[clear]
    np.testing.assert_array_equal(predicted, terminated)
    if env_id != "Ant-v5":  # the ant rarely falls under random actions; the state test below covers it
        assert terminated.sum() >= 3


def test_ant_terminates_when_the_torso_leaves_its_range():
    """The ant rarely falls under random actions, so its healthy range is checked on states put in place: the rule its
    ``step`` applies to the state it ends in (``not is_healthy``) against the function, at and around both bounds
    (healthy iff 0.2 <= z <= 1.0)."""
    env = gym.make("Ant-v5")
    env.reset(seed=0)
    ant = env.unwrapped
    assert ant._terminate_when_unhealthy
    fn = get_termination_fn("Ant-v5")
    for z, expected in ((0.1, True), (0.2, False), (0.55, False), (1.0, False), (1.2, True)):
        qpos = ant.data.qpos.copy()
        qpos[2] = z
        ant.set_state(qpos, np.zeros_like(ant.data.qvel))
        obs = ant._get_obs()
        assert obs[0] == z and (not ant.is_healthy) == expected, z
        assert bool(fn(None, None, th.tensor(obs[None], dtype=th.float64))[0]) == expected, z
    # A non-finite state is unhealthy too.
    qpos[3] = np.nan
    ant.set_state(qpos, np.zeros_like(ant.data.qvel))
    assert not ant.is_healthy and bool(fn(None, None, th.tensor(ant._get_obs()[None]))[0])
    # And through a real step: the torso lifted above the range falls back by less than a centimetre, so it ends there.
    qpos = ant.data.qpos.copy()
    qpos[2:7] = [1.2, 1.0, 0.0, 0.0, 0.0]
    ant.set_state(qpos, np.zeros_like(ant.data.qvel))
    nxt, _, terminated, _, _ = env.step(np.zeros(env.action_space.shape))
    assert nxt[0] > 1.0 and terminated and bool(fn(None, None, th.tensor(nxt[None], dtype=th.float32))[0])


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Reacher-v5", "Pendulum-v1"])
def test_never_terminating_envs(env_id):
    assert get_termination_fn(env_id) is never_terminates


def test_unknown_env_warns_and_sparse_ids_map_to_their_base():
    with pytest.warns(UserWarning, match="termination_fn"):
        assert get_termination_fn("MyCustomEnv-v0") is never_terminates
    assert get_termination_fn("SparseHopper-v5") is get_termination_fn("Hopper-v5")
    # The sparse ids are the registered ones (sb3_vsmbrl.envs.SPARSE_BASE_IDS), not any name with the prefix.
    with pytest.warns(UserWarning, match="termination_fn"):
        assert get_termination_fn("SparseWalker2d-v5") is never_terminates


def test_hopper_bounds_as_the_env_checks_them():
    healthy = th.tensor([[1.2, 0.05] + [0.5] * 9])
    assert not hopper_v5(healthy, None, healthy).item()
    for column, value in ((0, 0.7), (0, math.inf), (1, 0.2), (1, -0.2), (4, 100.0), (7, math.nan)):
        bad = healthy.clone()
        bad[0, column] = value
        assert hopper_v5(bad, None, bad).item(), (column, value)  # strict bounds; inf and NaN are outside
    for fn, width in ((hopper_v5, 12), (walker2d_v5, 18)):  # another observation layout: say so, do not misread it
        with pytest.raises(ValueError, match="termination_fn"):
            fn(None, None, th.zeros(3, width))
