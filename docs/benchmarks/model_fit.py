"""How well the learned ensemble fits an env's dynamics, off-line, with a given training loss.

    python docs/benchmarks/model_fit.py ENV_ID NLL_BETA [FITS]

Collects 5 000 transitions with Gaussian actions (std 0.3, clipped; seed 0) for training and 1 000 more (seed 1) as
fresh data, fits ``EnsembleDynamics`` with its defaults and ``nll_beta=NLL_BETA`` FITS times (default 2; warm-started,
as VSMBRL refits it), and after each fit prints the fit's own held-out MSE (``val_mse``, what ``diagnostics.csv``
logs as ``model_val_mse``) and the elites' MSE on the fresh data in normalised units (1.0 is no better than the mean
change): over the observation dims, the reward, and for Ant-v5 over qpos[2:] (13 dims), qvel (14) and the contact
forces (78) apart. One torch thread, torch seed 0.
"""

import sys
import time

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics
from sb3_vsmbrl.envs.termination import get_termination_fn


def collect(env: gym.Env, n: int, seed: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    obs, actions, next_obs, rewards = [], [], [], []
    o, _ = env.reset(seed=seed)
    for _ in range(n):
        a = np.clip(0.3 * rng.standard_normal(env.action_space.shape), -1.0, 1.0)
        o2, r, terminated, truncated, _ = env.step(a)
        obs.append(o), actions.append(a), next_obs.append(o2), rewards.append(r)
        o = env.reset()[0] if terminated or truncated else o2
    return tuple(np.asarray(x, dtype=np.float32) for x in (obs, actions, next_obs, rewards))


def fresh_mse(model: EnsembleDynamics, data: tuple[np.ndarray, ...]) -> np.ndarray:
    """(O,) the elites' mean squared error per output (S observation deltas, then the reward), normalised."""
    ens = model.ensemble
    obs, actions, next_obs, rewards = (th.as_tensor(x) for x in data)
    x = th.cat([obs, actions], dim=1)
    y = (th.cat([next_obs - obs, rewards[:, None]], dim=1) - ens.out_mean) / ens.out_std
    with th.no_grad():
        mean, _ = ens(x.unsqueeze(0).expand(ens.n_members, -1, -1))
    return ((mean[ens.elites] - y) ** 2).mean(dim=(0, 1)).numpy()


def main(env_id: str, nll_beta: float, fits: int = 2) -> None:
    th.set_num_threads(1)
    th.manual_seed(0)
    env, rng = gym.make(env_id), np.random.default_rng(0)
    train, fresh = collect(env, 5000, 0, rng), collect(env, 1000, 1, rng)
    obs_dim, action_dim = train[0].shape[1], train[1].shape[1]
    model = EnsembleDynamics(obs_dim, action_dim, get_termination_fn(env_id), nll_beta=nll_beta)
    start = time.time()
    for k in range(fits):
        losses = model.fit_arrays(*train)
        mse = fresh_mse(model, fresh)
        parts = f"obs {mse[:-1].mean():.3f} reward {mse[-1]:.3f}"
        if env_id == "Ant-v5":
            parts += f" (qpos {mse[:13].mean():.3f} qvel {mse[13:27].mean():.3f} contact forces {mse[27:105].mean():.3f})"
        print(
            f"{env_id} nll_beta={nll_beta} fit {k + 1}: val_mse {losses['val_mse']:.3f}, {int(losses['updates'])} updates;"
            f" fresh data: {parts}, all {mse.mean():.3f} ({time.time() - start:.0f} s)"
        )


if __name__ == "__main__":
    main(sys.argv[1], float(sys.argv[2]), *(int(a) for a in sys.argv[3:4]))
