"""Aggregation of a learning sweep: ``summary.csv``, ``table.md`` and ``curves_ENV.png`` under the sweep's folder.

Per (env, method), over seeds:

- final return: the deterministic evaluation return at the end of training, on the dense reward;
- AUC: the area under the evaluation curve divided by its length in steps, i.e. the mean evaluation return over
  training (trapezoid rule from step 0 to the budget), so it is in the units of the return and rewards learning
  early as well as learning well.

Both are reported as mean ± sample standard deviation (ddof=1) over seeds. The table has the layout of the paper's
Table I, one env per row and one method per column, with a "paper" column beside each of ours. The paper's numbers
come from a YAML file (``--paper-results``) with this layout::

    source: Raisi et al., arXiv 2209.08169, Table I
    entries:
      Hopper-v5:
        value_sum: {mean: 3000.0, std: 100.0, steps: 1000000}

keyed by env id and method (``sac``, a scoring, or a full method name such as ``value_sum-simulator``). Without a
file, or for an entry the file lacks, the paper cell reads "n/a (not found)": no number is ever made up.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_vsmbrl.benchmark.learn import (
    DYNAMICS,
    SCORINGS,
    VARIANT_SEP,
    BadRun,
    RunSpec,
    load_run,
    parse_method,
    split_variant,
)

#: Column order of the table: the baseline, then the scorings from the paper's baselines to its proposal.
TABLE_SCORINGS = ("reward_sum", "reward_value", "value_sum")
NOT_FOUND = "n/a (not found)"
#: Columns of ``summary.csv``.
SUMMARY_FIELDS = (
    "env_id",
    "method",
    "steps",
    "n_seeds",
    "final_mean",
    "final_std",
    "auc_mean",
    "auc_std",
    "policy_mean",
    "policy_std",
    "wall_time_s",
)


@dataclass
class Curve:
    """One finished run's evaluation curve."""

    spec: RunSpec
    timesteps: np.ndarray  # (T,)
    returns: np.ndarray  # (T,)
    wall_time_s: float
    policy_returns: np.ndarray | None = None  # (T,), the actor alone; None for runs logged without it
    code: str = "unknown"  # learn.code_fingerprint() of the code that made the run


@dataclass
class Summary:
    """Mean and spread over the seeds of one (env, method)."""

    env_id: str
    method: str
    steps: int
    n_seeds: int
    final_mean: float
    final_std: float
    auc_mean: float
    auc_std: float
    wall_time_s: float
    policy_mean: float = math.nan
    policy_std: float = math.nan


def read_curve(run_dir: Path, spec: RunSpec) -> Curve:
    """Load ``eval.csv`` and ``done.json`` of a finished run.

    :raises BadRun: when its files do not validate (:func:`sb3_vsmbrl.benchmark.learn.load_run`)
    """
    rows, done = load_run(run_dir, spec)
    return Curve(
        spec=spec,
        timesteps=np.array([r["timesteps"] for r in rows]),
        returns=np.array([r["return_mean"] for r in rows]),
        wall_time_s=float(done.get("wall_time_s", math.nan)),
        policy_returns=np.array([r["policy_return_mean"] for r in rows]),
        code=str(done.get("code", "unknown")),
    )


def normalized_auc(timesteps: np.ndarray, returns: np.ndarray) -> float:
    """Trapezoid area under the curve divided by its span: the mean evaluation return over training."""
    span = float(timesteps[-1] - timesteps[0])
    if span <= 0:
        return float(returns[-1])
    # Written out: np.trapezoid is numpy >= 2 only and np.trapz is gone from it.
    return float(np.sum(0.5 * (returns[1:] + returns[:-1]) * np.diff(timesteps)) / span)


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=np.float64)
    return float(array.mean()), float(array.std(ddof=1)) if array.size > 1 else math.nan


