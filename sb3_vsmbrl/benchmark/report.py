"""Aggregation of a learning sweep: ``summary.csv``, ``table.md`` and ``curves_ENV.png`` under the sweep's folder, and,
from the files newer runs write beside ``eval.csv``, ``diagnostics.md`` (the VSMBRL runs' training diagnostics),
``iqm.csv``/``iqm.md`` (interquartile means with stratified bootstrap intervals, when rliable imports) and ``rl_zoo/``
(every run's ``evaluations.npz`` in the RL Zoo's layout, for ``rl_zoo3.plots``).

Per (env, method), over seeds:

- final return: the deterministic evaluation return at the end of training, on the dense reward;
- AUC: the area under the evaluation curve divided by its length in steps, i.e. the mean evaluation return over
  training (trapezoid rule from step 0 to the budget), so it is in the units of the return and rewards learning
  early as well as learning well.

Both are reported as mean ± sample standard deviation (ddof=1) over seeds. The table has the layout of the paper's
Table I, one env per row and one method per column, with a "paper" column beside each of ours and the budgets of both
(ours are much smaller than the paper's on the cpu preset: the table says by how much). The paper's numbers come from
a YAML file (``--paper-results``, by default the paper's Table I shipped as :data:`PAPER_TABLE`) with this layout::

    source: Raisi et al., arXiv 2209.08169, Table I
    model: simulator          # optional: the on-board model of the numbers
    entries:
      Hopper-v5:
        value_sum: {mean: 3000.0, std: 100.0, steps: 1000000}

keyed by env id and method (``sac``, a scoring, or a full method name such as ``value_sum-simulator``). A scoring's
entry stands beside that scoring with every on-board model; when ``model`` is given, it is marked with that model
beside another's. For an entry the file lacks, the paper cell reads "n/a (not found)": no number is ever made up.
"""

from __future__ import annotations

import csv
import importlib.util
import itertools
import math
import shutil
import warnings
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from sb3_vsmbrl.benchmark.specs import DYNAMICS, SCORINGS, VARIANT_SEP, RunSpec, parse_method, split_variant
from sb3_vsmbrl.benchmark.storage import DIAGNOSTIC_FIELDS, BadRun, load_run, source_label

