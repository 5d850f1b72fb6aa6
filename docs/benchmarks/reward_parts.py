"""Where a planner's return differs from its actor's: the env's reward parts and the actions, on the same episodes.

    PYTHONPATH=. python docs/benchmarks/reward_parts.py CHECKPOINT.zip ENV_ID [EPISODES]

Plays EPISODES (default 2) episodes from reset seeds 10000, 10001, ... with the saved planner
(``model.predict(obs, deterministic=True)``) and with its actor alone (``model.policy.predict``), on ``ENV_ID``'s dense
reward (a sparse id in ``mode="dense"``), and prints per episode the return, the length, the sum of every numeric
``info`` entry whose name holds "reward", "penalty" or "cost" (Gymnasium's MuJoCo envs report their reward's parts
there), the mean |action| and the mean |a_t - a_{t-1}| over the episode (all action dimensions).
"""

import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.envs import dense_eval_kwargs

PART_WORDS = ("reward", "penalty", "cost")


def play(model: VSMBRL, env: gym.Env, seed: int, planner: bool) -> dict[str, float]:
    """One episode's return, length, summed reward parts and action statistics."""
    obs, _ = env.reset(seed=seed)
    th.manual_seed(seed)
    parts: dict[str, float] = {}
    actions, total = [], 0.0
    while True:
        agent = model if planner else model.policy
        action, _ = agent.predict(obs, deterministic=True)
        actions.append(np.asarray(action, dtype=np.float64).ravel())
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        for key, value in info.items():
            if any(word in key for word in PART_WORDS) and isinstance(value, (int, float, np.floating)):
                parts[key] = parts.get(key, 0.0) + float(value)
        if terminated or truncated:
            break
    a = np.stack(actions)  # (T, A)
    jitter = float(np.abs(np.diff(a, axis=0)).mean()) if len(a) > 1 else 0.0
    return {"return": total, "length": float(len(a)), **parts, "mean |a|": float(np.abs(a).mean()), "mean |da|": jitter}


def main() -> None:
    path, env_id = sys.argv[1], sys.argv[2]
    n = int(sys.argv[3]) if len(sys.argv) > 3 else 2
    th.set_num_threads(1)
    model = VSMBRL.load(path, device="cpu")
    env = gym.make(env_id, **dense_eval_kwargs(env_id))
    for k in range(n):
        for planner in (True, False):
            row = play(model, env, 10_000 + k, planner)
            cells = ", ".join(f"{key} {value:.3f}" for key, value in row.items())
            print(f"episode {k} {'planner' if planner else 'actor'}: {cells}", flush=True)


if __name__ == "__main__":
    main()
