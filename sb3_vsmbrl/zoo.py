"""RL Zoo (rl_zoo3) integration: ``--algo vsmbrl``, its default hyperparameters and its ``-optimize`` sampler.

rl_zoo3 has no plugin mechanism: it builds the ``--algo`` choices from ``rl_zoo3.utils.ALGOS`` when ``train()``
runs, looks samplers up in ``rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER`` and reads the default YAML from inside
its own package. :func:`register` is the whole integration: it adds VSMBRL to those tables in place and makes a
missing ``-conf`` mean the YAML shipped in ``sb3_vsmbrl/hyperparams/`` for the algorithms of :data:`ZOO_CONFIGS`
(``vsmbrl`` only: ``--algo sac`` and every other zoo algorithm keep the zoo's own file). Every way in runs the same
:func:`register`, so the rule holds for all of them:

- the start-up hook installed with the package (``_sb3_vsmbrl_zoo_hook``), which calls :func:`register` right
  after ``rl_zoo3`` is imported, so ``python -m rl_zoo3.train --algo vsmbrl ...`` works as is;
- ``python -m sb3_vsmbrl.train ...`` or ``sb3-vsmbrl-train ...`` (the zoo's train, same arguments), and
  ``sb3-vsmbrl-enjoy ...``, which need no hook;
- ``python -m sb3_vsmbrl.zoo train|enjoy ...`` (the zoo's two scripts by name).
"""

from __future__ import annotations

import functools
import importlib
import inspect
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from sb3_vsmbrl.scoring import SCORERS

HYPERPARAMS_DIR = Path(__file__).resolve().parent / "hyperparams"

#: Zoo algorithm name -> the packaged YAML it reads when ``-conf`` is not given. Only algorithms the zoo has no file
#: for: installing this package never changes what the zoo's own algorithms read, so the zoo's ``sac.yml`` stays the
#: default of ``--algo sac`` and the baseline's ``sac.yml`` is one ``-conf`` away (:func:`hyperparams_path`).
ZOO_CONFIGS: dict[str, str] = {"vsmbrl": "vsmbrl.yml"}

#: Values the ``-optimize`` sampler tries (see :func:`sample_vsmbrl_params`).
N_TRAJECTORIES = [1, 2, 4, 8, 16]
HORIZONS = [1, 2, 4, 8]
SCORINGS = list(SCORERS)
MODEL_SIZES = {"small": (128, 3), "medium": (200, 4), "large": (256, 4)}


def hyperparams_path(algo: str = "vsmbrl") -> Path:
    """The packaged YAML of ``algo`` ("vsmbrl" or "sac", the model-free baseline with the same ids and budgets)."""
    path = HYPERPARAMS_DIR / f"{algo}.yml"
    if not path.is_file():
        raise FileNotFoundError(f"sb3_vsmbrl ships no hyperparameters for algo {algo!r} (looked for {path})")
    return path


def convert_vsmbrl_params(sampled_params: dict[str, Any]) -> dict[str, Any]:
    """Turn the raw values of an optuna trial into VSMBRL keyword arguments.

    The zoo also calls this to rebuild a trial's hyperparameters from a study (``--storage --trial-id``).

    :param sampled_params: the trial's ``params`` (the names :func:`sample_vsmbrl_params` suggests)
    """
    sampled = sampled_params
    hidden_size, n_layers = MODEL_SIZES[sampled["model_size"]]
    return {
        "n_trajectories": sampled["n_trajectories"],
        "horizon": sampled["horizon"],
        "scoring": sampled["scoring"],
        "model_train_freq": sampled["model_train_freq"],
        # The whole mapping replaces the YAML's dynamics_kwargs; keys not sampled take EnsembleDynamics' defaults.
        "dynamics_kwargs": {
            "hidden_size": hidden_size,
            "n_layers": n_layers,
            "learning_rate": sampled["model_learning_rate"],
        },
    }


def sample_vsmbrl_params(trial: Any, n_actions: int, n_envs: int, additional_args: dict[str, Any]) -> dict[str, Any]:
    """``-optimize`` sampler: the planner (N, H, scoring) and the on-board model (size, learning rate, refit rate).

    SAC's own settings stay at the YAML's values, so a study measures the planner against a fixed learner; tune
    them with ``--algo sac`` on the same YAML if needed. The signature is the zoo's sampler signature.

    :param trial: the optuna trial
    :param n_actions: action dimension (unused: the planner needs no action noise)
    :param n_envs: number of envs (unused)
    :param additional_args: the zoo's extra arguments (unused: VSMBRL does not support HER)
    """
    return convert_vsmbrl_params(
        {
            "n_trajectories": trial.suggest_categorical("n_trajectories", N_TRAJECTORIES),
            "horizon": trial.suggest_categorical("horizon", HORIZONS),
            "scoring": trial.suggest_categorical("scoring", SCORINGS),
            "model_size": trial.suggest_categorical("model_size", list(MODEL_SIZES)),
            "model_learning_rate": trial.suggest_float("model_learning_rate", 1e-4, 3e-3, log=True),
            "model_train_freq": trial.suggest_categorical("model_train_freq", [100, 250, 1000]),
        }
    )