#: The paper's Table I (Sum-Val, Sum-R-Val, Sum-R: value_sum, reward_value, reward_sum; exact simulator), the
#: default of ``--paper-results``.
PAPER_TABLE = Path(__file__).with_name("paper_table1.yml")
#: Column order of the table: the baseline, then the scorings from the paper's baselines to its proposal.
TABLE_SCORINGS = SCORINGS[::-1]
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
    source: str = ""  # storage.source_label of done.json's "source": "commit X [+ uncommitted changes]", or ""
    diagnostics: dict[str, np.ndarray] | None = None  # diagnostics.csv by column, (T,) each, NaN for an empty cell
    evaluations: Path | None = None  # the run's evaluations.npz, when it has one that matches eval.csv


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

    :raises BadRun: when its files do not validate (:func:`sb3_vsmbrl.benchmark.storage.load_run`)
    """
    rows, done = load_run(run_dir, spec)
    timesteps = np.array([r["timesteps"] for r in rows])
    return Curve(
        spec=spec,
        timesteps=timesteps,
        returns=np.array([r["return_mean"] for r in rows]),
        wall_time_s=float(done.get("wall_time_s", math.nan)),
        policy_returns=np.array([r["policy_return_mean"] for r in rows]),
        code=str(done.get("code", "unknown")),
        source=source_label(done.get("source")),
        diagnostics=read_diagnostics(run_dir, timesteps),
        evaluations=check_evaluations(run_dir, timesteps),
    )


def read_diagnostics(run_dir: Path, timesteps: np.ndarray) -> dict[str, np.ndarray] | None:
    """``diagnostics.csv`` of a run (:data:`sb3_vsmbrl.benchmark.storage.DIAGNOSTIC_FIELDS`) by column, NaN for an
    empty cell or a column the file lacks; None when the run has none (SAC, runs of older code). The file is optional:
    one that cannot be read, or whose steps are not those of ``eval.csv``, is left out with a warning."""
    path = run_dir / "diagnostics.csv"
    if not path.is_file():
        return None
    try:
        with open(path, newline="") as file:
            rows = list(csv.DictReader(file))
        columns = {
            name: np.array([math.nan if row.get(name) in (None, "") else float(row[name]) for row in rows])
            for name in DIAGNOSTIC_FIELDS
        }
    except (OSError, UnicodeDecodeError, csv.Error, ValueError) as error:
        warnings.warn(f"{path}: cannot be read ({error}); its diagnostics are left out", stacklevel=2)
        return None
    if not np.array_equal(columns["timesteps"], timesteps):
        warnings.warn(f"{path}: its steps are not those of eval.csv; its diagnostics are left out", stacklevel=2)
        return None
    return columns


def check_evaluations(run_dir: Path, timesteps: np.ndarray) -> Path | None:
    """The run's ``evaluations.npz`` when it holds ``timesteps`` equal to ``eval.csv``'s and ``results`` and
    ``ep_lengths`` of one row per evaluation; None without one, and with a warning for one that does not."""
    path = run_dir / "evaluations.npz"
    if not path.is_file():
        return None
    try:
        with np.load(path) as data:
            steps, results, lengths = data["timesteps"], data["results"], data["ep_lengths"]
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
        warnings.warn(f"{path}: cannot be read ({error!r}); left out of rl_zoo/", stacklevel=2)
        return None
    if not (np.array_equal(steps, timesteps) and results.ndim == 2 and len(results) == len(steps)) or (
        lengths.shape != results.shape
    ):
        warnings.warn(f"{path}: does not match eval.csv (steps or shapes); left out of rl_zoo/", stacklevel=2)
        return None
    return path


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


@dataclass(frozen=True)
class PaperResults:
    """A paper-results YAML (module docstring).

    :param source: where the numbers come from, quoted above the table
    :param model: the on-board model they were measured with, or None when the file does not say
    :param entries: ``{env_id: {method or scoring: {"mean", "std", "steps"}}}``
    """

    source: str | None
    model: str | None
    entries: dict[str, dict[str, dict[str, float]]]


def load_paper_results(path: str | Path | None) -> PaperResults | None:
    """The paper's numbers from a YAML file (module docstring); None without a file.

    :raises ValueError: for an entry without ``mean`` and ``steps``, or an unknown ``model``
    """
    if path is None:
        return None
    with open(path) as file:
        data = yaml.safe_load(file) or {}
    entries = data.get("entries") or {}
    for env_id, methods in entries.items():
        for method, cell in methods.items():
            if not isinstance(cell, dict) or not {"mean", "steps"} <= set(cell):
                raise ValueError(f"{path}: entry {env_id}/{method} needs at least 'mean' and 'steps', got {cell}")
    model = data.get("model")
    if model is not None and model not in DYNAMICS:
        raise ValueError(f"{path}: model {model!r} is not one of {list(DYNAMICS)}")
    return PaperResults(source=data.get("source"), model=model, entries=entries)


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


def _paper_cells(paper: PaperResults, env_id: str, dynamics: str) -> dict[str, tuple[dict[str, float], bool]]:
    """The paper's entries for the columns of one table row: ``{"sac" or scoring: (entry, of another model)}``."""
    cells = paper.entries.get(env_id, {})
    found = {}
    for key in ("sac", *TABLE_SCORINGS):
        method = key if key == "sac" else f"{key}-{dynamics}"
        if method in cells:
            found[key] = (cells[method], False)
        elif key in cells:
            found[key] = (cells[key], key != "sac" and paper.model is not None and paper.model != dynamics)
    return found


def _paper_cell(found: dict[str, tuple[dict[str, float], bool]], key: str, paper: PaperResults, with_steps: bool) -> str:
    if key not in found:
        return NOT_FOUND
    cell, other_model = found[key]
    std = float(cell["std"]) if cell.get("std") is not None else math.nan
    text = _fmt(float(cell["mean"]), std)
    if with_steps:  # the row's budgets differ between the paper's columns: each cell says its own
        text += f" @ {_steps(cell['steps'])}"
    return f"{text} ({paper.model})" if other_model else text


def _ordering(values: dict[str, float]) -> str:
    """``{scoring: value}`` -> "value_sum > reward_value = reward_sum", NaNs left out; "-" for fewer than two."""
    present = sorted(((values[s], s) for s in SCORINGS if s in values and not math.isnan(values[s])), key=lambda p: -p[0])
    if len(present) < 2:
        return "-"
    text = present[0][1]
    for (before, _), (value, name) in itertools.pairwise(present):
        text += f" {'=' if value == before else '>'} {name}"
    return text


