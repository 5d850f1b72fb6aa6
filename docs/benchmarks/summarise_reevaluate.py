"""Print the re-evaluation table of docs/benchmarks.md from sweep folders whose runs have a reevaluate.csv.

    python docs/benchmarks/summarise_reevaluate.py FOLDER[,FOLDER...] [LAST]

A FOLDER is a sweep folder (``runs/ENV/METHOD/seedK/reevaluate.csv``) or a folder of copied files, as the records
keep them: ``seedK.csv`` (env and method named by the folder) or ``ENV_seedK.csv``.

For every (env, method) and every variant of ``python -m sb3_vsmbrl.benchmark reevaluate`` ("planner" as saved,
"actor" alone, and the others): the mean return over the last LAST (default 3) re-evaluated checkpoints per seed,
mean ± sample std over seeds; in how many seeds that mean is at least the actor's; and the share of deterministic
plans that overrode the policy's mean action. All variants of a checkpoint played the same episodes. Where a run's
checkpoints start at step 0, also the AUC over all of them, as the benchmark's report computes it from a run's own
evaluations (``normalized_auc``: trapezoids over the steps, divided by the span); "-" otherwise.
"""

import csv
import glob
import os
import sys
from collections import defaultdict

import numpy as np

from sb3_vsmbrl.benchmark.report import normalized_auc


def _reevaluations(root: str) -> list[tuple[str, str, str, str]]:
    """(path, env, method, "seedK") of each re-evaluation under ``root``, in either layout."""
    found = []
    for path in sorted(glob.glob(os.path.join(root, "runs", "*", "*", "seed*", "reevaluate.csv"))):
        env, method, seed = path.split(os.sep)[-4:-1]
        found.append((path, env, method, seed))
    label = os.path.basename(os.path.normpath(root))
    for path in sorted(glob.glob(os.path.join(root, "*seed*.csv"))):
        stem = os.path.basename(path)[: -len(".csv")]
        env, _, seed = stem.rpartition("_")
        found.append((path, env or label, label if env else "-", seed))
    return found


def main(folders: str, last: int = 3) -> None:
    # (env, method) -> variant -> seed -> (last-mean return, mean override share or None, AUC or None)
    cells: dict = defaultdict(lambda: defaultdict(dict))
    steps_seen: dict = defaultdict(set)
    for root in folders.split(","):
        for path, env, method, seed in _reevaluations(root):
            rows = list(csv.DictReader(open(path)))
            every = sorted({int(r["timesteps"]) for r in rows})
            steps = every[-last:]
            steps_seen[(env, method)].update(steps)
            for variant in dict.fromkeys(r["variant"] for r in rows):
                mine = [r for r in rows if r["variant"] == variant and int(r["timesteps"]) in steps]
                shares = [float(r["override_share"]) for r in mine if r["override_share"]]
                curve = np.array(
                    sorted((float(r["timesteps"]), float(r["return_mean"])) for r in rows if r["variant"] == variant)
                )
                whole = len(curve) == len(every) > 1 and every[0] == 0
                cells[(env, method)][variant][seed[4:]] = (
                    float(np.mean([float(r["return_mean"]) for r in mine])),
                    float(np.mean(shares)) if shares else None,
                    normalized_auc(curve[:, 0], curve[:, 1]) if whole else None,
                )

    def ms(values: list[float]) -> str:
        return f"{np.mean(values):.1f} ± {np.std(values, ddof=1):.1f}" if len(values) > 1 else f"{values[0]:.1f}"

    print(f"| env | method | checkpoints | variant | seeds | last {last} | >= actor | overrides | AUC |")
    print("|---|---|---|---|---|---|---|---|---|")
    for key, variants in sorted(cells.items()):
        actor = variants.get("actor", {})
        for variant, seeds in variants.items():
            names = sorted(seeds)
            returns = [seeds[s][0] for s in names]
            shares = [seeds[s][1] for s in names if seeds[s][1] is not None]
            aucs = [seeds[s][2] for s in names]
            wins = (
                "-"
                if variant == "actor"
                else f"{sum(seeds[s][0] >= actor[s][0] for s in names if s in actor)} of {len(names)}"
            )
            steps = ",".join(str(s) for s in sorted(steps_seen[key]))
            print(
                f"| {key[0]} | {key[1]} | {steps} | {variant} | {len(names)} ({','.join(names)}) | {ms(returns)} | {wins} | "
                f"{f'{np.mean(shares):.2f}' if shares else '-'} | {ms(aucs) if None not in aucs else '-'} |"
            )


if __name__ == "__main__":
    if len(sys.argv) not in (2, 3):
        sys.exit("usage: python docs/benchmarks/summarise_reevaluate.py FOLDER[,FOLDER...] [LAST]")
    main(sys.argv[1], *(int(a) for a in sys.argv[2:3]))
