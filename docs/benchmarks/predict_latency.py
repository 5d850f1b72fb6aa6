"""predict() latency at N = 4 and N = 256, H = 4, one Hopper-v5 env, for two checkouts in alternated processes.

    python docs/benchmarks/predict_latency.py OLD_CHECKOUT NEW_CHECKOUT [--pairs 6]

Each process builds ``VSMBRL("MlpPolicy", "Hopper-v5", learning_starts=100, model_learning_starts=200, seed=0)``
from one checkout (``PYTHONPATH``), calls ``learn(320)`` and times the median thread time of 300 ``predict`` calls
on one observation (100 at N = 256) after 30 warm-up calls, deterministic and stochastic, with one torch thread.
Processes of the two checkouts alternate, so both see the same machine; the report is the median of the process
medians and their range, in ms.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

# The timing loop is the speed benchmark's own (``speed._predict_ms``: 5 warm-up calls, then the median thread time),
# which every checkout since 1f88687 has; 25 more warm-up calls come first.
CHILD = """
import json
import torch as th
th.set_num_threads(1)
from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.benchmark.speed import _predict_ms
model = VSMBRL("MlpPolicy", "Hopper-v5", learning_starts=100, model_learning_starts=200, seed=0)
model.learn(320)
obs = model.env.reset()
out = {}
for n, calls in ((4, 300), (256, 100)):
    model.n_trajectories = n
    for det in (True, False):
        for _ in range(25):
            model.predict(obs, deterministic=det)
        out[f"N={n} {'deterministic' if det else 'stochastic'}"] = _predict_ms(model, obs, det, calls)[1]
print(json.dumps(out))
"""


def run(checkout: str) -> dict[str, float]:
    env = dict(os.environ, PYTHONPATH=os.path.abspath(checkout), OMP_NUM_THREADS="1")
    # From a neutral directory, so that the working directory does not shadow the checkout on sys.path.
    done = subprocess.run([sys.executable, "-c", CHILD], env=env, cwd="/", capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("old")
    parser.add_argument("new")
    parser.add_argument("--pairs", type=int, default=6, help="processes per checkout (default 6)")
    args = parser.parse_args()
    results: dict[str, list[dict[str, float]]] = {args.old: [], args.new: []}
    for _ in range(args.pairs):
        for checkout in (args.old, args.new):
            results[checkout].append(run(checkout))
            print(checkout, json.dumps(results[checkout][-1]), flush=True)
    print("\n| checkout | " + " | ".join(results[args.old][0]) + " |")
    print("|---|" + "---|" * len(results[args.old][0]))
    for checkout, rows in results.items():
        cells = []
        for key in rows[0]:
            values = [row[key] for row in rows]
            cells.append(f"{statistics.median(values):.2f} ({min(values):.2f}-{max(values):.2f})")
        print(f"| {checkout} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
