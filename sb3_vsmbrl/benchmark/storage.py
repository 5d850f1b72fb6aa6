"""A sweep's folder: what a finished run leaves in ``OUT/runs/ENV/METHOD/seedS/`` (``eval.csv``, ``done.json``, and
the optional ``diagnostics.csv`` and ``evaluations.npz``), when its files validate (:func:`load_run`), the runs a folder
records (:func:`recorded_specs`), and the fingerprint of the code that made them. The jobs of
:mod:`~sb3_vsmbrl.benchmark.learn` write these files and :mod:`~sb3_vsmbrl.benchmark.report` reads them; it imports
neither.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import itertools
import json
import math
import os
import subprocess
import warnings
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from sb3_vsmbrl.benchmark.specs import METHODS, RunSpec, parse_method, split_variant

__all__ = [
    "CHECKPOINTS",
    "DIAGNOSTIC_FIELDS",
    "EVAL_FIELDS",
    "BadRun",
    "code_fingerprint",
    "code_source",
    "describe_source",
    "is_done",
    "load_run",
    "recorded_specs",
    "source_label",
    "write_json",
    "write_run",
]

#: The folder of a run's saved models (``learn --checkpoints``), one ``STEPS.zip`` per evaluation point.
CHECKPOINTS = "checkpoints"
#: Columns of ``eval.csv``.
#: ``policy_return_mean`` is the SAC actor of a VSMBRL run evaluated alone, without the planner (the same number as
#: ``return_mean`` for SAC): it tells what the planner adds at decision time from what it did to learning.
EVAL_FIELDS = (
    "timesteps",
    "return_mean",
    "return_std",
    "length_mean",
    "policy_return_mean",
    "train_time_s",
    "eval_time_s",
)
#: Columns of ``diagnostics.csv``, one row per evaluation of a VSMBRL run (:meth:`VSMBRL.training_diagnostics` at
#: that point; an empty cell for a figure not there yet, such as the model's before its first fit). ``eval_plans`` is
#: the deterministic plans of that evaluation's planner episodes, ``override_share`` the share of them that did not
#: take the policy's mean action; the other counters are the run's totals so far. Not part of a run's validation.
DIAGNOSTIC_FIELDS = (
    "timesteps",
    "override_share",
    "eval_plans",
    "critic_loss",
    "imagined_critic_loss",
    "model_val_mse",
    "model_val_loss",
    "model_train_loss",
    "imagined_updates_per_step",
    "rollout_horizon",
    "open_loop_error_h",
    "open_loop_error_max",
    "calls",
    "fallbacks",
    "invalid_candidates",
    "deterministic_plans",
    "mean_overridden",
)


def recorded_specs(out_dir: str | Path, env_order: Sequence[str] = ()) -> list[RunSpec]:
    """The runs under ``out_dir/runs`` with the settings their own ``done.json`` records, whatever today's presets,
    YAML and defaults say: what ``--recorded`` aggregates. A ``done.json`` that holds no settings is skipped with a
    warning; the rest are checked as usual when aggregated (:func:`load_run`).

    :param out_dir: a sweep's folder
    :param env_order: env ids in the order wanted (a preset's); the others follow in alphabetical order
    :return: the runs env by env, then seed by seed, every method of a seed in :data:`METHODS` order (a variant after
        its method), as :func:`plan_runs` orders them
    """
    specs = []
    for path in sorted(Path(out_dir).glob("runs/*/*/seed*/done.json")):
        try:
            done = json.loads(path.read_text())
            spec = RunSpec(**done["spec"])
            parse_method(spec.method)
        except (OSError, ValueError, TypeError, KeyError) as error:
            warnings.warn(f"{path}: no settings to read ({error!r}); left out", stacklevel=2)
            continue
        specs.append(spec)
    envs = {env_id: i for i, env_id in enumerate(dict.fromkeys([*env_order, *sorted(s.env_id for s in specs)]))}

    def method_key(method: str) -> tuple[int, str]:
        base, variant = split_variant(method)
        return METHODS.index(base), variant or ""

    return sorted(specs, key=lambda s: (envs[s.env_id], s.seed, method_key(s.method)))


def _write_csv(path: Path, rows: Iterable[Mapping[str, float | None]], fields: Sequence[str] = EVAL_FIELDS) -> None:
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)  # None (a figure not there) is written as an empty cell
        writer.writeheader()
        writer.writerows(rows)
    os.replace(tmp, path)  # a reader never sees half a file


def _write_evaluations(path: Path, evaluations: Mapping[str, Sequence[Any]]) -> None:
    """``evaluations.npz`` as SB3's EvalCallback writes it (``timesteps``, ``results`` and ``ep_lengths``, one row
    of episodes per evaluation), which RL Zoo's plot scripts read; ``policy_results`` holds the actor alone."""
    import numpy as np

    tmp = path.with_suffix(".npz.tmp")
    with open(tmp, "wb") as file:  # a file object: np.savez would add ".npz" to a name
        arrays: dict[str, Any] = {key: np.asarray(value) for key, value in evaluations.items()}
        np.savez(file, **arrays)
    os.replace(tmp, path)


