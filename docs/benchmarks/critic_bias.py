"""Does a saved agent's critic over- or underestimate? Q(s_t, a_t) against the actor's own discounted return.

    python docs/benchmarks/critic_bias.py ENV EPISODES CHECKPOINT.zip [CHECKPOINT.zip ...]

For each checkpoint (a VSMBRL zip, e.g. a run's ``checkpoints/*.zip`` from ``learn --checkpoints``), plays
EPISODES episodes of ENV with the actor alone, sampling its actions as in training (start states from seeds
10 000, 10 001, ...), and compares the critic's min over its twins, Q(s_t, a_t), at every visited state with what
followed: the soft return r_t + sum_{k>=1} gamma^k (r_{t+k} - alpha log pi(a_{t+k} | s_{t+k})), which is what SAC's
critic estimates, and the plain discounted return. The last 300 steps of an episode cut by its time limit are left
out (their returns miss what would have followed). Prints one CSV row per checkpoint: the entropy coefficient,
the states counted, the mean Q, the mean of each return, Q's mean bias against each (positive: overestimation) and
the episodes' mean undiscounted return.
"""

import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl import VSMBRL

TAIL = 300  # steps left out at the end of a truncated episode


def discounted(values: np.ndarray, gamma: float) -> np.ndarray:
    """(T,) per-step values -> (T,) sums of gamma^k values[t + k] over k >= 0."""
    out = np.zeros(len(values))
    acc = 0.0
    for t in reversed(range(len(values))):
        acc = values[t] + gamma * acc
        out[t] = acc
    return out


def bias(env_id: str, episodes: int, path: str) -> str:
    model = VSMBRL.load(path, device="cpu")
    alpha = float(th.exp(model.log_ent_coef.detach())) if model.log_ent_coef is not None else float(model.ent_coef_tensor)
    env = gym.make(env_id)
    q_all, soft_all, plain_all, totals = [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        observations, actions, rewards, log_probs = [], [], [], []
        terminated = truncated = False
        while not (terminated or truncated):
            with th.no_grad():
                o = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)  # (1, S)
                a, log_prob = model.actor.action_log_prob(o)  # (1, A), (1,)
            observations.append(o)
            actions.append(a)
            log_probs.append(float(log_prob))
            obs, reward, terminated, truncated, _ = env.step(model.policy.unscale_action(a.numpy()[0]))
            rewards.append(float(reward))
        totals.append(sum(rewards))
        r = np.array(rewards)  # (T,)
        log_pi = np.array(log_probs)  # (T,)
        soft = discounted(r - alpha * log_pi, model.gamma) + alpha * log_pi  # no entropy term for a_t itself
        keep = len(r) if terminated else max(len(r) - TAIL, 0)
        if keep == 0:
            continue
        with th.no_grad():
            q = th.cat(model.critic(th.cat(observations[:keep]), th.cat(actions[:keep])), dim=1).min(dim=1).values
        q_all.append(q.numpy())
        soft_all.append(soft[:keep])
        plain_all.append(discounted(r, model.gamma)[:keep])
    q, soft, plain = (np.concatenate(x) for x in (q_all, soft_all, plain_all))
    return (
        f"{path},{alpha:.4f},{len(q)},{q.mean():.2f},{soft.mean():.2f},{plain.mean():.2f},"
        f"{(q - soft).mean():.2f},{(q - plain).mean():.2f},{np.mean(totals):.1f}"
    )


def main(argv: list[str]) -> None:
    if len(argv) < 3:
        raise SystemExit(__doc__)
    th.set_num_threads(1)
    env_id, episodes = argv[0], int(argv[1])
    print("checkpoint,alpha,states,q_mean,soft_return_mean,return_mean,bias_soft,bias_plain,episode_return")
    for path in argv[2:]:
        print(bias(env_id, episodes, path), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
