"""Where a VSMBRL Ant-v5 checkpoint's evaluation return goes, and whether its critic and model see the control cost.

    python docs/benchmarks/ant_parts.py CHECKPOINT.zip [OVERRIDES_JSON]

CHECKPOINT is a ``learn --checkpoints`` model (RUN/checkpoints/STEPS.zip); OVERRIDES_JSON (e.g.
'{"critic_margin": 1.0}') is passed to ``VSMBRL.load``. Prints, for one deterministic episode (seed 1000) with the
planner and one with the actor alone, the return split into Ant-v5's reward parts (survive, forward, ctrl, contact)
and the mean squared norm of the actions taken. Then, at six states of the actor's episode, 256 candidate actions
(the policy's mean and 255 samples): the correlation of the critic's Q (the one the planner scores with, the twins
reduced by ``q_reduction``) with the control cost -0.5 |a|^2, of the model's predicted reward with the true one (64
candidates stepped on copies of the simulator), and the squared norm of the candidate with the highest Q against the
mean action's. One torch thread.
"""

import json
import sys

import gymnasium as gym
import numpy as np
import torch as th

from sb3_vsmbrl import VSMBRL

PARTS = ("reward_survive", "reward_forward", "reward_ctrl", "reward_contact")


def episode(model: VSMBRL, planning: bool, probe: bool) -> None:
    env, sim = gym.make("Ant-v5"), gym.make("Ant-v5")
    sim.reset(seed=0)
    obs, _ = env.reset(seed=1000)
    totals, norms, step, done = dict.fromkeys(PARTS, 0.0), [], 0, False
    while not done:
        if planning:
            action, _ = model.predict(obs, deterministic=True)
        else:
            action, _ = model.policy.predict(obs, deterministic=True)
        if probe and step % 50 == 10 and step < 300:
            probe_state(model, env, sim, obs)
        norms.append(float((action**2).sum()))
        obs, _, terminated, truncated, info = env.step(action)
        for key in PARTS:
            totals[key] += float(info[key])
        step, done = step + 1, terminated or truncated
    parts = ", ".join(f"{key[7:]} {value:.1f}" for key, value in totals.items())
    name = "planner" if planning else "actor"
    print(f"{name}: {step} steps, return {sum(totals.values()):.1f} ({parts}); mean |a|^2 {np.mean(norms):.3f}")


def probe_state(model: VSMBRL, env: gym.Env, sim: gym.Env, obs: np.ndarray) -> None:
    state = th.as_tensor(obs, dtype=th.float32)[None].repeat(256, 1)  # (256, S)
    with th.no_grad():
        actions, _ = model.actor.action_log_prob(state)  # (256, A)
        actions[0] = model.actor(state[:1], deterministic=True)[0]
        q = model._planner_fns()[1](state, actions).numpy()  # (256,) the Q the planner scores with
        model_reward = model.dynamics_model.step(state, actions).reward.numpy()  # (256,)
    ctrl = -0.5 * (actions.numpy() ** 2).sum(axis=1)
    true_reward = []
    for action in actions[:64].numpy():
        sim.unwrapped.set_state(env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy())
        true_reward.append(sim.step(action)[1])
    print(
        f"  probe: corr(Q, ctrl cost) {np.corrcoef(q, ctrl)[0, 1]:+.2f}, corr(model reward, true reward)"
        f" {np.corrcoef(model_reward[:64], true_reward)[0, 1]:+.2f}, corr(true reward, ctrl cost)"
        f" {np.corrcoef(true_reward, ctrl[:64])[0, 1]:+.2f}; |a|^2 of the highest-Q candidate"
        f" {(actions[q.argmax()] ** 2).sum():.2f}, of the mean action {(actions[0] ** 2).sum():.2f}"
    )


def main(path: str, overrides: str = "{}") -> None:
    th.set_num_threads(1)
    model = VSMBRL.load(path, device="cpu", **json.loads(overrides))
    print(path, overrides)
    episode(model, planning=True, probe=False)
    episode(model, planning=False, probe=True)


if __name__ == "__main__":
    main(*sys.argv[1:3])