def write_run(
    run_dir: Path,
    rows: list[dict[str, float]],
    done: dict[str, Any] | None = None,
    diagnostics: Sequence[Mapping[str, float | None]] | None = None,
    evaluations: Mapping[str, Sequence[Any]] | None = None,
) -> None:
    """Write ``eval.csv`` (and, for a finished run, ``done.json``, last) under ``run_dir``; ``diagnostics.csv`` and
    ``evaluations.npz`` too when given (:func:`sb3_vsmbrl.benchmark.learn.run_job`'s ``diagnostics`` and ``evaluations``)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_csv(run_dir / "eval.csv", rows)
    if diagnostics:
        _write_csv(run_dir / "diagnostics.csv", diagnostics, DIAGNOSTIC_FIELDS)
    if evaluations:
        _write_evaluations(run_dir / "evaluations.npz", evaluations)
    if done is not None:
        write_json(run_dir / "done.json", done)


def write_json(path: Path, value: Any) -> None:
    """Write ``value`` as JSON to ``path`` through a temporary file of this process's own, then rename it into place,
    so a reader (or a second writer) never sees half a file."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(value, indent=2, sort_keys=True, default=str))
    os.replace(tmp, path)


class BadRun(ValueError):
    """A run folder's files do not hold a finished run of the settings asked for; the message says why."""


def load_run(run_dir: Path, spec: RunSpec) -> tuple[list[dict[str, float]], dict[str, Any]]:
    """The evaluation rows and the ``done.json`` of a finished run of ``spec``, once they validate: ``done.json`` an
    object with ``spec``'s fingerprint, ``eval.csv`` with every column of :data:`EVAL_FIELDS`, every value a finite
    number, steps that increase up to the budget. Whatever else a folder holds (a run cut short, a second sweep's
    log beside another's marker, a file edited by hand) makes the run unfinished, so a sweep redoes it.

    :raises BadRun: naming the first thing that does not validate
    """
    try:
        text = (run_dir / "done.json").read_text()
    except OSError:
        raise BadRun("no done.json") from None
    try:
        done = json.loads(text)
    except ValueError as error:
        raise BadRun(f"done.json is not JSON ({error})") from None
    if not isinstance(done, dict):
        raise BadRun(f"done.json holds a {type(done).__name__}, not an object")
    if done.get("fingerprint") != spec.fingerprint():
        raise BadRun(f"done.json has fingerprint {done.get('fingerprint')!r}, the settings {spec.fingerprint()!r}")
    wall = done.get("wall_time_s", 0.0)
    if isinstance(wall, bool) or not isinstance(wall, (int, float)) or not math.isfinite(wall):
        raise BadRun(f"done.json: wall_time_s = {wall!r} is not a number")
    rows: list[dict[str, float]] = []
    try:
        with open(run_dir / "eval.csv", newline="") as file:
            reader = csv.DictReader(file)
            missing = [name for name in EVAL_FIELDS if name not in (reader.fieldnames or ())]
            if missing:
                raise BadRun(f"eval.csv has no column {missing} (header {reader.fieldnames})")
            for row in reader:
                where = f"eval.csv line {reader.line_num}"
                if None in row:
                    raise BadRun(f"{where}: more values than columns")
                values = {}
                for name in EVAL_FIELDS:
                    if row[name] is None:
                        raise BadRun(f"{where}: no {name} (fewer values than columns)")
                    try:
                        values[name] = float(row[name])
                    except ValueError:
                        raise BadRun(f"{where}: {name} = {row[name]!r} is not a number") from None
                    if not math.isfinite(values[name]):
                        raise BadRun(f"{where}: {name} = {row[name]!r} is not finite")
                rows.append(values)
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise BadRun(f"eval.csv cannot be read ({error})") from None
    steps = [row["timesteps"] for row in rows]
    if not steps:
        raise BadRun("eval.csv has no rows")
    if any(not step.is_integer() for step in steps) or any(b <= a for a, b in itertools.pairwise(steps)):
        raise BadRun("eval.csv: timesteps are not whole numbers that increase")
    if steps[-1] != spec.n_timesteps:
        raise BadRun(f"eval.csv ends at step {steps[-1]:.0f}, the budget is {spec.n_timesteps}")
    return rows, done


