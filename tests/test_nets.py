"""The planner's plain-tensor forward passes must equal SB3's modules, and follow every weight change."""

import pytest
import torch as th
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.optim import fused_adam_supported
from sb3_vsmbrl.vsmbrl.nets import FastActor, FastCritics


def _modules(model):
    actor, critic = model.actor, model.critic
    return (
        lambda obs: actor.get_action_dist_params(obs)[:2],
        lambda obs, actions: th.cat(critic(obs, actions), dim=1).t(),
    )


@pytest.mark.parametrize(
    "policy_kwargs",
    [
        dict(net_arch=[16, 8]),
        dict(net_arch=dict(pi=[8], qf=[16, 16, 4]), activation_fn=nn.Tanh, n_critics=3),
    ],
)
def test_fast_nets_equal_the_modules_through_training(policy_kwargs, tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": policy_kwargs}, seed=0)
    actor_fn, critics_fn = model._nets()
    assert isinstance(actor_fn, FastActor) and isinstance(critics_fn, FastCritics)
    rows = (6, FastCritics.STACKED_ROWS + 1)  # the critics stacked, and one after the other
    for _ in range(2):
        for n in rows:
            obs, actions = th.randn(n, 3), th.rand(n, 1) * 2 - 1
            with th.inference_mode():
                mean, log_std = actor_fn(obs)
                q = critics_fn(obs, actions)
                ref_actor, ref_critics = _modules(model)
                ref_mean, ref_log_std = ref_actor(obs)
                assert q.shape == (policy_kwargs.get("n_critics", 2), n)
                assert th.allclose(mean, ref_mean, atol=1e-6) and th.allclose(log_std, ref_log_std, atol=1e-6)
                assert th.allclose(q, ref_critics(obs, actions), atol=1e-5)
        # Training moves every weight in place: the stacked copies must follow.
        model.learn(80)


def test_other_architectures_use_the_modules(tiny):
    class Extractor(BaseFeaturesExtractor):
        def __init__(self, observation_space):
            super().__init__(observation_space, features_dim=4)
            self.net = nn.Linear(3, 4)

        def forward(self, obs):
            return th.relu(self.net(obs))

    kwargs = {**tiny, "policy_kwargs": dict(net_arch=[16], features_extractor_class=Extractor)}
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **kwargs, seed=0)
    actor_fn, critics_fn = model._nets()
    assert not isinstance(actor_fn, FastActor) and not isinstance(critics_fn, FastCritics)
    model.learn(130)  # past model_learning_starts: the planner runs on the modules
    assert model.plan_stats["calls"] > 0


@pytest.mark.skipif(not fused_adam_supported("cpu"), reason="this torch has no fused Adam on the CPU")
def test_planning_uses_fused_adam_unless_the_user_chose_optimizer_settings(tiny):
    fused = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny)
    assert fused.critic.optimizer.defaults["fused"] and fused.actor.optimizer.defaults["fused"]
    assert fused.dynamics_model.optimizer.defaults["fused"]
    chosen = {**tiny, "policy_kwargs": dict(net_arch=[32], optimizer_kwargs=dict(eps=1e-5))}
    mine = VSMBRL("MlpPolicy", "Pendulum-v1", **chosen)
    assert not mine.critic.optimizer.defaults["fused"] and mine.critic.optimizer.defaults["eps"] == 1e-5
    sac_like = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, planning=False)
    assert not sac_like.critic.optimizer.defaults["fused"]


def test_replaced_optimizers_get_fresh_passes(tiny):
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, seed=0)
    first = model._nets()
    assert model._nets()[0] is first[0]  # reused while nothing changed
    old_hooks = len(model.critic.optimizer._optimizer_step_post_hooks)
    fused = fused_adam_supported("cpu") or None  # fused writes leave version counters alone: the hook must count
    model.critic.optimizer = th.optim.Adam(model.critic.parameters(), lr=1e-3, fused=fused)
    actor_fn, critics_fn = model._nets()
    assert actor_fn is not first[0] and critics_fn is not first[1]
    assert len(model.actor.optimizer._optimizer_step_post_hooks) == 1  # the old pass's hook was removed
    assert old_hooks == 1
    obs, actions = th.randn(5, 3), th.rand(5, 1)
    model.critic.optimizer.zero_grad()
    model.critic(obs, actions)[0].sum().backward()
    model.critic.optimizer.step()  # a step of the new optimizer must reach the new stacked copies
    with th.inference_mode():
        assert th.allclose(critics_fn(obs, actions), _modules(model)[1](obs, actions), atol=1e-5)


