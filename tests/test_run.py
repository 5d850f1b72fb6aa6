"""learn() past learning_starts and model_learning_starts, so SAC's train(), the model fit, the planner and
the imagined critic updates all really run."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from torch.overrides import TorchFunctionMode
from torch.utils._python_dispatch import TorchDispatchMode

from sb3_vsmbrl import VSMBRL


@pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5"])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_learn_plans_and_trains(env_id, n_envs, tiny):
    env = make_vec_env(env_id, n_envs=n_envs, seed=0)
    model = VSMBRL("MlpPolicy", env, seed=0, env_id=env_id, **tiny)
    critic_before = [p.clone() for p in model.critic.parameters()]
    model.learn(240)
    assert model.dynamics_model.ready() and int(model.dynamics_model.ensemble.n_fits) >= 2
    # Planning ran for every training step after the model became ready, for all envs at once.
    assert model.plan_stats["calls"] >= (240 - 96) // n_envs - 1
    # D1 holds (H+1) transitions per candidate per env per call, fewer only after imagined terminations.
    assert 0 < model.imagined_buffer.size() <= model.plan_stats["calls"] * n_envs * 3 * 3
    assert th.isfinite(model.imagined_buffer.observations[: model.imagined_buffer.size()]).all()
    assert model._n_updates > 0
    assert any(not th.equal(a, b) for a, b in zip(critic_before, model.critic.parameters(), strict=True))
    # Planned actions are valid env actions, for a batch and for a single unbatched observation.
    obs = env.reset()
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (n_envs, *env.action_space.shape) and env.action_space.contains(actions[0])
    assert np.array_equal(actions, model.predict(obs, deterministic=True)[0])  # a function of the input batch
    single, _ = model.predict(obs[0], deterministic=True)
    assert single.shape == env.action_space.shape
    if n_envs == 1:
        np.testing.assert_allclose(single, actions[0], atol=1e-6)


def test_imagined_updates_make_critic_updates_n_plus_one_times_actor_updates(tiny, monkeypatch):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=1, **{**tiny, "n_trajectories": 3})
    counts = {"critic": 0, "actor": 0}
    critic_step, actor_step = model.critic.optimizer.step, model.actor.optimizer.step

    def count(name, fn):
        def wrapped(*args, **kwargs):
            counts[name] += 1
            return fn(*args, **kwargs)

        return wrapped

    monkeypatch.setattr(model.critic.optimizer, "step", count("critic", critic_step))
    monkeypatch.setattr(model.actor.optimizer, "step", count("actor", actor_step))
    model.learn(200)
    # Once D1 has a batch, every SAC update on D2 is followed by N = 3 critic-only updates on D1.
    assert counts["actor"] > 0
    assert counts["critic"] > 3 * counts["actor"]
    assert counts["critic"] <= 4 * counts["actor"]


def test_evaluation_does_not_fill_the_imagined_buffer(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny).learn(200)
    size, calls = model.imagined_buffer.size(), model.plan_stats["calls"]
    evaluate_policy(model, gym.make("Pendulum-v1"), n_eval_episodes=1)
    assert model.plan_stats["calls"] == calls + 200  # evaluation plans ...
    assert model.imagined_buffer.size() == size  # ... but never writes D1


def test_planning_off_is_plain_sac(tiny):
    kwargs = {k: v for k, v in tiny.items() if k in ("learning_starts", "batch_size", "policy_kwargs")}
    sac = SAC("MlpPolicy", "Pendulum-v1", seed=3, **kwargs).learn(150)
    ablation = VSMBRL("MlpPolicy", "Pendulum-v1", seed=3, planning=False, **kwargs).learn(150)
    assert ablation.dynamics_model is None and ablation.imagined_buffer.size() == 0
    for a, b in zip(sac.policy.parameters(), ablation.policy.parameters(), strict=True):
        assert th.equal(a, b)
    obs = np.array([0.3, -0.2, 0.5], dtype=np.float32)
    assert np.array_equal(sac.predict(obs, deterministic=True)[0], ablation.predict(obs, deterministic=True)[0])


def test_falls_back_to_policy_before_the_model_is_ready(tiny, capsys):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, verbose=1, **{**tiny, "model_learning_starts": 10_000})
    model.learn(100)
    assert model.plan_stats["calls"] == 0 and not model.dynamics_model.ready()
    assert "not ready" in capsys.readouterr().out
    obs = np.zeros(3, dtype=np.float32)
    assert np.array_equal(model.predict(obs, deterministic=True)[0], model.policy.predict(obs, deterministic=True)[0])


def test_diagnostics_reach_the_logger(tiny, tmp_path):
    import csv

    from stable_baselines3.common.logger import configure

    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(400, log_interval=1)
    with open(tmp_path / "progress.csv") as f:
        header = next(csv.reader(f))
    expected = {
        "planner/time_ms",
        "planner/score_mean",
        "planner/score_std",
        "planner/action_gap",
        "planner/disagree_value_sum_vs_reward_sum",
        "planner/disagree_value_sum_vs_reward_value",
        "planner/disagree_reward_sum_vs_reward_value",
        "planner/invalid_candidates",
        "planner/fallbacks",
        "dynamics/train_loss",
        "dynamics/val_loss",
        "train/imagined_critic_loss",
    }
    assert expected <= set(header), expected - set(header)


def test_counters_reach_every_log_dump_a_callback_makes_too(tiny, tmp_path):
    import csv

    from stable_baselines3.common.callbacks import EvalCallback
    from stable_baselines3.common.logger import configure

    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(
        420, log_interval=1, callback=EvalCallback(make_vec_env("Pendulum-v1", seed=0), eval_freq=150, n_eval_episodes=1)
    )
    rows = list(csv.DictReader(open(tmp_path / "progress.csv")))
    evals = [row for row in rows if row.get("eval/mean_reward")]
    assert len(evals) == 2 and all(row["planner/calls"] for row in evals)  # EvalCallback's own dumps


class HostReads(TorchFunctionMode):
    """Records the torch calls that copy a tensor's value to the host (on an accelerator: a sync), at two levels:
    the Python-level reads (``tolist``, ``int(t)``, ``if t:``, ``.numpy()`` ...) and, through :class:`_SyncingOps`,
    the operators whose output size depends on the values (``nonzero``, boolean-mask indexing, ``masked_select``,
    ``unique`` ...) or that return a Python scalar."""

    READS = frozenset({"tolist", "item", "__int__", "__float__", "__bool__", "__index__", "numpy"})

    def __init__(self):
        super().__init__()
        self.seen = []
        self._ops = _SyncingOps(self.seen)

    def __enter__(self):
        self._ops.__enter__()
        return super().__enter__()

    def __exit__(self, *exc):
        super().__exit__(*exc)
        self._ops.__exit__(*exc)

    def __torch_function__(self, func, types, args=(), kwargs=None):
        name = getattr(func, "__name__", "")
        if name in self.READS:
            self.seen.append(name)
        return func(*args, **(kwargs or {}))


class _SyncingOps(TorchDispatchMode):
    OPS = frozenset(
        {"nonzero", "masked_select", "unique", "_unique", "_unique2", "unique_consecutive", "unique_dim", "bincount",
         "histc", "_local_scalar_dense", "is_nonzero", "equal", "allclose", "masked_scatter", "argwhere"}
    )  # fmt: skip

    def __init__(self, seen):
        super().__init__()
        self.seen = seen

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.__name__.split(".")[0]
        indices = args[1] if name.startswith("index") and len(args) > 1 and isinstance(args[1], (list, tuple)) else ()
        if name in self.OPS:
            self.seen.append(f"aten.{name}")
        elif name == "repeat_interleave" and isinstance(args[0], th.Tensor) and len(args) == 1:
            self.seen.append("aten.repeat_interleave(counts)")  # the repeats as a tensor: the output size is a read
        elif any(isinstance(i, th.Tensor) and i.dtype == th.bool for i in indices):
            self.seen.append(f"aten.{name}(bool mask)")
        return func(*args, **(kwargs or {}))


def test_host_reads_sees_each_kind_of_read():
    x = th.arange(-3.0, 5.0)
    with HostReads() as reads:
        x[x > 0], th.masked_select(x, x > 0), th.unique(x), x.repeat_interleave(th.ones(8, dtype=th.long))
        bool((x > 0).any()), x.tolist(), x.numpy(), x.nonzero()
        x.repeat_interleave(2), x[1:3] * 2  # no reads: a fixed repeat count, a slice
    assert reads.seen == [
        "aten.index(bool mask)",
        "aten.masked_select",
        "aten._unique2",
        "aten.repeat_interleave(counts)",
        "__bool__",
        "aten._local_scalar_dense",  # (the same read, seen at both levels)
        "tolist",
        "numpy",
        "aten.nonzero",
    ]


@pytest.mark.parametrize("deterministic", [True, False])
def test_a_plan_reads_the_device_only_for_its_action(tiny, deterministic, monkeypatch):
    """The path an agent off the CPU takes (counters left on the device, elites gathered instead of indexed): an
    evaluation predict reads only its action; a training rollout's plan adds D1's row count and its logged figures."""
    import sb3_vsmbrl.dynamics.ensemble

    model = VSMBRL("MlpPolicy", "Pendulum-v1", seed=0, **tiny)
    model.learn(200)
    model._plan_counts.lazy = True
    monkeypatch.setattr(sb3_vsmbrl.dynamics.ensemble, "host_reads_free", lambda device: False)
    obs = np.stack([model.observation_space.sample() for _ in range(2)])
    calls = model.plan_stats["calls"]
    with HostReads() as reads:
        model.predict(obs, deterministic=deterministic)
    assert reads.seen == ["numpy"]  # SB3's ``actions.cpu().numpy()``
    model._collecting = True
    try:
        with HostReads() as reads:
            model.predict(obs)
    finally:
        model._collecting = False
    assert sorted(reads.seen) == ["aten.nonzero", "numpy", "tolist"]
    assert model.plan_stats["calls"] == calls + 2  # read now, once
