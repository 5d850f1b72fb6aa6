"""``python -m sb3_vsmbrl.benchmark reevaluate RUN_DIR ... --variant NAME=JSON``: evaluate the models a ``learn
--checkpoints`` run saved again, under other planner settings, on the same episodes.

A setting that only changes how a trained VSMBRL acts (:data:`ACTING_SETTINGS`: ``eval_n_trajectories``,
``eval_horizon``, ``eval_proposal_scale``, ``consensus_draws``, ``critic_margin``, ``n_trajectories``, ``horizon``,
``scoring``, ``q_reduction``, ``common_noise``) can be compared on identical training this way: every checkpoint is
loaded once per variant (``VSMBRL.load(zip, **overrides)``), and every variant, the saved settings ("planner") and the
actor alone ("actor") play the same episodes (the same evaluation env seed for all of them at a checkpoint). One
``reevaluate.csv`` per run folder: a row per (checkpoint, variant); a later call replaces the rows it evaluates again
and keeps the others. The "planner" and "actor" rows of a checkpoint are not played again when the file already holds
them for the same number of episodes and the checkpoint is not newer than the file (a variant's name may be given new
overrides, so variants are always played).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sb3_vsmbrl.benchmark.specs import parse_variant
from sb3_vsmbrl.benchmark.storage import CHECKPOINTS

__all__ = ["ACTING_SETTINGS", "FIELDS", "checkpoints", "main", "reevaluate_run"]

#: The VSMBRL settings a variant may override: the ones that change how a trained agent acts, not how it learned.
ACTING_SETTINGS = (
    "eval_n_trajectories",
    "eval_horizon",
    "eval_proposal_scale",
    "consensus_draws",
    "critic_margin",
    "n_trajectories",
    "horizon",
    "scoring",
    "q_reduction",
    "common_noise",
)
#: Columns of ``reevaluate.csv``; ``override_share`` is the share of the variant's deterministic plans that did not
#: take the policy's mean action (empty for the actor alone, and where no plan was made: a model not fitted yet).
FIELDS = ("timesteps", "variant", "return_mean", "return_std", "length_mean", "episodes", "override_share")
#: Evaluation envs are seeded with the run's seed plus this plus the checkpoint's step: other start states than the
#: run's own evaluations (seed + 10_000, drawn on from one stream; before 2026-12-25 the actor alone's were + 20_000),
#: the same for every variant.
SEED_OFFSET = 30_000


def checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """The run's saved models, ``(steps, path)`` in step order."""
    found = [(int(path.stem), path) for path in (run_dir / CHECKPOINTS).glob("*.zip") if path.stem.isdigit()]
    return sorted(found)


