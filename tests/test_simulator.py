"""The exact-simulator on-board model against the real Gymnasium envs it copies."""

import copy
import pickle
import zipfile

import gymnasium as gym
import mujoco
import numpy as np
import pytest
import torch as th
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_vsmbrl.envs  # noqa: F401  registers the sparse ids
from sb3_vsmbrl.dynamics.simulator import SUPPORTED_ENV_IDS, SimulatorModel, register_decoder, registered_env_ids
from sb3_vsmbrl.envs import decoders
from sb3_vsmbrl.planning import shoot
from sb3_vsmbrl.scoring import reward_sum, value_sum

DENSE_IDS = [
    "Hopper-v5",
    "Walker2d-v5",
    "HalfCheetah-v5",
    "Ant-v5",
    "Humanoid-v5",
    "InvertedPendulum-v5",
    "InvertedDoublePendulum-v5",
    "Reacher-v5",
]
SPARSE_IDS = ["SparseInvertedDoublePendulum-v5", "SparseReacher-v5", "SparseHopper-v5"]
# Model outputs are float32, so "the same to 1e-6" is read with a relative part too (Humanoid's obs holds forces
# in the hundreds, where one float32 ulp is already 1e-5).
TOL = dict(rtol=1e-6, atol=1e-6)


def to_unit(env, a):
    """Env-unit actions -> the policy's [-1, 1] (the inverse of SB3's unscale_action), in float64."""
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    return 2.0 * (a - low) / (high - low) - 1.0


