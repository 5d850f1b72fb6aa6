"""The ensemble's sampling with several groups of rows on the CPU: each elite on its own rows against the two
accelerator paths (gathered weights per group, every elite on every row).

    python docs/benchmarks/sample_paths.py [--repeats 40] [--rounds 5]

``ProbabilisticEnsemble.sample`` at Hopper-v5's sizes (S = 11, A = 3, 7 members, 5 elites, 4 layers of 200) for M rows
in G groups (one model draw per group): 8 envs x 4 candidates (G = 8), one env without common noise (G = 4),
8 envs x 64 candidates (G = 64) and one draw per row (G = 250, as the open-loop error of ``imagined_error_bound``
draws); then ``open_loop_error`` on 250 segments of 8 steps and a training ``predict`` (stochastic) at 8 envs. The
accelerator paths are forced on the CPU by patching ``host_reads_free``. Each path runs ``--repeats`` calls per round
(median thread time), rounds in turn; printed: the median over rounds in ms, the ratios to the CPU path and the
largest difference of the outputs. One torch thread.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th

import sb3_vsmbrl.dynamics.ensemble as ensemble
from sb3_vsmbrl.dynamics.error import Segments, open_loop_error
from sb3_vsmbrl.envs.termination import never_terminates

ORIGINAL = ensemble.host_reads_free


def use(path: str) -> None:
    """``own``: the CPU's path; ``gather`` / ``every``: an accelerator's (host reads not free), by group count."""
    ensemble.host_reads_free = ORIGINAL if path == "own" else (lambda device: False)  # type: ignore[assignment]
    ensemble.ProbabilisticEnsemble.GATHER_GROUPS = 10**9 if path == "gather" else (0 if path == "every" else 64)


def timed(fn: Callable[[], Any], paths: list[str], repeats: int, rounds: int) -> dict[str, float]:
    times: dict[str, list[float]] = {path: [] for path in paths}
    for _ in range(rounds):
        for path in paths:
            use(path)
            fn()
            calls = []
            for _ in range(repeats):
                start = time.thread_time()
                fn()
                calls.append(time.thread_time() - start)
            times[path].append(statistics.median(calls))
    use("own")
    return {path: statistics.median(t) * 1e3 for path, t in times.items()}


def report(label: str, ms: dict[str, float], diff: float) -> None:
    others = "  ".join(f"{path} {ms[path]:8.2f} ms ({ms[path] / ms['own']:5.2f}x)" for path in ms if path != "own")
    print(f"{label:<38} own rows {ms['own']:7.2f} ms  {others}  max |diff| {diff:.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    th.set_num_threads(1)
    th.manual_seed(0)
    model = ensemble.EnsembleDynamics(11, 3, never_terminates)
    net = model.ensemble
    with th.no_grad():
        for M, G in ((32, 8), (4, 4), (512, 64), (250, 250)):
            obs, act, noise = th.randn(M, 11), th.randn(M, 3), th.randn(G, 13)  # (M, S), (M, A), (G, 1 + O)
            paths = ["own", "gather", "every"] if G <= 64 else ["own", "every"]
            outs = []
            for path in paths:
                use(path)
                outs.append(net.sample(obs, act, noise)[0])
            use("own")
            diff = max(float((outs[0] - out).abs().max()) for out in outs[1:])
            ms = timed(lambda o=obs, a=act, n=noise: net.sample(o, a, n), paths, args.repeats, args.rounds)
            report(f"sample, M = {M} rows, G = {G}", ms, diff)
    rng = np.random.default_rng(0)
    M, K = 250, 8
    segments = Segments(
        obs=rng.normal(size=(M, 11)),
        actions=rng.uniform(-1, 1, size=(M, K, 3)),
        targets=rng.normal(size=(M, K, 11)),
        valid=np.ones((M, K), dtype=bool),
        scale=np.ones(11),
    )
    errors = []
    for path in ("own", "every"):
        use(path)
        errors.append(open_loop_error(model, segments, th.Generator().manual_seed(0), "cpu"))
    use("own")
    ms = timed(
        lambda: open_loop_error(model, segments, th.Generator().manual_seed(0), "cpu"), ["own", "every"], 3, args.rounds
    )
    report("open_loop_error, 250 x 8 steps", ms, float(np.abs(errors[0] - errors[1]).max()))

    from stable_baselines3.common.env_util import make_vec_env

    from sb3_vsmbrl import VSMBRL

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_vec_env("Hopper-v5", n_envs=8, seed=0)
        agent = VSMBRL("MlpPolicy", env, learning_starts=100, model_learning_starts=200, seed=0).learn(400)
    obs = env.reset()
    ms = timed(lambda: agent.predict(obs, deterministic=False), ["own", "gather"], 20, args.rounds)
    report("VSMBRL predict, 8 envs, N = 4, H = 4", ms, float("nan"))


if __name__ == "__main__":
    main()
