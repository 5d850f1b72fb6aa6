"""The sparse-reward wrapper and the package's registered env ids."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import sb3_vsmbrl  # noqa: F401  (registers the ids)
from sb3_vsmbrl.envs import SPARSE_BASE_IDS, SparseReward, base_env_id, dense_eval_kwargs, make_sparse_env
from sb3_vsmbrl.envs.termination import get_termination_fn

PACKAGE_IDS = sorted(env_id for env_id, spec in gym.registry.items() if str(spec.entry_point).startswith("sb3_vsmbrl"))


class CountingEnv(gym.Env[np.ndarray, np.ndarray]):
    """Reward t + 1 on the t-th step (from 0); terminates after ``terminate_after`` steps if given."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self, terminate_after: int | None = None) -> None:
        self.terminate_after = terminate_after
        self.t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        self.t += 1
        terminated = self.terminate_after is not None and self.t >= self.terminate_after
        return np.full(1, self.t, np.float32), float(self.t), terminated, False, {}


def run_episode(env: gym.Env, seed: int) -> tuple[list[float], list[float], bool, bool]:
    """Rewards, ``info["dense_reward"]`` per step, and how the episode ended, under seeded random actions."""
    env.reset(seed=seed)
    env.action_space.seed(seed)
    rewards, dense = [], []
    while True:
        _, reward, terminated, truncated, info = env.step(env.action_space.sample())
        rewards.append(float(reward))
        dense.append(info["dense_reward"])
        if terminated or truncated:
            return rewards, dense, terminated, truncated


@pytest.mark.parametrize(
    "terminate_after, limit, terminated",
    [(4, 10, True), (None, 6, False), (5, 5, True)],  # terminated, truncated, both on the same step
)
def test_closed_form(terminate_after: int | None, limit: int, terminated: bool) -> None:
    """Rewards 1, 2, ..., k: "last" pays k on step k only, "cumulative" pays k(k+1)/2, "dense" pays each."""
    k = min(limit, terminate_after or limit)
    for mode, last in (("last", k), ("cumulative", k * (k + 1) / 2)):
        env = SparseReward(gym.wrappers.TimeLimit(CountingEnv(terminate_after), limit), mode=mode)
        rewards, dense, was_terminated, was_truncated = run_episode(env, seed=0)
        assert rewards == [0.0] * (k - 1) + [last]
        assert dense == [float(t) for t in range(1, k + 1)]
        assert was_terminated == terminated
        # A limit that falls on a terminating step truncates with Gymnasium's TimeLimit, not with RL Zoo's (importing
        # rl_zoo3, as the zoo tests do, replaces it in the process); the episode ends on step k either way.
        if not (terminated and limit == k):
            assert was_truncated == (limit == k)
    env = SparseReward(gym.wrappers.TimeLimit(CountingEnv(terminate_after), limit), mode="dense")
    assert run_episode(env, seed=0)[0] == [float(t) for t in range(1, k + 1)]


def test_episode_return_restarts_on_reset() -> None:
    env = SparseReward(gym.wrappers.TimeLimit(CountingEnv(), 3), mode="cumulative")
    first = run_episode(env, seed=0)[0]
    # A reset mid-episode must drop the partial sum as well.
    env.reset()
    env.step(env.action_space.sample())
    assert run_episode(env, seed=0)[0] == first == [0.0, 0.0, 6.0]


@pytest.mark.parametrize("sparse_id", sorted(SPARSE_BASE_IDS))
@pytest.mark.parametrize("max_episode_steps", [None, 7])
def test_registered_ids_against_base_env(sparse_id: str, max_episode_steps: int | None) -> None:
    """Same seed and actions as the base env: same observations and episode ends, the base env's rewards in
    info, and sparse rewards exactly zero except on the last step. Each id is run to its natural end (a
    termination for the pendulum and the hopper, the registered time limit for the reacher) and to a short time
    limit given to gym.make, which truncates the episode on a step that pays (the wrapper sits outside it)."""
    base_id = SPARSE_BASE_IDS[sparse_id]
    kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
    base = gym.make(base_id, **kwargs)
    base.reset(seed=3)
    base.action_space.seed(3)
    base_rewards, base_end = [], (False, False)
    while not any(base_end):
        _, reward, terminated, truncated, _ = base.step(base.action_space.sample())
        base_rewards.append(float(reward))
        base_end = (terminated, truncated)
    if max_episode_steps is None:
        # The two natural ends: only the reacher never terminates.
        assert base_end == ((False, True) if base_id == "Reacher-v5" else (True, False))
    for mode in ("last", "cumulative", "dense"):
        for env in (gym.make(sparse_id, mode=mode, **kwargs), make_sparse_env(base_id, mode, **kwargs)):
            rewards, dense, terminated, truncated = run_episode(env, seed=3)
            assert (terminated, truncated) == base_end
            np.testing.assert_array_equal(dense, base_rewards)
            if mode == "dense":
                np.testing.assert_array_equal(rewards, base_rewards)
                continue
            assert all(r == 0.0 for r in rewards[:-1])
            assert rewards[-1] == pytest.approx(base_rewards[-1] if mode == "last" else sum(base_rewards), rel=1e-12)
            assert rewards[-1] != 0.0


