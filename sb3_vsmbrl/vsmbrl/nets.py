"""Plain-tensor forward passes of SB3's MLP actor and twin critics, for the planner's horizon loop.

At a handful of rows the planner is dispatch-bound: each ``nn.Module`` call and each small op costs microseconds,
while the matmuls themselves cost less. These functions compute exactly what ``Actor.get_action_dist_params`` and
``ContinuousCritic.forward`` compute for SB3's default ``FlattenExtractor`` MLPs, with fewer calls:

- the actor's ``mu`` and ``log_std`` heads run as one matmul;
- the critics' layers are stacked, (C, in, out), and all C critics run in one batched matmul per layer.

The stacked copies are rebuilt only when a weight changed (:class:`sb3_vsmbrl.cache.VersionCache`, with the
optimizer's steps counted), so evaluation reuses them and training pays one copy per update. :class:`PlannerNets`
builds these objects for an agent's actor and critic and again when the networks or their optimizers are replaced.
Any other architecture (custom features extractors, images, gSDE, unknown activations) raises TypeError here and
:class:`PlannerNets` uses the modules themselves.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.policies import ContinuousCritic
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import LOG_STD_MAX, LOG_STD_MIN, Actor
from torch import nn
from torch.nn import functional as F

from sb3_vsmbrl.cache import VersionCache

ACTIVATIONS: dict[type[nn.Module], Callable[[th.Tensor], th.Tensor]] = {
    nn.ReLU: F.relu,
    nn.Tanh: th.tanh,
    nn.SiLU: F.silu,
    nn.ELU: F.elu,
    nn.GELU: F.gelu,
    nn.Sigmoid: th.sigmoid,
    nn.Identity: lambda x: x,
}

Layers = list[tuple[nn.Linear, Callable[[th.Tensor], th.Tensor] | None]]


def _mlp_layers(net: nn.Module) -> Layers | None:
    """An ``nn.Sequential`` of Linear layers, each optionally followed by a known activation -> [(linear, act)]."""
    if not isinstance(net, nn.Sequential):
        return None
    layers: Layers = []
    for module in net:
        if isinstance(module, nn.Linear):
            layers.append((module, None))
        elif type(module) in ACTIVATIONS and layers and layers[-1][1] is None:
            layers[-1] = (layers[-1][0], ACTIVATIONS[type(module)])
        else:
            return None
    return layers


def _critic_nets(critic: ContinuousCritic) -> list[Layers]:
    """SB3's MLP twin critic -> each Q-net's [(linear, act)]; TypeError for anything else.

    Exactly SB3's classes: a subclass may change ``forward``, which the plain-tensor passes do not call.
    """
    if type(critic) is not ContinuousCritic or type(critic.features_extractor) is not FlattenExtractor:
        raise TypeError("not an MLP critic")  # (a FlattenExtractor has no parameters of its own)
    nets = [_mlp_layers(q_net) for q_net in critic.q_networks]
    if any(layers is None for layers in nets):
        raise TypeError("not an MLP critic")
    return nets  # type: ignore[return-value]  # no None left


class FastActor:
    """(M, S) -> (mean, log_std), each (M, A): ``Actor.get_action_dist_params`` for MLP actors."""

    def __init__(self, actor: Actor) -> None:
        layers = _mlp_layers(actor.latent_pi)
        if (
            actor.use_sde
            # exactly SB3's classes: a subclass may change ``forward``, which this does not call
            or type(actor) is not Actor
            or type(actor.features_extractor) is not FlattenExtractor
            or layers is None
            or not isinstance(actor.mu, nn.Linear)
            or not isinstance(actor.log_std, nn.Linear)
        ):
            raise TypeError("not an MLP actor")
        self.layers: Layers = layers
        self.mu: nn.Linear = actor.mu
        self.log_std: nn.Linear = actor.log_std  # type: ignore[assignment]  # an nn.Linear, checked above
        self.heads: VersionCache[list[th.Tensor]] = VersionCache(actor.optimizer)

    def close(self) -> None:
        self.heads.close()

    def _stack_heads(self) -> list[th.Tensor]:
        return [th.cat([self.mu.weight, self.log_std.weight]), th.cat([self.mu.bias, self.log_std.bias])]

    def __call__(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.bound()(obs)

    def bound(self) -> Callable[[th.Tensor], tuple[th.Tensor, th.Tensor]]:
        """This forward pass on the weights as they are now, resolved once: for the calls of one plan, during which
        no weight changes (the stacked heads' version check is then made once, not at every horizon step)."""
        # The parameters as the modules hold them now: ``load_state_dict(..., assign=True)`` replaces them.
        mu, sigma = self.mu, self.log_std
        head_weight, head_bias = self.heads.get((mu.weight, mu.bias, sigma.weight, sigma.bias), self._stack_heads)
        hidden = [(linear.weight, linear.bias, act) for linear, act in self.layers]

        def forward(obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
            h = obs if obs.dtype == th.float32 else obs.float()
            for weight, bias, act in hidden:
                h = F.linear(h, weight, bias)
                h = act(h) if act is not None else h
            mean, log_std = F.linear(h, head_weight, head_bias).chunk(2, dim=-1)
            return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

        return forward


class FastCritics:
    """(M, S), (M, A) -> (C, M) the C critics' Q-values: ``ContinuousCritic.forward`` for MLP critics."""

    def __init__(self, critic: ContinuousCritic) -> None:
        nets = _critic_nets(critic)
        if len({tuple((lin.weight.shape, act) for lin, act in n) for n in nets}) != 1:
            raise TypeError("critics of different shapes")
        self.acts = [act for _, act in nets[0]]
        #: the critics' Linear layers, critic-major: critic c's layer d at ``c * depth + d``
        self.linears = [lin for n in nets for lin, _ in n]
        self.stacked: VersionCache[list[th.Tensor]] = VersionCache(critic.optimizer)
        self.n_critics = len(nets)

    def close(self) -> None:
        self.stacked.close()

    def _stack(self) -> list[th.Tensor]:
        """Per layer, the (C, in, out) weights and (C, 1, out) biases of the C critics, from the layers as they are
        now (a method, not a closure over the modules: a deep copy or an unpickled agent stacks its own)."""
        depth = len(self.acts)
        out = []
        for d in range(depth):
            layers = self.linears[d::depth]  # layer d of every critic
            out.append(th.stack([lin.weight.t() for lin in layers]))  # (C, in, out)
            out.append(th.stack([lin.bias for lin in layers]).unsqueeze(1))  # (C, 1, out)
        return out

    def __call__(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.bound()(obs, actions)

    #: Up to this many rows the C critics run stacked, one batched matmul per layer: fewer ops, where a plan of a few
    #: candidates is dispatch-bound (20 rows at N = 4, H = 4: 1.2-1.3x faster than one critic after the other).
    #: Above it each critic runs its own layers, plain matmuls, which the CPU's kernels run faster than the batched
    #: one on many rows (1.2-1.6x at 1280 rows, N = 256; docs/benchmarks.md, the predict latency section).
    STACKED_ROWS = 32

    def bound(self) -> Callable[[th.Tensor, th.Tensor], th.Tensor]:
        """This forward pass on the weights as they are now (:meth:`FastActor.bound`). The stacked copy is fetched
        (and rebuilt after a weight change) only when a call has few enough rows to use it."""
        # The parameters as the modules hold them now: ``load_state_dict(..., assign=True)`` replaces them.
        params = [p for lin in self.linears for p in (lin.weight, lin.bias)]
        depth, n_critics, stacked_rows = len(self.acts), self.n_critics, self.STACKED_ROWS
        linears = list(zip(params[::2], params[1::2], self.acts * n_critics, strict=True))  # critic-major, as linears
        per_critic = [linears[c * depth : (c + 1) * depth] for c in range(n_critics)]
        stacked: list[tuple[th.Tensor, th.Tensor, Any]] = []

        def forward(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            x = th.cat([obs if obs.dtype == th.float32 else obs.float(), actions], dim=1)  # (M, S + A)
            if x.shape[0] > stacked_rows:
                out = []
                for critic in per_critic:
                    h = x
                    for weight, bias, act in critic:
                        h = F.linear(h, weight, bias)
                        h = act(h) if act is not None else h
                    out.append(h)  # (M, 1)
                return th.cat(out, dim=1).t()  # (C, M)
            if not stacked:
                copies = self.stacked.get(params, self._stack)
                stacked.extend((copies[2 * d], copies[2 * d + 1], act) for d, act in enumerate(self.acts))
            h = x.expand(n_critics, *x.shape)  # (C, M, S + A)
            for weight, bias, act in stacked:
                h = th.baddbmm(bias, h, weight)
                h = act(h) if act is not None else h
            return h.squeeze(-1)  # (C, M)

        return forward


class CriticRegression:
    """SAC's critic loss ``0.5 * sum_c mse(Q_c(s, a), y)`` and its gradient, written into each parameter's ``.grad``
    without autograd, for SB3's MLP critics with ReLU hidden layers (the default).

    Each Q-net's forward keeps its activations; the backward is the chain rule by hand: per layer, the weight
    gradient ``g.T @ h``, the bias gradient ``g.sum(0)`` and, below the top, ``relu'(h) * (g @ W)``, with the ops
    autograd runs for ``F.linear`` and ``F.relu``, so the gradients equal ``loss.backward()``'s to the bit (tested).
    No graph is recorded or walked: at the imagined updates' batch of 256 this saves what autograd's bookkeeping costs
    (measured in docs/benchmarks.md). Other architectures raise TypeError and keep autograd.
    """

    def __init__(self, critic: ContinuousCritic) -> None:
        self.nets: list[list[nn.Linear]] = []
        for layers in _critic_nets(critic):
            if layers[-1][1] is not None or any(act is not F.relu for _, act in layers[:-1]):
                raise TypeError("not an MLP critic with ReLU hidden layers")
            self.nets.append([lin for lin, _ in layers])
        # Autograd leaves frozen parameters without a gradient and runs gradient hooks; this would do neither.
        params = [p for linears in self.nets for lin in linears for p in (lin.weight, lin.bias)]
        if any(not p.requires_grad or p._backward_hooks for p in params):
            raise TypeError("a critic parameter is frozen or has a gradient hook")

    @th.no_grad()
    def __call__(self, obs: th.Tensor, actions: th.Tensor, target: th.Tensor) -> th.Tensor:
        """(b, S), (b, A), (b, 1) -> the 0-d loss; each Q-net's parameters get their ``.grad``."""
        x = th.cat([obs if obs.dtype == th.float32 else obs.float(), actions], dim=1)  # (b, S + A)
        losses = []
        for linears in self.nets:
            inputs = [x]  # the input of each layer: x, then the hidden activations, each (b, hidden)
            for linear in linears[:-1]:
                inputs.append(F.relu(F.linear(inputs[-1], linear.weight, linear.bias)))
            q = F.linear(inputs[-1], linears[-1].weight, linears[-1].bias)  # (b, 1)
            losses.append(F.mse_loss(q, target))
            # d(0.5 * mse)/dq, in autograd's order: mse's 2 / b, then the 0.5 of the sum.
            grad = (q - target).mul(2.0 / q.numel()).mul_(0.5)  # (b, 1)
            for depth in range(len(linears) - 1, -1, -1):
                linear, h = linears[depth], inputs[depth]
                for param in (linear.weight, linear.bias):
                    if param.grad is None:
                        param.grad = th.empty_like(param)
                th.mm(grad.t(), h, out=linear.weight.grad)
                th.sum(grad, 0, out=linear.bias.grad)
                if depth > 0:
                    grad = th.ops.aten.threshold_backward(grad.mm(linear.weight), h, 0)  # relu' at the layer below
        return 0.5 * th.stack(losses).sum()


class PlannerNets:
    """The planner's forward passes of an agent's actor and critic: :class:`FastActor` and :class:`FastCritics` for
    SB3's MLPs, the modules themselves otherwise. Built on the first :meth:`get` and again whenever the actor, the
    critic or one of their optimizers is another object (``load``, ``set_parameters`` with new optimizers ...).
    """

    def __init__(self) -> None:
        self._owners: tuple[Any, ...] = ()
        self._fns: tuple[Any, Any] | None = None

    def __getstate__(self) -> dict[str, Any]:
        # A deep copy or an unpickled agent builds its passes from its own networks (the module fallbacks are
        # closures over the networks they were built for, and lambdas do not pickle).
        return {"_owners": (), "_fns": None}

    def get(self, actor: Actor, critic: ContinuousCritic) -> tuple[Any, Any]:
        """:return: ``actor_fn`` (M, S) -> mean, log_std (M, A) and ``critics_fn`` (M, S), (M, A) -> (C, M)"""
        owners = (actor, critic, actor.optimizer, critic.optimizer)
        if self._fns is None or any(a is not b for a, b in zip(self._owners, owners, strict=True)):
            self.close()
            actor_fn: Any
            critics_fn: Any
            try:
                actor_fn = FastActor(actor)
            except TypeError:
                actor_fn = lambda obs: actor.get_action_dist_params(obs)[:2]  # noqa: E731
            try:
                critics_fn = FastCritics(critic)
            except TypeError:
                critics_fn = lambda obs, actions: th.cat(critic(obs, actions), dim=1).t()  # noqa: E731
            self._owners, self._fns = owners, (actor_fn, critics_fn)
        return self._fns

    def bound(self, actor: Actor, critic: ContinuousCritic) -> tuple[Any, Any]:
        """:meth:`get`'s passes with the fast ones' weights resolved now (:meth:`FastActor.bound`): for one plan."""
        actor_fn, critics_fn = self.get(actor, critic)
        return (
            actor_fn.bound() if isinstance(actor_fn, FastActor) else actor_fn,
            critics_fn.bound() if isinstance(critics_fn, FastCritics) else critics_fn,
        )

    def close(self) -> None:
        """Stop the fast passes' optimizer hooks (the networks are being replaced)."""
        for fn in self._fns or ():
            if isinstance(fn, (FastActor, FastCritics)):
                fn.close()
        self._fns = None
