"""The paper's learning comparison: ``python -m sb3_vsmbrl.benchmark learn --preset cpu``.

A sweep is the product env ids x methods x seeds. A method is plain SB3 SAC (``sac``, from ``hyperparams/sac.yml``)
or VSMBRL with one scoring and one on-board model (``value_sum-ensemble`` ... ``reward_sum-simulator``, from
``hyperparams/vsmbrl.yml``). Every run is an independent job: it trains with the YAML's settings (a preset may
override the budget and, for ``smoke`` only, shrink the networks), evaluates the deterministic policy every
``eval_freq`` steps on the dense reward (sparse ids are scored on the dense reward, as in the paper), and writes

    OUT/runs/ENV/METHOD/seedS/eval.csv     one row per evaluation, written as the run goes
    OUT/runs/ENV/METHOD/seedS/done.json    the run's settings, fingerprint, wall time; its presence marks it finished
    OUT/runs/ENV/METHOD/seedS/diagnostics.csv, evaluations.npz    VSMBRL's training diagnostics at each evaluation;
                                           every episode, as SB3's EvalCallback stores them (optional, not validated)

A finished run whose files validate (:func:`load_run`: the fingerprint of its settings, every column, finite numbers,
the whole budget) is skipped, so an interrupted sweep resumes where it stopped; SIGTERM and SIGINT end the workers and
leave every run finished or redoable. ``--variant NAME=JSON`` adds ``METHOD+NAME`` beside every VSMBRL method, its
constructor arguments updated, for ablations. Jobs run in a local process pool (``--workers``) or on a Ray cluster
(``--ray-address``). When every job is through, :mod:`sb3_vsmbrl.benchmark.report` aggregates the finished runs into
``summary.csv``, ``table.md`` (the paper's Table I beside ours) and one learning-curve PNG per env, with
``diagnostics.md``, ``iqm.md`` and the RL Zoo's layout ``rl_zoo/`` from the optional files.
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import itertools
import json
import math
import os
import platform
import re
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, cast

import yaml

from sb3_vsmbrl.dynamics import DYNAMICS
from sb3_vsmbrl.scoring import SCORERS

#: Scorings of the comparison, paper eq. 6 first (each with every on-board model of :data:`DYNAMICS`).
SCORINGS = ("value_sum", "reward_value", "reward_sum")
#: Every method of a sweep: the model-free baseline, then each scoring with each on-board model.
METHODS: tuple[str, ...] = ("sac", *(f"{s}-{d}" for d in DYNAMICS for s in SCORINGS))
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
    "calls",
    "fallbacks",
    "invalid_candidates",
    "deterministic_plans",
    "mean_overridden",
)
#: Between a method and its variant's name: ``value_sum-ensemble+d1off`` (``--variant``).
VARIANT_SEP = "+"
_VARIANT_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
#: YAML keys that are not constructor arguments and that the harness reads itself.
_HARNESS_KEYS = ("n_timesteps", "policy")

assert set(SCORINGS) <= set(SCORERS), "the benchmark's scorings must be registered scorers"


def split_variant(method: str) -> tuple[str, str | None]:
    """``"value_sum-ensemble+d1off"`` -> ``("value_sum-ensemble", "d1off")``; a plain name -> ``(name, None)``."""
    base, sep, variant = method.partition(VARIANT_SEP)
    return base, (variant if sep else None)


def parse_method(method: str) -> tuple[str, str | None, str | None]:
    """``"sac"`` -> ``("sac", None, None)``; ``"value_sum-ensemble"`` -> ``("vsmbrl", "value_sum", "ensemble")``.

    A variant (``value_sum-ensemble+d1off``, see :func:`parse_variant`) parses as its base method.

    :param method: a name from :data:`METHODS`, or a VSMBRL one with ``+VARIANT``
    :raises ValueError: for an unknown name
    """
    base, variant = split_variant(method)
    if variant is not None and not _VARIANT_NAME.fullmatch(variant):
        raise ValueError(f"method {method!r}: a variant name is letters, digits, '_', '.' and '-'")
    if base == "sac":
        if variant is not None:
            raise ValueError(f"method {method!r}: SAC has no variants (they are VSMBRL settings)")
        return "sac", None, None
    scoring, _, dynamics = base.rpartition("-")
    if scoring not in SCORINGS or dynamics not in DYNAMICS:
        raise ValueError(f"unknown method {method!r}: use one of {list(METHODS)}, optionally with +VARIANT")
    return "vsmbrl", scoring, dynamics


#: Keys a variant may not set: they name the method or the run, which a variant keeps.
_VARIANT_FIXED = ("scoring", "dynamics", "planning", "seed", "env_id", "policy", "env")


def parse_variant(text: str) -> tuple[str, dict[str, Any]]:
    """One ``--variant NAME=JSON``: ``d1off={"imagined_updates_per_step": 0}`` -> ``("d1off", {...})``.

    The JSON object holds VSMBRL constructor arguments that replace the method's own; its ``dynamics_kwargs``, if
    any, are merged key by key into the method's. The keys are checked against the constructors in
    :func:`make_spec`, where the on-board model is known.

    :raises ValueError: naming the variant, for a bad name or JSON that is not an object
    """
    name, sep, payload = text.partition("=")
    name = name.strip()
    if not sep or not _VARIANT_NAME.fullmatch(name):
        raise ValueError(f"--variant {text!r}: write NAME=JSON, NAME of letters, digits, '_', '.' and '-'")
    try:
        overrides = json.loads(payload)
    except json.JSONDecodeError as error:
        raise ValueError(f"--variant {name!r}: bad JSON ({error}): {payload!r}") from error
    if not isinstance(overrides, dict):
        raise ValueError(f"--variant {name!r}: the JSON must be an object of constructor arguments, got {payload!r}")
    if not isinstance(overrides.get("dynamics_kwargs", {}), dict):
        raise ValueError(f"--variant {name!r}: dynamics_kwargs must be an object, got {overrides['dynamics_kwargs']!r}")
    return name, overrides


@dataclass(frozen=True)
class EnvBudget:
    """One env of a preset.

    :param env_id: a registered id with an entry in both hyperparams files
    :param n_timesteps: training budget in env steps; None keeps the YAML's ``n_timesteps``
    :param eval_freq: evaluate every this many env steps (and at step 0 and at the end)
    """

    env_id: str
    n_timesteps: int | None
    eval_freq: int


@dataclass(frozen=True)
class Preset:
    """A named sweep.

    :param name: preset name
    :param envs: the envs and their budgets
    :param seeds: seeds of every (env, method)
    :param n_eval_episodes: episodes per evaluation
    :param overrides: keyword arguments replacing the YAML's for every run (SAC and VSMBRL)
    :param vsmbrl_overrides: keyword arguments replacing the YAML's for VSMBRL runs only
    :param ensemble_overrides: ``dynamics_kwargs`` replacing the YAML's for ensemble runs only
    :param description: one line for ``--help`` and the report
    """

    name: str
    envs: tuple[EnvBudget, ...]
    seeds: tuple[int, ...]
    n_eval_episodes: int
    overrides: dict[str, Any] = field(default_factory=dict)
    vsmbrl_overrides: dict[str, Any] = field(default_factory=dict)
    ensemble_overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""


PRESETS: dict[str, Preset] = {
    # Tiny networks and a few hundred steps: past learning_starts and model_learning_starts, so SAC's updates, the
    # model fits, the planner and the imagined critic updates all run. A harness check, not a result.
    "smoke": Preset(
        name="smoke",
        # A sparse id, so the smoke run also checks that evaluation pays the dense reward.
        envs=(EnvBudget("SparseInvertedDoublePendulum-v5", 160, 80),),
        seeds=(0, 1),
        n_eval_episodes=2,
        overrides=dict(learning_starts=40, batch_size=32, buffer_size=5_000, policy_kwargs=dict(net_arch=[32, 32])),
        vsmbrl_overrides=dict(
            n_trajectories=2, horizon=2, model_learning_starts=64, model_train_freq=48, imagined_buffer_size=2_000
        ),
        ensemble_overrides=dict(n_members=3, n_elites=2, hidden_size=32, n_layers=2, max_epochs=2, batch_size=64),
        description="harness check: one sparse env, 160 steps, tiny networks, N=2, H=2 (seconds per run)",
    ),
    # The paper's settings at budgets a 2-core CPU machine gets through in a few hours (docs/benchmarks.md has the
    # measured time of each env).
    "cpu": Preset(
        name="cpu",
        envs=(
            EnvBudget("InvertedPendulum-v5", 5_000, 500),
            EnvBudget("InvertedDoublePendulum-v5", 10_000, 1_000),
            EnvBudget("SparseInvertedDoublePendulum-v5", 10_000, 1_000),
            EnvBudget("Hopper-v5", 20_000, 2_000),
            # The paper's Cassie experiment (N = 3, H = 3 from the YAML) at a taste of its budget: a Cassie step is 60
            # MuJoCo steps, so it is the slowest env per step (docs/cassie.md).
            EnvBudget("CassieWalk-v0", 5_000, 1_000),
        ),
        seeds=(0, 1),
        n_eval_episodes=5,
        description="paper settings, 5 envs (Cassie included) at 5k-20k steps, 2 seeds (about 6 h on 2 cores)",
    ),
    # The paper's envs at the YAML budgets (1M steps; 100k for InvertedPendulum), for a GPU machine or a cluster.
    "paper": Preset(
        name="paper",
        envs=tuple(
            EnvBudget(env_id, None, 5_000 if env_id == "InvertedPendulum-v5" else 10_000)
            for env_id in (
                "InvertedPendulum-v5",
                "InvertedDoublePendulum-v5",
                "Reacher-v5",
                "Hopper-v5",
                "Walker2d-v5",
                "HalfCheetah-v5",
                "Ant-v5",
                "Humanoid-v5",
                "SparseInvertedDoublePendulum-v5",
                "SparseReacher-v5",
                "SparseHopper-v5",
                # Needs the Menagerie Cassie model (the cassie extra); without it these runs fail and the rest go on.
                "CassieWalk-v0",
            )
        ),
        seeds=(0, 1, 2, 3, 4),
        n_eval_episodes=10,
        description="paper settings and budgets (1M steps), every paper env of the YAML, 5 seeds (GPU or cluster)",
    ),
}


@dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; a plain, picklable record so that it travels to pool and Ray workers.

    :param env_id: env id
    :param method: a name from :data:`METHODS`, or a VSMBRL one with ``+VARIANT`` (its own run folder)
    :param seed: seed of the agent, the training env and (offset) the evaluation env
    :param n_timesteps: training budget
    :param eval_freq: evaluation period in env steps
    :param n_eval_episodes: episodes per evaluation
    :param policy: the YAML's policy name
    :param kwargs: constructor keyword arguments of SAC or VSMBRL, YAML merged with the preset's overrides
    """

    env_id: str
    method: str
    seed: int
    n_timesteps: int
    eval_freq: int
    n_eval_episodes: int
    policy: str
    kwargs: dict[str, Any]

    @property
    def algo(self) -> str:
        return parse_method(self.method)[0]

    @property
    def relpath(self) -> Path:
        return Path("runs") / self.env_id / self.method / f"seed{self.seed}"

    def fingerprint(self) -> str:
        """Hash of the settings: a finished run counts for a restarted sweep only if its settings are the same."""
        payload = json.dumps(asdict(self), sort_keys=True, default=str)
        return hashlib.sha256(payload.encode()).hexdigest()[:16]