def summarize(curves: Sequence[Curve]) -> list[Summary]:
    """Group curves by (env, method), in first-seen order, and reduce over seeds."""
    groups: dict[tuple[str, str], list[Curve]] = {}
    for curve in curves:
        groups.setdefault((curve.spec.env_id, curve.spec.method), []).append(curve)
    summaries = []
    for (env_id, method), group in groups.items():
        final_mean, final_std = _mean_std([float(c.returns[-1]) for c in group])
        auc_mean, auc_std = _mean_std([normalized_auc(c.timesteps, c.returns) for c in group])
        policy = [float(c.policy_returns[-1]) for c in group if c.policy_returns is not None]
        policy_mean, policy_std = _mean_std(policy) if len(policy) == len(group) else (math.nan, math.nan)
        summaries.append(
            Summary(
                env_id=env_id,
                method=method,
                steps=group[0].spec.n_timesteps,
                n_seeds=len(group),
                final_mean=final_mean,
                final_std=final_std,
                auc_mean=auc_mean,
                auc_std=auc_std,
                wall_time_s=float(np.mean([c.wall_time_s for c in group])),
                policy_mean=policy_mean,
                policy_std=policy_std,
            )
        )
    return summaries


def load_paper_results(path: str | Path | None) -> tuple[str | None, dict[str, dict[str, dict[str, float]]]]:
    """``(source, entries)`` of a paper-results YAML (module docstring); ``(None, {})`` without a file."""
    if path is None:
        return None, {}
    with open(path) as file:
        data = yaml.safe_load(file) or {}
    entries = data.get("entries", {})
    for env_id, methods in entries.items():
        for method, cell in methods.items():
            if not {"mean", "steps"} <= set(cell):
                raise ValueError(f"{path}: entry {env_id}/{method} needs at least 'mean' and 'steps', got {cell}")
    return data.get("source"), entries


def _fmt(mean: float, std: float) -> str:
    if math.isnan(mean):
        return "n/a"
    if math.isnan(std):
        return f"{mean:.1f}"
    return f"{mean:.1f} ± {std:.1f}"


def _steps(steps: float) -> str:
    steps = int(steps)
    if steps >= 1_000_000 and steps % 100_000 == 0:
        return f"{steps / 1e6:g}M"
    if steps >= 1_000 and steps % 100 == 0:
        return f"{steps / 1e3:g}k"
    return str(steps)


def _paper_cell(entries: dict[str, dict[str, dict[str, float]]], env_id: str, method: str, scoring: str) -> str:
    cells = entries.get(env_id, {})
    cell = cells.get(method) or cells.get(scoring)
    if cell is None:
        return NOT_FOUND
    std = float(cell["std"]) if cell.get("std") is not None else math.nan
    return f"{_fmt(float(cell['mean']), std)} @ {_steps(cell['steps'])}"


def _ordering(row: dict[str, Summary], attribute: str) -> str:
    present = [(getattr(row[s], attribute), s) for s in SCORINGS if s in row and not math.isnan(getattr(row[s], attribute))]
    return " > ".join(name for _, name in sorted(present, reverse=True)) if len(present) > 1 else "-"


def _variants(methods: Iterable[str], dynamics: str) -> list[str | None]:
    """None (the plain methods), then every variant name among ``methods`` of this on-board model, first seen first."""
    names = [split_variant(m)[1] for m in methods if m != "sac" and parse_method(m)[2] == dynamics]
    return [None, *dict.fromkeys(n for n in names if n is not None)]


