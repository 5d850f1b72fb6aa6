"""What a run of the learning benchmark is: the methods (:data:`METHODS`) and their ``+VARIANT`` ablations, the
presets, and the resolution of one run's settings (:class:`RunSpec`, :func:`make_spec`, :func:`plan_runs`) from the
YAML files, a preset and a variant. :mod:`~sb3_vsmbrl.benchmark.storage`, :mod:`~sb3_vsmbrl.benchmark.learn` (the
jobs and the command line) and :mod:`~sb3_vsmbrl.benchmark.report` import it; it imports none of them.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from sb3_vsmbrl.dynamics import DYNAMICS
from sb3_vsmbrl.scoring import SCORERS

__all__ = [
    "DYNAMICS",
    "METHODS",
    "PRESETS",
    "SCORINGS",
    "VARIANT_SEP",
    "EnvBudget",
    "Preset",
    "RunSpec",
    "load_hyperparams",
    "make_spec",
    "parse_method",
    "parse_variant",
    "plan_runs",
    "split_variant",
]

#: Scorings of the comparison, paper eq. 6 first (each with every on-board model of :data:`DYNAMICS`).
SCORINGS = ("value_sum", "reward_value", "reward_sum")
#: Every method of a sweep: the model-free baseline, then each scoring with each on-board model.
METHODS: tuple[str, ...] = ("sac", *(f"{s}-{d}" for d in DYNAMICS for s in SCORINGS))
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
    :param methods: the preset's methods when none are selected; None means every plain method
    """

    name: str
    envs: tuple[EnvBudget, ...]
    seeds: tuple[int, ...]
    n_eval_episodes: int
    overrides: dict[str, Any] = field(default_factory=dict)
    vsmbrl_overrides: dict[str, Any] = field(default_factory=dict)
    ensemble_overrides: dict[str, Any] = field(default_factory=dict)
    description: str = ""
    methods: tuple[str, ...] | None = None


#: The Table I envs of the ``cpu`` preset, which the ``table1`` preset runs at the same budgets.
_CPU_TABLE1_ENVS = (
    EnvBudget("InvertedDoublePendulum-v5", 10_000, 1_000),
    EnvBudget("SparseInvertedDoublePendulum-v5", 10_000, 1_000),
    EnvBudget("Hopper-v5", 20_000, 2_000),
)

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
            n_trajectories=2,
            horizon=2,
            model_learning_starts=64,
            model_train_freq=48,
            imagined_buffer_size=2_000,
            imagined_warmup=0,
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
            *_CPU_TABLE1_ENVS,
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
    # Every env of the paper's Table I at budgets a CPU machine can finish in days, not months: the exact simulator
    # (the paper's on-board model) with the three scorings, SAC, and value_sum with the learned ensemble; 3 seeds, as
    # the paper's three trials. Resumable: finished runs are skipped.
    "table1": Preset(
        name="table1",
        envs=(
            *_CPU_TABLE1_ENVS,
            EnvBudget("SparseReacher-v5", 20_000, 2_000),
            EnvBudget("Walker2d-v5", 30_000, 3_000),
            EnvBudget("HalfCheetah-v5", 30_000, 3_000),
            EnvBudget("SparseHopper-v5", 30_000, 3_000),
            EnvBudget("Ant-v5", 30_000, 3_000),
            EnvBudget("Humanoid-v5", 30_000, 3_000),
        ),
        seeds=(0, 1, 2),
        n_eval_episodes=5,
        description="the paper's Table I envs at 10k-30k steps: simulator x 3 scorings, SAC, value_sum-ensemble, 3 seeds",
        methods=("sac", "value_sum-simulator", "reward_value-simulator", "reward_sum-simulator", "value_sum-ensemble"),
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
        for method in (methods or preset.methods or METHODS)
    ]