def load_hyperparams(algo: str, env_id: str) -> dict[str, Any]:
    """The YAML entry of ``env_id`` for ``algo`` ("sac" or "vsmbrl"), as plain Python values.

    :raises KeyError: when the file has no entry for the id
    """
    from sb3_vsmbrl.zoo import hyperparams_path

    path = hyperparams_path(algo)
    with open(path) as file:
        entries = yaml.safe_load(file)
    if env_id not in entries:
        raise KeyError(f"{path} has no entry for {env_id!r}; known ids: {sorted(entries)}")
    return copy.deepcopy(entries[env_id])


def _check_yaml_keys(cls: type, kwargs: dict[str, Any], env_id: str) -> None:
    from sb3_vsmbrl.dynamics.base import unknown_arguments

    # A YAML key the harness would silently drop (normalize, n_envs, env_wrapper ...) would make the run differ
    # from what the file says; refuse it instead.
    unknown, _ = unknown_arguments(cls, kwargs, fixed=("policy", "env"))
    if unknown:
        raise ValueError(f"{env_id}: {cls.__name__} does not take {unknown}; the benchmark runs constructor arguments only")


def _apply_variant(params: dict[str, Any], method: str, variant: Mapping[str, Any]) -> None:
    """Update ``params`` (a VSMBRL method's constructor arguments) with a variant's, ``dynamics_kwargs`` key by key."""
    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.dynamics.base import unknown_arguments

    name, dynamics = split_variant(method)[1], parse_method(method)[2]
    overrides = copy.deepcopy(dict(variant))
    unknown, allowed = unknown_arguments(VSMBRL, overrides, fixed=_VARIANT_FIXED)
    if unknown:
        raise ValueError(f"--variant {name!r}: {unknown} are not settings a variant can change; VSMBRL takes {allowed}")
    dynamics_kwargs = overrides.pop("dynamics_kwargs", None) or {}
    if dynamics_kwargs:
        from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics
        from sb3_vsmbrl.dynamics.simulator import SimulatorModel

        model = EnsembleDynamics if dynamics == "ensemble" else SimulatorModel
        unknown, allowed = unknown_arguments(model, dynamics_kwargs, fixed=())
        if unknown:
            raise ValueError(
                f"--variant {name!r}: dynamics_kwargs {unknown} are not settings of {model.__name__} (the {dynamics} "
                f"model of {method}), which takes {allowed}; keep the variant to the other model with --dynamics"
            )
        params["dynamics_kwargs"] = {**params.get("dynamics_kwargs", {}), **dynamics_kwargs}
    params.update(overrides)


