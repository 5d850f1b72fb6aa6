"""During ``learn`` the exact simulator plans from the training envs' own MuJoCo states, not decoded observations."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_vsmbrl  # noqa: F401  registers the sparse ids
from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.dynamics.simulator import SimulatorModel

TOL = dict(rtol=1e-6, atol=1e-6)  # model outputs and buffer entries are float32
#: Tiny exact-simulator runs: N = 2 candidates of one step each, an 8-unit network.
SIMULATOR = dict(dynamics="simulator", n_trajectories=2, horizon=1, policy_kwargs=dict(net_arch=[8]), seed=0)


class RecordingVSMBRL(VSMBRL):
    """Keeps, for every training plan, the executed candidate's first imagined transition and the replay buffer
    row where SAC stores the real one."""

    def plan(self, obs, deterministic=False):
        plan = super().plan(obs, deterministic)
        if self._collecting:
            rows = th.arange(obs.shape[0])
            first = plan.rollout
            self.first_steps.append(
                (
                    self.replay_buffer.pos,
                    obs.cpu().numpy().copy(),
                    first.next_obs[0, rows, plan.best].cpu().numpy(),
                    first.rewards[0, rows, plan.best].cpu().numpy(),
                    bool(plan.fallback.any()),
                )
            )
        return plan


def learn_and_record(env_id, max_episode_steps, steps=240):
    """Two envs (DummyVecEnv, so both auto-reset after terminations and truncations), tiny nets, N=2, H=1."""
    env = make_vec_env(env_id, n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=max_episode_steps))
    model = RecordingVSMBRL("MlpPolicy", env, learning_starts=40, batch_size=16, **SIMULATOR)
    model.first_steps = []
    model.learn(steps)
    positions, obs, imagined, imagined_reward, fallback = zip(*model.first_steps, strict=True)
    positions = np.array(positions)
    buffer = model.replay_buffer
    return model, dict(
        obs=np.stack(obs),  # (P, 2, S) observations planned for
        imagined=np.stack(imagined),  # (P, 2, S) first imagined next obs of the executed candidate
        imagined_reward=np.stack(imagined_reward),  # (P, 2)
        fallback=np.array(fallback),
        real=buffer.next_observations[positions],  # (P, 2, S) the real next obs (terminal obs at episode ends)
        real_reward=buffer.rewards[positions],  # (P, 2)
        actions=buffer.actions[positions],  # (P, 2, A) the executed actions, in [-1, 1]
        dones=buffer.dones[positions],
        timeouts=buffer.timeouts[positions],
    )


@pytest.mark.parametrize("env_id, max_episode_steps", [("Walker2d-v5", 30), ("SparseReacher-v5", 9)])
def test_the_executed_candidates_first_step_is_the_real_step(env_id, max_episode_steps):
    """Walker2d's observation clips joint velocities, so most of its states cannot be decoded exactly; planned from
    the env's own MjData, the first imagined transition of the executed candidate is the real one to float32
    rounding, right after auto-resets too (episode ends by termination and by the short time limit). For the sparse
    reacher, the imagined reward of a step the time limit truncates is the dense reward the wrapper pays."""
    model, r = learn_and_record(env_id, max_episode_steps)
    rows = r["obs"].shape[0] * 2
    assert rows >= 180 and not r["fallback"].any()
    diagnostics = model.dynamics_model.diagnostics()
    assert diagnostics["env_states"] == 2 * rows  # every planned row, times N = 2 candidates
    assert diagnostics["decoded_obs"] == diagnostics["unmatched_env_states"] == 0
    # Both kinds of episode end happened while planning, so plans right after auto-resets are in the comparison.
    assert r["timeouts"].any() and (r["dones"].astype(bool) & ~r["timeouts"].astype(bool)).any() == (env_id == "Walker2d-v5")
    np.testing.assert_allclose(r["imagined"], r["real"], **TOL)
    np.testing.assert_allclose(r["imagined_reward"], r["real_reward"], **TOL)
    sim = SimulatorModel(env_id, model.action_space)
    obs, actions = r["obs"].reshape(rows, -1), r["actions"].reshape(rows, -1)
    if env_id == "Walker2d-v5":
        # The states the test is about: velocities beyond the clip, where decoding the observation goes wrong.
        lossy = sim.decoder.lossy(obs)
        assert lossy.sum() >= 20
        decoded = sim.step(sim.reset(th.as_tensor(obs[lossy])), th.as_tensor(actions[lossy])).obs.numpy()
        error = np.abs(decoded - r["real"].reshape(rows, -1)[lossy]).max(axis=1)
        assert np.median(error) > 1e-3
    else:
        paid = r["real_reward"] != 0
        assert paid.sum() >= 10 and np.array_equal(paid, r["timeouts"].astype(bool))  # paid on the truncating step only
        # Decoded observations know no step count: those steps would be imagined at 0.
        decoded = sim.step(sim.reset(th.as_tensor(obs)), th.as_tensor(actions)).reward.numpy()
        assert (decoded == 0).all()


def test_an_offer_is_used_only_for_its_own_observations():
    venv = make_vec_env("Hopper-v5", n_envs=2, seed=0)
    obs = venv.reset()
    sim = SimulatorModel("Hopper-v5", venv.action_space)
    truth = sim.env_states(venv)
    sim.plan_next_from_env(venv, obs)
    assert th.equal(sim.reset(th.as_tensor(obs).repeat_interleave(3, dim=0)), truth.repeat_interleave(3, dim=0))
    # Consumed by that reset: the next one decodes.
    sim.reset(th.as_tensor(obs))
    sim.plan_next_from_env(venv, obs)
    sim.reset(th.as_tensor(obs[::-1].copy()))  # other observations: decoded, counted as unmatched
    assert sim.diagnostics() == dict(
        env_states=6.0, unmatched_env_states=2.0, decoded_obs=4.0, clipped_obs=0.0, unstable_steps=0.0
    )


def test_the_env_state_is_the_one_of_the_returned_observation_after_auto_resets():
    """What the pairing rests on: after every VecEnv step, each env's MjData is the state of the observation the
    step returned, the reset observation when the episode ended (2-step episodes: a reset every other step)."""
    venv = make_vec_env("Hopper-v5", n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=2))
    assert isinstance(venv, DummyVecEnv)
    obs = venv.reset()
    ends = 0
    for _ in range(5):
        for i, data in enumerate(venv.get_attr("data")):
            env = venv.envs[i].unwrapped
            assert env.data is data
            np.testing.assert_array_equal(env._get_obs(), obs[i])
        obs, _, dones, infos = venv.step(np.zeros((2, 3), dtype=np.float32))
        ends += int(dones.sum())
        assert all(("terminal_observation" in info) == done for info, done in zip(infos, dones, strict=True))
    assert ends == 4


def test_subprocess_envs_give_the_same_states_and_learn():
    """A SubprocVecEnv's states travel through get_attr and are those of the same envs in this process."""
    kwargs = dict(n_envs=2, seed=0, env_kwargs=dict(max_episode_steps=3))
    local = make_vec_env("Walker2d-v5", **kwargs)
    remote = make_vec_env("Walker2d-v5", vec_env_cls=SubprocVecEnv, **kwargs)
    try:
        sim = SimulatorModel("Walker2d-v5", local.action_space)
        actions = np.random.default_rng(0).uniform(-1, 1, size=(4, 2, 6)).astype(np.float32)
        np.testing.assert_array_equal(local.reset(), remote.reset())
        for a in actions:  # through an auto-reset (3-step episodes)
            assert th.equal(sim.env_states(local), sim.env_states(remote))
            local.step(a)
            remote.step(a)
        model = VSMBRL("MlpPolicy", remote, learning_starts=10, batch_size=8, **SIMULATOR)
        model.learn(30)
        diagnostics = model.dynamics_model.diagnostics()
        assert diagnostics["env_states"] == 2 * 20 and diagnostics["decoded_obs"] == diagnostics["unmatched_env_states"] == 0
        with pytest.raises(ValueError, match="frame_skip=2"):
            VSMBRL(
                "MlpPolicy",
                make_vec_env("Walker2d-v5", n_envs=2, vec_env_cls=SubprocVecEnv, env_kwargs=dict(frame_skip=2)),
                dynamics="simulator",
            )
    finally:
        local.close()
        remote.close()


def test_cassie_plans_from_its_own_state():
    """Cassie's single solver iteration makes the warm start matter; from the env's state the step is the real one."""
    from sb3_vsmbrl.envs.cassie import CassieModelNotFoundError

    try:
        venv = make_vec_env("CassieWalk-v0", n_envs=1, seed=0)
    except CassieModelNotFoundError:
        pytest.skip("the Menagerie Cassie model is not available")
    sim = SimulatorModel("CassieWalk-v0", venv.action_space)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, size=(1, 10)).astype(np.float32)
        sim.plan_next_from_env(venv, obs)
        imagined = sim.step(sim.reset(th.as_tensor(obs)), th.as_tensor(a))
        obs, reward, dones, infos = venv.step(a)
        real = infos[0]["terminal_observation"][None] if dones[0] else obs
        np.testing.assert_allclose(imagined.obs.numpy(), real, **TOL)
        np.testing.assert_allclose(imagined.reward.numpy(), reward, **TOL)
    assert sim.diagnostics()["env_states"] == 20 and sim.diagnostics()["decoded_obs"] == 0
