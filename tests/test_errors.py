import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(n_trajectories=0), "n_trajectories"),
        (dict(n_trajectories=2.5), "n_trajectories"),
        (dict(horizon=-1), "horizon"),
        (dict(gamma=1.0), "gamma"),
        (dict(gamma=-0.1), "gamma"),
        (dict(scoring="best"), "scoring"),
        (dict(scoring=lambda rewards: rewards), "scoring"),
        (dict(dynamics="neural-ode"), "dynamics"),
        (dict(q_reduction="max"), "q_reduction"),
        (dict(model_train_freq=0), "model_train_freq"),
        (dict(imagined_buffer_size=0), "imagined_buffer_size"),
        (dict(termination_fn="hopper"), "termination_fn"),
    ],
)
def test_bad_arguments_raise_before_training(kwargs, name):
    with pytest.raises(ValueError, match=name):
        VSMBRL("MlpPolicy", "Pendulum-v1", **kwargs)


def test_bad_spaces():
    with pytest.raises(ValueError, match="Box action space"):
        VSMBRL("MlpPolicy", "CartPole-v1")
    dict_env = gym.wrappers.TransformObservation(
        gym.make("Pendulum-v1"), lambda o: {"x": o}, gym.spaces.Dict({"x": gym.make("Pendulum-v1").observation_space})
    )
    with pytest.raises(ValueError, match="observation space"):
        VSMBRL("MlpPolicy", dict_env)
    # Only flat observations can be planned on: SAC's image and Dict policies are not offered.
    for policy in ("CnnPolicy", "MultiInputPolicy"):
        with pytest.raises(ValueError, match=f"Policy {policy} unknown"):
            VSMBRL(policy, "Pendulum-v1")


class NaNModel(OnboardModel):
    """Returns NaN for every other row, or for all rows."""

    def __init__(self, every=2):
        self.every = every

    def reset(self, obs):
        return obs

    def step(self, state, actions, noise=None):
        bad = (th.arange(state.shape[0]) % self.every) == 0
        nxt = th.where(bad[:, None], th.full_like(state, th.nan), state)
        reward = th.where(bad, th.full_like(nxt[:, 0], th.inf), th.zeros_like(nxt[:, 0]))
        return ModelStep(nxt, nxt, reward, th.zeros_like(bad))


@pytest.mark.parametrize("every", [2, 1])
def test_nan_from_the_model_never_reaches_buffers_or_env(tiny, every):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **{**tiny, "model_learning_starts": 10**9})
    model.dynamics_model = NaNModel(every)
    model.learn(150)
    size = model.imagined_buffer.size()
    for x in (model.imagined_buffer.observations, model.imagined_buffer.next_observations, model.imagined_buffer.rewards):
        assert th.isfinite(x[:size]).all()
    assert np.isfinite(model.replay_buffer.actions[:150]).all()
    assert model.plan_stats["invalid_candidates"] > 0
    if every == 1:  # every candidate invalid: the policy acts, and that is counted
        assert size == 0 and model.plan_stats["fallbacks"] == model.plan_stats["calls"] > 0
    else:
        assert size > 0 and model.plan_stats["fallbacks"] == 0


