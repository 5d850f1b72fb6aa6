"""The learned model's open-loop error (sb3_vsmbrl.dynamics.error) and the imagined horizon it sets."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel
from sb3_vsmbrl.dynamics.error import MIN_SEGMENTS, error_horizon, open_loop_error, recent_segments


class Drift(OnboardModel):
    """s' = s + a + bias: with bias 0 the true dynamics of the buffers below."""

    def __init__(self, bias: float = 0.0) -> None:
        self.bias = bias

    def reset(self, obs: th.Tensor) -> th.Tensor:
        return obs.to(th.float32)

    def step(self, state: th.Tensor, actions: th.Tensor, noise: th.Tensor | None = None) -> ModelStep:
        nxt = state + actions + self.bias
        return ModelStep(nxt, nxt, th.zeros(state.shape[0]), th.zeros(state.shape[0], dtype=th.bool))


def walk_buffer(n_steps: int, n_envs: int = 1, episode: int = 1000, size: int = 1000, omu: bool = False) -> ReplayBuffer:
    """A buffer of s' = s + a in 2 dims, episodes of ``episode`` steps starting at 0."""
    box = spaces.Box(-np.inf, np.inf, (2,), np.float32)
    rb = ReplayBuffer(
        size,
        box,
        spaces.Box(-1, 1, (2,), np.float32),
        "cpu",
        n_envs=n_envs,
        optimize_memory_usage=omu,
        handle_timeout_termination=False,
    )
    rng = np.random.default_rng(0)
    obs = np.zeros((n_envs, 2), np.float32)
    for t in range(n_steps):
        a = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
        nxt = obs + a
        done = np.full(n_envs, (t + 1) % episode == 0)
        rb.add(obs, nxt, a, np.zeros(n_envs), done, [{}] * n_envs)
        obs = np.where(done[:, None], 0.0, nxt).astype(np.float32)
    return rb


def test_segments_follow_the_episodes_and_the_newest_rows():
    rb = walk_buffer(20, n_envs=2, episode=5)
    seg = recent_segments(rb, 7, 3)
    assert seg is not None
    assert seg.obs.shape == (14, 2) and seg.actions.shape == (14, 3, 2) and seg.targets.shape == (14, 3, 2)
    # rows 13..19; episodes end at rows 14 and 19: a segment from row 13 reads rows 13 and 14, then a new episode;
    # one from row 17 reads rows 17, 18 and 19 (row 19's next observation is its episode's last)
    valid = seg.valid.reshape(7, 2, 3)[:, 0]  # env 0, (start row, step)
    expected = np.array(
        [[1, 1, 0], [1, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0]],  # rows 13..19
        dtype=bool,
    )
    np.testing.assert_array_equal(valid, expected)
    np.testing.assert_array_equal(seg.valid.reshape(7, 2, 3)[:, 1], expected)  # both envs end together
    # each valid target is the start plus the actions so far: s_k = s_0 + a_0 + ... + a_{k-1}
    walked = seg.obs[:, None] + np.cumsum(seg.actions, axis=1)
    np.testing.assert_allclose(seg.targets[seg.valid], walked[seg.valid], atol=1e-5)
    assert recent_segments(rb, 0, 3) is None


def test_segments_with_optimize_memory_usage_do_not_read_across_an_episode_end():
    rb = walk_buffer(20, episode=5, size=50, omu=True)
    seg = recent_segments(rb, 7, 3)
    assert seg is not None
    # with optimize_memory_usage the last row of an episode has no next observation of its own
    expected = np.array([[1, 0, 0], [0, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0], [0, 0, 0]], dtype=bool)
    np.testing.assert_array_equal(seg.valid, expected)
    walked = seg.obs[:, None] + np.cumsum(seg.actions, axis=1)
    np.testing.assert_allclose(seg.targets[seg.valid], walked[seg.valid], atol=1e-5)


def test_the_error_is_zero_for_the_true_dynamics_and_grows_linearly_with_a_bias():
    rb = walk_buffer(200)
    seg = recent_segments(rb, 100, 4)
    assert seg is not None
    gen = th.Generator().manual_seed(0)
    np.testing.assert_allclose(open_loop_error(Drift(), seg, gen, "cpu"), 0.0, atol=1e-5)
    # a bias c in every dim: after k steps each dim is off by k c, in units of that dim's std
    c = 0.05
    expected = np.arange(1, 5) * c * np.sqrt(np.mean(1 / seg.scale**2))
    np.testing.assert_allclose(open_loop_error(Drift(c), seg, gen, "cpu"), expected, rtol=1e-4)