def markdown_table(
    summaries: Sequence[Summary], attribute: str, paper: dict[str, dict[str, dict[str, float]]] | None
) -> list[str]:
    """One markdown table per on-board model: env rows, method columns, "paper" beside each when ``paper`` is given.

    A variant of the methods (``value_sum-ensemble+d1off``) has a row of its own under its env's, ``ENV +d1off``;
    SAC has no variants and the paper none of our variants, so those cells read "-".

    :param summaries: the aggregates
    :param attribute: "final", "auc" or "policy" (the final return of the actor alone)
    :param paper: the paper's entries, or None for a table without paper columns
    """
    lines: list[str] = []
    by_env: dict[str, dict[str, Summary]] = {}
    for s in summaries:
        by_env.setdefault(s.env_id, {})[s.method] = s
    for dynamics in DYNAMICS:
        if not any(m != "sac" and parse_method(m)[2] == dynamics for row in by_env.values() for m in row):
            continue
        header = ["Env", "Steps (ours)", "Seeds", "SAC"]
        if paper is not None:
            header.append("SAC (paper)")
        for scoring in TABLE_SCORINGS:
            header.append(scoring)
            if paper is not None:
                header.append(f"{scoring} (paper)")
        header.append("Our order of the scorings")
        lines += [f"On-board model: **{dynamics}**", "", "| " + " | ".join(header) + " |"]
        lines.append("|" + "|".join(["---"] * len(header)) + "|")
        for env_id, row in by_env.items():
            for variant in _variants(row, dynamics):
                suffix = "" if variant is None else VARIANT_SEP + variant
                methods = [f"{s}-{dynamics}{suffix}" for s in TABLE_SCORINGS]
                cells = [s for s in row.values() if (s.method == "sac" and variant is None) or s.method in methods]
                if not cells:
                    continue
                seeds = sorted({s.n_seeds for s in cells})
                label = env_id if variant is None else f"{env_id} {VARIANT_SEP}{variant}"
                values = [label, _steps(max(s.steps for s in cells)), "/".join(map(str, seeds))]
                for method, scoring in (("sac", "sac"), *((f"{s}-{dynamics}{suffix}", s) for s in TABLE_SCORINGS)):
                    summary = row.get(method)
                    if variant is not None and method == "sac":
                        values.append("-")
                    elif summary is None:
                        values.append("not run")
                    else:
                        values.append(_fmt(getattr(summary, f"{attribute}_mean"), getattr(summary, f"{attribute}_std")))
                    if paper is not None:
                        values.append(_paper_cell(paper, env_id, method, scoring) if variant is None else "-")
                by_scoring = {parse_method(m)[1] or "": s for m, s in row.items() if m in methods}
                values.append(_ordering(by_scoring, f"{attribute}_mean"))
                lines.append("| " + " | ".join(values) + " |")
        lines.append("")
    return lines


