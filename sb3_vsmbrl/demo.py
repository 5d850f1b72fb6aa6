"""``python -m sb3_vsmbrl.demo``: train VSMBRL on a small MuJoCo task on the CPU, with a learning curve.

Prints the deterministic evaluation return before and after training, saves the model and a PNG of the
evaluation return against env steps.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.envs import dense_eval_kwargs
from sb3_vsmbrl.evaluation import PeriodicEvaluation


def _pyplot() -> Any:
    """``matplotlib.pyplot`` on the file-only Agg backend; matplotlib is an extra (``plots``), not a dependency."""
    try:
        import matplotlib
    except ImportError as error:
        raise ImportError('the demo draws its learning curve with matplotlib: pip install "sb3-vsmbrl[plots]"') from error
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curve(rows: list[tuple[int, float, float]], title: str, path: Path) -> None:
    plt = _pyplot()
    steps, mean, std = (np.array(x) for x in zip(*rows, strict=True))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(steps, mean, marker="o", label="VSMBRL (value_sum)")
    ax.fill_between(steps, mean - std, mean + std, alpha=0.25)
    ax.set_xlabel("env steps")
    ax.set_ylabel("evaluation return (deterministic)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def eval_vec_env(env_id: str, seed: int) -> Any:
    """The demo's evaluation env: a sparse id (trained on the last step's reward) is evaluated on the dense reward,
    as the paper reports it and as the benchmark does."""
    return make_vec_env(env_id, n_envs=1, seed=seed, env_kwargs=dense_eval_kwargs(env_id))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="InvertedPendulum-v5")
    parser.add_argument("--timesteps", type=int, default=6000)
    parser.add_argument("--eval-freq", type=int, default=1000)
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default="demo_out")
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads; these small networks run fastest on one, and more oversubscribe"
    )
    args = parser.parse_args(argv)
    _pyplot()  # fail before training, not after it, when matplotlib is missing
    th.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    env = make_vec_env(args.env, n_envs=1, seed=args.seed)
    eval_env = eval_vec_env(args.env, args.seed + 1000)
    model = VSMBRL(
        "MlpPolicy",
        env,
        env_id=args.env,
        n_trajectories=4,
        horizon=4,
        scoring="value_sum",
        learning_starts=500,
        model_learning_starts=500,
        model_train_freq=250,
        seed=args.seed,
        verbose=0,
    )
    rows: list[tuple[int, float, float]] = []

    def evaluate(agent: VSMBRL) -> None:
        returns, _ = evaluate_policy(
            agent, eval_env, n_eval_episodes=args.eval_episodes, deterministic=True, return_episode_rewards=True
        )
        rows.append((agent.num_timesteps, float(np.mean(returns)), float(np.std(returns))))
        if len(rows) == 1:
            print(f"[demo] {args.env}: evaluation return before training: {rows[0][1]:.1f} ± {rows[0][2]:.1f}")

    start = time.perf_counter()
    # The benchmark's learning-curve callback: step 0, every eval_freq steps, and the end.
    model.learn(args.timesteps, callback=PeriodicEvaluation(evaluate, args.eval_freq), progress_bar=True)
    minutes = (time.perf_counter() - start) / 60
    mean, std = rows[-1][1], rows[-1][2]
    print(f"[demo] evaluation return after {model.num_timesteps} steps ({minutes:.1f} min): {mean:.1f} ± {std:.1f}")
    stats = model.plan_stats
    print(
        f"[demo] planner calls {stats['calls']}, invalid candidates {stats['invalid_candidates']}, "
        f"fallbacks {stats['fallbacks']}"
    )
    model_path = out / f"vsmbrl_{args.env}"
    model.save(model_path)
    png = out / f"learning_curve_{args.env}.png"
    plot_curve(rows, f"VSMBRL on {args.env} (seed {args.seed})", png)
    print(f"[demo] saved {model_path}.zip and {png}")


if __name__ == "__main__":
    main()