def _variants(methods: Iterable[str], dynamics: str) -> list[str | None]:
    """None (the plain methods), then every variant name among ``methods`` of this on-board model, first seen first."""
    names = [split_variant(m)[1] for m in methods if m != "sac" and parse_method(m)[2] == dynamics]
    return [None, *dict.fromkeys(n for n in names if n is not None)]


def markdown_table(summaries: Sequence[Summary], attribute: str, paper: PaperResults | None) -> list[str]:
    """One markdown table per on-board model: env rows, method columns, "paper" beside each when ``paper`` is given.

    With ``paper``, a *Steps (paper)* column stands beside *Steps (ours)*. A variant of the methods
    (``value_sum-ensemble+d1off``) has a row of its own under its env's, ``ENV +d1off``; SAC has no variants and the
    paper none of our variants, so those cells read "-".

    :param summaries: the aggregates
    :param attribute: "final", "auc" or "policy" (the final return of the actor alone)
    :param paper: the paper's numbers, or None for a table without paper columns
    """
    lines: list[str] = []
    by_env: dict[str, dict[str, Summary]] = {}
    for s in summaries:
        by_env.setdefault(s.env_id, {})[s.method] = s
    for dynamics in DYNAMICS:
        if not any(m != "sac" and parse_method(m)[2] == dynamics for row in by_env.values() for m in row):
            continue
        header = ["Env", "Steps (ours)", *(["Steps (paper)"] if paper is not None else []), "Seeds", "SAC"]
        if paper is not None:
            header.append("SAC (paper)")
        for scoring in TABLE_SCORINGS:
            header.append(scoring)
            if paper is not None:
                header.append(f"{scoring} (paper)")
        header.append("Our order of the scorings")
        if paper is not None:
            header.append("The paper's order")
        lines += [f"On-board model: **{dynamics}**", "", "| " + " | ".join(header) + " |"]
        lines.append("|" + "|".join(["---"] * len(header)) + "|")
        for env_id, row in by_env.items():
            found = _paper_cells(paper, env_id, dynamics) if paper is not None else {}
            paper_steps = sorted({int(cell["steps"]) for cell, _ in found.values()})
            for variant in _variants(row, dynamics):
                suffix = "" if variant is None else VARIANT_SEP + variant
                methods = [f"{s}-{dynamics}{suffix}" for s in TABLE_SCORINGS]
                cells = [s for s in row.values() if (s.method == "sac" and variant is None) or s.method in methods]
                if not cells:
                    continue
                seeds = sorted({s.n_seeds for s in cells})
                values = [
                    env_id if variant is None else f"{env_id} {VARIANT_SEP}{variant}",
                    _steps(max(s.steps for s in cells)),
                ]
                if paper is not None:
                    values.append("-" if variant is not None else "/".join(map(_steps, paper_steps)) or "n/a")
                values.append("/".join(map(str, seeds)))
                for key in ("sac", *TABLE_SCORINGS):
                    summary = row.get("sac" if key == "sac" else f"{key}-{dynamics}{suffix}")
                    if variant is not None and key == "sac":
                        values.append("-")
                    elif summary is None:
                        values.append("not run")
                    else:
                        values.append(_fmt(getattr(summary, f"{attribute}_mean"), getattr(summary, f"{attribute}_std")))
                    if paper is not None:
                        values.append("-" if variant is not None else _paper_cell(found, key, paper, len(paper_steps) > 1))
                by_scoring = {
                    parse_method(m)[1] or "": getattr(s, f"{attribute}_mean") for m, s in row.items() if m in methods
                }
                values.append(_ordering(by_scoring))
                if paper is not None:
                    theirs = {key: float(cell["mean"]) for key, (cell, _) in found.items() if key != "sac"}
                    values.append("-" if variant is not None else _ordering(theirs))
                lines.append("| " + " | ".join(values) + " |")
        lines.append("")
    return lines


def budget_ratio(summaries: Sequence[Summary], paper: PaperResults) -> float:
    """How many times the paper's largest budget exceeds ours, at most, over the envs that both have (0 for none)."""
    ratios = [
        max(float(cell["steps"]) for cell in paper.entries[s.env_id].values()) / s.steps
        for s in summaries
        if paper.entries.get(s.env_id) and s.steps > 0
    ]
    return max(ratios, default=0.0)


