"""The actor alone on a finished run's own evaluation episodes, from its checkpoints.

Runs recorded before 2026-12-25 evaluated the actor alone on other start states than the planner (the actor's env
seeded with the run's seed + 20 000, the planner's with + 10 000), so their planner-against-actor figures compare
different episodes. This replays both streams at every checkpoint (each saved right after its evaluation, so with the
weights that evaluation used), in order, as the run drew them:

- on the actor's old stream, which must give the recorded ``policy_return_mean`` again (the replay's check);
- on the planner's stream, which gives the actor's return on the planner's own episodes: the paired comparison
  ``benchmark learn`` makes since then.

Usage (one thread; RUN is a run folder with ``done.json``, ``eval.csv`` and ``checkpoints/``)::

    PYTHONPATH=. python docs/benchmarks/paired_actor.py RUN [RUN ...] [--last 3] [--reuse]

Writes ``RUN/paired_actor.csv`` (timesteps, the planner's recorded return, the actor's recorded return, the actor's
return on the planner's episodes) and prints, per run, the mean of the last ``--last`` evaluations of each and the
AUC (the harness's: the trapezoid mean over training) of the planner and of the actor on its episodes. ``--reuse``
reads an existing ``paired_actor.csv`` instead of playing the episodes again.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from sb3_vsmbrl.benchmark.report import normalized_auc


def replay(run: Path) -> list[dict[str, float]]:
    """One row per checkpoint, in step order: the recorded returns and the actor's on the planner's episodes."""
    import torch as th

    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.benchmark.reevaluate import checkpoints
    from sb3_vsmbrl.evaluation import episodes, make_eval_env

    th.set_num_threads(1)
    spec = json.loads((run / "done.json").read_text())["spec"]
    with open(run / "eval.csv", newline="") as file:
        recorded = {int(r["timesteps"]): r for r in csv.DictReader(file)}
    n = int(spec["n_eval_episodes"])
    planner_env = make_eval_env(spec["env_id"], spec["seed"] + 10_000)
    old_env = make_eval_env(spec["env_id"], spec["seed"] + 20_000)
    rows = []
    found = checkpoints(run)
    if [step for step, _ in found] != sorted(recorded):
        raise ValueError(f"{run}: checkpoints {[s for s, _ in found]} are not the evaluations {sorted(recorded)}")
    for step, path in found:
        policy = VSMBRL.load(path, device="cpu").policy
        old = episodes(policy, old_env, n)[0]
        paired = episodes(policy, planner_env, n)[0]
        rows.append(
            {
                "timesteps": step,
                "return_mean": float(recorded[step]["return_mean"]),
                "policy_return_mean": float(recorded[step]["policy_return_mean"]),
                "replayed_policy_return_mean": sum(old) / n,
                "paired_policy_return_mean": sum(paired) / n,
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--last", type=int, default=3)
    parser.add_argument("--reuse", action="store_true")
    args = parser.parse_args()
    print(
        f"| run | replay check: max abs diff | planner, last {args.last} | actor, own episodes | actor, planner's episodes"
        " | AUC: planner / actor on its episodes |"
    )
    print("|---|---|---|---|---|---|")
    for run in args.runs:
        if args.reuse and (run / "paired_actor.csv").exists():
            with open(run / "paired_actor.csv", newline="") as file:
                rows = [{key: float(value) for key, value in row.items()} for row in csv.DictReader(file)]
        else:
            rows = replay(run)
            with open(run / "paired_actor.csv", "w", newline="") as file:
                writer = csv.DictWriter(file, fieldnames=list(rows[0]))
                writer.writeheader()
                writer.writerows(rows)
        check = max(abs(r["replayed_policy_return_mean"] - r["policy_return_mean"]) for r in rows)
        tail = rows[-args.last :]

        def mean(key: str, tail: list[dict[str, float]] = tail) -> float:
            return sum(r[key] for r in tail) / len(tail)

        steps = np.array([r["timesteps"] for r in rows])
        auc = [normalized_auc(steps, np.array([r[key] for r in rows])) for key in ("return_mean", "paired_policy_return_mean")]
        print(
            f"| {run} | {check:.3g} | {mean('return_mean'):.1f} | {mean('policy_return_mean'):.1f} |"
            f" {mean('paired_policy_return_mean'):.1f} | {auc[0]:.1f} / {auc[1]:.1f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