def real_rollout(env_id, sim, steps=48, seed=0):
    """Random and fixed actions on the real env; every transition with the exact model state it started from.

    Episodes that end are reset, so the batch mixes reset observations and observations reached by stepping.
    """
    env = gym.make(env_id).unwrapped
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    fixed = [low, high, np.zeros_like(low), 0.5 * low]
    rows = {k: [] for k in ("obs", "state", "action", "next_obs", "reward", "terminated", "after_reset")}
    obs, _ = env.reset(seed=seed)
    after_reset = True
    for t in range(steps):
        a = rng.uniform(low, high) if t % 3 else fixed[(t // 3) % len(fixed)]
        state = sim.state_from_mjdata([env.data])[0]
        next_obs, reward, terminated, _, _ = env.step(a)
        for key, value in zip(rows, (obs, state, a, next_obs, reward, terminated, after_reset), strict=True):
            rows[key].append(value)
        obs, after_reset = next_obs, False
        if terminated:
            obs, _ = env.reset()
            after_reset = True
    out = {k: np.array(v) for k, v in rows.items() if k != "state"}
    out["state"] = th.stack(rows["state"])
    out["unit_action"] = th.as_tensor(to_unit(env, out["action"]))
    return env, out


def test_unknown_env_id_lists_the_supported_ones_and_the_hook():
    with pytest.raises(ValueError) as error:
        SimulatorModel("Pendulum-v1", gym.spaces.Box(-2, 2, (1,)))
    message = str(error.value)
    assert all(env_id in message for env_id in DENSE_IDS + SPARSE_IDS)
    assert "register_decoder" in message and "docs/simulator.md" in message


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="action space"):
        SimulatorModel("Hopper-v5", gym.spaces.Box(-1, 1, (2,)))
    with pytest.raises(ValueError, match="action wrappers"):  # Humanoid's torques are in [-0.4, 0.4]
        SimulatorModel("Humanoid-v5", gym.spaces.Box(-1, 1, (17,)))
    with pytest.raises(ValueError, match="cumulative"):
        SimulatorModel("SparseHopper-v5", gym.spaces.Box(-1, 1, (3,)), sparse_mode="cumulative")
    sim = SimulatorModel("Hopper-v5", gym.spaces.Box(-1, 1, (3,)))
    with pytest.raises(ValueError, match="n_threads"):
        SimulatorModel("Hopper-v5", gym.spaces.Box(-1, 1, (3,)), n_threads=0)
    with pytest.raises(ValueError, match=r"\(M, 11\)"):
        sim.reset(th.zeros(4, 12))


def test_supported_ids():
    assert set(SUPPORTED_ENV_IDS) == set(DENSE_IDS + SPARSE_IDS)


@pytest.mark.parametrize("env_id", DENSE_IDS)
def test_one_step_matches_env_step(env_id):
    sim = SimulatorModel(env_id, gym.make(env_id).action_space)
    _, r = real_rollout(env_id, sim)

    # From the exact MjData state, the model is the env: every row, every number.
    out = sim.step(r["state"], r["unit_action"])
    np.testing.assert_allclose(out.obs.numpy(), r["next_obs"], **TOL)
    np.testing.assert_allclose(out.reward.numpy(), r["reward"], **TOL)
    assert np.array_equal(out.terminated.numpy(), r["terminated"])
    assert out.state.dtype == th.float64 and out.obs.dtype == th.float32 and out.obs.shape == r["next_obs"].shape

    # From the observation alone (what predict has), one batched step over all rows.
    state = sim.reset(th.as_tensor(r["obs"]))
    out = sim.step(state, r["unit_action"])
    lossy = sim.decoder.lossy(r["obs"]) if sim.decoder.lossy else np.zeros(len(r["obs"]), dtype=bool)
    assert sim.diagnostics()[sim.decoder.lossy_name] == lossy.sum()
    obs_ok = np.isclose(out.obs.numpy(), r["next_obs"], **TOL).all(axis=1)
    reward_ok = np.isclose(out.reward.numpy(), r["reward"], **TOL)
    if env_id in ("Ant-v5", "Humanoid-v5"):
        # What no observation carries (docs/simulator.md): the body position Ant/Humanoid read before stepping
        # (the previous step's last RK4 stage) and Humanoid's PGS warm start. Right after a reset the env holds
        # exactly what the decoder rebuilds, so those rows are exact; the others are close.
        after_reset = r["after_reset"]
        assert reward_ok[after_reset].all() and obs_ok[after_reset].all()
        assert np.abs(out.reward.numpy() - r["reward"]).max() < 0.1
        np.testing.assert_allclose(out.obs.numpy(), r["next_obs"], rtol=1e-4, atol=1e-4)
        if env_id == "Ant-v5":
            assert obs_ok.all()
    else:
        # Every inexact row is one the model flagged (clipped velocity, ambiguous angle).
        assert not (~obs_ok & ~lossy).any() and not (~reward_ok & ~lossy).any()
    assert np.array_equal(out.terminated.numpy()[~lossy], r["terminated"][~lossy])
    if env_id in ("Walker2d-v5", "Reacher-v5"):
        assert lossy.any()  # random actions reach |qvel| > 10 (Walker2d) and an elbow past its limit (Reacher)


@pytest.mark.parametrize("env_id", ["Ant-v5", "Humanoid-v5"])
def test_first_step_reward_offset_is_the_same_for_every_action(env_id):
    """The one inexact number of a decoded Ant/Humanoid state is the stale 'position before' of the forward
    velocity: it depends on the observation only, so every candidate gets the same offset and the ranking holds;
    and from the model's own state on, the carried fields make the following steps exact."""
    env = gym.make(env_id).unwrapped
    sim = SimulatorModel(env_id, env.action_space)
    env.reset(seed=1)
    for _ in range(8):
        obs, *_ = env.step(env.action_space.sample())
    saved = copy.copy(env.data)
    rng = np.random.default_rng(2)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    actions, second = rng.uniform(low, high, size=(6, low.size)), rng.uniform(low, high, size=(6, low.size))
    real = []
    for a, b in zip(actions, second, strict=True):
        mujoco.mj_copyData(env.data, env.model, saved)
        real.append((env.step(a)[1], *env.step(b)[:2]))
    real_first, real_obs2, real_second = (np.array(x) for x in zip(*real, strict=True))
    out = sim.step(sim.reset(th.as_tensor(np.repeat(obs[None], 6, axis=0))), th.as_tensor(to_unit(env, actions)))
    offset = out.reward.numpy() - real_first
    np.testing.assert_allclose(offset, offset[0], atol=1e-5)
    sim.step(out.state.flip(0), th.as_tensor(to_unit(env, actions)))  # scramble the MjData pool: Z alone must do
    out2 = sim.step(out.state, th.as_tensor(to_unit(env, second)))
    # Humanoid's warm start still differs (PGS), so its second step is close rather than exact.
    tol = TOL if env_id == "Ant-v5" else dict(rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(out2.reward.numpy(), real_second, **tol)
    np.testing.assert_allclose(out2.obs.numpy(), real_obs2, **tol)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5", "Humanoid-v5"])
def test_left_out_coordinates_do_not_matter(env_id):
    """Shift real states far in x (and y), past the floor's drawn size: same observation, reward and termination,
    and the next state moves by the same shift. This is why the decoder may set them to 0."""
    sim = SimulatorModel(env_id, gym.make(env_id).action_space)
    _, r = real_rollout(env_id, sim, steps=24, seed=3)
    free = env_id in ("Ant-v5", "Humanoid-v5")
    shift = np.array([57.25, -43.5]) if free else np.array([57.25])
    shifted = r["state"].clone()
    shifted[:, : shift.size] += th.as_tensor(shift)
    for _, columns, shape in sim._fields:  # world positions of the bodies (body 0, the world, stays put)
        field = shifted[:, columns].reshape(-1, *shape)
        field[:, 1:, :2] += th.as_tensor(shift)
        shifted[:, columns] = field.reshape(len(shifted), -1)
    a, b = sim.step(r["state"], r["unit_action"]), sim.step(shifted, r["unit_action"])
    np.testing.assert_allclose(b.obs.numpy(), a.obs.numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(b.reward.numpy(), a.reward.numpy(), rtol=1e-6, atol=1e-6)
    assert th.equal(a.terminated, b.terminated)
    np.testing.assert_allclose(
        (b.state - a.state)[:, : shift.size].numpy(), np.broadcast_to(shift, (len(a.state), shift.size))
    )


def test_clipped_velocity_is_detected_and_counted():
    env = gym.make("Hopper-v5").unwrapped
    sim = SimulatorModel("Hopper-v5", env.action_space)
    env.reset(seed=0)
    qvel = env.data.qvel.copy()
    qvel[3] = 14.0  # thigh spinning faster than the observation can say
    env.set_state(env.data.qpos.copy(), qvel)
    obs = env.unwrapped._get_obs()
    assert obs[5 + 3] == 10.0
    state = sim.reset(th.as_tensor(np.stack([obs, obs])))
    assert sim.diagnostics()["clipped_obs"] == 2 and sim.diagnostics()["decoded_obs"] == 2
    assert state[0, 6 + 3].item() == 10.0  # the decoded velocity is the clipped one


def test_reacher_elbow_past_its_limit_is_flagged():
    env = gym.make("Reacher-v5").unwrapped
    sim = SimulatorModel("Reacher-v5", env.action_space)
    env.reset(seed=0)
    assert tuple(env.model.jnt_range[1]) == (-3.0, 3.0)
    qpos = env.data.qpos.copy()
    for elbow, flagged in ((1.0, 0), (3.05, 1), (-3.2, 2)):
        qpos[1] = elbow
        env.set_state(qpos, env.data.qvel.copy())
        state = sim.reset(th.as_tensor(env._get_obs()[None]))
        assert sim.diagnostics()["ambiguous_angle_obs"] == flagged
    # -3.2 is beyond -pi: the observation cannot tell it from -3.2 + 2*pi, beyond the other limit.
    assert state[0, 1].item() == pytest.approx(-3.2 + 2 * np.pi)


@pytest.mark.parametrize("env_id", SPARSE_IDS)
def test_sparse_ids_pay_the_dense_reward_only_on_the_last_step(env_id):
    # Limits short enough for random actions to reach them, long enough for the two falling envs to fall first.
    limit = {"SparseHopper-v5": 25, "SparseInvertedDoublePendulum-v5": 8, "SparseReacher-v5": 8}[env_id]
    env = gym.make(env_id, max_episode_steps=limit)  # SparseReward(TimeLimit(...)) with mode="last"
    sim = SimulatorModel(env_id, env.action_space)
    dense_sim = SimulatorModel(env_id, env.action_space, sparse_mode="dense")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    low, high = env.action_space.low, env.action_space.high
    states, steps_left, actions, rewards, dense, ended = [], [], [], [], [], []
    for _ in range(100):
        a = rng.uniform(low, high).astype(np.float32)
        left = limit - env.get_wrapper_attr("_elapsed_steps")
        states.append(sim.state_from_mjdata([env.unwrapped.data])[0])
        steps_left.append(sim.state_from_mjdata([env.unwrapped.data], [left])[0])
        _, reward, term, trunc, info = env.step(a)
        actions.append(a)
        rewards.append(reward)
        dense.append(info["dense_reward"])
        ended.append((term, trunc))
        if term or trunc:
            env.reset()
    unit = th.as_tensor(to_unit(env, np.array(actions, dtype=np.float64)))
    terminated, truncated = (np.array(x) for x in zip(*ended, strict=True))
    assert truncated.any() and (terminated.any() or env_id == "SparseReacher-v5")  # both ends (the reacher never falls)
    # Knowing the steps left (an env's state during learn), the model pays exactly what the wrapper paid.
    out = sim.step(th.stack(steps_left), unit)
    assert np.array_equal(out.terminated.numpy(), terminated)
    np.testing.assert_allclose(out.reward.numpy(), rewards, **TOL)
    np.testing.assert_allclose(dense_sim.step(th.stack(steps_left), unit).reward.numpy(), dense, **TOL)
    assert th.equal(out.state[:, -1], th.stack(steps_left)[:, -1] - 1)
    # Not knowing them (a state from an observation), a truncating step is paid 0: nothing tells the step count.
    out = sim.step(th.stack(states), unit)
    np.testing.assert_allclose(out.reward.numpy(), np.where(terminated, dense, 0.0), **TOL)
    np.testing.assert_allclose(dense_sim.step(th.stack(states), unit).reward.numpy(), dense, **TOL)


def inverted_pendulum_obs(angle, angular_velocity):
    return np.array([0.0, angle, 0.0, angular_velocity])


def test_planner_finds_the_only_action_that_keeps_the_pendulum_up():
    """Pole at +-0.15 rad falling outwards at 2.1 rad/s: of five candidate pushes, only the full push towards the
    lean keeps |angle| <= 0.2 through the next step (checked on the real env first), so the answer is known."""
    env = gym.make("InvertedPendulum-v5").unwrapped
    candidates = th.tensor([0.5, 1.0, -1.0, 0.0, -0.5])
    obs = np.stack([inverted_pendulum_obs(0.15, 2.1), inverted_pendulum_obs(-0.15, -2.1)])
    survivors = []
    for o in obs:
        alive = []
        for c in candidates.tolist():
            env.set_state(o[:2], o[2:])
            alive.append(not env.step(np.array([3.0 * c]))[2])
        survivors.append(alive)
    assert survivors == [[False, True, False, False, False], [False, False, True, False, False]]

    def policy(s, noise):
        sampled = candidates.repeat(s.shape[0] // len(candidates)).unsqueeze(1)  # (M, 1)
        return sampled, th.zeros_like(sampled)

    sim = SimulatorModel("InvertedPendulum-v5", env.action_space)
    obs_t = th.as_tensor(obs, dtype=th.float32)
    plan = shoot(obs_t, sim, policy, lambda s, a: th.zeros(s.shape[0]), reward_sum, len(candidates), 0, 0.99, action_dim=1)
    assert plan.best.tolist() == [1, 2] and plan.actions[:, 0].tolist() == [1.0, -1.0]
    # With value summation and a constant critic, surviving the first step is what earns the second term.
    plan = shoot(obs_t, sim, policy, lambda s, a: th.ones(s.shape[0]), value_sum, len(candidates), 1, 0.99, action_dim=1)
    assert plan.best.tolist() == [1, 2]
    assert plan.rollout.terminated[0].tolist() == [[not x for x in alive] for alive in survivors]


def test_rows_are_independent_and_calls_keep_no_state():
    sim = SimulatorModel("Hopper-v5", gym.make("Hopper-v5").action_space)
    _, r = real_rollout("Hopper-v5", sim, steps=12)
    first = sim.step(r["state"], r["unit_action"])
    order = th.randperm(len(r["state"]), generator=th.Generator().manual_seed(0))
    again = sim.step(r["state"][order], r["unit_action"][order])
    assert th.equal(again.obs, first.obs[order]) and th.equal(again.state, first.state[order])
    rebuilt = pickle.loads(pickle.dumps(sim))  # only the constructor arguments travel
    assert th.equal(rebuilt.step(r["state"], r["unit_action"]).state, first.state)
    threaded = SimulatorModel("Hopper-v5", sim.action_space, n_threads=3).step(r["state"], r["unit_action"])
    assert all(th.equal(x, y) for x, y in zip(threaded, first, strict=True))


def test_unstable_physics_comes_back_as_nan_and_is_counted():
    sim = SimulatorModel("InvertedPendulum-v5", gym.make("InvertedPendulum-v5").action_space)
    state = sim.reset(th.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1e300]]))
    out = sim.step(state, th.zeros(2, 1))
    assert th.isfinite(out.obs[0]).all() and th.isnan(out.obs[1]).all() and th.isnan(out.reward[1])
    assert sim.diagnostics()["unstable_steps"] == 1


def test_register_decoder_adds_an_env(monkeypatch):
    monkeypatch.setattr(decoders, "_DECODERS", dict(decoders._DECODERS))  # keep the registry clean for others

    def decode(obs):  # InvertedPendulum under a second name
        return obs[:, :2], obs[:, 2:4]

    register_decoder("MyPendulum-v0", decode, 4, base_env_id="InvertedPendulum-v5")
    assert "MyPendulum-v0" in registered_env_ids()
    sim = SimulatorModel("MyPendulum-v0", gym.make("InvertedPendulum-v5").action_space)
    out = sim.step(sim.reset(th.tensor([[0.0, 0.05, 0.0, 0.0]])), th.zeros(1, 1))
    assert out.reward.item() == 1.0 and not out.terminated.item()
    with pytest.raises(ValueError, match="no field"):
        register_decoder("Broken-v0", decode, 4, pre_step_fields=("not_a_field",))


def test_a_decoder_registered_beside_its_env_is_found(monkeypatch, tmp_path):
    """An env module that registers its decoder when imported needs no import by the user."""
    monkeypatch.setattr(decoders, "_DECODERS", dict(decoders._DECODERS))
    (tmp_path / "my_pendulum_env.py").write_text(
        "from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv\n"
        "from sb3_vsmbrl.dynamics.simulator import register_decoder\n"
        "register_decoder('LazyPendulum-v0', lambda obs: (obs[:, :2], obs[:, 2:4]), 4)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    gym.register("LazyPendulum-v0", entry_point="my_pendulum_env:InvertedPendulumEnv")
    try:
        sim = SimulatorModel("LazyPendulum-v0", gym.make("InvertedPendulum-v5").action_space)
        assert sim.decoder.obs_dim == 4
    finally:
        del gym.registry["LazyPendulum-v0"]


def test_vsmbrl_learns_and_reloads_with_the_simulator(tmp_path, tiny):
    from sb3_vsmbrl import VSMBRL

    # The tiny settings without the ensemble's dynamics_kwargs, planning from step 50 with N = H = 2.
    settings = {**tiny, "dynamics_kwargs": None, "n_trajectories": 2, "horizon": 2, "learning_starts": 50}
    model = VSMBRL("MlpPolicy", "InvertedDoublePendulum-v5", dynamics="simulator", seed=0, **settings)
    assert isinstance(model.dynamics_model, SimulatorModel)
    model.learn(150)
    assert model.num_timesteps == 150 and model.imagined_buffer.size() > 0  # the planner ran and fed D1
    # Training rollouts plan from the env's own state (100 planned steps, 2 candidates each), nothing is decoded.
    diagnostics = model.dynamics_model.diagnostics()
    assert diagnostics["env_states"] == 200 and diagnostics["decoded_obs"] == diagnostics["unmatched_env_states"] == 0
    obs = np.stack([gym.make("InvertedDoublePendulum-v5").reset(seed=s)[0] for s in range(3)])
    before = model.predict(obs, deterministic=True)[0]
    model.save(tmp_path / "model")
    with zipfile.ZipFile(tmp_path / "model.zip") as archive:
        assert not any("dynamics_model" in name for name in archive.namelist())
        data = archive.read("data").decode()
    assert '"dynamics_model"' not in data and '"simulator"' in data and '"InvertedDoublePendulum-v5"' in data
    loaded = VSMBRL.load(tmp_path / "model")
    assert isinstance(loaded.dynamics_model, SimulatorModel)
    assert np.array_equal(before, loaded.predict(obs, deterministic=True)[0])
    # Evaluation plans from observations alone, on an env the model never saw.
    calls = loaded.plan_stats["calls"]
    evaluate_policy(loaded, Monitor(gym.make("InvertedDoublePendulum-v5")), n_eval_episodes=1)
    assert loaded.plan_stats["calls"] > calls
    assert loaded.dynamics_model.diagnostics()["decoded_obs"] > 0 and loaded.dynamics_model.diagnostics()["env_states"] == 0


def test_vsmbrl_reads_the_sparse_mode_from_the_env():
    from stable_baselines3.common.env_util import make_vec_env

    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.envs import SparseReward

    def build(env, **kwargs):
        return VSMBRL("MlpPolicy", env, dynamics="simulator", policy_kwargs=dict(net_arch=[8]), **kwargs)

    sparse_id = "SparseInvertedDoublePendulum-v5"
    assert build(sparse_id).dynamics_model.sparse_mode == "last"
    dense_env = make_vec_env(sparse_id, env_kwargs=dict(mode="dense"))
    assert build(dense_env).dynamics_model.sparse_mode == "dense"
    with pytest.raises(ValueError, match=r"dynamics_kwargs: sparse_mode='last', but the env pays .*mode='dense'"):
        build(dense_env, dynamics_kwargs=dict(sparse_mode="last"))
    with pytest.raises(ValueError, match=r"env: SparseReward\(mode='cumulative'\)"):
        build(make_vec_env(sparse_id, env_kwargs=dict(mode="cumulative")))
    # A dense id wrapped by hand would be planned on dense rewards: refused, naming the sparse id to pass.
    hand_wrapped = make_vec_env("InvertedDoublePendulum-v5", wrapper_class=SparseReward)
    with pytest.raises(ValueError, match="env_id='InvertedDoublePendulum-v5' is a dense id"):
        build(hand_wrapped)
    assert build(hand_wrapped, env_id=sparse_id).dynamics_model.sparse_mode == "last"
    # The planner's rewards follow the detected mode: with mode="dense" a surviving step pays the dense reward.
    model = build(dense_env)
    obs = th.as_tensor(dense_env.reset())
    step = model.dynamics_model.step(model.dynamics_model.reset(obs), th.zeros(1, 1))
    assert not bool(step.terminated[0]) and float(step.reward[0]) > 0


class SubclassedHopper(HopperEnv):
    """A Hopper whose step might be anything: the model steps Gymnasium's own class."""


def _frame_skip_changed_after_construction():
    env = gym.make("Hopper-v5")
    env.unwrapped.frame_skip = 2
    return env


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: gym.wrappers.NormalizeObservation(gym.make("Hopper-v5")), "wrapped in NormalizeObservation"),
        (lambda: gym.wrappers.TransformReward(gym.make("Hopper-v5"), lambda r: 2 * r), "wrapped in TransformReward"),
        (lambda: gym.make("Hopper-v5", frame_skip=1), "built with frame_skip=1, the model with frame_skip=4"),
        (lambda: gym.make("Hopper-v5", healthy_reward=100), "built with healthy_reward=100"),
        (
            lambda: gym.make("Hopper-v5", exclude_current_positions_from_observation=False),
            "exclude_current_positions_from_observation=False",
        ),
        (_frame_skip_changed_after_construction, "the env has frame_skip=2, the model frame_skip=4"),
        (lambda: gym.wrappers.TimeLimit(SubclassedHopper(), 1000), "the env is a SubclassedHopper"),
        (lambda: gym.wrappers.TimeLimit(gym.make("SparseHopper-v5"), 5), "TimeLimit outside SparseReward"),
    ],
)
def test_envs_the_model_does_not_copy_are_refused(make, match):
    from sb3_vsmbrl import VSMBRL

    env_id = "SparseHopper-v5" if "Sparse" in match else "Hopper-v5"
    with pytest.raises(ValueError, match=match):
        VSMBRL("MlpPolicy", make(), dynamics="simulator", env_id=env_id, policy_kwargs=dict(net_arch=[8]))