def plot_curves(curves: Sequence[Curve], env_id: str, path: Path) -> Path:
    """Learning curves of one env: one panel per on-board model, mean over seeds with a ±std band, SAC in each."""
    try:
        import matplotlib
    except ImportError as error:
        raise ImportError('the learning curves need matplotlib: pip install "sb3-vsmbrl[plots]" (or [bench])') from error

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


def _paper_lines(summaries: Sequence[Summary], paper: PaperResults | None) -> list[str]:
    """What the table says about the paper's numbers: where they come from, their model, their budgets."""
    if paper is None:
        return ["No paper numbers in this table (--paper-results none)."]
    lines = [f"Paper numbers: {paper.source or 'source not given'}, at the budget in *Steps (paper)*."]
    if paper.model is not None:
        lines.append(
            f"They were measured with the {paper.model} on-board model; beside another model's columns they are "
            f"marked ({paper.model})."
        )
    ratio = budget_ratio(summaries, paper)
    if ratio > 1.5:
        lines.append(
            f"**Our budgets are up to {ratio:.0f}x smaller than the paper's**: our returns are those of a far shorter "
            "training, so compare the order of the scorings rather than the values."
        )
    return lines


#: The columns of ``diagnostics.md``: a ``diagnostics.csv`` column (or, for ``gap``, eval.csv's planner return less
#: the actor's), its heading, and its format.
DIAGNOSTICS_TABLE = (
    ("model_val_mse", "Model held-out MSE", "{:.4g}"),
    ("override_share", "Plans off the mean action", "{:.1%}"),
    ("critic_loss", "Critic loss, real", "{:.4g}"),
    ("imagined_critic_loss", "Critic loss, imagined", "{:.4g}"),
    ("gap", "Planner - actor return", "{:+.1f}"),
)


def diagnostics_lines(curves: Sequence[Curve]) -> list[str]:
    """``diagnostics.md``: per (env, method) with ``diagnostics.csv`` files, one row per evaluation step, each column
    the mean over the seeds that have a number there ("-" where none has: the model before its first fit, an
    evaluation without a plan); an empty list when no run has diagnostics."""
    groups: dict[tuple[str, str], list[Curve]] = {}
    for curve in curves:
        if curve.diagnostics is not None:
            groups.setdefault((curve.spec.env_id, curve.spec.method), []).append(curve)
    if not groups:
        return []
    lines = [
        "# Training diagnostics of the VSMBRL runs (mean over seeds at each evaluation)",
        "",
        "From each run's `diagnostics.csv` (`VSMBRL.training_diagnostics()` at each evaluation) and `eval.csv`. "
        "*Model held-out MSE*: the ensemble's latest fit, elites, normalised units (none for the simulator). "
        "*Plans off the mean action*: the share of that evaluation's deterministic plans whose chosen candidate was "
        "not the policy's mean action. *Critic loss*: on real (D2) and imagined (D1) minibatches, the mean over the "
        "last 1000 SAC updates (runs of code before `45313b4`: the latest update's, one minibatch). "
        "*Planner - actor return*: the evaluation return with the planner less that of the SAC actor alone "
        "(the two evaluations draw start states of their own, so it is not 0 even where the planner does not act).",
        "",
    ]
    for (env_id, method), group in groups.items():
        steps = sorted({float(t) for c in group for t in c.timesteps})
        header = ["Steps", *(title for _, title, _ in DIAGNOSTICS_TABLE)]
        lines += [f"## {env_id}, {method} (seeds: {len(group)})", "", "| " + " | ".join(header) + " |"]
        lines.append("|" + "|".join(["---"] * len(header)) + "|")
        for step in steps:
            cells = [_steps(step)]
            for key, _, fmt in DIAGNOSTICS_TABLE:
                values = []
                for curve in group:
                    at = np.flatnonzero(curve.timesteps == step)
                    if at.size == 0 or curve.diagnostics is None:
                        continue
                    if key == "gap":
                        value = (
                            math.nan if curve.policy_returns is None else curve.returns[at[0]] - curve.policy_returns[at[0]]
                        )
                    else:
                        value = curve.diagnostics[key][at[0]]
                    if math.isfinite(value):
                        values.append(float(value))
                cells.append(fmt.format(float(np.mean(values))) if values else "-")
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _rliable() -> tuple[Any, Any] | str:
    """rliable's ``library`` and ``metrics``, or why they do not import (not installed; rliable 1.2 also needs
    ``arch < 8``, which does not import with pandas 3)."""
    try:
        from rliable import library, metrics
    except Exception as error:  # an ImportError, or a TypeError from a dependency's version
        return f"{type(error).__name__}: {error}"
    return library, metrics