def plot_curves(curves: Sequence[Curve], env_id: str, path: Path) -> Path:
    """Learning curves of one env: one panel per on-board model, mean over seeds with a ±std band, SAC in each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = [c for c in curves if c.spec.env_id == env_id]
    panels = [d for d in DYNAMICS if any(parse_method(c.spec.method)[2] == d for c in mine)] or ["sac only"]
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.6), squeeze=False, sharey=True)
    colors = {"sac": "black", "reward_sum": "tab:orange", "reward_value": "tab:green", "value_sum": "tab:blue"}
    # A variant keeps its scoring's colour, with a line style of its own.
    styles: list[Any] = [":", "-.", (0, (5, 1)), (0, (3, 1, 1, 1, 1, 1)), (0, (1, 3))]
    for ax, dynamics in zip(axes[0], panels, strict=True):
        variants = _variants((c.spec.method for c in mine), dynamics) if dynamics != "sac only" else [None]
        for number, variant in enumerate(variants):
            suffix = "" if variant is None else VARIANT_SEP + variant
            for key in ("sac", *TABLE_SCORINGS) if variant is None else TABLE_SCORINGS:
                method = key if key == "sac" else f"{key}-{dynamics}{suffix}"
                group = [c for c in mine if c.spec.method == method]
                if not group:
                    continue
                # Seeds share their evaluation steps; a shorter curve (another budget) is cut to the common part.
                length = min(len(c.timesteps) for c in group)
                steps = group[0].timesteps[:length]
                returns = np.stack([c.returns[:length] for c in group])  # (seeds, T)
                mean, std = returns.mean(axis=0), returns.std(axis=0, ddof=1) if len(group) > 1 else np.zeros(length)
                label = f"SAC (n={len(group)})" if key == "sac" else f"{key}{suffix} (n={len(group)})"
                style = "--" if key == "sac" else "-" if variant is None else styles[(number - 1) % len(styles)]
                ax.plot(steps, mean, color=colors[key], linestyle=style, label=label)
                ax.fill_between(steps, mean - std, mean + std, color=colors[key], alpha=0.15, linewidth=0)
        ax.set_title(f"{env_id}, {dynamics}" if dynamics != "sac only" else env_id, fontsize=10)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    axes[0][0].set_ylabel("eval return (dense, deterministic)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def aggregate(out_dir: str | Path, specs: Sequence[RunSpec], paper_results: str | Path | None = None) -> list[Path]:
    """Aggregate the finished runs among ``specs`` under ``out_dir``; runs not finished yet are listed as missing.

    :param out_dir: the sweep's folder
    :param specs: the sweep's runs
    :param paper_results: YAML of the paper's numbers (module docstring), or None
    :return: the files written
    """
    out = Path(out_dir)
    curves: list[Curve] = []
    missing: list[tuple[RunSpec, str]] = []  # the runs left out, with why when a marker is there but does not validate
    for spec in specs:
        try:
            curves.append(read_curve(out / spec.relpath, spec))
        except BadRun as error:
            if not (out / spec.relpath / "done.json").exists():
                missing.append((spec, ""))  # not finished yet
                continue
            missing.append((spec, f" ({error})"))
            warnings.warn(f"{out / spec.relpath}: {error}; left out as not finished", stacklevel=2)
    summaries = summarize(curves)
    written: list[Path] = []

    summary_path = out / "summary.csv"
    with open(summary_path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(SUMMARY_FIELDS)
        writer.writerows([getattr(s, name) for name in SUMMARY_FIELDS] for s in summaries)
    written.append(summary_path)

    source, entries = load_paper_results(paper_results)
    lines = [
        "### Final evaluation return (mean ± std over seeds)",
        "",
        "Deterministic policy, dense reward, at the end of each run; ours at the budget in *Steps (ours)*, the paper's "
        "at the budget after its @.",
        f"Paper numbers: {source or NOT_FOUND + ' — see docs/benchmarks.md'}.",
        "",
        *markdown_table(summaries, "final", entries),
        "### Area under the learning curve (mean evaluation return over training, mean ± std over seeds)",
        "",
        *markdown_table(summaries, "auc", None),
    ]
    if any(not math.isnan(s.policy_mean) for s in summaries if s.method != "sac"):
        lines += [
            "### Final return of the SAC actor alone (VSMBRL runs evaluated without the planner)",
            "",
            "Against the first table, this separates what the planner adds when acting from what planning and the "
            "imagined critic updates did to the learned policy; the SAC column repeats SAC's final return.",
            "",
            *markdown_table(summaries, "policy", None),
        ]
    codes: dict[str, int] = {}
    for curve in curves:
        codes[curve.code] = codes.get(curve.code, 0) + 1
    lines.append("Code of the runs (learn.code_fingerprint): " + ", ".join(f"{c} ({n} runs)" for c, n in codes.items()))
    if len(codes) > 1:
        lines.append("**The runs above come from different code; compare them with care.**")
    lines.append("")
    if missing:
        lines += ["Runs not finished (left out above):", ""]
        lines += [f"- {s.env_id} {s.method} seed {s.seed}{why}" for s, why in missing]
        lines.append("")
    table_path = out / "table.md"
    table_path.write_text("\n".join(lines))
    written.append(table_path)

    for env_id in dict.fromkeys(c.spec.env_id for c in curves):
        written.append(plot_curves(curves, env_id, out / f"curves_{env_id}.png"))
    return written
