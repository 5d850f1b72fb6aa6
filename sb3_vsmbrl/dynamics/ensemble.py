"""A learned on-board model: a probabilistic ensemble of Gaussian MLPs (defaults as MBPO / PETS).

Letters: ``E`` members, ``K`` elites, ``M`` rows, ``S`` obs dim, ``A`` action dim, ``D = S + A`` input dim,
``O = S + 1`` output dim (state delta and reward).
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_vsmbrl.cache import VersionCache
from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel, is_int, is_real, next_observations, normalising_std
from sb3_vsmbrl.envs.termination import TerminationFn
from sb3_vsmbrl.optim import fused_adam_supported

#: (K, in, out) weights and (K, 1, out) biases per layer; per elite, its layers' (in, out) and (1, out) views; the
#: (O,) output scale
EliteLayers = tuple[list[tuple[th.Tensor, th.Tensor]], list[list[tuple[th.Tensor, th.Tensor]]], th.Tensor]


class EnsembleLinear(nn.Module):
    """E independent linear layers applied in one batched matmul: (E, M, in) -> (E, M, out)."""

    def __init__(self, n_members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        # Same init as nn.Linear, drawn per member.
        bound = 1.0 / math.sqrt(in_features)
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features).uniform_(-bound, bound))  # (E, in, out)
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features).uniform_(-bound, bound))  # (E, 1, out)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return th.baddbmm(self.bias, x, self.weight)


class ProbabilisticEnsemble(nn.Module):
    """E Gaussian MLPs predicting (delta s, r) from (s, a), with normalisers held as buffers.

    :param obs_dim: S
    :param action_dim: A
    :param n_members: E, ensemble size
    :param n_elites: K, members used for prediction (the best on held-out data)
    :param hidden_size: width of each hidden layer
    :param n_layers: number of hidden layers (SiLU)
    """

    in_mean: th.Tensor
    in_std: th.Tensor
    out_mean: th.Tensor
    out_std: th.Tensor
    elites: th.Tensor
    n_fits: th.Tensor

    def __init__(
        self, obs_dim: int, action_dim: int, n_members: int = 7, n_elites: int = 5, hidden_size: int = 200, n_layers: int = 4
    ) -> None:
        super().__init__()
        if not 1 <= n_elites <= n_members:
            raise ValueError(
                f"dynamics_kwargs: need 1 <= n_elites <= n_members, got n_elites={n_elites}, n_members={n_members}"
            )
        self.obs_dim, self.action_dim, self.n_members = obs_dim, action_dim, n_members
        in_dim, out_dim = obs_dim + action_dim, obs_dim + 1
        sizes = [in_dim] + [hidden_size] * n_layers
        self.hidden = nn.ModuleList(EnsembleLinear(n_members, i, o) for i, o in itertools.pairwise(sizes))
        self.head = EnsembleLinear(n_members, sizes[-1], 2 * out_dim)
        # Learned soft bounds on the log-variance (PETS), so variance cannot collapse or explode off-data.
        self.max_logvar = nn.Parameter(th.full((out_dim,), 0.5))
        self.min_logvar = nn.Parameter(th.full((out_dim,), -10.0))
        self.register_buffer("in_mean", th.zeros(in_dim))
        self.register_buffer("in_std", th.ones(in_dim))
        self.register_buffer("out_mean", th.zeros(out_dim))
        self.register_buffer("out_std", th.ones(out_dim))
        self.register_buffer("elites", th.arange(n_elites))
        self.register_buffer("n_fits", th.zeros((), dtype=th.long))
        #: ``n_fits > 0`` kept on the host (set by a fit, by ``load_state_dict`` and on unpickling), so that
        #: ``ready()``, asked on every predict, reads no device tensor; ``n_fits`` is written by those alone
        self.fitted = False
        self.register_load_state_dict_post_hook(_note_fitted)
        self._elite_cache: VersionCache[EliteLayers] = VersionCache()
        #: the tensors the elite cache depends on, gathered on first use (the module lookups cost more than a
        #: plan step's version check) and again after whatever can replace them: ``to()`` and the like
        #: (``_apply``), ``load_state_dict`` (``assign=True``), unpickling and deep copies
        self._cache_inputs: tuple[th.Tensor, ...] | None = None

    def __setstate__(self, state: dict[str, Any]) -> None:
        super().__setstate__(state)
        if "fitted" not in state:  # pickled before the host flag existed
            self.register_load_state_dict_post_hook(_note_fitted)
        _note_fitted(self, None)  # (also forgets the elite cache's inputs)

    def _apply(self, fn: Any, recurse: bool = True) -> ProbabilisticEnsemble:
        self._cache_inputs = None
        return super()._apply(fn, recurse)

    def __setattr__(self, name: str, value: Any) -> None:
        if name != "_cache_inputs":  # a replaced parameter or buffer of this module
            self.__dict__["_cache_inputs"] = None
        super().__setattr__(name, value)

    def forward(self, x: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """(E, M, D) raw inputs -> mean, log-variance, each (E, M, O), in normalised output units."""
        return self._run(x, [(layer.weight, layer.bias) for layer in (*self.hidden, self.head)])

    def _elite_layers(self) -> EliteLayers:
        """The elites' layers for sampling, (K, in, out) weights and (K, 1, out) biases, with the normalisers folded
        in: the first layer takes raw inputs and the head's mean half gives raw outputs; the same layers as K lists
        of per-elite views, (in, out) and (1, out), so that a plan on one draw indexes no tensor; and the (O,)
        output scale, which the (normalised) standard deviation still needs.

        Copied once per weight change (:class:`sb3_vsmbrl.cache.VersionCache`): tensor version counters move on
        every in-place write (optimizer steps, ``load_state_dict``, the normalisers and the elite choice of a fit),
        so the copy is rebuilt exactly when something it depends on changed.
        """
        if self._cache_inputs is None:  # new tensors may carry the old ones' version counts: build anew
            self._elite_cache.invalidate()
            self._cache_inputs = (
                *(self.elites, self.in_mean, self.in_std, self.out_mean, self.out_std),
                *(p for layer in (*self.hidden, self.head) for p in (layer.weight, layer.bias)),
            )

        def build() -> EliteLayers:
            layers = (*self.hidden, self.head)
            copies = [(layer.weight[self.elites].clone(), layer.bias[self.elites].clone()) for layer in layers]
            # x_norm @ W + b = x @ (W / std[:, None]) + (b - (mean / std) @ W)
            w0, b0 = copies[0]
            copies[0] = (w0 / self.in_std[:, None], b0 - ((self.in_mean / self.in_std) @ w0).unsqueeze(1))
            # the mean half of the head, scaled back to raw units: y = y_norm * out_std + out_mean
            wh, bh = copies[-1]
            out_dim = self.out_std.shape[0]
            wh[..., :out_dim] *= self.out_std
            bh[..., :out_dim] = bh[..., :out_dim] * self.out_std + self.out_mean
            per_elite = [[(weight[k], bias[k]) for weight, bias in copies] for k in range(len(self.elites))]
            return copies, per_elite, self.out_std.clone()

        return self._elite_cache.get(self._cache_inputs, build)

    def _bound_logvar(self, logvar: th.Tensor) -> th.Tensor:
        logvar = self.max_logvar - F.softplus(self.max_logvar - logvar)
        return self.min_logvar + F.softplus(logvar - self.min_logvar)

    def _run(self, x: th.Tensor, layers: list[tuple[th.Tensor, th.Tensor]]) -> tuple[th.Tensor, th.Tensor]:
        h = (x - self.in_mean) / self.in_std
        for weight, bias in layers[:-1]:
            h = F.silu(th.baddbmm(bias, h, weight))
        mean, logvar = th.baddbmm(layers[-1][1], h, layers[-1][0]).chunk(2, dim=-1)
        return mean, self._bound_logvar(logvar)

    #: On an accelerator, up to this many groups of rows each gather their elite's weights (G weight copies); beyond,
    #: every elite runs on every row (K times the matmuls). Measured on the CPU at 8 envs, N = 64: 2x faster than
    #: switching at G > K (the CPU now runs each elite on its own rows instead).
    GATHER_GROUPS = 64

    def sample(
        self, obs: th.Tensor, actions: th.Tensor, noise: th.Tensor | None = None, aleatoric: bool = True
    ) -> tuple[th.Tensor, th.Tensor]:
        """TS1 sampling: a random elite per draw, then a Gaussian sample of its prediction.

        :param noise: (G, 1 + O) standard normal draws for G equal contiguous groups of rows: column 0 picks the
            group's elite (uniformly, through the normal CDF), the rest is the aleatoric noise. None draws a fresh
            one per row from torch's global generator.
        :param aleatoric: False returns the chosen elite's mean prediction
        :return: state delta (M, S) and reward (M,), in raw units.
        """
        x = th.cat([obs, actions], dim=-1)  # (M, D)
        layers, per_elite, out_std = self._elite_layers()
        M, K = x.shape[0], len(per_elite)
        if noise is None:
            noise = th.randn(M, 2 + self.obs_dim, device=x.device)
        G = noise.shape[0]
        per = M // G
        if host_reads_free(x.device):
            # On the CPU, where reading the picks costs nothing: each drawn elite runs its own layers, plain matmuls,
            # on its own rows only (measured 3-12x faster than gathering G weight sets, docs/benchmarks.md).
            if G == 1:  # one draw for every row (common noise, one env): the pick on the host, no tensor op
                head = _elite_head(per_elite[_elite_pick_on_host(float(noise[0, 0]), K)], x)  # (M, 2 O)
            else:
                pick = _elite_picks(noise, K)  # (G,) elite slot
                row_pick = pick.repeat_interleave(per)  # (M,) elite slot of each row
                head = x.new_empty(M, 2 * (self.obs_dim + 1))  # (M, 2 O)
                for k, elite in enumerate(per_elite):
                    idx = (row_pick == k).nonzero().squeeze(1)  # (M_k,)
                    if idx.numel() > 0:
                        head.index_copy_(0, idx, _elite_head(elite, x.index_select(0, idx)))
        elif G <= self.GATHER_GROUPS:
            pick = _elite_picks(noise, K)
            # On an accelerator (no host read): each group runs its own elite on its own rows, one batched matmul
            # over G gathered weight sets.
            h = x.view(G, per, -1)  # (G, per, D)
            for weight, bias in layers[:-1]:
                h = F.silu(th.baddbmm(bias[pick], h, weight[pick]))
            head = th.baddbmm(layers[-1][1][pick], h, layers[-1][0][pick]).reshape(M, -1)  # (M, 2 O)
        else:
            # Many groups on an accelerator: every elite on every row (K times the work), then each row keeps its own
            # elite's output.
            pick = _elite_picks(noise, K)
            h = x.unsqueeze(0).expand(K, M, -1)  # (K, M, D)
            for weight, bias in layers[:-1]:
                h = F.silu(th.baddbmm(bias, h, weight))
            every = th.baddbmm(layers[-1][1], h, layers[-1][0])  # (K, M, 2 O)
            rows = pick.repeat_interleave(per).view(1, M, 1).expand(1, M, every.shape[-1])
            head = every.gather(0, rows).squeeze(0)  # (M, 2 O)
        mean, logvar = head.chunk(2, dim=-1)  # (M, O) each: mean in raw units, log-variance normalised
        if not aleatoric:
            return mean[:, : self.obs_dim], mean[:, self.obs_dim]
        z = noise[:, 1:] if per == 1 else noise[:, 1:].unsqueeze(1).expand(G, per, -1).reshape(M, -1)  # (M, O)
        out = mean + (0.5 * self._bound_logvar(logvar)).exp() * out_std * z  # (M, O)
        return out[:, : self.obs_dim], out[:, self.obs_dim]


def gaussian_nll(mean: th.Tensor, logvar: th.Tensor, target: th.Tensor, beta: float = 0.0) -> th.Tensor:
    """(E, b, O) predicted means, log-variances and targets -> (E,) the mean Gaussian NLL, constants dropped; with
    ``beta`` > 0, each element weighted by its predicted variance ** beta, held constant in the gradient (beta-NLL,
    ``EnsembleDynamics``'s ``nll_beta``): at beta = 1 the means get the gradient of the squared error."""
    nll = (mean - target) ** 2 * th.exp(-logvar) + logvar  # (E, b, O)
    if beta > 0.0:
        nll = nll * th.exp(beta * logvar.detach())
    return nll.mean(dim=(1, 2))


def _elite_picks(noise: th.Tensor, n_elites: int) -> th.Tensor:
    """(G, 1 + O) draws -> (G,) elite slots in [0, K): column 0's normal CDF, uniform on [0, 1), times K (NaN: 0)."""
    return (0.5 * (1.0 + th.erf(noise[:, 0] / math.sqrt(2.0))) * n_elites).long().clamp_(0, n_elites - 1)


def _elite_pick_on_host(u: float, n_elites: int) -> int:
    """:func:`_elite_picks` for one draw's column-0 value ``u``, in Python: no tensor op."""
    if u != u:  # NaN, as the tensor formula's clamp leaves it
        return 0
    return min(int(0.5 * (1.0 + math.erf(u / math.sqrt(2.0))) * n_elites), n_elites - 1)


def _elite_head(layers: list[tuple[th.Tensor, th.Tensor]], x: th.Tensor) -> th.Tensor:
    """One elite's MLP on rows ``x`` (R, D) from its per-layer (in, out) weights and (1, out) biases: (R, 2 O)."""
    h = x
    for weight, bias in layers[:-1]:
        h = F.silu(th.addmm(bias, h, weight))
    return th.addmm(layers[-1][1], h, layers[-1][0])


def host_reads_free(device: th.device) -> bool:
    """Whether reading a tensor's value on the host costs nothing (no wait for the device): on the CPU."""
    return device.type == "cpu"


def _note_fitted(module: ProbabilisticEnsemble, incompatible_keys: Any) -> None:
    """``load_state_dict`` post-hook of :class:`ProbabilisticEnsemble`: its host copy of ``n_fits > 0``, and the elite
    cache's inputs gathered again (``assign=True`` replaces the tensors)."""
    module.fitted = bool(module.n_fits > 0)
    module._cache_inputs = None


class EnsembleDynamics(OnboardModel):
    """The ensemble behind the planner's interface, with its training loop on real data (D2).

    :param obs_dim: S
    :param action_dim: A
    :param termination_fn: batched ``(obs, actions, next_obs) -> bool`` for the env
    :param device: torch device of the networks
    :param learning_rate: Adam learning rate
    :param weight_decay: L2 penalty (Adam ``weight_decay``)
    :param batch_size: minibatch size of model training
    :param holdout_ratio: share of the sampled data kept out for validation / early stopping / elite choice
    :param max_holdout: cap on the held-out set
    :param max_epochs: epochs per fit at most
    :param patience: stop after this many epochs without a 1% improvement of the held-out loss
    :param updates_per_fit: gradient steps per fit at most, whatever the data size, so each refit costs about the
        same; fits are warm-started, and the first one, from scratch, may take five times as many
    :param max_train_samples: each fit trains on a fresh random subset of D2 of at most this size, which bounds
        the cost of a fit on long runs; None uses all of D2 every time
    :param bootstrap: each member trains on its own bootstrap resample of the training split (drawn once per fit)
        instead of a reshuffle of the same data
    :param aleatoric_noise: True: imagined steps sample the chosen elite's Gaussian (PETS's TS1); False (the default,
        by measurement in docs/benchmarks.md): its mean prediction
    :param nll_beta: beta in [0, 1] of the training loss, the beta-NLL of Seitzer et al. (ICLR 2022): each output's
        Gaussian NLL weighted by its predicted variance to the power beta, the weight held constant in the gradient.
        1 (the default, by measurement in docs/benchmarks.md, table R) gives the means the gradient of a squared
        error, so outputs whose variance the model shrinks (contact forces that are nearly always 0) no longer
        dominate the shared layers and starve the others of their fit; 0 is the plain NLL, the default before those
        measurements (CHANGELOG.md). The held-out loss is the plain NLL either way
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        termination_fn: TerminationFn,
        device: th.device | str = "cpu",
        n_members: int = 7,
        n_elites: int = 5,
        hidden_size: int = 200,
        n_layers: int = 4,
        learning_rate: float = 1e-3,
        weight_decay: float = 1e-5,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 2000,
        max_epochs: int = 50,
        patience: int = 5,
        updates_per_fit: int = 100,
        max_train_samples: int | None = 10_000,
        bootstrap: bool = False,
        aleatoric_noise: bool = False,
        nll_beta: float = 1.0,
    ) -> None:
        if not is_real(nll_beta) or not 0.0 <= nll_beta <= 1.0:
            raise ValueError(f"dynamics_kwargs: nll_beta must be a number in [0, 1], got {nll_beta!r}")
        if not is_real(holdout_ratio) or not 0.0 < holdout_ratio < 1.0:
            raise ValueError(f"dynamics_kwargs: holdout_ratio must be in (0, 1), got {holdout_ratio!r}")
        integers = dict(
            n_members=n_members,
            n_elites=n_elites,
            hidden_size=hidden_size,
            n_layers=n_layers,
            batch_size=batch_size,
            max_holdout=max_holdout,
            max_epochs=max_epochs,
            patience=patience,
            updates_per_fit=updates_per_fit,
            max_train_samples=1 if max_train_samples is None else max_train_samples,
        )
        for name, value in integers.items():
            if not is_int(value) or value < 1:
                raise ValueError(f"dynamics_kwargs: {name} must be an integer >= 1, got {value!r}")
        for name, number, low_ok in (("learning_rate", learning_rate, False), ("weight_decay", weight_decay, True)):
            if not is_real(number) or not (number >= 0 if low_ok else number > 0):
                raise ValueError(f"dynamics_kwargs: {name} must be a number {'>= 0' if low_ok else '> 0'}, got {number!r}")
        self.ensemble = ProbabilisticEnsemble(obs_dim, action_dim, n_members, n_elites, hidden_size, n_layers).to(device)
        self.optimizer = th.optim.Adam(
            self.ensemble.parameters(), lr=learning_rate, weight_decay=weight_decay, fused=fused_adam_supported(device) or None
        )
        self.termination_fn = termination_fn
        self.batch_size, self.holdout_ratio, self.max_holdout = batch_size, holdout_ratio, max_holdout
        self.max_epochs, self.patience, self.max_train_samples = max_epochs, patience, max_train_samples
        self.updates_per_fit = updates_per_fit
        self.bootstrap, self.aleatoric_noise = bool(bootstrap), bool(aleatoric_noise)
        self.nll_beta = float(nll_beta)
        self.last_losses: dict[str, float] = {}
        #: (mean, std) of a VecNormalize the agent's observations went through, set by the agent before planning:
        #: the termination functions read raw observations (obs * std + mean). None: observations are raw.
        self.obs_normalization: tuple[th.Tensor, th.Tensor] | None = None

    saved_state = ("ensemble", "optimizer")
    shape_kwargs = ("n_members", "n_elites", "hidden_size", "n_layers")

    def set_obs_normalization(self, stats: tuple[th.Tensor, th.Tensor] | None) -> None:
        self.obs_normalization = stats

    def reset(self, obs: th.Tensor) -> th.Tensor:
        return obs.to(self.ensemble.in_mean.dtype)

    @property
    def noise_dim(self) -> int:  # type: ignore[override]
        return self.ensemble.obs_dim + 2  # the elite choice, then S + 1 aleatoric draws

    def step(self, state: th.Tensor, actions: th.Tensor, noise: th.Tensor | None = None) -> ModelStep:
        delta, reward = self.ensemble.sample(state, actions, noise, self.aleatoric_noise)
        next_obs = state + delta  # (M, S)
        if self.obs_normalization is None:
            terminated = self.termination_fn(state, actions, next_obs)
        else:
            mean, std = self.obs_normalization
            terminated = self.termination_fn(state * std + mean, actions, next_obs * std + mean)
        return ModelStep(next_obs, next_obs, reward, terminated)

    def ready(self) -> bool:
        return self.ensemble.fitted

    def diagnostics(self) -> dict[str, float]:
        return dict(self.last_losses)

    # ------------------------------------------------------------------ training
    def _nll(self, x: th.Tensor, y: th.Tensor, beta: float = 0.0) -> th.Tensor:
        """Gaussian NLL per member of the ensemble's prediction: (E, b, D), (E, b, O) normalised -> (E,)."""
        mean, logvar = self.ensemble(x)
        return gaussian_nll(mean, logvar, y, beta)

    def fit_arrays(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray) -> dict[str, float]:
        """Train on transitions given as flat arrays (n, S), (n, A), (n, S), (n,); returns the losses."""
        model, device = self.ensemble, self.ensemble.in_mean.device
        x_all = th.as_tensor(np.concatenate([obs, actions], axis=1), dtype=th.float32, device=device)  # (n, D)
        y_all = th.as_tensor(np.concatenate([next_obs - obs, rewards[:, None]], axis=1), dtype=th.float32, device=device)
        keep = th.isfinite(x_all).all(dim=1) & th.isfinite(y_all).all(dim=1)
        x_all, y_all = x_all[keep], y_all[keep]
        n = x_all.shape[0]
        if n < 2:
            return {}
        order = th.randperm(n, device=device)
        n_hold = min(max(1, int(n * self.holdout_ratio)), self.max_holdout, n - 1)
        hold, train = order[:n_hold], order[n_hold:]
        with th.no_grad():
            model.in_mean.copy_(x_all[train].mean(0))
            model.in_std.copy_(normalising_std(x_all[train]))
            model.out_mean.copy_(y_all[train].mean(0))
            model.out_std.copy_(normalising_std(y_all[train]))
        y_norm = (y_all - model.out_mean) / model.out_std  # (n, O)
        x_hold, y_hold = x_all[hold], y_norm[hold]
        E, n_train = model.n_members, train.shape[0]

        def holdout_mse() -> th.Tensor:
            with th.no_grad():
                mean, _ = model(x_hold.unsqueeze(0).expand(E, -1, -1))
                return ((mean - y_hold) ** 2).mean(dim=(1, 2))  # (E,)

        best, since_best, epochs, train_loss = holdout_mse(), 0, 0, float("nan")
        first = int(model.n_fits) == 0
        budget = self.updates_per_fit * (5 if first else 1)
        # The first fit, from scratch, is bounded by its update budget and patience, not by max_epochs: on the
        # first 1000 samples an epoch is a handful of updates.
        max_epochs = budget if first else self.max_epochs
        # (E, n_train) each member's sample of the training split: a bootstrap resample, or the split itself
        members = train[th.randint(n_train, (E, n_train), device=device)] if self.bootstrap else train.expand(E, -1)
        updates = 0
        for _ in range(max_epochs):
            if updates >= budget:
                break
            # Each member sees its own shuffle of its sample.
            perm = members.gather(1, th.argsort(th.rand(E, n_train, device=device), dim=1))  # (E, n_train)
            losses: list[th.Tensor] = []  # kept on the device, read once per epoch
            for start in range(0, n_train, self.batch_size):
                idx = perm[:, start : start + self.batch_size]  # (E, b)
                loss = self._nll(x_all[idx], y_norm[idx], self.nll_beta).sum()
                loss = loss + 0.01 * (model.max_logvar.sum() - model.min_logvar.sum())
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                losses.append(loss.detach())
                updates += 1
                if updates >= budget:
                    break
            train_loss, epochs = float(np.mean(th.stack(losses).tolist())) / E, epochs + 1
            mse = holdout_mse()
            improved = (best - mse) / best.abs().clamp_min(1e-12) > 0.01
            best = th.where(improved, mse, best)
            since_best = 0 if bool(improved.any()) else since_best + 1
            if since_best >= self.patience:
                break
        mse = holdout_mse()
        with th.no_grad():
            model.elites.copy_(th.argsort(mse)[: len(model.elites)])
            model.n_fits += 1
            model.fitted = True
            val_nll = self._nll(x_hold.unsqueeze(0).expand(E, -1, -1), y_hold.unsqueeze(0).expand(E, -1, -1))
        # Fused Adam writes the weights without moving their version counters: drop the sampling copy explicitly.
        model._elite_cache.invalidate()
        self.last_losses = {
            "train_loss": train_loss,
            "val_loss": float(val_nll[model.elites].mean()),
            "val_mse": float(mse[model.elites].mean()),
            "epochs": float(epochs),
            "updates": float(updates),
            "n_samples": float(n),
        }
        return self.last_losses

    def fit(self, replay_buffer: Any, logger: Any = None, vec_normalize_env: Any = None) -> None:
        """Train on (a random subset of) the real replay buffer D2, in the agent's observation space."""
        size = replay_buffer.buffer_size if replay_buffer.full else replay_buffer.pos
        if size < 2:
            return
        n_envs = replay_buffer.n_envs
        flat = np.arange(size * n_envs)
        if replay_buffer.optimize_memory_usage:
            # observations[t + 1] is the next observation only within an episode: at an episode's end it holds the
            # next episode's reset observation, and once the ring is full, row ``pos`` was just overwritten.
            valid = replay_buffer.dones[:size].reshape(-1) == 0
            if replay_buffer.full:
                valid[replay_buffer.pos * n_envs : (replay_buffer.pos + 1) * n_envs] = False
            flat = flat[valid]
        if self.max_train_samples is not None and flat.size > self.max_train_samples:
            flat = np.random.choice(flat, self.max_train_samples, replace=False)
        t, e = flat // n_envs, flat % n_envs
        obs = replay_buffer.observations[t, e].reshape(len(flat), -1)
        next_obs = next_observations(replay_buffer, t, e).reshape(len(flat), -1)
        actions = replay_buffer.actions[t, e].reshape(len(flat), -1)
        rewards = replay_buffer.rewards[t, e].reshape(-1)
        if vec_normalize_env is not None:
            # Plan in the space the agent sees: normalised observations and rewards, as SAC trains on.
            obs, next_obs = vec_normalize_env.normalize_obs(obs), vec_normalize_env.normalize_obs(next_obs)
            rewards = vec_normalize_env.normalize_reward(rewards)
        losses = self.fit_arrays(obs, actions, next_obs, rewards)
        if logger is not None:
            for key, value in losses.items():
                logger.record(f"dynamics/{key}", value)