def test_the_planners_policy_fn_gives_the_mean_alone_without_noise(tiny):
    """``policy_fn(obs, None)`` (the mean policy's later steps of a deterministic plan) is the mean action twice, the
    same numbers as the mean half of a sampled call; with noise it is SAC's squashed Gaussian sample."""
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, seed=0)
    policy_fn, _, _ = model._planner_fns()
    obs, noise = th.randn(5, 3), th.randn(5, 1)
    with th.inference_mode():
        sampled, mean = policy_fn(obs, noise)
        mean_only = policy_fn(obs, None)
        ref_mean, ref_log_std = model.actor.get_action_dist_params(obs)[:2]
    assert th.equal(mean_only[0], mean) and th.equal(mean_only[1], mean)
    assert th.allclose(mean, th.tanh(ref_mean), atol=1e-6)
    assert th.allclose(sampled, th.tanh(ref_mean + ref_log_std.exp() * noise), atol=1e-6)


def test_fast_nets_follow_parameters_replaced_rather_than_written(tiny):
    """``load_state_dict(..., assign=True)`` puts new parameter tensors into the same modules; they start with the
    version counts the old ones may also have, so only their identity says the stacked copies are stale."""
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, seed=0)
    other = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, seed=1)
    actor_fn, critics_fn = model._nets()
    obs, actions = th.randn(5, 3), th.rand(5, 1) * 2 - 1
    with th.inference_mode():
        actor_fn(obs), critics_fn(obs, actions)  # build the stacked copies from the first weights
    # New tensors of version 0, as the old untrained ones: version counts alone cannot tell them apart.
    model.actor.load_state_dict({k: v.clone() for k, v in other.actor.state_dict().items()}, assign=True)
    model.critic.load_state_dict({k: v.clone() for k, v in other.critic.state_dict().items()}, assign=True)
    assert model._nets() == (actor_fn, critics_fn)  # same modules and optimizers: the same passes
    with th.inference_mode():
        mean, log_std = actor_fn(obs)
        ref_mean, ref_log_std = _modules(other)[0](obs)
        assert th.allclose(mean, ref_mean, atol=1e-6) and th.allclose(log_std, ref_log_std, atol=1e-6)
        assert th.allclose(critics_fn(obs, actions), _modules(other)[1](obs, actions), atol=1e-5)


def test_version_cache_survives_pickling_and_deep_copies():
    import copy
    import pickle

    from sb3_vsmbrl.cache import VersionCache

    weight = th.ones(3)
    cache: VersionCache[th.Tensor] = VersionCache()
    builds = []

    def build():
        builds.append(1)
        return weight * 2

    assert th.equal(cache.get([weight], build), th.full((3,), 2.0))
    cache.get([weight], build)
    assert len(builds) == 1  # unchanged tensor: no rebuild
    for clone in (copy.deepcopy(cache), pickle.loads(pickle.dumps(cache))):
        clone.get([weight], build)  # a copy builds anew on first use, then reuses
        clone.get([weight], build)
    assert len(builds) == 3
    weight = th.ones(3)  # another tensor, same version count as the first
    cache.get([weight], build)
    assert len(builds) == 4


def test_deep_copies_and_unpickled_agents_plan_with_their_own_networks(tiny):
    """The planner's passes of a copy read the copy's weights, not those of the agent it was copied from."""
    import copy
    import pickle

    model = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny, seed=0).learn(200)
    obs, actions = th.randn(6, 3), th.rand(6, 1) * 2 - 1
    with th.inference_mode():
        model._nets()[1](obs, actions)  # the original's stacked copies are built
    twins = [copy.deepcopy(model), pickle.loads(pickle.dumps(model))]
    model.learn(200)  # the original moves on; the copies keep their weights
    for twin in twins:
        actor_fn, critics_fn = twin._nets()
        with th.inference_mode():
            assert th.allclose(critics_fn(obs, actions), _modules(twin)[1](obs, actions), atol=1e-5)
            assert th.allclose(actor_fn(obs)[0], _modules(twin)[0](obs)[0], atol=1e-6)
            assert not th.allclose(critics_fn(obs, actions), _modules(model)[1](obs, actions), atol=1e-3)


def _autograd_critic_step(critic, obs, actions, target):
    """SAC's critic loss and its gradients, by autograd (what ``VSMBRL._train_critic_imagined`` did before)."""
    from torch.nn import functional as F

    critic.optimizer.zero_grad()
    loss = 0.5 * th.stack([F.mse_loss(q, target) for q in critic(obs, actions)]).sum()
    loss.backward()
    return loss.detach(), [p.grad.clone() for p in critic.parameters()]


@pytest.mark.parametrize("batch, policy_kwargs", [(32, dict(net_arch=[16, 8])), (37, dict(net_arch=[24], n_critics=3))])
def test_critic_regression_gives_autograds_loss_and_gradients_to_the_bit(batch, policy_kwargs, tiny):
    from sb3_vsmbrl.vsmbrl.nets import CriticRegression

    model = VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": policy_kwargs}, seed=0)
    regression = CriticRegression(model.critic)
    generator = th.Generator().manual_seed(1)
    for _ in range(2):
        obs, actions = th.randn(batch, 3, generator=generator), th.rand(batch, 1, generator=generator) * 2 - 1
        target = 10 * th.randn(batch, 1, generator=generator)
        ref_loss, ref_grads = _autograd_critic_step(model.critic, obs, actions, target)
        model.critic.optimizer.zero_grad()  # no .grad at all: the hand-written pass makes them
        loss = regression(obs, actions, target)
        assert th.equal(loss, ref_loss)
        assert all(th.equal(p.grad, g) for p, g in zip(model.critic.parameters(), ref_grads, strict=True))
        model.critic.optimizer.step()  # the weights move; the next round must see them