@pytest.mark.parametrize("env_id", PACKAGE_IDS)
def test_env_checker(env_id: str, make_env) -> None:
    env = make_env(env_id)
    with warnings.catch_warnings():
        # The point is to check the wrapped env; the checker only warns that it is not the raw one, and that the
        # MuJoCo envs' observation bounds are infinite (as Gymnasium defines them).
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version.*")
        warnings.filterwarnings("ignore", message=".*Box observation space m.* value is .*infinity.*")
        check_env(env, skip_render_check=True)
    env.close()


def test_sparse_ids_are_registered_with_the_base_env_settings() -> None:
    assert set(SPARSE_BASE_IDS) <= set(PACKAGE_IDS)
    for sparse_id, base_id in SPARSE_BASE_IDS.items():
        env, base = gym.make(sparse_id), gym.make(base_id)
        assert env.spec is not None and base.spec is not None
        assert env.spec.id == sparse_id
        assert env.spec.max_episode_steps == base.spec.max_episode_steps
        assert env.observation_space == base.observation_space and env.action_space == base.action_space
        assert base_env_id(sparse_id) == base_id
        # Imagined rollouts of the sparse env end exactly when the base env's do.
        assert get_termination_fn(sparse_id) is get_termination_fn(base_id)


@pytest.mark.parametrize("sparse_id", sorted(SPARSE_BASE_IDS))
def test_sparse_reward_is_the_outermost_wrapper(sparse_id: str) -> None:
    """gym.make puts SparseReward outside every time limit it applies, the registered one or max_episode_steps=,
    and the spec it reports rebuilds the same stack with the same mode."""
    base_limit = gym.spec(SPARSE_BASE_IDS[sparse_id]).max_episode_steps
    for kwargs, limit in (({}, base_limit), ({"max_episode_steps": 5}, 5), ({"mode": "dense"}, base_limit)):
        env = gym.make(sparse_id, **kwargs)
        assert isinstance(env, SparseReward) and isinstance(env.env, gym.wrappers.TimeLimit)
        assert env.env.spec is not None and env.env.spec.max_episode_steps == limit
        assert env.mode == kwargs.get("mode", "last")
        rebuilt = gym.make(env.spec)
        assert isinstance(rebuilt, SparseReward) and rebuilt.mode == env.mode
        assert rebuilt.get_wrapper_attr("_max_episode_steps") == limit
    with pytest.raises(ValueError, match="mode='sum' is unknown"):
        make_sparse_env(SPARSE_BASE_IDS[sparse_id], mode="sum")


def test_a_truncated_sparse_hopper_pays_its_last_step() -> None:
    """The case the wrapper used to miss: a time limit given to gym.make of the sparse id. Zero torques keep the
    hopper up for 5 steps, so the episode is truncated, and its 5th step pays that step's dense reward."""
    env = gym.make("SparseHopper-v5", max_episode_steps=5)
    env.reset(seed=0)
    steps = [env.step(np.zeros(3, dtype=np.float32)) for _ in range(5)]
    assert [(s[2], s[3]) for s in steps] == [(False, False)] * 4 + [(False, True)]
    assert [s[1] for s in steps[:4]] == [0.0] * 4
    assert steps[-1][1] == steps[-1][4]["dense_reward"] > 0.0


def test_dense_eval_helpers() -> None:
    assert dense_eval_kwargs("SparseHopper-v5") == {"mode": "dense"}
    assert dense_eval_kwargs("Hopper-v5") == {}
    assert base_env_id("Hopper-v5") == "Hopper-v5"
    env = gym.make("SparseReacher-v5", **dense_eval_kwargs("SparseReacher-v5"))
    assert env.get_wrapper_attr("mode") == "dense"


def test_bad_mode() -> None:
    with pytest.raises(ValueError, match="mode='sum' is unknown"):
        gym.make("SparseHopper-v5", mode="sum")
