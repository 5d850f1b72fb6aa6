"""CassieWalk-v0: the env contract of issue 6, its model lookup, and VSMBRL (N = 3, H = 3) on it.

The Menagerie model comes from ``$MENAGERIE_ROOT`` (tests/conftest.py points it at the shared tree when it
exists) or from mujoco-menagerie's cache; without either every test but the missing-model ones is skipped (the
tests never download it). Each env step is 60 MuJoCo steps (about 2 ms), so episodes here are short.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import warnings
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch as th
from gymnasium.utils.env_checker import check_env
from stable_baselines3 import SAC

from sb3_vsmbrl.dynamics.simulator import SimulatorModel, registered_env_ids
from sb3_vsmbrl.envs import cassie
from sb3_vsmbrl.envs.cassie import (
    ACTION_SCALE,
    CONTROL_DT,
    MIN_PELVIS_HEIGHT,
    NOMINAL_POSE,
    OBS_DIM,
    SIM_STEPS_PER_ACTION,
    SIM_TIMESTEP,
    W_ACTION_RATE,
    CassieModelNotFoundError,
    CassieWalkEnv,
    cassie_walk_termination,
    decode_observation,
    find_cassie_model,
)
from sb3_vsmbrl.envs.termination import get_termination_fn

ENV_ID = "CassieWalk-v0"
TERMS = ("reward_speed", "reward_upright", "reward_gait", "reward_action_rate", "reward_torque")


def _model_available() -> bool:
    """A local tree or an already downloaded copy: the tests never download the model."""
    if os.environ.get("MENAGERIE_ROOT"):
        try:
            find_cassie_model()
        except CassieModelNotFoundError:
            return False
        return True
    try:
        import mujoco_menagerie
    except ImportError:
        return False
    return mujoco_menagerie.Cache().is_cached(mujoco_menagerie.get("agility_cassie"))


needs_model = pytest.mark.skipif(not _model_available(), reason="the Menagerie Cassie model is not available")


@pytest.fixture(scope="module")
def env() -> gym.Env:
    if not _model_available():
        pytest.skip("the Menagerie Cassie model is not available")
    env = gym.make(ENV_ID)
    yield env
    env.close()


def rollout(env: gym.Env, seed: int, steps: int, actions: np.ndarray | None = None) -> tuple[list, list, list]:
    obs, _ = env.reset(seed=seed)
    observations, rewards, infos = [obs], [], []
    for t in range(steps):
        action = np.zeros(10, dtype=np.float32) if actions is None else actions[t]
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            assert not (truncated and len(infos) < (env.spec.max_episode_steps or 0))  # only the time limit truncates
            break
    return observations, rewards, infos


# ---------------------------------------------------------------------------------------------- the contract
@needs_model
def test_env_checker(env: gym.Env) -> None:
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space m.* value is .*infinity.*")
        check_env(env.unwrapped, skip_render_check=True)
    assert env.observation_space.shape == (OBS_DIM,) and env.observation_space.dtype == np.float64
    assert env.action_space.shape == (10,) and np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)


@needs_model
def test_exactly_sixty_sim_steps_per_env_step(env: gym.Env, monkeypatch: pytest.MonkeyPatch) -> None:
    assert env.unwrapped.model.opt.timestep == SIM_TIMESTEP == 0.0005
    assert env.unwrapped.dt == pytest.approx(CONTROL_DT) and CONTROL_DT == pytest.approx(0.03)
    env.reset(seed=0)
    calls: list[int] = []
    real_step = mujoco.mj_step

    def counting_step(model: mujoco.MjModel, data: mujoco.MjData, nstep: int = 1) -> None:
        calls.append(nstep)
        real_step(model, data, nstep)

    monkeypatch.setattr(mujoco, "mj_step", counting_step)
    time_before = env.unwrapped.data.time
    for _ in range(3):
        env.step(env.action_space.sample())
    assert sum(calls) == 3 * SIM_STEPS_PER_ACTION == 180
    assert round((env.unwrapped.data.time - time_before) / SIM_TIMESTEP) == 180


@needs_model
def test_pd_targets_are_nominal_plus_scaled_action_and_expert(env: gym.Env) -> None:
    env.reset(seed=0)
    action = np.linspace(-0.5, 0.5, 10).astype(np.float32)
    env.step(action)
    np.testing.assert_allclose(env.unwrapped.data.ctrl, NOMINAL_POSE + ACTION_SCALE * action.astype(np.float64))
    seen: list[np.ndarray] = []

    def expert(obs: np.ndarray) -> np.ndarray:
        seen.append(obs)
        return np.full(10, 0.2)

    with_expert = CassieWalkEnv(expert=expert)
    obs, _ = with_expert.reset(seed=0)
    with_expert.step(action)
    np.testing.assert_array_equal(seen[0], obs)  # the expert sees the observation the agent acted on
    np.testing.assert_allclose(with_expert.data.ctrl, NOMINAL_POSE + ACTION_SCALE * (action + 0.2))
    # Targets never leave the joints' ranges, however large action + expert are.
    with_expert.step(np.ones(10, dtype=np.float32))
    joint_range = with_expert.model.actuator_ctrlrange
    assert np.all(with_expert.data.ctrl <= joint_range[:, 1]) and np.all(with_expert.data.ctrl >= joint_range[:, 0])
    with_expert.close()


@needs_model
def test_expert_from_an_sb3_model(env: gym.Env, tmp_path: Path) -> None:
    """A loaded model, its policy or a saved zip (through sb3_vsmbrl.experts) acts through its deterministic predict."""
    from sb3_vsmbrl.experts import load_expert

    sac = SAC("MlpPolicy", env, policy_kwargs=dict(net_arch=[8]), buffer_size=10, seed=0, device="cpu")
    sac.save(tmp_path / "expert.zip")
    for expert in (sac, sac.policy, load_expert(tmp_path / "expert.zip", "SAC")):
        expert_env = CassieWalkEnv(expert=expert)
        obs, _ = expert_env.reset(seed=0)
        action = np.zeros(10, dtype=np.float32)
        expert_env.step(action)
        expected = np.clip(
            NOMINAL_POSE + ACTION_SCALE * sac.predict(obs, deterministic=True)[0], *expert_env.model.actuator_ctrlrange.T
        )
        np.testing.assert_allclose(expert_env.data.ctrl, expected, rtol=1e-6)
        expert_env.close()
    with pytest.raises(ValueError, match="neither VSMBRL nor"):
        load_expert(tmp_path / "expert.zip", "NoSuchAlgo")
    # The env loads nothing itself: a path is refused, naming the loader.
    with pytest.raises(ValueError, match=r"sb3_vsmbrl\.experts\.load_expert"):
        CassieWalkEnv(expert=tmp_path / "expert.zip")


@needs_model
def test_seeded_resets_are_reproducible(env: gym.Env) -> None:
    actions = np.random.default_rng(0).uniform(-0.3, 0.3, (8, 10)).astype(np.float32)
    observations, rewards, infos = rollout(env, seed=5, steps=8, actions=actions)
    again = rollout(env, seed=5, steps=8, actions=actions)
    np.testing.assert_array_equal(np.array(observations), np.array(again[0]))
    assert rewards == again[1] and infos == again[2]
    other, _ = env.reset(seed=6)
    assert not np.array_equal(other, observations[0])  # another seed: another command and velocity noise
    low, high = cassie.COMMAND_RANGE
    assert low <= observations[0][cassie.OBS_COMMAND] <= high


@needs_model
def test_nominal_pose_with_zero_action_stands_for_one_second(env: gym.Env) -> None:
    steps = math.ceil(1.0 / CONTROL_DT)  # 34 steps = 1.02 s
    observations, _, infos = rollout(env, seed=0, steps=steps)
    assert len(infos) == steps  # neither terminated nor truncated
    heights = np.array([obs[0] for obs in observations])
    assert heights.min() > 0.9 > MIN_PELVIS_HEIGHT  # it does not even crouch: settled stance ~0.96 m
    assert np.ptp(heights) < 0.02
    tilt = np.array([2.0 * np.arcsin(min(1.0, float(np.hypot(obs[2], obs[3])))) for obs in observations])  # rad
    assert tilt.max() < 0.05


@needs_model
def test_the_registered_time_limit_truncates_a_standing_episode(env: gym.Env) -> None:
    assert env.spec is not None and env.spec.max_episode_steps == cassie.MAX_EPISODE_STEPS == 300
    assert cassie.MAX_EPISODE_STEPS * CONTROL_DT == pytest.approx(cassie.TIME_LIMIT)
    observations, _, _ = rollout(env, seed=1, steps=400)
    assert len(observations) == 301 and min(obs[0] for obs in observations) > 0.9  # stood all 9 s, then truncated


@needs_model
def test_reward_terms_are_finite_documented_and_sum_to_the_reward(env: gym.Env) -> None:
    actions = np.random.default_rng(1).uniform(-1, 1, (40, 10)).astype(np.float32)
    _, rewards, infos = rollout(env, seed=2, steps=40, actions=actions)
    for reward, info in zip(rewards, infos, strict=True):
        assert set(TERMS) <= set(info)
        values = np.array([info[k] for k in TERMS])
        assert np.isfinite(values).all() and np.isfinite(reward)
        assert reward == pytest.approx(values.sum(), abs=1e-12)
        assert 0 <= info["reward_speed"] <= cassie.W_SPEED and 0 <= info["reward_upright"] <= cassie.W_UPRIGHT
        assert 0 <= info["reward_gait"] <= cassie.W_GAIT
        assert info["reward_action_rate"] <= 0 and info["reward_torque"] <= 0
    for term in TERMS:  # each one is spelled out in the module docstring (and docs/cassie.md)
        assert f"``{term.removeprefix('reward_')}" in (cassie.__doc__ or "")


@needs_model
def test_action_rate_and_speed_terms_in_closed_form(env: gym.Env) -> None:
    obs, _ = env.reset(seed=0)
    action = np.full(10, 0.5, dtype=np.float32)
    x_before = env.unwrapped.data.qpos[0]
    _, _, _, _, info = env.step(action)
    assert info["reward_action_rate"] == pytest.approx(-W_ACTION_RATE * 0.25)  # previous action was 0
    _, _, _, _, info = env.step(action)
    assert info["reward_action_rate"] == 0.0
    # speed: exp(-((vx - command)^2 + vy^2) / sigma^2) with velocities over the 30 ms step
    vx, vy, command = info["x_velocity"], info["y_velocity"], info["command"]
    assert command == obs[cassie.OBS_COMMAND]
    expected = cassie.W_SPEED * math.exp(-((vx - command) ** 2 + vy**2) / cassie.SPEED_SIGMA**2)
    assert info["reward_speed"] == pytest.approx(expected)
    assert env.unwrapped.data.qpos[0] != x_before


@needs_model
def test_clock_advances_one_step_of_the_gait_period(env: gym.Env) -> None:
    obs, info = env.reset(seed=0)
    assert info["phase"] == 0.0 and obs[cassie.OBS_CLOCK].tolist() == [0.0, 1.0]
    for t in range(1, 4):
        obs, _, _, _, info = env.step(np.zeros(10, dtype=np.float32))
        angle = 2 * math.pi * t * CONTROL_DT / cassie.GAIT_PERIOD
        np.testing.assert_allclose(obs[cassie.OBS_CLOCK], [math.sin(angle), math.cos(angle)], atol=1e-12)


@needs_model
def test_falling_terminates_and_the_termination_fn_agrees(env: gym.Env) -> None:
    actions = -np.ones((60, 10), dtype=np.float32)  # bending everything drops the pelvis within ~0.3 s
    observations, _, infos = rollout(env, seed=0, steps=60, actions=actions)
    assert len(infos) < 60 and infos[-1]["pelvis_height"] < MIN_PELVIS_HEIGHT
    obs = th.as_tensor(np.array(observations[:-1]))
    next_obs = th.as_tensor(np.array(observations[1:]))
    done = cassie_walk_termination(obs, th.as_tensor(actions[: len(infos)]), next_obs)
    assert done.tolist() == [False] * (len(infos) - 1) + [True]
    assert get_termination_fn(ENV_ID) is cassie_walk_termination


@needs_model
def test_rgb_array_rendering(tmp_path: Path) -> None:
    """Rendering needs an OpenGL context, which MuJoCo picks at import: try it in a subprocess (EGL by default)."""
    script = (
        "import gymnasium as gym, numpy as np, sb3_vsmbrl\n"
        "env = gym.make('CassieWalk-v0', render_mode='rgb_array', width=64, height=48)\n"
        "env.reset(seed=0)\n"
        "frame = env.render()\n"
        "assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0, frame.shape\n"
        "print('rendered')\n"
    )
    environ = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", script], env=environ, capture_output=True, text=True, timeout=120)
    output = proc.stdout + proc.stderr
    if proc.returncode != 0 and any(word in output for word in ("GL", "gl", "display", "Display")):
        pytest.skip(f"no OpenGL context here: {output.strip().splitlines()[-1]}")
    assert proc.returncode == 0 and "rendered" in proc.stdout, output[-3000:]


# --------------------------------------------------------------------------------------------- missing model
def test_missing_model_under_menagerie_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MENAGERIE_ROOT", str(tmp_path))
    with pytest.raises(CassieModelNotFoundError, match="MENAGERIE_ROOT") as error:
        gym.make(ENV_ID)
    message = str(error.value)
    assert str(tmp_path / "agility_cassie" / "scene.xml") in message
    assert "pip install mujoco-menagerie" in message and "mujoco-menagerie prefetch agility_cassie" in message
    assert isinstance(error.value, FileNotFoundError)


def test_missing_model_offline_download_fails_fast(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("mujoco_menagerie")
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    monkeypatch.setenv("MENAGERIE_CACHE_DIR", str(tmp_path / "cache"))
    # The package fetches archives with urllib from MENAGERIE_BASE_URL: an empty local folder answers "not found"
    # at once, and sockets are closed off so that no path through the package can wait on a network.
    monkeypatch.setenv("MENAGERIE_BASE_URL", (tmp_path / "nowhere").as_uri())

    def no_network(*args: object, **kwargs: object) -> None:
        raise OSError("network access is disabled in this test")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(socket, "create_connection", no_network)
    with pytest.raises(CassieModelNotFoundError, match="mujoco-menagerie could not provide it") as error:
        find_cassie_model()
    assert "MENAGERIE_ROOT" in str(error.value) and "not found" in str(error.value)


def test_missing_model_without_the_package(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("MENAGERIE_ROOT", raising=False)
    monkeypatch.setitem(sys.modules, "mujoco_menagerie", None)  # import mujoco_menagerie raises ImportError
    with pytest.raises(CassieModelNotFoundError, match="mujoco-menagerie is not installed") as error:
        find_cassie_model()
    assert "pip install mujoco-menagerie" in str(error.value)


@needs_model
def test_menagerie_root_is_what_the_package_resolves_too() -> None:
    mujoco_menagerie = pytest.importorskip("mujoco_menagerie")
    package_path = Path(mujoco_menagerie.get("agility_cassie").xml("scene"))
    assert package_path.resolve() == find_cassie_model().resolve()
    assert Path(os.environ["MENAGERIE_ROOT"]).resolve() in package_path.resolve().parents


# ------------------------------------------------------------------------------ the exact-simulator model
@needs_model
def test_observation_rebuilds_the_state(env: gym.Env) -> None:
    observations, _, _ = rollout(env, seed=3, steps=5, actions=np.full((5, 10), 0.3, dtype=np.float32))
    data = env.unwrapped.data
    qpos, qvel = decode_observation(np.array(observations[-1])[None])
    assert qpos[0, 0] == qpos[0, 1] == 0.0 and data.qpos[0] != 0.0  # x and y are the only coordinates left out
    np.testing.assert_array_equal(qpos[0, 2 : cassie.PHASE_QPOS], data.qpos[2 : cassie.PHASE_QPOS])
    assert qpos[0, cassie.PHASE_QPOS] == pytest.approx(data.qpos[cassie.PHASE_QPOS], abs=1e-14)
    np.testing.assert_array_equal(qpos[0, cassie.COMMAND_QPOS :], data.qpos[cassie.COMMAND_QPOS :])
    np.testing.assert_array_equal(qvel[0], data.qvel)
    copy = CassieWalkEnv()
    copy.reset(seed=0)
    copy.set_state_from_observation(observations[-1])
    np.testing.assert_allclose(copy._get_obs(), observations[-1], rtol=0, atol=1e-14)
    copy.close()


@needs_model
def test_simulator_model_steps_cassie_like_the_env(env: gym.Env) -> None:
    assert ENV_ID in registered_env_ids()
    model = SimulatorModel(ENV_ID, env.action_space)
    # Multiples of 1/8: the model's [-1, 1] -> action-space mapping ((a + 1) / 2 * 2 - 1) is then exact.
    actions = np.random.default_rng(4).integers(-4, 5, (4, 10)) / 8.0
    obs, _ = env.reset(seed=4)
    for t, action in enumerate(actions):
        from_obs = model.reset(th.as_tensor(obs[None]))
        exact = model.state_from_mjdata([env.unwrapped.data])
        obs, reward, terminated, _, _ = env.step(action.astype(np.float32))
        a = th.as_tensor(action[None])
        step = model.step(exact, a)  # the real MjData, warm start included: bit for bit
        np.testing.assert_array_equal(step.obs[0].numpy(), obs.astype(np.float32))
        assert step.reward[0].item() == np.float32(reward) and bool(step.terminated[0]) == terminated
        imagined = model.step(from_obs, a)
        if t == 0:
            # Right after reset the solver's warm start is 0 in the env too, so the observation is the whole state.
            np.testing.assert_array_equal(imagined.obs[0].numpy(), obs.astype(np.float32))
        else:
            # Later only the solver's warm start differs (Menagerie's iterations=1 makes it visible): typically
            # ~1e-7, more in the fast spring velocities at a touch-down (set_state_from_observation's docstring).
            assert np.median(np.abs(imagined.obs[0].numpy() - obs)) < 1e-5
            assert imagined.reward[0].item() == pytest.approx(reward, abs=1e-2)


# ------------------------------------------------------------------------------------ VSMBRL (N = 3, H = 3)
def _vsmbrl(tiny: dict, dynamics: str, **kwargs: object):
    """The tests' tiny settings with the paper's Cassie planner (N = 3, H = 3) and earlier starts: a step is slow."""
    from sb3_vsmbrl import VSMBRL

    settings = {**tiny, "n_trajectories": 3, "horizon": 3, "learning_starts": 32, "model_learning_starts": 64}
    settings.update(buffer_size=1000, imagined_buffer_size=1000, seed=0, device="cpu", **kwargs)
    return VSMBRL("MlpPolicy", ENV_ID, dynamics=dynamics, **settings)


@needs_model
def test_vsmbrl_learns_on_cassie_with_the_ensemble(tiny: dict) -> None:
    model = _vsmbrl(tiny, "ensemble")
    model.learn(100)
    assert model.num_timesteps == 100 and model._n_updates > 0
    assert model.dynamics_model.ready() and int(model.dynamics_model.ensemble.n_fits) >= 1
    assert model.plan_stats["calls"] > 0 and model.imagined_buffer.size() > 0
    assert th.isfinite(model.imagined_buffer.observations[: model.imagined_buffer.size()]).all()


@needs_model
def test_vsmbrl_learns_on_cassie_with_the_simulator(tiny: dict) -> None:
    model = _vsmbrl(tiny, "simulator", dynamics_kwargs=None)  # the exact simulator takes none of the ensemble's
    model.learn(48)
    assert model._n_updates > 0 and model.plan_stats["calls"] > 0
    diagnostics = model.dynamics_model.diagnostics()
    # Training plans start from the env's own state, not from decoded observations.
    assert diagnostics["env_states"] >= 3 * model.plan_stats["calls"] and diagnostics["decoded_obs"] == 0
    assert diagnostics["unstable_steps"] == 0
