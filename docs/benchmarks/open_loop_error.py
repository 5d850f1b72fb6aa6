"""A saved VSMBRL's learned model, k = 1..K steps from real states: its open-loop error and its elites' disagreement.

    python docs/benchmarks/open_loop_error.py ENV_ID CHECKPOINT.zip [CHECKPOINT.zip ...] [--steps 2000] [--k 8]

The agent's actor (sampled, as in training) runs ``--steps`` steps of the env; from every state it visited the model
is stepped ``--k`` times with the actions taken (``sb3_vsmbrl.dynamics.error``, as ``imagined_error_bound`` measures
it during training). Printed per k, medians over the segments, in units of each observation dim's std over the
collected states: the error of the model's state against the real one, and the elites' disagreement at the model's
state (the RMS over dims of their predictions' std), and for ``--bound`` the imagined horizon between 4 and K that
the error allows.
"""

from __future__ import annotations

import argparse
import warnings

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

import sb3_vsmbrl  # noqa: F401  (registers the sparse envs)
from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.dynamics.error import error_horizon, open_loop_error, recent_segments


def collect(agent: VSMBRL, env_id: str, steps: int, seed: int) -> ReplayBuffer:
    env = gym.make(env_id)
    buffer = ReplayBuffer(steps, env.observation_space, env.action_space, "cpu", handle_timeout_termination=False)
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        with th.no_grad():
            action = agent.policy._predict(th.as_tensor(obs, dtype=th.float32)[None], deterministic=False)[0].numpy()
        nxt, reward, terminated, truncated, _ = env.step(action)
        buffer.add(obs[None], nxt[None], action[None], np.array([reward]), np.array([terminated or truncated]), [{}])
        obs = env.reset()[0] if terminated or truncated else nxt
    return buffer


def disagreement(agent: VSMBRL, obs: np.ndarray, actions: np.ndarray, scale: np.ndarray, seed: int) -> np.ndarray:
    """(M, K): the elites' disagreement at each state of the model's open-loop rollout (a random elite per row and
    step, as the error's rollout)."""
    ens = agent.dynamics_model.ensemble  # type: ignore[union-attr]
    S, K = obs.shape[1], actions.shape[1]
    gen = th.Generator().manual_seed(seed)
    s = th.as_tensor(obs, dtype=th.float32)
    std = th.as_tensor(scale, dtype=th.float32)
    out = []
    with th.no_grad():
        for k in range(K):
            x = th.cat([s, th.as_tensor(actions[:, k], dtype=th.float32)], dim=1)
            mean, _ = ens(x.unsqueeze(0).expand(ens.n_members, -1, -1))  # (E, M, O) normalised
            deltas = mean[ens.elites][..., :S] * ens.out_std[:S] + ens.out_mean[:S]  # (K_e, M, S) raw
            out.append(((deltas.std(0) / std) ** 2).mean(-1).sqrt())
            pick = th.randint(len(ens.elites), (s.shape[0],), generator=gen)
            s = s + deltas[pick, th.arange(s.shape[0])]
    return th.stack(out, 1).numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id")
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--bound", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    th.set_num_threads(1)
    warnings.filterwarnings("ignore")
    print(f"k: {' '.join(f'{k:>6d}' for k in range(1, args.k + 1))}")
    for path in args.checkpoints:
        agent = VSMBRL.load(path, device="cpu")
        buffer = collect(agent, args.env_id, args.steps, args.seed)
        seg = recent_segments(buffer, args.steps, args.k)
        assert seg is not None
        assert agent.dynamics_model is not None
        errors = open_loop_error(agent.dynamics_model, seg, th.Generator().manual_seed(args.seed), "cpu")
        spread = disagreement(agent, seg.obs, seg.actions, seg.scale, args.seed)
        spread = np.array([np.median(spread[seg.valid[:, k], k]) for k in range(args.k)])
        h = error_horizon(errors, args.bound, 4, args.k)
        print(path)
        print(f"   error:        {' '.join(f'{e:6.3f}' for e in errors)}   horizon at bound {args.bound}: {h}")
        print(f"   disagreement: {' '.join(f'{d:6.3f}' for d in spread)}")


if __name__ == "__main__":
    main()
