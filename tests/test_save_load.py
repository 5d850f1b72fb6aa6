import zipfile

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env

from sb3_vsmbrl import VSMBRL


def test_save_load_restores_the_model_exactly(tiny, tmp_path):
    model = VSMBRL("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny).learn(200)
    obs = np.stack([model.observation_space.sample() * 0.1 for _ in range(5)])
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model")
    names = zipfile.ZipFile(tmp_path / "model.zip").namelist()
    assert "dynamics_model.ensemble.pth" in names and "dynamics_model.optimizer.pth" in names
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        data = archive.read("data").decode()
    assert '"imagined_buffer"' not in data and '"dynamics_model"' not in data

    loaded = VSMBRL.load(tmp_path / "model")  # no env and no other import needed
    assert loaded.dynamics_model.ready() and loaded.imagined_buffer.size() == 0
    for a, b in zip(
        model.dynamics_model.ensemble.state_dict().values(), loaded.dynamics_model.ensemble.state_dict().values(), strict=True
    ):
        assert th.equal(a, b)
    assert np.array_equal(before, loaded.predict(obs, deterministic=True)[0])
    assert loaded.n_trajectories == model.n_trajectories and loaded.env_id == "InvertedPendulum-v5"
    # And it keeps learning where it stopped.
    loaded.set_env(make_vec_env("InvertedPendulum-v5", n_envs=1, seed=1))
    loaded.learn(100, reset_num_timesteps=False)
    assert loaded.num_timesteps == 300


def test_same_seed_same_actions(tiny):
    def run():
        model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=7, **tiny).learn(200)
        obs = np.array([[0.1, 0.9, -0.4], [1.0, 0.0, 2.0]], dtype=np.float32)
        return (
            model.predict(obs, deterministic=True)[0],
            model.predict(obs, deterministic=False)[0],
            model.replay_buffer.actions[:200],
        )

    first, second = run(), run()
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a, b)


def test_load_can_switch_the_onboard_model_or_planning_off(tiny, tmp_path):
    """``load`` with ``dynamics`` or ``planning`` changed: the policy and critics come back exactly, the saved model's
    settings and weights are left behind, and a new learned model is fitted by ``learn``."""
    env_id = "InvertedPendulum-v5"
    model = VSMBRL("MlpPolicy", env_id, seed=0, **tiny).learn(150)
    model.save(tmp_path / "ensemble")
    obs = np.stack([model.observation_space.sample() * 0.1 for _ in range(3)])
    actor_alone = model.policy.predict(obs, deterministic=True)[0]

    sac_like = VSMBRL.load(tmp_path / "ensemble", planning=False)
    assert sac_like.dynamics_model is None and sac_like.dynamics_kwargs == {}
    assert np.array_equal(sac_like.predict(obs, deterministic=True)[0], actor_alone)  # the actor alone
    sac_like.save(tmp_path / "sac_like")

    exact = VSMBRL.load(tmp_path / "ensemble", dynamics="simulator")
    assert type(exact.dynamics_model).__name__ == "SimulatorModel" and exact.dynamics_kwargs == {}
    for a, b in zip(model.critic.state_dict().values(), exact.critic.state_dict().values(), strict=True):
        assert th.equal(a, b)
    exact.save(tmp_path / "exact")

    for path, overrides in ((tmp_path / "sac_like", dict(planning=True)), (tmp_path / "exact", dict(dynamics="ensemble"))):
        with pytest.warns(UserWarning, match="new, unfitted ensemble"):
            learned = VSMBRL.load(path, env=make_vec_env(env_id, n_envs=1, seed=1), **overrides)
        assert not learned.dynamics_model.ready()
        assert np.array_equal(learned.predict(obs, deterministic=True)[0], actor_alone)  # the policy acts meanwhile
        learned.learn(120, reset_num_timesteps=False)
        assert learned.dynamics_model.ready()