def test_dynamics_kwargs_of_the_wrong_model_are_named():
    zoo_hint = r"dynamics_kwargs=dict\(\).*-params dynamics:\"'simulator'\" dynamics_kwargs:\"dict\(\)\""
    with pytest.raises(ValueError, match=r"dynamics_kwargs: \['n_members'\].*SimulatorModel.*" + zoo_hint):
        VSMBRL("MlpPolicy", "InvertedPendulum-v5", dynamics="simulator", dynamics_kwargs=dict(n_members=7))
    with pytest.raises(ValueError, match=r"dynamics_kwargs: \['hidden'\].*hidden_size"):
        VSMBRL("MlpPolicy", "InvertedPendulum-v5", dynamics_kwargs=dict(hidden=64))
    with pytest.raises(ValueError, match=r"\['nll_bta'\] are not settings of EnsembleDynamics \(did you mean 'nll_beta'\?\)"):
        VSMBRL("MlpPolicy", "InvertedPendulum-v5", dynamics_kwargs=dict(nll_bta=0.0))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(gamma="0.9"), "gamma"),
        (dict(imagined_buffer_size=1.5), "imagined_buffer_size"),
        (dict(imagined_buffer_size=100, imagined_batch_size=256), "imagined_batch_size"),
        (dict(imagined_buffer_size=100, batch_size=256), "imagined_batch_size"),
        (dict(imagined_warmup=-1), "imagined_warmup"),
        (dict(imagined_updates_until=-5), "imagined_updates_until"),
        (dict(imagined_updates_until=2.5), "imagined_updates_until"),
        (dict(common_noise="yes"), "common_noise"),
        (dict(planning="no"), "planning"),
        (dict(dynamics_kwargs="dict(n_members=5)"), "dynamics_kwargs must be a dict"),
        (dict(env_id=123), "env_id"),
        (dict(consensus_draws=-1), "consensus_draws"),
        (dict(consensus_draws=2.0), "consensus_draws"),
        (dict(critic_margin=-0.5), "critic_margin"),
        (dict(critic_margin=float("nan")), "critic_margin"),
        (dict(critic_margin="1"), "critic_margin"),
        (dict(train_critic_margin=-1.0), "train_critic_margin"),
        (dict(train_critic_margin=True), "train_critic_margin"),
        (dict(eval_n_trajectories=0), "eval_n_trajectories"),
        (dict(eval_n_trajectories=1.5), "eval_n_trajectories"),
        (dict(eval_horizon=-1), "eval_horizon"),
        (dict(eval_horizon="8"), "eval_horizon"),
        (dict(eval_proposal_scale=-0.5), "eval_proposal_scale"),
        (dict(eval_proposal_scale=float("nan")), "eval_proposal_scale"),
        (dict(eval_proposal_scale="0.5"), "eval_proposal_scale"),
        (dict(horizon=4, imagined_horizon=3), "imagined_horizon"),
        (dict(imagined_horizon=6.0), "imagined_horizon"),
        (dict(imagined_horizon=8, imagined_error_bound=0.0), "imagined_error_bound"),
        (dict(imagined_horizon=8, imagined_error_bound=float("inf")), "imagined_error_bound"),
        (dict(imagined_horizon=8, imagined_error_bound="0.1"), "imagined_error_bound"),
        (dict(imagined_error_bound=0.1), "imagined_error_bound=0.1 needs imagined_horizon > horizon"),
        (dict(horizon=4, imagined_horizon=4, imagined_error_bound=0.1), "imagined_error_bound"),
        (dict(dynamics_kwargs=dict(hidden_size=0)), "hidden_size"),
        (dict(dynamics_kwargs=dict(learning_rate=-1e-3)), "learning_rate"),
        (dict(dynamics_kwargs=dict(max_train_samples=0)), "max_train_samples"),
        (dict(dynamics_kwargs=dict(max_holdout=0)), "max_holdout"),
    ],
)
def test_weak_inputs_get_clear_errors(kwargs, name):
    with pytest.raises(ValueError, match=name):
        VSMBRL("MlpPolicy", "Pendulum-v1", **kwargs)


def test_a_scoring_whose_output_depends_on_the_horizon_is_refused():
    with pytest.raises(ValueError, match="scoring"):
        VSMBRL("MlpPolicy", "Pendulum-v1", scoring=lambda r, q, alive, gamma: q[..., :3].sum(-1) if q.shape[-1] > 4 else q)


@pytest.mark.parametrize(
    "overrides, name",
    [
        (dict(n_trajectories=0), "n_trajectories"),
        (dict(horizon=-1), "horizon"),
        (dict(gamma=1.5), "gamma"),
        (dict(imagined_batch_size=10**7), "imagined_batch_size"),
        (dict(consensus_draws=-2), "consensus_draws"),
        (dict(critic_margin=float("inf")), "critic_margin"),
        (dict(train_critic_margin=float("nan")), "train_critic_margin"),
    ],
)
def test_load_checks_what_the_constructor_checks(tiny, tmp_path, overrides, name):
    VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).save(tmp_path / "m")
    with pytest.raises(ValueError, match=name):
        VSMBRL.load(tmp_path / "m", **overrides)


def test_an_env_id_nothing_knows_is_an_error_with_the_closest_id():
    message = r"env_id='InvertedPendulum-v55' is not a registered env id \(did you mean 'InvertedPendulum-v5'\?\)"
    with pytest.raises(ValueError, match=message):
        VSMBRL("MlpPolicy", "InvertedPendulum-v5", env_id="InvertedPendulum-v55")
    VSMBRL("MlpPolicy", "InvertedPendulum-v5", env_id="InvertedPendulum-v5", policy_kwargs=dict(net_arch=[8]))


