"""``python -m sb3_vsmbrl.benchmark speed``: throughput against SB3 SAC and predict() latency.

Throughput: one SAC and one VSMBRL per on-board model, all warmed up past ``learning_starts`` and
``model_learning_starts`` in the same process, then timed in alternating blocks of ``--block`` env steps
(A/B/A/B...), so machine noise hits every method alike; the figure is the ratio of the medians of the per-block
env-steps/s. Latency: the median wall time of ``predict()`` over repeated calls for each (N, H, n_envs).
Writes JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from datetime import date
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.benchmark.learn import load_hyperparams
from sb3_vsmbrl.optim import fused_adam_supported

#: The paper's SAC settings, as the packaged YAML gives them (its ``&paper`` anchor, Hopper-v5's entry).
PAPER: dict[str, Any] = {
    key: value
    for key, value in load_hyperparams("vsmbrl", "Hopper-v5").items()
    if key in ("batch_size", "learning_rate", "gamma", "tau", "policy_kwargs")
}


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def throughput(
    env_id: str, dynamics: list[str], warmup: int, block: int, n_blocks: int, device: str, seed: int
) -> dict[str, Any]:
    """Per-block env-steps/s of SAC and of VSMBRL (N=4, H=4) with each on-board model, alternating blocks."""
    start = dict(learning_starts=warmup // 2, **PAPER)
    models: dict[str, Any] = {"sac": SAC("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed, device=device, **start)}
    if fused_adam_supported(device):
        # SAC with the same fused Adam VSMBRL uses: the ratio against it isolates what planning and imagined
        # training cost, apart from the optimizer kernel.
        fused = {**start, "policy_kwargs": {**PAPER["policy_kwargs"], "optimizer_kwargs": dict(fused=True)}}
        models["sac_fused_adam"] = SAC("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed, device=device, **fused)
    for name in dynamics:
        models[f"vsmbrl_{name}"] = VSMBRL(
            "MlpPolicy",
            make_vec_env(env_id, seed=seed),
            env_id=env_id,
            dynamics=name,
            n_trajectories=4,
            horizon=4,
            model_learning_starts=warmup // 2,
            seed=seed,
            device=device,
            **start,
        )
    for model in models.values():
        model.learn(warmup)
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(n_blocks):
        for name, model in models.items():
            begin = time.perf_counter()
            model.learn(block, reset_num_timesteps=False)
            rates[name].append(block / (time.perf_counter() - begin))
    medians = {name: float(np.median(r)) for name, r in rates.items()}
    parts = {name: breakdown(model, 20) for name, model in models.items() if name == "vsmbrl_ensemble"}
    parts["sac"] = {"sac_update": _median_ms(lambda: models["sac"].train(1, models["sac"].batch_size), 20)}
    return {
        "breakdown_ms": parts,
        "env_id": env_id,
        "block": block,
        "n_blocks": n_blocks,
        "steps_per_s": rates,
        "median_steps_per_s": medians,
        "ratio_to_sac": {name: medians[name] / medians["sac"] for name in medians if name != "sac"},
        "ratio_to_sac_fused_adam": (
            {name: medians[name] / medians["sac_fused_adam"] for name in medians if name.startswith("vsmbrl")}
            if "sac_fused_adam" in medians
            else {}
        ),
    }


def _median_ms(fn: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        fn()
        times.append(time.perf_counter() - begin)
    return 1e3 * float(np.median(times))


def breakdown(model: VSMBRL, repeats: int) -> dict[str, float]:
    """Where one env step of a warmed-up VSMBRL goes, in ms: the parts timed one by one."""
    obs = np.asarray(model.env.reset())  # type: ignore[union-attr]
    per_step = model.n_imagined_updates(1)  # imagined critic updates per SAC update, as train() makes them now
    assert model.dynamics_model is not None
    parts = {
        "sac_update": _median_ms(lambda: SAC.train(model, 1, model.batch_size), repeats),
        "imagined_critic_updates": _median_ms(lambda: model._train_critic_imagined(per_step, model.batch_size), repeats),
        "predict": _median_ms(lambda: model.predict(obs, deterministic=False), repeats),
    }
    # One refit every model_train_freq steps, spread over those steps.
    fit = _median_ms(lambda: model.dynamics_model.fit(model.replay_buffer), 3)  # type: ignore[union-attr]
    parts["model_fit_per_step"] = fit / model.model_train_freq
    return parts


def latency(
    env_id: str, ns: list[int], hs: list[int], n_envs_list: list[int], repeats: int, device: str, seed: int
) -> list[dict]:
    """Median predict() time per (N, H, n_envs), with a fitted ensemble of the default size."""
    model = VSMBRL("MlpPolicy", env_id, model_learning_starts=0, seed=seed, device=device, **PAPER)
    model.learn(300)  # a real ensemble fit on real data, so predict plans
    assert model.dynamics_model is not None and model.dynamics_model.ready()
    rows = []
    for n_envs in n_envs_list:
        obs = np.stack([model.observation_space.sample() * 0.1 for _ in range(n_envs)]).astype(np.float32)
        for h in hs:
            for n in ns:
                model.n_trajectories, model.horizon = n, h
                for _ in range(5):
                    model.predict(obs, deterministic=True)
                times = []
                for _ in range(repeats):
                    begin = time.perf_counter()
                    model.predict(obs, deterministic=True)
                    times.append(time.perf_counter() - begin)
                rows.append({"n_envs": n_envs, "N": n, "H": h, "ms": 1e3 * float(np.median(times))})
    return rows


def markdown(result: dict[str, Any]) -> str:
    lines = [f"Date {result['date']}, commit `{result['commit']}`, device `{result['device']}`, `{result['command']}`", ""]
    if "throughput" in result:
        tp = result["throughput"]
        lines += [
            f"**Throughput on {tp['env_id']}** (median of {tp['n_blocks']} alternating blocks of {tp['block']} env steps)",
            "",
            "| method | env-steps/s | ratio to SAC | ratio to SAC with fused Adam |",
            "|---|---|---|---|",
        ]
        fused = tp.get("ratio_to_sac_fused_adam", {})
        for name, rate in tp["median_steps_per_s"].items():
            ratio = "1.00" if name == "sac" else f"{tp['ratio_to_sac'][name]:.2f}"
            ratio_fused = "1.00" if name == "sac_fused_adam" else (f"{fused[name]:.2f}" if name in fused else "")
            lines.append(f"| {name} | {rate:.1f} | {ratio} | {ratio_fused} |")
        lines.append("")
        for name, parts in tp.get("breakdown_ms", {}).items():
            summary = ", ".join(f"{part} {ms:.2f}" for part, ms in parts.items())
            lines.append(f"Per env step, ms (median, each part timed alone), {name}: {summary}")
        lines.append("")
    if "latency" in result:
        rows = result["latency"]
        ns = sorted({r["N"] for r in rows})
        lines += ["**predict() latency, ms (median)**", "", "| n_envs | H | " + " | ".join(f"N={n}" for n in ns) + " |"]
        lines.append("|---|---|" + "---|" * len(ns))
        for n_envs in sorted({r["n_envs"] for r in rows}):
            for h in sorted({r["H"] for r in rows}):
                cells = [f"{r['ms']:.2f}" for n in ns for r in rows if (r["n_envs"], r["H"], r["N"]) == (n_envs, h, n)]
                lines.append(f"| {n_envs} | {h} | " + " | ".join(cells) + " |")
        by_key = {(r["n_envs"], r["H"], r["N"]): r["ms"] for r in rows}
        if (1, 4, 4) in by_key and (1, 4, 256) in by_key:
            lines += ["", f"latency(N=256) / latency(N=4) at H=4, one env: {by_key[(1, 4, 256)] / by_key[(1, 4, 4)]:.2f}"]
        lines.append("")
    lines.append(f"Peak RSS: {result['peak_rss_mib']:.0f} MiB")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sb3_vsmbrl.benchmark speed", description=__doc__)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--dynamics", nargs="+", default=["ensemble", "simulator"], choices=["ensemble", "simulator"])
    parser.add_argument("--warmup", type=int, default=1500, help="env steps before timing (half of them random)")
    parser.add_argument("--block", type=int, default=250, help="env steps per timed block (a multiple of model_train_freq)")
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks per method")
    parser.add_argument("--n", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    parser.add_argument("--h", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 avoids oversubscription)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip", nargs="*", default=[], choices=["throughput", "latency"])
    parser.add_argument("--out", default="bench_out/speed")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "commit": _commit(),
        "device": args.device if args.device != "cpu" else f"cpu ({platform.processor() or platform.machine()})",
        "threads": args.threads,
        "command": "python -m sb3_vsmbrl.benchmark speed " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    if "latency" not in args.skip:
        result["latency"] = latency(args.env, args.n, args.h, args.n_envs, args.repeats, args.device, args.seed)
    if "throughput" not in args.skip:
        result["throughput"] = throughput(
            args.env, args.dynamics, args.warmup, args.block, args.blocks, args.device, args.seed
        )
    result["peak_rss_mib"] = _peak_rss_mib()
    (out / "speed.json").write_text(json.dumps(result, indent=2))
    table = markdown(result)
    (out / "speed.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