def make_spec(
    preset: Preset,
    budget: EnvBudget,
    method: str,
    seed: int,
    n_timesteps: int | None = None,
    variants: Mapping[str, Mapping[str, Any]] | None = None,
) -> RunSpec:
    """Resolve one run's settings: the YAML entry, the method, the preset's overrides, then the variant's.

    :param preset: the preset
    :param budget: the env and its budget
    :param method: a name from :data:`METHODS`, or a VSMBRL one with ``+VARIANT``
    :param seed: the seed
    :param n_timesteps: replaces the preset's and the YAML's budget when given (``--n-timesteps``)
    :param variants: constructor arguments by variant name (:func:`parse_variant`), for methods with ``+VARIANT``
    :raises ValueError: for an unknown method or variant, or a variant's unknown constructor argument
    """
    from stable_baselines3 import SAC

    from sb3_vsmbrl import VSMBRL

    algo, scoring, dynamics = parse_method(method)
    params = load_hyperparams(algo, budget.env_id)
    yaml_budget = params.pop("n_timesteps", None)
    policy = params.pop("policy", "MlpPolicy")
    params.update(copy.deepcopy(preset.overrides))
    if algo == "vsmbrl":
        params.update(scoring=scoring, dynamics=dynamics, planning=True)
        params.update(copy.deepcopy(preset.vsmbrl_overrides))
        if dynamics == "simulator":
            # The YAML's dynamics_kwargs describe the learned ensemble; the exact simulator takes none of them.
            params.pop("dynamics_kwargs", None)
        elif preset.ensemble_overrides:
            params["dynamics_kwargs"] = {**params.get("dynamics_kwargs", {}), **preset.ensemble_overrides}
        variant = split_variant(method)[1]
        if variant is not None:
            if variant not in (variants or {}):
                raise ValueError(f"method {method!r}: no variant {variant!r}; define it with --variant {variant}=JSON")
            _apply_variant(params, method, (variants or {})[variant])
    _check_yaml_keys(VSMBRL if algo == "vsmbrl" else SAC, params, budget.env_id)
    total = n_timesteps or budget.n_timesteps or yaml_budget
    if total is None:
        raise ValueError(f"{budget.env_id}: no budget (neither the preset nor the YAML gives n_timesteps)")
    return RunSpec(
        env_id=budget.env_id,
        method=method,
        seed=int(seed),
        n_timesteps=int(total),
        eval_freq=min(int(budget.eval_freq), int(total)),
        n_eval_episodes=preset.n_eval_episodes,
        policy=policy,
        kwargs=params,
    )