def reevaluate_run(
    run_dir: Path,
    variants: Mapping[str, dict[str, Any]],
    n_episodes: int | None = None,
    last: int | None = None,
) -> list[dict[str, Any]]:
    """Evaluate every checkpoint of one VSMBRL run as saved ("planner"), by its actor alone ("actor") and under
    each variant's overrides, on the same episodes.

    :param run_dir: a run folder with ``done.json`` (or ``eval.csv``'s spec in it) and ``checkpoints/``
    :param variants: name -> keyword overrides for ``VSMBRL.load``
    :param n_episodes: episodes per (checkpoint, variant); None takes the run's own ``n_eval_episodes``
    :param last: only the last this many checkpoints
    :return: the ``reevaluate.csv`` rows (:data:`FIELDS`), also written there
    :raises ValueError: for a folder without a finished VSMBRL run or without checkpoints
    """
    import numpy as np

    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.evaluation import episodes as play
    from sb3_vsmbrl.evaluation import make_eval_env

    if n_episodes is not None and n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    if last is not None and last < 1:
        raise ValueError(f"last must be >= 1, got {last}")
    for name, overrides in variants.items():
        wrong = sorted(set(overrides) - set(ACTING_SETTINGS))
        if name in ("planner", "actor") or wrong:
            why = "is a reserved name" if not wrong else f"sets {wrong}, which do not change how a trained agent acts"
            raise ValueError(f"variant {name!r} {why}; a variant may set {list(ACTING_SETTINGS)}")
    done_path = run_dir / "done.json"
    if not done_path.exists():
        raise ValueError(f"runs: {run_dir} has no done.json (not a finished run)")
    spec = json.loads(done_path.read_text())["spec"]
    if not spec["method"].startswith(("value_sum", "reward_sum", "reward_value")):
        raise ValueError(f"runs: {run_dir} is a {spec['method']} run; only VSMBRL runs have a planner to vary")
    saved = checkpoints(run_dir)
    if not saved:
        raise ValueError(f"runs: {run_dir} has no {CHECKPOINTS}/*.zip (run learn with --checkpoints)")
    if last is not None:
        saved = saved[-last:]
    episodes = int(spec["n_eval_episodes"]) if n_episodes is None else n_episodes
    env_id, seed = spec["env_id"], int(spec["seed"])
    for name, overrides in variants.items():  # every variant's values checked before any evaluation
        try:
            VSMBRL.load(saved[0][1], device="cpu", **overrides)
        except ValueError as error:
            raise ValueError(f"variant {name!r}: {error}") from error
    path = run_dir / "reevaluate.csv"
    previous: list[dict[str, str]] = []
    if path.exists():
        with open(path, newline="") as file:
            previous = list(csv.DictReader(file))
    written = path.stat().st_mtime if previous else -math.inf
    # The saved settings and the actor play the same episodes as before: their rows can be taken as they are.
    reusable = {
        (int(r["timesteps"]), r["variant"]): r
        for r in previous
        if r["variant"] in ("planner", "actor") and int(r["episodes"]) == episodes
    }
    rows: list[dict[str, Any]] = []
    for steps, checkpoint in saved:
        for name, overrides in {"planner": {}, "actor": {}, **variants}.items():
            old = reusable.get((steps, name))
            if old is not None and checkpoint.stat().st_mtime <= written:
                rows.append(_typed(old))
                continue
            env = make_eval_env(env_id, seed + SEED_OFFSET + steps)
            model = VSMBRL.load(checkpoint, device="cpu", **overrides)
            before = dict(model.plan_stats)  # the training run's counters: only this evaluation's plans count
            agent: Any = model.policy if name == "actor" else model
            returns, lengths = play(agent, env, episodes)
            env.close()
            made = model.plan_stats["deterministic_plans"] - before["deterministic_plans"]
            overridden = model.plan_stats["mean_overridden"] - before["mean_overridden"]
            rows.append(
                {
                    "timesteps": steps,
                    "variant": name,
                    "return_mean": float(np.mean(returns)),
                    "return_std": float(np.std(returns)),
                    "length_mean": float(np.mean(lengths)),
                    "episodes": episodes,
                    "override_share": overridden / made if name != "actor" and made > 0 else None,
                }
            )
    done = {(row["timesteps"], row["variant"]) for row in rows}
    kept = [r for r in previous if (int(r["timesteps"]), r["variant"]) not in done]
    # Per checkpoint: the saved planner, the actor, then the variants in the order they were first evaluated.
    first = {"planner": 0, "actor": 1}
    merged = sorted([*kept, *rows], key=lambda r: (int(r["timesteps"]), first.get(r["variant"], 2)))
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=FIELDS)
        writer.writeheader()
        writer.writerows(merged)
    return rows


def _typed(row: Mapping[str, str]) -> dict[str, Any]:
    """A ``reevaluate.csv`` row as :func:`reevaluate_run` makes it (numbers, None for an empty share)."""
    share = row["override_share"]
    return {
        "timesteps": int(row["timesteps"]),
        "variant": row["variant"],
        "return_mean": float(row["return_mean"]),
        "return_std": float(row["return_std"]),
        "length_mean": float(row["length_mean"]),
        "episodes": int(row["episodes"]),
        "override_share": float(share) if share else None,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sb3_vsmbrl.benchmark reevaluate",
        description="Evaluate the checkpoints of finished VSMBRL runs (learn --checkpoints) again under other planner "
        "settings, with the saved settings and the actor alone on the same episodes; writes RUN/reevaluate.csv.",
    )
    parser.add_argument("runs", nargs="+", help="run folders (RUN/done.json, RUN/checkpoints/)")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help=f"load overrides of acting settings ({', '.join(ACTING_SETTINGS)}), "
        "e.g. consensus4='{\"consensus_draws\": 4}' (repeatable)",
    )
    parser.add_argument("--episodes", type=int, help="episodes per checkpoint and variant, >= 1 (default: the run's own)")
    parser.add_argument("--last", type=int, help="only the last this many checkpoints of each run, >= 1 (default: all)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    variants: dict[str, dict[str, Any]] = {}
    try:
        for text in args.variant:
            name, overrides = parse_variant(text)
            if name in variants:
                raise ValueError(f"--variant {name!r} is given twice")
            variants[name] = overrides
        # Flushed: a re-evaluation runs for minutes per run, and its log is usually a file (block-buffered).
        print(f"{'run':60s} {'steps':>7}  {'variant':14s} {'return':>10}", flush=True)
        for run in args.runs:
            rows = reevaluate_run(Path(run), variants, args.episodes, args.last)
            for row in rows:
                print(f"{run:60s} {row['timesteps']:>7}  {row['variant']:14s} {row['return_mean']:10.1f}", flush=True)
    except ValueError as error:
        raise SystemExit(f"reevaluate: {error}") from error
    return 0