def is_done(run_dir: Path, spec: RunSpec) -> bool:
    """True when ``run_dir`` holds a finished run of ``spec`` whose files validate (:func:`load_run`)."""
    try:
        load_run(run_dir, spec)
    except BadRun:
        return False
    return True


@functools.cache
def code_fingerprint() -> str:
    """Hash of the package's source and YAML files: which code produced a run.

    It is recorded, not part of :meth:`RunSpec.fingerprint`: a restarted sweep keeps the runs that edited code
    produced, and the report lists every code hash among the runs it aggregates, so a mix is visible. Computed once
    per process, at its first call (a run calls it before it trains): a process runs the modules it imported at its
    start, whatever is edited on disk afterwards.
    """
    import sb3_vsmbrl
    from sb3_vsmbrl.zoo import HYPERPARAMS_DIR

    root = Path(sb3_vsmbrl.__file__).resolve().parent
    files = sorted(p for p in root.rglob("*.py") if "__pycache__" not in p.parts)
    files += sorted(HYPERPARAMS_DIR.resolve().glob("*.yml"))
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def git_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Where the files at ``path`` come from: the git commit checked out there and whether ``path`` has changes
    against it (untracked files included). ``commit`` and ``dirty`` are None where ``path`` is in no git work tree
    or git cannot run (an installed wheel, a machine without git)."""
    state: dict[str, Any] = {"path": str(Path(path).resolve()), "commit": None, "dirty": None}

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", *args], cwd=state["path"], capture_output=True, text=True, check=True, timeout=30
        ).stdout.strip()

    try:
        commit = git("rev-parse", "HEAD")
        changes = git("status", "--porcelain", "--", ".")
    except (OSError, subprocess.SubprocessError):
        return state
    state.update(commit=commit[:12], dirty=bool(changes))
    return state


@functools.cache
def code_source() -> dict[str, Any]:
    """:func:`git_state` of the package this process imported, taken once per process with
    :func:`code_fingerprint`: it names the folder the code came from (a clone, or a working tree that is being
    edited), its commit and whether it had uncommitted changes."""
    import sb3_vsmbrl

    return git_state(Path(sb3_vsmbrl.__file__).resolve().parent)


def machine_description() -> dict[str, Any]:
    """What a run's floating-point results depend on besides the code: the CPU model, the instruction set torch's
    kernels were built for on it (``torch.backends.cpu.get_cpu_capability``), torch's thread count and the versions
    of the libraries that compute the env and the learning. Two machines with another CPU model can give runs of
    the same code and seed that part at the last digits and then apart; ``done.json`` keeps this beside ``source``."""
    import platform
    from importlib import metadata

    import torch as th

    cpu = platform.processor() or ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    versions: dict[str, str] = {}
    for name in ("stable-baselines3", "gymnasium", "mujoco", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {
        "cpu": cpu,
        "torch_cpu_capability": th.backends.cpu.get_cpu_capability(),
        "torch_threads": th.get_num_threads(),
        "libraries": versions,
    }


def source_label(source: Any) -> str:
    """A run's ``source`` (:func:`code_source`, as ``done.json`` records it) in words: ``commit X``, with ``+
    uncommitted changes`` where the package folder had some; "" where no commit is recorded (no git work tree, or
    a run of code before ``source`` existed)."""
    if not isinstance(source, Mapping) or not source.get("commit"):
        return ""
    return f"commit {source['commit']}" + (" + uncommitted changes" if source.get("dirty") else "")


def describe_source(code: str, source: Mapping[str, Any]) -> str:
    """One line on the code a sweep runs, e.g. ``code 1a2b3c4d5e6f from /repo/sb3_vsmbrl (commit ce7611d0a1b2 +
    uncommitted changes)``: printed when a sweep starts, so a run meant for a clean clone that imports a working
    tree being edited shows it at once."""
    return f"code {code} from {source.get('path')} ({source_label(source) or 'not in a git work tree'})"