def _hint_packaged_file(algo: str, env_id: str, zoo_config: str) -> None:
    """Warn when the zoo's own file, the default, lacks ``env_id`` but a packaged file has it (the baseline's)."""
    ours = HYPERPARAMS_DIR / f"{algo}.yml"
    if not ours.is_file():
        return
    import yaml

    with open(ours) as file:
        if env_id not in yaml.safe_load(file):
            return
    try:
        with open(zoo_config) as file:
            zoo_ids = yaml.safe_load(file) or {}
    except (OSError, yaml.YAMLError):
        return
    if env_id not in zoo_ids:
        warnings.warn(
            f"{zoo_config} has no entry for {env_id} (the zoo falls back on its 'default' entry, if any); "
            f"the sb3_vsmbrl settings for {algo} on {env_id} are -conf {ours}",
            stacklevel=3,
        )


def _default_config(init: Callable[..., None]) -> Callable[..., None]:
    """Wrap ``ExperimentManager.__init__``: a missing ``-conf`` means our YAML for the algorithms of
    :data:`ZOO_CONFIGS`, and the zoo's own file, with a hint where only ours has the env id, for the others."""
    signature = inspect.signature(init)

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        bound = signature.bind(self, *args, **kwargs)
        if bound.arguments.get("config") is None:
            if self.algo in ZOO_CONFIGS:
                self.config = str(hyperparams_path(self.algo))
            else:
                _hint_packaged_file(self.algo, str(bound.arguments["env_id"]), self.config)

    __init__._sb3_vsmbrl = True  # type: ignore[attr-defined]
    return __init__


def register() -> None:
    """Make ``vsmbrl`` a zoo algorithm (``ALGOS``, sampler, converter, default YAML) and register our env ids.

    Idempotent; the zoo's tables are modified in place because its scripts hold references to them.
    """
    import rl_zoo3.exp_manager
    import rl_zoo3.hyperparams_opt
    import rl_zoo3.utils

    import sb3_vsmbrl.envs  # noqa: F401  (the sparse ids, for the zoo's env-id check)
    from sb3_vsmbrl import VSMBRL

    rl_zoo3.utils.ALGOS["vsmbrl"] = VSMBRL
    rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER["vsmbrl"] = sample_vsmbrl_params
    rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER["vsmbrl"] = convert_vsmbrl_params
    manager = rl_zoo3.exp_manager.ExperimentManager
    if not getattr(manager.__init__, "_sb3_vsmbrl", False):
        manager.__init__ = _default_config(manager.__init__)  # type: ignore[method-assign]


#: The zoo's scripts by name (its own CLI module, ``rl_zoo3.cli``, also loads the plotting scripts).
SCRIPTS = {"train": "rl_zoo3.train", "enjoy": "rl_zoo3.enjoy"}
USAGE = "usage: python -m sb3_vsmbrl.zoo {train,enjoy} [zoo arguments] | hyperparams {vsmbrl,sac}"


def run_script(script: str, argv: list[str] | None = None) -> None:
    """Run one of the zoo's scripts (``"train"`` or ``"enjoy"``) with VSMBRL registered.

    :param script: a key of :data:`SCRIPTS`
    :param argv: the script's arguments, without the program name; defaults to ``sys.argv[1:]``
    """
    argv = sys.argv[1:] if argv is None else argv
    register()
    module = importlib.import_module(SCRIPTS[script])
    # The zoo's scripts parse sys.argv themselves.
    sys.argv = [sys.argv[0], *argv]
    getattr(module, script)()


def train(argv: list[str] | None = None) -> None:
    """``sb3-vsmbrl-train ARGS``: ``rl_zoo3.train`` with VSMBRL registered (see :func:`run_script`)."""
    run_script("train", argv)


def enjoy(argv: list[str] | None = None) -> None:
    """``sb3-vsmbrl-enjoy ARGS``: ``rl_zoo3.enjoy`` with VSMBRL registered (see :func:`run_script`)."""
    run_script("enjoy", argv)


def main(argv: list[str] | None = None) -> None:
    """``python -m sb3_vsmbrl.zoo train|enjoy ARGS`` runs that zoo script; ``hyperparams ALGO`` prints a YAML's path.

    :param argv: ``[COMMAND, *ARGS]``; defaults to ``sys.argv[1:]``
    """
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["hyperparams"] and len(argv) == 2:
        try:
            print(hyperparams_path(argv[1]))
        except FileNotFoundError as error:
            raise SystemExit(f"{error}\n{USAGE}") from None
    elif argv[:1] and argv[0] in SCRIPTS:
        sys.argv[0] = f"{sys.argv[0]} {argv[0]}"  # the zoo's usage line then names the command
        run_script(argv[0], argv[1:])
    else:
        raise SystemExit(USAGE)


if __name__ == "__main__":
    main()