#: Columns of ``iqm.csv``.
IQM_FIELDS = (
    "env_id",
    "method",
    "n_seeds",
    "final_iqm",
    "final_ci_low",
    "final_ci_high",
    "auc_iqm",
    "auc_ci_low",
    "auc_ci_high",
)


def interval_estimates(curves: Sequence[Curve], reps: int = 2000, seed: int = 0) -> list[dict[str, Any]] | str:
    """Per (env, method), the interquartile mean over seeds of the final return and of the AUC, each with a 95%
    stratified bootstrap confidence interval (rliable, Agarwal et al. 2021; percentile method, ``reps`` resamples,
    the seeds of each column resampled on their own); rows of :data:`IQM_FIELDS`, in first-seen order. With fewer
    than four seeds the IQM trims nothing and equals the mean.

    :return: the rows, or why rliable is not available
    """
    modules = _rliable()
    if isinstance(modules, str):
        return modules
    library, metrics = modules
    groups: dict[tuple[str, str], list[Curve]] = {}
    for curve in curves:
        groups.setdefault((curve.spec.env_id, curve.spec.method), []).append(curve)
    scores = {
        key: np.array([[float(c.returns[-1]), normalized_auc(c.timesteps, c.returns)] for c in group])  # (seeds, 2)
        for key, group in groups.items()
    }

    def iqm(x: np.ndarray) -> np.ndarray:  # (seeds, 2) -> (2,)
        return np.array([metrics.aggregate_iqm(x[:, 0]), metrics.aggregate_iqm(x[:, 1])])

    rows = []
    # rliable 1.2 draws its resamples from NumPy's global generator whatever random_state says: seed that one for
    # intervals that a rebuild reproduces, and give it back as it was.
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)  # arch's note on random_state, which rliable passes on
            for (env_id, method), matrix in scores.items():
                point, interval = library.get_interval_estimates(
                    {"run": matrix}, iqm, reps=reps, random_state=np.random.RandomState(seed)
                )
                (final, auc), ((final_low, auc_low), (final_high, auc_high)) = point["run"], interval["run"]
                numbers = [float(x) for x in (final, final_low, final_high, auc, auc_low, auc_high)]
                rows.append(dict(zip(IQM_FIELDS, (env_id, method, len(matrix), *numbers), strict=True)))
    finally:
        np.random.set_state(state)
    return rows


def iqm_lines(rows: Sequence[dict[str, Any]], summaries: Sequence[Summary]) -> list[str]:
    """``iqm.md``: the IQM and its interval beside the mean ± std of ``table.md``, one row per (env, method)."""
    by_key = {(s.env_id, s.method): s for s in summaries}
    header = ["Env", "Method", "Seeds", "Final, mean ± std", "Final, IQM [95% CI]", "AUC, mean ± std", "AUC, IQM [95% CI]"]
    lines = [
        "# Interquartile mean over seeds, 95% stratified bootstrap confidence interval (rliable)",
        "",
        "Beside the mean ± std (ddof = 1) of `table.md`. With fewer than four seeds the IQM trims nothing and equals "
        "the mean, and an interval from so few seeds is rough.",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] * len(header)) + "|",
    ]
    for row in rows:
        s = by_key[(row["env_id"], row["method"])]
        lines.append(
            f"| {row['env_id']} | {row['method']} | {row['n_seeds']} | {_fmt(s.final_mean, s.final_std)} | "
            f"{row['final_iqm']:.1f} [{row['final_ci_low']:.1f}, {row['final_ci_high']:.1f}] | "
            f"{_fmt(s.auc_mean, s.auc_std)} | {row['auc_iqm']:.1f} [{row['auc_ci_low']:.1f}, {row['auc_ci_high']:.1f}] |"
        )
    lines.append("")
    return lines


#: The folder of the RL Zoo's layout under a sweep's folder: ``rl_zoo/METHOD/ENV_SEED/evaluations.npz``.
ZOO_DIR = "rl_zoo"


