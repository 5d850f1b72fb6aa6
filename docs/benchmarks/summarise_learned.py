"""Print the learned-model tables of docs/benchmarks.md from sweep folders.

    python docs/benchmarks/summarise_learned.py FOLDER[,FOLDER...] BUDGET [LABEL]

For every (env, method) with runs that reach BUDGET env steps (longer runs are cut at BUDGET, which is the same
training: nothing before BUDGET depends on the total), one markdown row: seeds, AUC (mean evaluation return over
[0, BUDGET], trapezoids), final return, the mean of the last three evaluations for the planner and for the actor
alone, in how many seeds the planner's last-three mean is at least the actor's, and the share of deterministic
(evaluation) plans whose chosen candidate was not the policy's mean action (from done.json, over the whole run).
Mean ± sample std over seeds.
"""

import csv
import glob
import json
import os
import sys
from collections import defaultdict

import numpy as np

from sb3_vsmbrl.benchmark.report import normalized_auc


def main(folders: str, budget: float, label: str = "") -> None:
    rows = defaultdict(list)
    for root in folders.split(","):
        for path in sorted(glob.glob(os.path.join(root, "runs", "*", "*", "seed*", "eval.csv"))):
            env, method, seed = path.split(os.sep)[-4:-1]
            table = list(csv.DictReader(open(path)))
            t = np.array([float(r["timesteps"]) for r in table])
            if t[-1] < budget:
                continue
            keep = t <= budget
            t = t[keep]
            y = np.array([float(r["return_mean"]) for r in table])[keep]
            actor = np.array([float(r["policy_return_mean"]) for r in table])[keep]
            share = None
            done = os.path.join(os.path.dirname(path), "done.json")
            if os.path.exists(done):
                stats = json.load(open(done)).get("plan_stats", {})
                if stats.get("deterministic_plans"):
                    share = stats["mean_overridden"] / stats["deterministic_plans"]
            auc = normalized_auc(t, y)  # evaluations start at step 0: the mean return over [0, BUDGET]
            rows[(env, method)].append((seed[4:], auc, y[-1], y[-3:].mean(), actor[-3:].mean(), share))

    def ms(values: list[float]) -> str:
        return f"{np.mean(values):.1f} ± {np.std(values, ddof=1):.1f}" if len(values) > 1 else f"{values[0]:.1f}"

    print("| env | method | seeds | AUC | final | last 3 | actor alone, last 3 | planner >= actor | overrides |")
    print("|---|---|---|---|---|---|---|---|---|")
    for (env, method), runs in sorted(rows.items()):
        cols = list(zip(*runs, strict=True))
        wins = "-" if method == "sac" else f"{sum(p >= a for p, a in zip(cols[3], cols[4], strict=True))} of {len(runs)}"
        shares = [s for s in cols[5] if s is not None]
        print(
            f"| {env} | {method}{label} | {len(runs)} ({','.join(cols[0])}) | {ms(cols[1])} | {ms(cols[2])} | "
            f"{ms(cols[3])} | {ms(cols[4])} | {wins} | {f'{np.mean(shares):.2f}' if shares else '-'} |"
        )


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit("usage: python docs/benchmarks/summarise_learned.py FOLDER[,FOLDER...] BUDGET [LABEL]")
    main(sys.argv[1], float(sys.argv[2]), *sys.argv[3:4])