def test_envs_the_model_copies_are_accepted_and_set_env_is_checked():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecFrameStack, VecMonitor, VecNormalize

    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.envs import SparseReward

    def build(env, **kwargs):
        return VSMBRL("MlpPolicy", env, dynamics="simulator", policy_kwargs=dict(net_arch=[8]), **kwargs)

    # Neutral wrappers and arguments that only change resets or drawing.
    build(gym.wrappers.RecordEpisodeStatistics(gym.make("Hopper-v5", render_mode="rgb_array", reset_noise_scale=0.2)))
    build(VecMonitor(DummyVecEnv([lambda: gym.make("Hopper-v5")] * 2)))
    build(gym.make("SparseHopper-v5", max_episode_steps=5))
    build(make_vec_env("Hopper-v5", wrapper_class=SparseReward), env_id="SparseHopper-v5")
    with pytest.raises(ValueError, match="VecFrameStack"):
        build(VecFrameStack(make_vec_env("Hopper-v5"), 2))
    # A sparse id planned for an env that pays dense rewards.
    with pytest.raises(ValueError, match="the env pays the dense reward, the model sparse_mode='last'"):
        build(gym.make("Hopper-v5"), env_id="SparseHopper-v5")
    model = build("Hopper-v5")
    env = model.env
    with pytest.raises(ValueError, match="VecNormalize"):
        model.set_env(VecNormalize(make_vec_env("Hopper-v5")))
    with pytest.raises(ValueError, match="healthy_reward=3"):
        model.set_env(gym.make("Hopper-v5", healthy_reward=3))
    assert model.env is env
    model.set_env(gym.make("Hopper-v5"))
    assert model.env is not env


def test_cassie_with_an_expert_is_refused(make_env):
    from sb3_vsmbrl import VSMBRL

    env = make_env("CassieWalk-v0", expert=lambda obs: np.zeros(10))
    with pytest.raises(ValueError, match="built with expert=<function"):
        VSMBRL("MlpPolicy", env, dynamics="simulator", policy_kwargs=dict(net_arch=[8]))


def test_the_mjdata_pool_shrinks_after_a_large_batch():
    sim = SimulatorModel("InvertedPendulum-v5", gym.make("InvertedPendulum-v5").action_space)
    obs = th.zeros(300, 4, dtype=th.float64)
    sim.step(sim.reset(obs), th.zeros(300, 1))
    assert len(sim._pool) == 300
    small = sim.reset(obs[:4])
    out = sim.step(small, th.zeros(4, 1))
    assert len(sim._pool) == SimulatorModel.POOL_KEEP and th.isfinite(out.obs).all()