def write_zoo_tree(out: Path, curves: Sequence[Curve]) -> Path | None:
    """Copy every run's ``evaluations.npz`` into the RL Zoo's layout, ``out/rl_zoo/ALGO/ENV_N/evaluations.npz``, the
    method as ALGO (in lower case, as ``rl_zoo3.plots.all_plots`` looks it up) and the seed as N. The tree is made
    anew from ``curves`` at every aggregate, like ``summary.csv``; only its own files are removed.

    :return: the tree's folder, or None when no run has the file
    """
    root = out / ZOO_DIR
    for old in root.glob("*/*/evaluations.npz"):
        old.unlink()
    for folder in [*root.glob("*/*"), *root.glob("*"), root]:
        try:
            folder.rmdir()  # the empty ones only
        except OSError:
            pass
    owners: dict[Path, str] = {}
    for curve in curves:
        if curve.evaluations is None:
            continue
        spec = curve.spec
        target = root / spec.method.lower() / f"{spec.env_id}_{spec.seed}" / "evaluations.npz"
        if owners.setdefault(target, spec.method) != spec.method:
            warnings.warn(
                f"{spec.method} and {owners[target]} share {target.parent} in {ZOO_DIR}/ (case); left out", stacklevel=2
            )
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(curve.evaluations, target)
    return root if owners else None


def aggregate(
    out_dir: str | Path,
    specs: Sequence[RunSpec],
    paper_results: str | Path | None = PAPER_TABLE,
    iqm_reps: int = 2000,
) -> list[Path]:
    """Aggregate the finished runs among ``specs`` under ``out_dir``; runs not finished yet are listed as missing.

    :param out_dir: the sweep's folder
    :param specs: the sweep's runs
    :param paper_results: YAML of the paper's numbers (module docstring), by default the paper's Table I; None for
        a table without paper columns
    :param iqm_reps: bootstrap resamples of ``iqm.md`` (about 0.3 s per 1000 and (env, method) on one core)
    :return: the files written (``rl_zoo/`` as one folder)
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

    paper = load_paper_results(paper_results)
    lines = [
        "### Final evaluation return (mean ± std over seeds)",
        "",
        "Deterministic policy, dense reward, at the end of each run, at the budget in *Steps (ours)*.",
        *_paper_lines(summaries, paper),
        "",
        *markdown_table(summaries, "final", paper),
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
    sources: dict[str, set[str]] = {}
    for curve in curves:
        codes[curve.code] = codes.get(curve.code, 0) + 1
        if curve.source:
            sources.setdefault(curve.code, set()).add(curve.source)
    lines.append(
        "Code of the runs (learn.code_fingerprint): "
        + ", ".join(f"{c} ({n} runs{''.join('; ' + x for x in sorted(sources.get(c, ())))})" for c, n in codes.items())
    )
    if len(codes) > 1:
        lines.append("**The runs above come from different code; compare them with care.**")
    lines.append("")
    estimates = interval_estimates(curves, iqm_reps) if curves else []
    if isinstance(estimates, str):
        lines += [f"No IQM with bootstrap intervals (iqm.md): rliable does not import ({estimates}).", ""]
    elif estimates:
        with open(out / "iqm.csv", "w", newline="") as file:
            iqm_writer = csv.DictWriter(file, fieldnames=IQM_FIELDS)
            iqm_writer.writeheader()
            iqm_writer.writerows(estimates)
        (out / "iqm.md").write_text("\n".join(iqm_lines(estimates, summaries)))
        written += [out / "iqm.csv", out / "iqm.md"]
        lines += ["Interquartile means with 95% stratified bootstrap intervals (rliable): iqm.md.", ""]
    if missing:
        lines += ["Runs not finished (left out above):", ""]
        lines += [f"- {s.env_id} {s.method} seed {s.seed}{why}" for s, why in missing]
        lines.append("")
    table_path = out / "table.md"
    table_path.write_text("\n".join(lines))
    written.append(table_path)

    diagnostics = diagnostics_lines(curves)
    if diagnostics:
        (out / "diagnostics.md").write_text("\n".join(diagnostics))
        written.append(out / "diagnostics.md")
    zoo = write_zoo_tree(out, curves)
    if zoo is not None:
        written.append(zoo)

    if curves and importlib.util.find_spec("matplotlib") is None:
        warnings.warn("matplotlib is not installed: no curves (pip install 'sb3-vsmbrl[plots]')", stacklevel=2)
        return written
    for env_id in dict.fromkeys(c.spec.env_id for c in curves):
        written.append(plot_curves(curves, env_id, out / f"curves_{env_id}.png"))
    return written
