import copy
import pickle

import numpy as np
import pytest
import torch as th

import sb3_vsmbrl.dynamics.ensemble as ensemble_module
from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics, EnsembleLinear, ProbabilisticEnsemble
from sb3_vsmbrl.envs.termination import never_terminates


def linear_system(n, rng):
    """s' = s + 0.1 * (W a + s @ R), r = sum(s) - a_0^2: a smooth known system."""
    W = np.array([[1.0, 0.0], [0.5, -1.0], [0.0, 2.0]])
    R = np.array([[0.0, 0.2, 0.0], [-0.2, 0.0, 0.1], [0.0, -0.1, 0.0]])
    s = rng.uniform(-1, 1, size=(n, 3))
    a = rng.uniform(-1, 1, size=(n, 2))
    nxt = s + 0.1 * (a @ W.T + s @ R)
    r = s.sum(1) - a[:, 0] ** 2
    return s.astype(np.float32), a.astype(np.float32), nxt.astype(np.float32), r.astype(np.float32)


def test_ensemble_layer_is_one_batched_matmul():
    layer = EnsembleLinear(4, 3, 5)
    assert layer.weight.shape == (4, 3, 5)
    x = th.randn(4, 7, 3)
    expected = th.stack([x[e] @ layer.weight[e] + layer.bias[e] for e in range(4)])
    assert th.allclose(layer(x), expected, atol=1e-6)


def test_normalisers_are_saved_in_the_state_dict():
    keys = ProbabilisticEnsemble(3, 2).state_dict().keys()
    assert {"in_mean", "in_std", "out_mean", "out_std", "elites", "n_fits"} <= set(keys)


def test_ensemble_fits_a_known_system():
    th.manual_seed(0)
    rng = np.random.default_rng(0)
    model = EnsembleDynamics(
        3,
        2,
        never_terminates,
        n_members=4,
        n_elites=2,
        hidden_size=64,
        n_layers=2,
        max_epochs=60,
        patience=60,
        learning_rate=3e-3,
        max_train_samples=None,
    )
    assert not model.ready()
    losses = model.fit_arrays(*linear_system(3000, rng))
    assert model.ready() and np.isfinite(losses["train_loss"]) and np.isfinite(losses["val_loss"])
    # ready() reads a host flag that load_state_dict keeps in step with the saved n_fits, both ways
    fresh = EnsembleDynamics(3, 2, never_terminates, n_members=4, n_elites=2, hidden_size=64, n_layers=2)
    unfitted = copy.deepcopy(fresh.ensemble.state_dict())
    fresh.ensemble.load_state_dict(model.ensemble.state_dict())
    assert fresh.ready()
    fresh.ensemble.load_state_dict(unfitted)
    assert not fresh.ready() and copy.deepcopy(model).ready() and pickle.loads(pickle.dumps(model.ensemble)).fitted
    # an ensemble pickled before the flag existed gets it, and the hook, from its n_fits
    state = copy.deepcopy(model.ensemble).__getstate__()
    state = {**state, "_load_state_dict_post_hooks": type(state["_load_state_dict_post_hooks"])()}
    del state["fitted"]
    old = ProbabilisticEnsemble.__new__(ProbabilisticEnsemble)
    old.__setstate__(state)
    assert old.fitted
    old.load_state_dict(unfitted)
    assert not old.fitted
    s, a, nxt, r = linear_system(500, rng)
    with th.no_grad():
        mean, _ = model.ensemble(th.cat([th.tensor(s), th.tensor(a)], 1).unsqueeze(0).expand(4, -1, -1))
        pred = mean[model.ensemble.elites].mean(0) * model.ensemble.out_std + model.ensemble.out_mean
    delta_err = (pred[:, :3] - th.tensor(nxt - s)).abs().max().item()
    reward_err = (pred[:, 3] - th.tensor(r)).abs().max().item()
    # The deltas span about ±0.3 and the reward about ±4: errors well below 5% of those ranges.
    assert delta_err < 0.015, delta_err
    assert reward_err < 0.2, reward_err

    # TS1 sampling stays near the mean and is a function of the given draws.
    step = lambda seed: model.step(  # noqa: E731
        th.tensor(s[:8]), th.tensor(a[:8]), th.randn(8, model.noise_dim, generator=th.Generator().manual_seed(seed))
    )
    first, again = step(3), step(3)
    assert th.equal(first.obs, again.obs) and th.equal(first.reward, again.reward)
    assert (first.obs - th.tensor(nxt[:8])).abs().max() < 0.1
    assert not first.terminated.any()