def test_planner_options_without_planning_are_named_as_ignored():
    with pytest.warns(UserWarning, match=r"planning=False: eval_n_trajectories=16, imagined_horizon=8 ignored"):
        VSMBRL("MlpPolicy", "Pendulum-v1", planning=False, eval_n_trajectories=16, imagined_horizon=8)
    with pytest.warns(UserWarning, match=r"planning=False: n_trajectories=8, horizon=8, scoring='reward_sum' ignored"):
        VSMBRL("MlpPolicy", "Pendulum-v1", planning=False, horizon=8, scoring="reward_sum", n_trajectories=8)
    with pytest.warns(UserWarning, match=r"planning=False: model_train_freq=100, dynamics_kwargs=\{'n_members': 3\} ignored"):
        VSMBRL("MlpPolicy", "Pendulum-v1", planning=False, model_train_freq=100, dynamics_kwargs=dict(n_members=3))
    with warnings.catch_warnings():  # the defaults written out, and SAC's own settings, are not ignored ones
        warnings.simplefilter("error")
        VSMBRL("MlpPolicy", "Pendulum-v1", planning=False, horizon=4, n_trajectories=4, gamma=0.98, batch_size=64)


def test_predict_refuses_an_empty_batch_and_reads_deterministic_as_sb3_does(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(150)
    assert model.dynamics_model.ready()  # the planner's path
    with pytest.raises(ValueError, match=r"observation: empty \(shape \(0, 3\)\)"):
        model.predict(np.zeros((0, 3), dtype=np.float32))
    obs = np.array([0.1, 0.9, -0.4], dtype=np.float32)
    action = model.predict(obs, deterministic=None)[0]  # None is False for SB3: a sampled action
    assert action.shape == (1,) and np.isfinite(action).all()
    assert np.array_equal(model.predict(obs, deterministic=1)[0], model.predict(obs, deterministic=True)[0])


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(eval_n_trajectory=16), r"eval_n_trajectory: not a setting of VSMBRL \(did you mean 'eval_n_trajectories'\?\)"),
        (dict(foo=1), "foo: not a setting of VSMBRL"),
        (dict(dynamics_kwargs="x"), "dynamics_kwargs must be a dict"),
        (dict(dynamics_kwargs=dict(hidden_size=64)), r"dynamics_kwargs: \{'hidden_size': 64\} would change the shapes"),
        (dict(dynamics_kwargs=dict(n_members=5)), r"\{'n_members': 5\}.*saved \{'n_members': 3\}"),
    ],
)
def test_load_names_a_keyword_it_cannot_apply(tiny, tmp_path, overrides, message):
    VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).save(tmp_path / "m")
    with pytest.raises(ValueError, match=message):
        VSMBRL.load(tmp_path / "m", **overrides)


def test_loading_a_sac_zip_says_so(tmp_path):
    from stable_baselines3 import SAC

    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8])).save(tmp_path / "sac")
    with pytest.raises(ValueError, match="not a VSMBRL model"):
        VSMBRL.load(tmp_path / "sac")


def test_load_keeps_the_planner_schedule(tiny, tmp_path):
    """A run saved and resumed refits and draws exactly when an uninterrupted one does."""
    straight = VSMBRL("MlpPolicy", "Pendulum-v1", seed=3, **tiny).learn(150)
    straight.save(tmp_path / "m")
    resumed = VSMBRL.load(tmp_path / "m", env=straight.get_env())
    assert resumed._last_model_fit == straight._last_model_fit == 96
    assert resumed.plan_stats == straight.plan_stats and resumed._first_model_fit == straight._first_model_fit
    assert th.equal(resumed._train_generator.get_state(), straight._train_generator.get_state())


def test_the_simulator_on_an_env_it_cannot_copy_names_the_env_first():
    with pytest.raises(ValueError, match=r"Pendulum-v1.*no exact simulator copy"):
        VSMBRL("MlpPolicy", "Pendulum-v1", dynamics="simulator", dynamics_kwargs=dict(n_members=7))


def test_numpy_scalars_are_numbers_and_bools_are_not(tiny):
    """Settings read from an array or a config come as NumPy scalars: each real-number check takes them, no check
    takes a bool."""
    model = VSMBRL(
        "MlpPolicy",
        "Pendulum-v1",
        gamma=np.float32(0.9),
        critic_margin=np.float64(0.5),
        train_critic_margin=np.int64(1),
        imagined_horizon=8,
        imagined_error_bound=np.float32(0.1),
        **tiny,
    )
    assert model.critic_margin == 0.5 and model.imagined_error_bound == pytest.approx(0.1)
    for name, value in (("gamma", True), ("critic_margin", np.bool_(True)), ("imagined_error_bound", True)):
        extra = dict(imagined_horizon=8) if name == "imagined_error_bound" else {}
        with pytest.raises(ValueError, match=name):
            VSMBRL("MlpPolicy", "Pendulum-v1", **{name: value}, **extra, **tiny)