def _split(values: str | None) -> list[str] | None:
    return None if values is None else [v.strip() for v in values.split(",") if v.strip()]


def plan_runs(
    preset: Preset,
    envs: Sequence[str] | None = None,
    methods: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    n_timesteps: int | None = None,
    variants: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[RunSpec]:
    """The runs of a sweep, in the order they are submitted: env by env in the order given (the presets list the
    cheapest first, so early results come early), then seed by seed, every method of a seed together.

    :param preset: the preset
    :param envs: a subset of the preset's env ids (default: all); an id outside the preset runs with the preset's
        first eval period
    :param methods: a subset of :data:`METHODS` and of their variants (default: every plain method)
    :param seeds: replaces the preset's seeds
    :param n_timesteps: replaces every env's budget
    :param variants: the variants that methods named ``METHOD+VARIANT`` use (:func:`make_spec`)
    """
    budgets = {b.env_id: b for b in preset.envs}
    fallback_freq = preset.envs[0].eval_freq
    chosen = [budgets.get(e, EnvBudget(e, None, fallback_freq)) for e in envs] if envs else list(preset.envs)
    for method in methods or ():
        parse_method(method)
    return [
        make_spec(preset, budget, method, seed, n_timesteps, variants)
        for budget in chosen
        for seed in (seeds if seeds is not None else preset.seeds)
        for method in (methods or METHODS)
    ]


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


# ---------------------------------------------------------------------------------------------------- one run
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
    ``evaluations.npz`` too when given (:func:`run_job`'s ``diagnostics`` and ``evaluations``)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    _write_csv(run_dir / "eval.csv", rows)
    if diagnostics:
        _write_csv(run_dir / "diagnostics.csv", diagnostics, DIAGNOSTIC_FIELDS)
    if evaluations:
        _write_evaluations(run_dir / "evaluations.npz", evaluations)
    if done is not None:
        tmp = run_dir / "done.json.tmp"
        tmp.write_text(json.dumps(done, indent=2, sort_keys=True, default=str))
        os.replace(tmp, run_dir / "done.json")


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


def code_fingerprint() -> str:
    """Hash of the package's source and YAML files as imported: which code produced a run.

    It is recorded, not part of :meth:`RunSpec.fingerprint`: a restarted sweep keeps the runs that edited code
    produced, and the report lists every code hash among the runs it aggregates, so a mix is visible.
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


def run_job(spec: RunSpec, run_dir: str | None = None, threads: int = 1) -> dict[str, Any]:
    """Train and evaluate one run; the unit of work of the pool and of Ray.

    Evaluation rows go to ``run_dir/eval.csv`` as they come when that folder can be written (live progress on a
    local or shared disk); the caller writes the returned rows and ``done.json`` itself, so a Ray worker on
    another machine needs no shared disk.

    :param spec: the run
    :param run_dir: where to write progress; None writes nothing
    :param threads: torch intra-op threads (1 per job: jobs, not threads, fill the cores)
    :return: ``{"rows": [...], "done": {...}, "diagnostics": [...], "evaluations": {...}}``: the ``eval.csv`` rows,
        the ``diagnostics.csv`` rows (:data:`DIAGNOSTIC_FIELDS`; empty for SAC), and every episode's return and
        length (``evaluations.npz``: ``timesteps`` (T,), ``results``, ``ep_lengths`` and ``policy_results`` (T, episodes))
    """
    import gymnasium as gym
    import torch as th
    from stable_baselines3 import SAC
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    import sb3_vsmbrl
    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.envs import dense_eval_kwargs
    from sb3_vsmbrl.evaluation import PeriodicEvaluation

    th.set_num_threads(threads)
    out = Path(run_dir) if run_dir is not None else None
    rows: list[dict[str, float]] = []
    diagnostics: list[dict[str, float | None]] = []
    evaluations: dict[str, list[Any]] = {"timesteps": [], "results": [], "ep_lengths": [], "policy_results": []}

    def make_eval_env(seed: int) -> DummyVecEnv:
        env = DummyVecEnv([lambda: Monitor(gym.make(spec.env_id, **dense_eval_kwargs(spec.env_id)))])
        env.seed(seed)
        return env

    # Evaluation episodes draw their start states from their own stream, the same for every method of a seed; the
    # actor-alone evaluation has a stream of its own, so it leaves the planner's evaluation episodes unchanged.
    eval_env, policy_env = make_eval_env(spec.seed + 10_000), make_eval_env(spec.seed + 20_000)
    clock = {"start": time.perf_counter(), "eval": 0.0}

    def episodes(agent: Any, env: DummyVecEnv) -> tuple[list[float], list[int]]:
        result = evaluate_policy(
            agent, env, n_eval_episodes=spec.n_eval_episodes, deterministic=True, return_episode_rewards=True
        )
        return cast(tuple[list[float], list[int]], result)

    def evaluate(model: Any) -> None:
        start = time.perf_counter()
        before = model.training_diagnostics() if spec.algo == "vsmbrl" else {}
        returns, lengths = episodes(model, eval_env)
        after = model.training_diagnostics() if spec.algo == "vsmbrl" else {}
        policy_returns = episodes(model.policy, policy_env)[0] if spec.algo == "vsmbrl" else returns
        clock["eval"] += time.perf_counter() - start
        row = {
            "timesteps": int(model.num_timesteps),
            "return_mean": float(sum(returns) / len(returns)),
            "return_std": float(th.tensor(returns, dtype=th.float64).std(unbiased=False)),
            "length_mean": float(sum(lengths) / len(lengths)),
            "policy_return_mean": float(sum(policy_returns) / len(policy_returns)),
            "train_time_s": round(time.perf_counter() - clock["start"] - clock["eval"], 3),
            "eval_time_s": round(clock["eval"], 3),
        }
        rows.append(row)
        for key, value in (("timesteps", row["timesteps"]), ("results", returns), ("ep_lengths", lengths)):
            evaluations[key].append(value)
        evaluations["policy_results"].append(policy_returns)
        if spec.algo == "vsmbrl":
            diagnostics.append(_diagnostics_row(row["timesteps"], before, after))
        if out is not None:
            try:
                write_run(out, rows, diagnostics=diagnostics, evaluations=evaluations)
            except OSError:  # a Ray worker that cannot reach the driver's disk: the rows still come back
                pass

    kwargs = copy.deepcopy(spec.kwargs)
    if spec.algo == "sac":
        model: Any = SAC(spec.policy, spec.env_id, seed=spec.seed, **kwargs)
    else:
        model = VSMBRL(spec.policy, spec.env_id, seed=spec.seed, env_id=spec.env_id, **kwargs)
    model.learn(spec.n_timesteps, callback=PeriodicEvaluation(evaluate, spec.eval_freq))
    done: dict[str, Any] = {
        "fingerprint": spec.fingerprint(),
        "spec": asdict(spec),
        "wall_time_s": round(time.perf_counter() - clock["start"], 1),
        "eval_time_s": round(clock["eval"], 1),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "host": platform.node(),
        "versions": {"sb3_vsmbrl": sb3_vsmbrl.__version__, "torch": th.__version__, "python": platform.python_version()},
        "code": code_fingerprint(),
    }
    if spec.algo == "vsmbrl":
        done["plan_stats"] = dict(model.plan_stats)
    for env in (eval_env, policy_env, model.env):
        env.close()
    return {"rows": rows, "done": done, "diagnostics": diagnostics, "evaluations": evaluations}


def _diagnostics_row(timesteps: float, before: Mapping[str, float], after: Mapping[str, float]) -> dict[str, float | None]:
    """One ``diagnostics.csv`` row from :meth:`VSMBRL.training_diagnostics` before and after the planner's evaluation
    episodes: the figures as they stand after it, and that evaluation's own share of plans that overrode the mean."""
    plans = after.get("deterministic_plans", 0.0) - before.get("deterministic_plans", 0.0)
    overridden = after.get("mean_overridden", 0.0) - before.get("mean_overridden", 0.0)
    row: dict[str, float | None] = {name: after.get(name) for name in DIAGNOSTIC_FIELDS}
    # No plan in this evaluation (the model not ready yet: the policy acted alone) leaves the share empty, not 0.
    row.update(timesteps=timesteps, eval_plans=plans, override_share=overridden / plans if plans > 0 else None)
    return row


# ---------------------------------------------------------------------------------------------------- sweeps
Report = Callable[[str], None]
#: The signals that stop a sweep: ``kill`` and Ctrl-C.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Interrupted(BaseException):
    """A stop signal reached the sweep. A BaseException, like KeyboardInterrupt, so that no ``except Exception``
    around a job records it as that job's failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def _catch_stop_signals(handler: Callable[[int, Any], None] = _raise_interrupted) -> None:
    # Only the main thread may set handlers; a sweep driven from another thread keeps the default behaviour.
    if threading.current_thread() is threading.main_thread():
        for signum in STOP_SIGNALS:
            signal.signal(signum, handler)


@contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGTERM and SIGINT raise :class:`Interrupted` in the sweep, whose clean-up then stops the workers."""
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    _catch_stop_signals()
    try:
        yield
    finally:
        if threading.current_thread() is threading.main_thread():
            for signum, handler in previous.items():
                if handler is not None:
                    signal.signal(signum, handler)


def _stop_pool(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """Cancel the queued jobs and end the worker processes (what ``terminate_workers`` does in Python 3.14).

    A job stopped half way has written part of its ``eval.csv`` and no ``done.json``, which only this process
    writes, so the run counts as unfinished and is redone by the next sweep.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(deadline - time.monotonic(), 0.0))
        if process.is_alive():
            process.kill()
            process.join(1.0)


def _finish(out_dir: Path, spec: RunSpec, result: dict[str, Any], report: Report, index: str) -> None:
    write_run(out_dir / spec.relpath, result["rows"], result["done"], result.get("diagnostics"), result.get("evaluations"))
    last = result["rows"][-1]
    report(
        f"{index} done {spec.env_id} {spec.method} seed {spec.seed}: return {last['return_mean']:.1f} "
        f"at {last['timesteps']} steps, {result['done']['wall_time_s']:.0f} s"
    )


def _fail(out_dir: Path, spec: RunSpec, error: str, report: Report, index: str) -> None:
    run_dir = out_dir / spec.relpath
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "error.txt").write_text(error)
    report(f"{index} FAILED {spec.env_id} {spec.method} seed {spec.seed}: see {run_dir / 'error.txt'}")


def run_sweep(
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    workers: int = 1,
    threads: int = 1,
    ray_address: str | None = None,
    report: Report = print,
) -> dict[str, list[RunSpec]]:
    """Run every spec that has no finished run under ``out_dir`` yet.

    :param specs: the runs
    :param out_dir: the sweep's folder
    :param workers: concurrent runs of the local pool; 1 runs them one after another in this process
    :param threads: torch threads per run
    :param ray_address: run on Ray instead: an address for ``ray.init`` ("auto", "ray://host:10001"), or "local"
        to start a local instance with ``workers`` CPUs
    :param report: where progress lines go
    :return: ``{"skipped": [...], "finished": [...], "failed": [...]}``
    :raises Interrupted: on SIGTERM or SIGINT, once the queued jobs are cancelled and the running ones ended; every
        run is then finished (``done.json``, full ``eval.csv``) or has no ``done.json`` and is redone by a restart
    """
    out = Path(out_dir)
    todo = [s for s in specs if not is_done(out / s.relpath, s)]
    status: dict[str, list[RunSpec]] = {"skipped": [s for s in specs if s not in todo], "finished": [], "failed": []}
    report(f"{len(specs)} runs: {len(status['skipped'])} already finished, {len(todo)} to run -> {out}")
    if not todo:
        return status
    total = len(todo)
    for spec in todo:
        # A marker left by other settings describes a log this run is about to overwrite: until this run finishes,
        # its folder holds no done.json at all.
        (out / spec.relpath / "done.json").unlink(missing_ok=True)

    def collect(spec: RunSpec, result: dict[str, Any] | None, error: str | None) -> None:
        index = f"[{len(status['finished']) + len(status['failed']) + 1}/{total}]"
        if result is not None:
            _finish(out, spec, result, report, index)
            status["finished"].append(spec)
        else:
            _fail(out, spec, error or "unknown error", report, index)
            status["failed"].append(spec)

    with _stop_on_signals():
        if ray_address is not None:
            _run_ray(todo, out, workers, threads, ray_address, collect)
        elif workers <= 1:
            for spec in todo:
                try:
                    result = run_job(spec, str(out / spec.relpath), threads)
                except Exception:
                    collect(spec, None, traceback.format_exc())
                else:
                    collect(spec, result, None)
        else:
            _run_pool(todo, out, workers, threads, collect)
    return status


def _run_pool(
    todo: Sequence[RunSpec],
    out: Path,
    workers: int,
    threads: int,
    collect: Callable[[RunSpec, dict[str, Any] | None, str | None], None],
) -> None:
    """The jobs in a local process pool; on any way out but the normal one (a stop signal), the workers are ended."""
    # spawn, not fork: a forked copy of a process that already ran torch can deadlock in its thread pools.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    try:
        futures: dict[Future, RunSpec] = {pool.submit(run_job, s, str(out / s.relpath), threads): s for s in todo}
        while futures:
            finished, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in finished:
                spec = futures.pop(future)
                error = future.exception()
                if error is None:
                    collect(spec, future.result(), None)
                else:
                    collect(spec, None, "".join(traceback.format_exception(error)))
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def _run_ray(
    todo: Sequence[RunSpec],
    out: Path,
    workers: int,
    threads: int,
    address: str,
    collect: Callable[[RunSpec, dict[str, Any] | None, str | None], None],
) -> None:
    """The same jobs as Ray tasks, one CPU per torch thread; results come back to this process, which writes them."""
    try:
        import ray
    except ImportError as error:
        raise SystemExit("--ray-address needs Ray: pip install 'sb3-vsmbrl[bench]' (or pip install ray)") from error
    if address == "local":
        ray.init(num_cpus=max(workers, threads), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    # ray.init put its own SIGTERM handler (sys.exit) in place of the sweep's. And an exception raised by a handler
    # while Ray's compiled wait runs comes out as a SystemError: this handler only records the signal, and the loop
    # below, which waits in short slices, raises it.
    stops: list[int] = []
    _catch_stop_signals(lambda signum, frame: stops.append(signum))
    pending: dict[Any, RunSpec] = {}
    try:
        remote = ray.remote(num_cpus=threads, max_retries=0)(run_job)
        pending = {remote.remote(s, str(out / s.relpath), threads): s for s in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if stops:
                raise Interrupted(stops[0])
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception:
                    collect(spec, None, traceback.format_exc())
                else:
                    collect(spec, result, None)
    except BaseException:
        # A stop signal: end the tasks still queued or running (on a cluster too), then leave.
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished or gone
                pass
        raise
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------------- CLI
def build_parser() -> argparse.ArgumentParser:
    presets = "; ".join(f"{p.name}: {p.description}" for p in PRESETS.values())
    parser = argparse.ArgumentParser(
        prog="python -m sb3_vsmbrl.benchmark learn",
        description="The paper's learning comparison: SAC and VSMBRL (3 scorings x 2 on-board models) over env ids "
        f"and seeds, then the aggregate table and curves. Presets: {presets}.",
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="the sweep (default: cpu)")
    parser.add_argument("--envs", help="comma-separated subset of env ids (default: the preset's)")
    parser.add_argument(
        "--methods", help=f"comma-separated subset of {','.join(METHODS)} and of their +VARIANT names (default: all)"
    )
    parser.add_argument("--dynamics", help="keep only these on-board models (comma-separated); SAC always stays")
    parser.add_argument("--scorings", help="keep only these scorings (comma-separated); SAC always stays")
    parser.add_argument("--no-sac", action="store_true", help="leave out the SAC baseline")
    parser.add_argument("--seeds", help="comma-separated seeds (default: the preset's)")
    parser.add_argument("--n-timesteps", type=int, help="budget of every env, replacing the preset's")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="add METHOD+NAME beside every selected VSMBRL method, its constructor arguments updated by the JSON object "
        "(dynamics_kwargs merged key by key), e.g. 'd1off={\"imagined_updates_per_step\": 0}'; repeatable",
    )
    parser.add_argument("--out", help="output folder (default: bench_out/PRESET)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="concurrent runs (default: CPU count)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (default: 1)")
    parser.add_argument("--ray-address", help='run the jobs on Ray: "auto", "ray://HOST:10001", or "local"')
    parser.add_argument(
        "--paper-results",
        help="YAML of the paper's numbers for the table (see docs/benchmarks.md); default: the paper's Table I shipped "
        "with the package (sb3_vsmbrl/benchmark/paper_table1.yml); 'none' leaves the paper columns out",
    )
    parser.add_argument("--aggregate-only", action="store_true", help="only aggregate the finished runs under --out")
    parser.add_argument("--no-aggregate", action="store_true", help="run, but do not aggregate")
    parser.add_argument("--list", action="store_true", help="print the runs (finished or not) and exit")
    parser.add_argument(
        "--recorded",
        action="store_true",
        help="with --aggregate-only or --list: the runs found under --out, with the settings their done.json records "
        "(--envs, --methods, --seeds filter them), instead of today's preset, YAML and defaults",
    )
    return parser


def select_methods(args: argparse.Namespace, variants: Iterable[str] = ()) -> list[str]:
    """The methods that ``--methods``, ``--dynamics``, ``--scorings`` and ``--no-sac`` leave, each plain VSMBRL
    method followed by its ``+VARIANT`` for every name of ``variants``; a variant named in ``--methods`` stays alone."""
    methods = _split(args.methods) or list(METHODS)
    dynamics, scorings = _split(args.dynamics), _split(args.scorings)
    for value, allowed, flag in ((dynamics, DYNAMICS, "--dynamics"), (scorings, SCORINGS, "--scorings")):
        if value and not set(value) <= set(allowed):
            raise SystemExit(f"{flag}: unknown {sorted(set(value) - set(allowed))}, use {list(allowed)}")
    kept: list[str] = []
    for method in methods:
        algo, scoring, dyn = parse_method(method)
        if algo == "sac":
            if not args.no_sac:
                kept.append(method)
        elif (not dynamics or dyn in dynamics) and (not scorings or scoring in scorings):
            kept.append(method)
            if split_variant(method)[1] is None:
                kept += [f"{method}{VARIANT_SEP}{name}" for name in variants]
    return list(dict.fromkeys(kept))


@contextmanager
def _warnings_to_stderr() -> Iterator[None]:
    """Warnings (a run left out) as one line each, without the source line Python prints with a warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for warning in caught:
                print(f"warning: {warning.message}", file=sys.stderr)


def _recorded(
    out: Path, preset: Preset, args: argparse.Namespace, methods: list[str], seeds: list[int] | None
) -> list[RunSpec]:
    """``--recorded``: the runs under ``out`` as recorded, filtered like a planned sweep."""
    if not (args.aggregate_only or args.list):
        raise ValueError("--recorded goes with --aggregate-only or --list (a recorded run is finished already)")
    envs = _split(args.envs)
    return [
        spec
        for spec in recorded_specs(out, [b.env_id for b in preset.envs])
        if (not envs or spec.env_id in envs)
        and (spec.method in methods or (args.variant == [] and split_variant(spec.method)[0] in methods))
        and (seeds is None or spec.seed in seeds)
    ]


def main(argv: list[str] | None = None) -> int:
    """``python -m sb3_vsmbrl.benchmark learn ...``; returns 1 when a run failed, 128 + N when signal N stopped it.

    :param argv: arguments without the program name; defaults to ``sys.argv[1:]``
    """
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    preset = PRESETS[args.preset]
    out = Path(args.out or Path("bench_out") / preset.name)
    seeds = [int(s) for s in _split(args.seeds) or []] or None
    try:
        variants: dict[str, dict[str, Any]] = {}
        for text in args.variant:
            name, overrides = parse_variant(text)
            if name in variants:
                raise ValueError(f"--variant {name!r} is given twice")
            variants[name] = overrides
        methods = select_methods(args, variants)
        if args.recorded:
            with _warnings_to_stderr():
                specs = _recorded(out, preset, args, methods, seeds)
        else:
            specs = plan_runs(preset, _split(args.envs), methods, seeds, args.n_timesteps, variants)
    except (KeyError, ValueError) as error:
        raise SystemExit(f"learn: {error}") from error
    if args.list:
        for spec in specs:
            state, why = "done", ""
            try:
                load_run(out / spec.relpath, spec)
            except BadRun as error:
                # A marker whose run does not validate is redone; say why, so that nobody wonders.
                state, why = "todo", f"  ({error})" if (out / spec.relpath / "done.json").exists() else ""
            print(f"{state}  {spec.env_id:34s} {spec.method:28s} seed {spec.seed}  {spec.n_timesteps} steps{why}")
        return 0
    status: dict[str, list[RunSpec]] = {"failed": []}
    if not args.aggregate_only:
        command = " ".join(["python -m sb3_vsmbrl.benchmark learn", *(sys.argv[1:] if argv is None else argv)])
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(
            json.dumps({"command": command, "preset": preset.name, "runs": len(specs)}, indent=2, sort_keys=True)
        )
        start = time.perf_counter()
        try:
            status = run_sweep(specs, out, args.workers, args.threads, args.ray_address)
        except Interrupted as stop:
            print(
                f"sweep: {stop} after {time.perf_counter() - start:.0f} s; the runs not finished have no done.json and "
                "run again when the sweep is started again",
                file=sys.stderr,
            )
            return 128 + stop.signum  # the shell's status for a process ended by that signal
        elapsed = time.perf_counter() - start
        print(f"sweep: {len(status['finished'])} finished, {len(status['failed'])} failed in {elapsed:.0f} s")
    if not args.no_aggregate:
        from sb3_vsmbrl.benchmark.report import PAPER_TABLE, aggregate

        paper = None if args.paper_results == "none" else args.paper_results or PAPER_TABLE
        with _warnings_to_stderr():
            written = aggregate(out, specs, paper_results=paper)
        for path in written:
            print(f"wrote {path}")
    return 1 if status["failed"] else 0