def test_fit_skips_non_finite_transitions():
    rng = np.random.default_rng(1)
    s, a, nxt, r = linear_system(200, rng)
    nxt[::7] = np.nan
    r[::11] = np.inf
    model = EnsembleDynamics(3, 2, never_terminates, n_members=2, n_elites=1, hidden_size=16, n_layers=1, max_epochs=2)
    losses = model.fit_arrays(s, a, nxt, r)
    assert np.isfinite(losses["train_loss"]) and losses["n_samples"] < 200
    assert all(th.isfinite(p).all() for p in model.ensemble.parameters())


def _replayed_sample(ens, obs, act, noise):
    """What sample() must return, from each row's chosen elite run through the full (unfolded) forward pass."""
    M, K, G = obs.shape[0], len(ens.elites), noise.shape[0]
    with th.no_grad():
        mean, logvar = ens(th.cat([obs, act], 1).unsqueeze(0).expand(ens.n_members, -1, -1))
    # Group g (rows g*M/G .. (g+1)*M/G - 1) uses draw g: its elite from the normal CDF of column 0, then the rest.
    rows_noise = noise.repeat_interleave(M // G, dim=0)  # (M, 1 + O)
    slot = (0.5 * (1 + th.erf(rows_noise[:, 0] / 2**0.5)) * K).long().clamp(0, K - 1)
    member = ens.elites[slot]
    rows = th.arange(M)
    return (mean[member, rows] + (0.5 * logvar[member, rows]).exp() * rows_noise[:, 1:]) * ens.out_std + ens.out_mean


@pytest.mark.parametrize("host_reads", [True, False])
@pytest.mark.parametrize("groups", [1, 2, 7, 70])
def test_ts1_uses_the_elites_exactly(groups, host_reads, monkeypatch):
    """sample() must equal running the chosen elite's own network on each row, for one draw shared by all rows and
    for many groups: on the CPU each drawn elite on its own rows; where host reads cost (an accelerator), gathered
    weights per group up to GATHER_GROUPS, then every elite on every row and a gather. And follow weight changes."""
    monkeypatch.setattr(ensemble_module, "host_reads_free", lambda device: host_reads)
    th.manual_seed(0)
    ens = ProbabilisticEnsemble(3, 2, n_members=4, n_elites=2, hidden_size=8, n_layers=2)
    ens.elites.copy_(th.tensor([3, 1]))
    # Non-trivial normalisers: sampling folds them into the cached elite weights.
    ens.in_mean.copy_(th.randn(5))
    ens.in_std.copy_(th.rand(5) + 0.5)
    ens.out_mean.copy_(th.randn(4))
    ens.out_std.copy_(th.rand(4) + 0.5)
    obs, act = th.randn(140, 3), th.randn(140, 2)
    noise = th.randn(groups, 1 + 4, generator=th.Generator().manual_seed(5))
    for _ in range(2):
        delta, reward = ens.sample(obs, act, noise)
        expected = _replayed_sample(ens, obs, act, noise)
        assert th.allclose(delta, expected[:, :3], atol=1e-5) and th.allclose(reward, expected[:, 3], atol=1e-5)
        with th.no_grad():  # in-place changes of weights and normalisers must reach the cached elite weights
            ens.hidden[0].weight.add_(0.5)
            ens.in_std.mul_(2.0)
            ens.out_mean.add_(1.0)


def test_one_draw_picks_the_elite_the_tensor_formula_picks():
    """With one draw for all rows the CPU picks the elite on the host: the same slot as the batched formula on each
    side of every slot boundary, and at NaN (slot 0) and +-inf (the last and the first)."""
    from statistics import NormalDist

    th.manual_seed(2)
    K = 5
    ens = ProbabilisticEnsemble(3, 2, n_members=6, n_elites=K, hidden_size=8, n_layers=2)
    ens.elites.copy_(th.tensor([5, 0, 3, 1, 4]))
    obs, act = th.randn(4, 3), th.randn(4, 2)
    edges = [NormalDist().inv_cdf(k / K) for k in range(1, K)]
    for z in [*(e + d for e in edges for d in (-1e-3, 1e-3)), 0.0, -8.0, 8.0, float("nan"), float("inf"), -float("inf")]:
        noise = th.zeros(1, 1 + 4)
        noise[0, 0] = z
        delta, reward = ens.sample(obs, act, noise)
        expected = _replayed_sample(ens, obs, act, noise)
        assert th.allclose(delta, expected[:, :3], atol=1e-5) and th.allclose(reward, expected[:, 3], atol=1e-5), z
        assert int(ensemble_module._elite_picks(noise, K)[0]) == (0 if z != z else min(int(NormalDist().cdf(z) * K), K - 1))


def test_many_groups_with_an_elite_no_row_picks():
    """On the CPU's per-elite path, an elite that no row draws is skipped and every row still gets its own."""
    th.manual_seed(1)
    ens = ProbabilisticEnsemble(3, 2, n_members=3, n_elites=3, hidden_size=8, n_layers=2)
    obs, act = th.randn(80, 3), th.randn(80, 2)
    noise = th.randn(80, 1 + 4, generator=th.Generator().manual_seed(3))
    noise[:, 0] = th.where(noise[:, 0] > 0, 3.0, -3.0)  # slots 0 and 2 only
    delta, reward = ens.sample(obs, act, noise)
    expected = _replayed_sample(ens, obs, act, noise)
    assert th.allclose(delta, expected[:, :3], atol=1e-5) and th.allclose(reward, expected[:, 3], atol=1e-5)


def test_sampling_follows_replaced_tensors():
    """Tensors replaced rather than written in place (``load_state_dict(assign=True)``, ``double()``, a new
    parameter) can carry the old ones' version counts: the cached elite weights must follow them all the same."""
    th.manual_seed(0)
    make = lambda: ProbabilisticEnsemble(3, 2, n_members=3, n_elites=2, hidden_size=8, n_layers=2)  # noqa: E731
    ens, other = make(), make()
    obs, act = th.randn(6, 3), th.randn(6, 2)
    noise = th.randn(1, 1 + 4, generator=th.Generator().manual_seed(2))
    ens.sample(obs, act, noise)  # fills the cache
    ens.load_state_dict(other.state_dict(), assign=True)
    assert th.equal(ens.sample(obs, act, noise)[0], other.sample(obs, act, noise)[0])
    ens.double()
    delta, _ = ens.sample(obs.double(), act.double(), noise.double())
    expected = _replayed_sample(ens, obs.double(), act.double(), noise.double())
    assert delta.dtype == th.float64 and th.allclose(delta, expected[:, :3])
    ens.float()
    ens.out_std = th.full((4,), 2.0)  # a buffer replaced by assignment
    assert th.allclose(ens.sample(obs, act, noise)[0], _replayed_sample(ens, obs, act, noise)[:, :3], atol=1e-5)


def test_sampling_follows_every_refit():
    """The optimizer (fused Adam where torch has it) must not leave the cached elite weights stale."""
    rng = np.random.default_rng(3)
    model = EnsembleDynamics(3, 2, never_terminates, n_members=3, n_elites=2, hidden_size=16, n_layers=2, max_epochs=3)
    obs, act = th.randn(9, 3), th.randn(9, 2)
    noise = th.randn(9, model.noise_dim, generator=th.Generator().manual_seed(1))
    for _ in range(3):
        model.fit_arrays(*linear_system(400, rng))
        with th.inference_mode():
            delta, reward = model.ensemble.sample(obs, act, noise)
        expected = _replayed_sample(model.ensemble, obs, act, noise)
        assert th.allclose(delta, expected[:, :3], atol=1e-5) and th.allclose(reward, expected[:, 3], atol=1e-5)


def test_constant_columns_are_not_blown_up_by_normalisation():
    # A column that is 0 throughout training (a limit force) and then non-zero must give finite, sane errors.
    rng = np.random.default_rng(2)
    s, a, nxt, r = linear_system(600, rng)
    s[:, 2] = nxt[:, 2] = 0.0
    model = EnsembleDynamics(3, 2, never_terminates, n_members=2, n_elites=1, hidden_size=16, n_layers=1, max_epochs=3)
    model.fit_arrays(s, a, nxt, r)
    assert model.ensemble.in_std[2] == 1.0 and model.ensemble.out_std[2] == 1.0
    probe = th.tensor(s[:4])
    probe[:, 2] = 5.0
    out = model.step(probe, th.tensor(a[:4]))
    assert th.isfinite(out.obs).all() and (out.obs[:, :2] - probe[:, :2]).abs().max() < 5.0


@pytest.mark.parametrize("beta", [0.0, 0.5, 1.0])
def test_beta_nll_in_closed_form(beta):
    """beta-NLL: the loss is the Gaussian NLL weighted by the variance ** beta, the weight a constant in the gradient,
    so d/d mean = 2 (mean - y) var ** (beta - 1) and d/d logvar = (1 - (mean - y) ** 2 / var) var ** beta, per element
    over the b * O elements of a member; beta = 0 is the plain NLL, beta = 1 the squared error's gradient for the means."""
    g = th.Generator().manual_seed(0)
    mean, logvar, y = (th.randn(2, 3, 4, generator=g, dtype=th.float64) for _ in range(3))
    mean.requires_grad_(True)
    logvar.requires_grad_(True)
    loss = ensemble_module.gaussian_nll(mean, logvar, y, beta)
    var, err, n = logvar.detach().exp(), (mean - y).detach(), 3 * 4
    assert loss.shape == (2,)
    th.testing.assert_close(loss.detach(), ((err**2 / var + logvar.detach()) * var**beta).mean(dim=(1, 2)))
    loss.sum().backward()
    th.testing.assert_close(mean.grad, 2 * err * var ** (beta - 1) / n)
    th.testing.assert_close(logvar.grad, (1 - err**2 / var) * var**beta / n)


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan"), True, np.bool_(True), "1", np.float32(1.5)])
def test_nll_beta_is_checked(bad):
    with pytest.raises(ValueError, match=r"dynamics_kwargs: nll_beta must be a number in \[0, 1\]"):
        EnsembleDynamics(3, 2, never_terminates, nll_beta=bad)


def test_numpy_scalars_are_numbers():
    """NumPy's scalars pass the checks as Python's numbers do (a config read with NumPy gives them)."""
    model = EnsembleDynamics(
        3, 2, never_terminates, nll_beta=np.float32(0.5), learning_rate=np.float64(1e-3), holdout_ratio=np.float32(0.2)
    )
    assert model.nll_beta == 0.5 and isinstance(model.nll_beta, float)


def test_nll_beta_trains_the_ensemble_with_its_loss(monkeypatch):
    """A fit passes ``nll_beta`` to every training loss and reports the plain NLL on the held-out split."""
    seen: list[float] = []
    original = ensemble_module.gaussian_nll

    def spy(mean, logvar, target, beta=0.0):
        seen.append(beta)
        return original(mean, logvar, target, beta)

    monkeypatch.setattr(ensemble_module, "gaussian_nll", spy)
    small = dict(n_members=2, n_elites=1, hidden_size=16, n_layers=1, max_epochs=2)
    model = EnsembleDynamics(3, 2, never_terminates, nll_beta=0.0, **small)
    model_b = EnsembleDynamics(3, 2, never_terminates, **small)  # the default: beta-NLL at beta = 1
    data = linear_system(600, np.random.default_rng(3))
    model_b.fit_arrays(*data)
    assert seen and set(seen) == {1.0, 0.0} and seen[-1] == 0.0  # training at beta, the held-out loss plain
    seen.clear()
    losses = model.fit_arrays(*data)
    assert set(seen) == {0.0} and all(np.isfinite(v) for v in losses.values())
