"""Where a deterministic planner falls and its actor does not: a saved VSMBRL checkpoint, on a few episodes.

    python docs/benchmarks/trace_episode.py CHECKPOINT.zip [EPISODES] [ENV_ID]

Per episode (reset seeds 10000, 10001, ...): the return of the planner (``model.plan(obs, deterministic=True)``), of
the actor's mean action and of the actor's sampled action, with the share of steps where the plan did not take the
policy's mean candidate. For the first episode where the planner gets less than half its actor's return, the last
30 steps of the planner's episode: the chosen candidate, its score gap over the mean candidate, the critics' Q of
the chosen and of the mean first action, the ensemble's one-step error on the executed action (max over the
observation), the reward, and the first two observation entries (Hopper's height and torso angle).
"""

import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl import VSMBRL


def episode(model: VSMBRL, env: gym.Env, seed: int, mode: str) -> tuple[float, list[dict[str, float]]]:
    """mode: "planner", "mean" (the actor's mean action) or "sampled" (the actor's sampled action)."""
    obs, _ = env.reset(seed=seed)
    th.manual_seed(seed)
    rows, total = [], 0.0
    while True:
        o = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)  # (1, S)
        with th.inference_mode():
            plan = model.plan(o, deterministic=True)
            best = int(plan.best[0])
            if mode == "planner":
                action = plan.actions[0].numpy()
            elif mode == "mean":
                action = plan.policy_mean[0].numpy()
            else:
                action = model.actor(o, deterministic=False)[0].numpy()
            predicted = plan.rollout.next_obs[0, 0, best].numpy()  # (S,) the model's s_1 for the chosen a_0
            q_first = plan.rollout.q_values[0, 0].numpy()  # (N,) Q(s_0, a_0) of each candidate
            gap = float(plan.scores[0, best] - plan.scores[0, 0])
        next_obs, reward, terminated, truncated, _ = env.step(model.policy.unscale_action(np.clip(action, -1, 1)))
        rows.append(
            dict(best=best, gap=gap, q_best=float(q_first[best]), q_mean=float(q_first[0]),
                 model_err=float(np.abs(predicted - next_obs).max()), reward=float(reward), x0=float(obs[0]), x1=float(obs[1]))
        )  # fmt: skip
        total += float(reward)
        obs = next_obs
        if terminated or truncated:
            return total, rows


def main(path: str, episodes: int = 3, env_id: str = "Hopper-v5") -> None:
    th.set_num_threads(1)
    model = VSMBRL.load(path, device="cpu")
    env = gym.make(env_id)
    traced = False
    for k in range(episodes):
        seed = 10_000 + k
        planner, rows = episode(model, env, seed, "planner")
        mean, _ = episode(model, env, seed, "mean")
        sampled, _ = episode(model, env, seed, "sampled")
        overrides = np.mean([r["best"] != 0 for r in rows])
        print(f"seed {seed}: planner {planner:.1f} ({len(rows)} steps, overrides {overrides:.0%}), actor {mean:.1f}, "
              f"sampled actor {sampled:.1f}")  # fmt: skip
        if not traced and planner < 0.5 * mean:
            traced = True
            for t, r in list(enumerate(rows))[-30:]:
                print(
                    f"  t={t:3d} best={r['best']} gap={r['gap']:7.3f} Q(best)={r['q_best']:7.2f} Q(mean)={r['q_mean']:7.2f} "
                    f"model_err={r['model_err']:6.3f} r={r['reward']:6.3f} obs[0]={r['x0']:5.2f} obs[1]={r['x1']:6.3f}"
                )


if __name__ == "__main__":
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]), *sys.argv[3:4])
