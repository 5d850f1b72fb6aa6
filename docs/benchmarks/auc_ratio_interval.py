"""How sure is an AUC ratio of two methods over few seeds? A percentile bootstrap over seeds.

    python docs/benchmarks/auc_ratio_interval.py FOLDER ENV METHOD [BASELINE] [--resamples N] [--budget STEPS]

Reads FOLDER/runs/ENV/{METHOD,BASELINE}/seed*/eval.csv (BASELINE defaults to ``sac``), computes each seed's AUC as
the harness's table does (``sb3_vsmbrl.benchmark.report.normalized_auc``: the mean evaluation return over the run),
and prints the ratio of the two methods' mean AUCs with the 2.5 / 50 / 97.5 percentiles of that ratio when both
methods' seeds are resampled with replacement (N = 20 000 resamples, seed 0), and the share of resamples at or above
1.3. With ``--budget``, each run is cut at that many env steps first (as ``summarise_learned.py`` cuts them), so
runs of different lengths, or one still running, compare over the same stretch; a run short of it is an error.
"""

import argparse
import csv
import glob
import os

import numpy as np

from sb3_vsmbrl.benchmark.report import normalized_auc


def auc(path: str, budget: float | None = None) -> float:
    rows = list(csv.DictReader(open(path)))
    t = np.array([float(r["timesteps"]) for r in rows])
    y = np.array([float(r["return_mean"]) for r in rows])
    if budget is not None:
        if t[-1] < budget:
            raise SystemExit(f"{path}: ends at {t[-1]:.0f} steps, short of --budget {budget:.0f}")
        keep = t <= budget
        t, y = t[keep], y[keep]
    return normalized_auc(t, y)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder")
    parser.add_argument("env")
    parser.add_argument("method")
    parser.add_argument("baseline", nargs="?", default="sac")
    parser.add_argument("--resamples", type=int, default=20_000)
    parser.add_argument("--budget", type=float, default=None, help="cut every run at this many env steps")
    args = parser.parse_args()
    aucs = {}
    for name in (args.method, args.baseline):
        paths = sorted(glob.glob(os.path.join(args.folder, "runs", args.env, name, "seed*", "eval.csv")))
        if not paths:
            raise SystemExit(f"no runs of {name} under {args.folder}/runs/{args.env}")
        aucs[name] = np.array([auc(p, args.budget) for p in paths])
    a, b = aucs[args.method], aucs[args.baseline]
    rng = np.random.default_rng(0)
    ratios = rng.choice(a, (args.resamples, a.size)).mean(1) / rng.choice(b, (args.resamples, b.size)).mean(1)
    low, mid, high = np.quantile(ratios, [0.025, 0.5, 0.975])
    print(f"{args.method}: AUC per seed {np.round(a, 1).tolist()}; {args.baseline}: {np.round(b, 1).tolist()}")
    print(f"ratio of means {a.mean() / b.mean():.3f}; bootstrap 2.5/50/97.5%: {low:.3f} / {mid:.3f} / {high:.3f}")
    print(f"share of resamples >= 1.3: {np.mean(ratios >= 1.3):.3f}")


if __name__ == "__main__":
    main()