def test_critic_regression_refuses_other_activations_and_vsmbrl_keeps_autograd_there(tiny):
    from sb3_vsmbrl.vsmbrl.nets import CriticRegression

    model = VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": dict(net_arch=[16], activation_fn=nn.Tanh)})
    with pytest.raises(TypeError, match="ReLU"):
        CriticRegression(model.critic)
    model.learn(200)  # past the model's first fit: the imagined updates run, through autograd
    assert model.training_diagnostics()["imagined_critic_loss"] > 0


def test_critic_regression_refuses_what_autograd_would_treat_otherwise(tiny):
    from stable_baselines3.common.torch_layers import FlattenExtractor

    from sb3_vsmbrl.vsmbrl.nets import CriticRegression

    class Scaled(FlattenExtractor):
        def forward(self, obs):
            return 10.0 * super().forward(obs)

    model = VSMBRL(
        "MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": dict(net_arch=[16], features_extractor_class=Scaled)}
    )
    with pytest.raises(TypeError, match="MLP critic"):
        CriticRegression(model.critic)  # a subclass's forward would be skipped
    for change in (lambda p: p.requires_grad_(False), lambda p: p.register_hook(lambda g: 2 * g)):
        model = VSMBRL("MlpPolicy", "Pendulum-v1", **tiny)
        change(model.critic.qf0[0].weight)
        with pytest.raises(TypeError, match="frozen or has a gradient hook"):
            CriticRegression(model.critic)
    frozen = model.critic.qf1[0].weight.requires_grad_(False).detach().clone()
    model.learn(200)  # the imagined updates fall back to autograd, which leaves the frozen layer as it was
    assert th.equal(model.critic.qf1[0].weight, frozen) and model.training_diagnostics()["imagined_critic_loss"] > 0


def test_critic_layer_norm_normalises_every_hidden_layer_and_plans_on_the_modules(tiny, tmp_path):
    kwargs = {**tiny, "policy_kwargs": dict(net_arch=[16, 8], critic_layer_norm=True)}
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **kwargs, seed=0)
    for critic in (model.critic, model.critic_target):
        for q_net in critic.q_networks:
            kinds = [type(m) for m in q_net]
            assert kinds == [nn.Linear, nn.LayerNorm, nn.ReLU, nn.Linear, nn.LayerNorm, nn.ReLU, nn.Linear]
    assert model.critic.qf0 is model.critic.q_networks[0]  # registered: the optimizer and Polyak updates see it
    norms = {id(p) for q in model.critic.q_networks for m in q if isinstance(m, nn.LayerNorm) for p in m.parameters()}
    assert norms <= {id(p) for group in model.critic.optimizer.param_groups for p in group["params"]} and len(norms) == 8
    # By hand: LayerNorm's initial affine weights are 1 and 0, so the first hidden layer is relu(standardised Wx + b).
    x = th.randn(5, 4)
    first = model.critic.qf0[0]
    z = first(x)
    ref = th.relu((z - z.mean(1, keepdim=True)) / th.sqrt(z.var(1, unbiased=False, keepdim=True) + 1e-5))
    assert th.allclose(model.critic.qf0[:3](x), ref, atol=1e-6)
    actor_fn, critics_fn = model._nets()
    assert isinstance(actor_fn, FastActor) and not isinstance(critics_fn, FastCritics)
    model.learn(200)  # past the model's first fit: plans and imagined updates run on the modules, through autograd
    assert model.plan_stats["calls"] > 0 and model.training_diagnostics()["imagined_critic_loss"] > 0
    model.save(tmp_path / "ln")
    loaded = VSMBRL.load(tmp_path / "ln", device="cpu")
    assert loaded.policy.critic_layer_norm is True
    obs = th.randn(3, 3).numpy()
    assert (loaded.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]).all()


def test_critic_layer_norm_off_builds_sacs_networks_from_the_same_draws(tiny):
    from stable_baselines3 import SAC

    sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16, 8]), seed=3)
    off = dict(net_arch=[16, 8], critic_layer_norm=False)
    model = VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": off}, seed=3)
    pairs = zip(sac.policy.state_dict().items(), model.policy.state_dict().items(), strict=True)
    assert all(ka == kb and th.equal(a, b) for (ka, a), (kb, b) in pairs)
    with pytest.raises(TypeError, match="critic_layer_norm"):
        VSMBRL("MlpPolicy", "Pendulum-v1", **{**tiny, "policy_kwargs": dict(net_arch=[16], critic_layer_norm="yes")})