def test_unmeasured_and_non_finite_steps():
    rb = walk_buffer(200, episode=3)
    seg = recent_segments(rb, 100, 4)
    assert seg is not None
    errors = open_loop_error(Drift(), seg, th.Generator().manual_seed(0), "cpu")
    assert np.isfinite(errors[:3]).all() and np.isnan(errors[3])  # no episode is 4 steps long
    short = recent_segments(rb, MIN_SEGMENTS - 1, 1)
    assert short is not None and np.isnan(open_loop_error(Drift(), short, th.Generator(), "cpu")).all()
    assert (open_loop_error(Drift(float("nan")), seg, th.Generator(), "cpu")[:3] == np.inf).all()


def test_error_horizon():
    errors = np.array([0.01, 0.02, 0.05, 0.08, 0.09, 0.12, 0.2, 0.3])
    assert error_horizon(errors, 0.1, 4, 8) == 5
    assert error_horizon(errors, 1.0, 4, 8) == 8
    assert error_horizon(errors, 0.085, 4, 8) == 4  # already over after 5 steps: stays at the planning horizon
    assert error_horizon(errors[:6], 1.0, 4, 8) == 6  # nothing measured beyond 6 steps
    assert error_horizon(np.array([0.01, 0.02, np.nan, 0.03]), 1.0, 1, 4) == 2  # NaN stops
    assert error_horizon(np.array([0.01, 0.02, np.inf]), 1.0, 1, 3) == 2


def test_measuring_draws_nothing_from_the_global_generator():
    seg = recent_segments(walk_buffer(200), 100, 4)
    assert seg is not None
    before = th.random.get_rng_state()
    open_loop_error(Drift(), seg, th.Generator().manual_seed(0), "cpu")
    assert th.equal(before, th.random.get_rng_state())


@pytest.mark.parametrize("bound, expected", [(1e6, "cap"), (1e-9, "horizon")])
def test_imagined_error_bound_sets_the_training_rollouts_between_horizon_and_imagined_horizon(tiny, tmp_path, bound, expected):
    H = tiny["horizon"]
    agent = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, imagined_horizon=H + 3, imagined_error_bound=bound, **tiny)
    assert agent.rollout_horizon == H  # nothing measured yet
    agent.learn(300)  # fits at 96, 160, 224, 288: the last three measure first
    errors = agent._open_loop_error
    assert errors is not None and errors.shape == (H + 3,) and np.isfinite(errors).all()
    assert agent.rollout_horizon == (H + 3 if expected == "cap" else H)
    diag = agent.training_diagnostics()
    assert diag["rollout_horizon"] == agent.rollout_horizon
    assert diag["open_loop_error_h"] == errors[H - 1] and diag["open_loop_error_max"] == errors[-1]
    agent._collecting = True  # as in a training rollout
    assert agent.plan(th.zeros(1, 3)).rollout.obs.shape[0] == agent.rollout_horizon + 1
    agent._collecting = False
    agent.save(tmp_path / "m")
    loaded = VSMBRL.load(tmp_path / "m")
    assert loaded.rollout_horizon == agent.rollout_horizon  # the measured horizon survives save and load
    assert VSMBRL.load(tmp_path / "m", imagined_error_bound=None).rollout_horizon == H + 3


def test_every_ensemble_run_measures_its_open_loop_error_without_changing_its_training(tiny):
    a = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(250)
    errors = a._open_loop_error
    assert errors is not None and errors.shape == (tiny["horizon"],) and np.isfinite(errors).all()
    assert a.training_diagnostics()["rollout_horizon"] == tiny["horizon"]
    b = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    b._measure_open_loop_error = lambda: None  # type: ignore[method-assign]
    b.learn(250)
    for p, q in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        assert th.equal(p, q)


def test_the_simulator_takes_no_error_bound():
    with pytest.raises(ValueError, match=r"imagined_error_bound=0\.1 is for a learned model"):
        VSMBRL("MlpPolicy", "InvertedPendulum-v5", dynamics="simulator", imagined_horizon=8, imagined_error_bound=0.1)
