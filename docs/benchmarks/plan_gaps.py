"""How far a deterministic plan's chosen candidate beats the policy's mean candidate, step by step.

    PYTHONPATH=. python docs/benchmarks/plan_gaps.py CHECKPOINT.zip ENV_ID

Plays one episode from reset seed 10000 with the saved planner (``model.predict(obs, deterministic=True)``) on
``ENV_ID``'s dense reward (a sparse id in ``mode="dense"``) and, at every step, reads the plan's scores: candidate 0
is the policy's mean action, so ``best != 0`` is an override. Prints the return, the share of overrides, the median
score of the mean candidate S_0, and percentiles of the overrides' gaps S_best - S_0, absolute and relative to
|S_0|: what a selection rule keyed on the scores would have to tell apart.
"""

import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.envs import dense_eval_kwargs


def main() -> None:
    path, env_id = sys.argv[1], sys.argv[2]
    th.set_num_threads(1)
    model = VSMBRL.load(path, device="cpu")
    env = gym.make(env_id, **dense_eval_kwargs(env_id))
    obs, _ = env.reset(seed=10_000)
    gaps, base, overrides, total = [], [], [], 0.0
    while True:
        with th.no_grad():
            plan = model.plan(th.as_tensor(obs[None], dtype=th.float32), deterministic=True)
        scores, best = plan.scores[0].numpy(), int(plan.best[0])  # (N,), the chosen candidate
        gaps.append(float(scores[best] - scores[0]))
        base.append(float(scores[0]))
        overrides.append(best != 0)
        action, _ = model.predict(obs, deterministic=True)  # the same plan (deterministic plans are seeded alike)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += float(reward)
        if terminated or truncated:
            break
    gap, s0, over = np.array(gaps), np.array(base), np.array(overrides)
    print(f"return {total:.1f}, {len(gap)} steps, overrides {over.mean():.3f}, median S_0 {np.median(s0):.4g}")
    if over.any():
        rel = gap[over] / np.maximum(np.abs(s0[over]), 1e-8)
        for name, values in (("gap", gap[over]), ("gap / |S_0|", rel)):
            p10, p50, p90, p99 = np.percentile(values, [10, 50, 90, 99])
            print(f"  overrides' {name}: p10 {p10:.3g}, median {p50:.3g}, p90 {p90:.3g}, p99 {p99:.3g}")


if __name__ == "__main__":
    main()
