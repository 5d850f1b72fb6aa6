"""RL Zoo integration: the YAML files, the registration, the start-up hook, the zoo's command lines and the installs.

The zoo's scripts and our wrappers run in this process with ``sys.argv`` patched; only the literal
``python -m rl_zoo3.train --algo vsmbrl`` runs in a fresh interpreter, since that is what the start-up hook is for.
Every run uses tiny budgets and networks, but gets past ``learning_starts`` and ``model_learning_starts``, so SAC's
updates, the model fit and the planner all run.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.metadata
import importlib.util
import inspect
import os
import pkgutil
import shutil
import site
import subprocess
import sys
import sysconfig
import tarfile
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import gymnasium as gym
import numpy as np
import optuna
import pytest
import rl_zoo3.exp_manager
import rl_zoo3.hyperparams_opt
import rl_zoo3.utils
import yaml
from stable_baselines3 import SAC

import _sb3_vsmbrl_zoo_hook
import sb3_vsmbrl.train
import sb3_vsmbrl.zoo as zoo
from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.benchmark.__main__ import main as benchmark_main
from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics
from sb3_vsmbrl.zoo import convert_vsmbrl_params, hyperparams_path, register, sample_vsmbrl_params

ROOT = Path(__file__).resolve().parents[1]
ALGOS = {"vsmbrl": VSMBRL, "sac": SAC}
# Keys the zoo consumes itself instead of passing them to the algorithm.
ZOO_KEYS = {"n_timesteps", "n_envs", "normalize", "env_wrapper", "vec_env_wrapper", "frame_stack", "callback"}
ZOO_KEYS |= {"monitor_kwargs", "env_kwargs", "noise_type", "noise_std"}
PAPER = {"n_trajectories": 4, "horizon": 4, "gamma": 0.99, "learning_rate": 3e-4, "batch_size": 256, "tau": 0.002}
SMALL_BUDGETS = {"Pendulum-v1": 20_000, "InvertedPendulum-v5": 100_000}

SAC_TINY = ["learning_starts:64", "batch_size:32", "buffer_size:5000", "policy_kwargs:dict(net_arch=[32, 32])"]
VSMBRL_TINY = [
    *SAC_TINY,
    "model_learning_starts:96",
    "model_train_freq:64",
    "n_trajectories:3",
    "horizon:2",
    "imagined_buffer_size:2000",
    "dynamics_kwargs:dict(n_members=3, n_elites=2, hidden_size=32, n_layers=2, max_epochs=2, batch_size=64)",
]


def _build_module() -> ModuleType:
    """The build step (``_sb3_vsmbrl_build.py``): at the top of the source tree, in no wheel, so loaded by path."""
    spec = importlib.util.spec_from_file_location("_sb3_vsmbrl_build", ROOT / "_sb3_vsmbrl_build.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


STARTUP_FILES: dict[str, str] = _build_module().STARTUP_FILES


def load_yaml(algo: str) -> dict[str, dict[str, Any]]:
    with open(hyperparams_path(algo)) as file:
        return yaml.safe_load(file)


def run(*args: str, cwd: Path, hook: bool = True, python: str = sys.executable, check: bool = True) -> str:
    """Run ``python ARGS`` in ``cwd``; return stdout and stderr together, failing with them if it fails."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    env.pop("SB3_VSMBRL_NO_ZOO_HOOK", None)
    if not hook:
        env["SB3_VSMBRL_NO_ZOO_HOOK"] = "1"
    proc = subprocess.run([python, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    output = proc.stdout + proc.stderr
    if check:
        assert proc.returncode == 0, f"python {' '.join(args)} failed:\n{output[-6000:]}"
    return output


def zoo_script(name: str) -> Callable[[list[str]], None]:
    """The zoo's ``train`` or ``enjoy`` script as a function of its arguments (the script parses ``sys.argv``)."""

    def main(argv: list[str]) -> None:
        sys.argv = [f"rl_zoo3.{name}", *argv]
        getattr(importlib.import_module(f"rl_zoo3.{name}"), name)()

    return main


ZOO_TRAIN, ZOO_ENJOY = zoo_script("train"), zoo_script("enjoy")


@pytest.fixture
def in_process(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> Callable[..., str]:
    """``in_process(main, *argv, cwd=dir)``: call ``main(argv)`` in ``dir``, return what it printed.

    ``sys.argv`` and the working directory are restored after the test.
    """

    def call(main: Callable[[list[str]], None], *argv: str, cwd: Path) -> str:
        monkeypatch.chdir(cwd)
        monkeypatch.setattr(sys, "argv", ["zoo", *argv])
        capsys.readouterr()
        main(list(argv))
        captured = capsys.readouterr()
        return captured.out + captured.err

    return call


def unregister(monkeypatch: pytest.MonkeyPatch) -> None:
    """Put the zoo as it is without the hook: no ``vsmbrl`` in its tables, ``ExperimentManager`` unpatched."""
    register()
    for table in (
        rl_zoo3.utils.ALGOS,
        rl_zoo3.hyperparams_opt.HYPERPARAMS_SAMPLER,
        rl_zoo3.hyperparams_opt.HYPERPARAMS_CONVERTER,
    ):
        monkeypatch.delitem(table, "vsmbrl")
    manager = rl_zoo3.exp_manager.ExperimentManager
    monkeypatch.setattr(manager, "__init__", manager.__init__.__wrapped__)  # type: ignore[attr-defined]


# ---------------------------------------------------------------- YAML
def test_both_files_have_the_same_ids_and_budgets() -> None:
    vsmbrl, sac = load_yaml("vsmbrl"), load_yaml("sac")
    assert vsmbrl.keys() == sac.keys()
    for env_id in vsmbrl:
        assert vsmbrl[env_id]["n_timesteps"] == sac[env_id]["n_timesteps"]
        # The baseline differs by the planner and the model only.
        assert {k: v for k, v in vsmbrl[env_id].items() if k in sac[env_id]} == sac[env_id]


def test_paper_settings() -> None:
    issue_ids = {"Ant-v5", "Hopper-v5", "HalfCheetah-v5", "Walker2d-v5", "Humanoid-v5", "InvertedDoublePendulum-v5"}
    issue_ids |= {"SparseInvertedDoublePendulum-v5", "SparseReacher-v5", "SparseHopper-v5"}
    issue_ids |= {"Pendulum-v1", "InvertedPendulum-v5", "Reacher-v5"}
    config = load_yaml("vsmbrl")
    assert issue_ids <= config.keys()
    # Only these: an env added later (Cassie) may bring its own settings.
    for env_id in sorted(issue_ids):
        entry = config[env_id]
        assert {k: entry[k] for k in PAPER} == PAPER, env_id
        assert entry["policy_kwargs"] == {"net_arch": [256, 256]}
        assert entry["scoring"] == "value_sum" and entry["dynamics"] == "ensemble"
        assert entry["n_timesteps"] == SMALL_BUDGETS.get(env_id, 1_000_000)


@pytest.mark.parametrize("algo, env_id", [(algo, env_id) for algo in sorted(ALGOS) for env_id in load_yaml(algo)])
def test_every_entry_makes_and_builds(algo: str, env_id: str, make_env) -> None:
    """Every id makes, every key is an argument of the algorithm (or one the zoo consumes), and the model builds."""
    entry = load_yaml(algo)[env_id]
    accepted = set(inspect.signature(ALGOS[algo].__init__).parameters)
    assert set(entry) - ZOO_KEYS <= accepted, f"{algo} does not take {set(entry) - ZOO_KEYS - accepted}"
    if "dynamics_kwargs" in entry:
        model_args = set(inspect.signature(EnsembleDynamics.__init__).parameters)
        assert set(entry["dynamics_kwargs"]) <= model_args
    env = make_env("Pendulum-v1" if env_id == "default" else env_id)  # the zoo's entry for every other id
    kwargs = {k: v for k, v in entry.items() if k not in ZOO_KEYS}
    # Small buffers: building the model is what is checked, not allocating a million transitions.
    kwargs["buffer_size"] = 1000
    if algo == "vsmbrl":
        kwargs["imagined_buffer_size"] = 1000
    model = ALGOS[algo](env=env, **kwargs)
    assert model.gamma == entry["gamma"]
    env.close()


# ---------------------------------------------------------------- registration and the one rule for the default YAML
def test_register() -> None:
    from rl_zoo3.exp_manager import ExperimentManager
    from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER

    register()
    register()  # idempotent
    assert rl_zoo3.ALGOS["vsmbrl"] is VSMBRL
    assert HYPERPARAMS_SAMPLER["vsmbrl"] is sample_vsmbrl_params
    assert HYPERPARAMS_CONVERTER["vsmbrl"] is convert_vsmbrl_params
    assert "SparseHopper-v5" in gym.registry

    def config(algo: str, **kwargs: Any) -> str:
        return ExperimentManager(argparse.Namespace(), algo, "Pendulum-v1", "unused_logs", **kwargs).config

    assert config("vsmbrl") == str(hyperparams_path("vsmbrl"))
    assert config("vsmbrl", config="mine.yml") == "mine.yml"
    # The zoo's own algorithms keep the zoo's own files, sac included: the baseline's YAML is one -conf away.
    assert config("sac") == str(Path(rl_zoo3.__file__).parent / "hyperparams" / "sac.yml")
    assert config("sac", config=str(hyperparams_path("sac"))) == str(hyperparams_path("sac"))
    # Where the zoo's file lacks an id that ours has, a warning names the baseline's file.
    with pytest.warns(UserWarning, match=r"no entry for SparseHopper-v5 .* -conf .*sac\.yml"):
        ExperimentManager(argparse.Namespace(), "sac", "SparseHopper-v5", "unused_logs")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        config("sac")  # the zoo has Pendulum-v1
        config("ppo")  # no file of ours


def test_sampler_and_converter() -> None:
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    accepted = set(inspect.signature(VSMBRL.__init__).parameters)
    model_args = set(inspect.signature(EnsembleDynamics.__init__).parameters)
    for _ in range(10):
        trial = study.ask()
        params = sample_vsmbrl_params(trial, n_actions=1, n_envs=1, additional_args={})
        assert set(params) <= accepted and set(params["dynamics_kwargs"]) <= model_args
        assert {"n_trajectories", "horizon", "scoring"} <= set(params)
        # What the zoo rebuilds from a stored study (--storage --trial-id) is what the trial ran with.
        assert convert_vsmbrl_params(trial.params) == params
        study.tell(trial, 0.0)
    VSMBRL("MlpPolicy", "Pendulum-v1", buffer_size=100, imagined_buffer_size=300, **params)


def test_command_lines(capsys: pytest.CaptureFixture[str]) -> None:
    """The console scripts are the wrappers; ``python -m sb3_vsmbrl.zoo hyperparams ALGO`` prints the YAML for -conf."""
    dist = importlib.metadata.distribution("sb3-vsmbrl")
    scripts = {ep.name: ep.load() for ep in dist.entry_points if ep.group == "console_scripts"}
    assert scripts == {"sb3-vsmbrl-train": zoo.train, "sb3-vsmbrl-enjoy": zoo.enjoy, "sb3-vsmbrl-benchmark": benchmark_main}
    assert sb3_vsmbrl.train.main is zoo.train
    zoo.main(["hyperparams", "sac"])
    assert capsys.readouterr().out == f"{hyperparams_path('sac')}\n"
    with pytest.raises(SystemExit, match=r"usage: python -m sb3_vsmbrl\.zoo"):
        zoo.main(["plots"])
    with pytest.raises(SystemExit, match=r"(?s)no hyperparameters for algo 'ppo'.*usage: python -m sb3_vsmbrl\.zoo"):
        zoo.main(["hyperparams", "ppo"])


# ---------------------------------------------------------------- the start-up hook
def test_startup_hook_is_installed_and_costs_nothing(tmp_path: Path) -> None:
    """Both start-up files sit in site-packages; at start-up the hook adds one finder and imports nothing."""
    site_dirs = (*site.getsitepackages(), site.getusersitepackages())
    for name, content in STARTUP_FILES.items():
        files = [Path(d, name) for d in site_dirs if Path(d, name).is_file()]
        assert files, f"{name} is not in site-packages: reinstall the package (pip install -e '.[zoo]')"
        assert files[0].read_text() == content
    # PEP 829: the .start file of the same name as the .pth file, one pkg.mod:callable entry point (Python >= 3.15).
    (pth, pth_line), (start, start_line) = STARTUP_FILES.items()
    assert Path(pth).stem == Path(start).stem and pth_line.startswith("import ")
    assert pkgutil.resolve_name(start_line.strip()) is _sb3_vsmbrl_zoo_hook.install
    # The module imports nothing that start-up has not loaded already (site loads os and sys before .pth files).
    hook_dir = str(Path(_sb3_vsmbrl_zoo_hook.__file__).parent)
    probe = f"import os, sys; before = set(sys.modules); sys.path.append({hook_dir!r}); import _sb3_vsmbrl_zoo_hook as h; "
    probe += "h.install(); print(*sorted(set(sys.modules) - before))"
    assert run("-S", "-c", probe, cwd=tmp_path).split() == ["_sb3_vsmbrl_zoo_hook"]
    # A real start-up: the finder waits at the head of sys.meta_path, nothing heavy is loaded; the opt-out works.
    probe = "import sys; print(sorted({'torch', 'sb3_vsmbrl', 'rl_zoo3'} & set(sys.modules)), type(sys.meta_path[0]).__name__)"
    assert run("-c", probe, cwd=tmp_path).split() == ["[]", "ZooHook"]
    assert "ZooHook" not in run("-c", probe, cwd=tmp_path, hook=False)


# ---------------------------------------------------------------- the zoo's command lines
@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The literal ``python -m rl_zoo3.train --algo vsmbrl --env Pendulum-v1 -n 300`` (tiny settings); its directory.

    The one zoo run in a fresh interpreter: only there does ``--algo vsmbrl`` depend on the start-up hook alone.
    """
    cwd = tmp_path_factory.mktemp("zoo")
    out = run(
        "-m",
        "rl_zoo3.train",
        "--algo",
        "vsmbrl",
        "--env",
        "Pendulum-v1",
        "-n",
        "300",
        "--seed",
        "0",
        "-params",
        *VSMBRL_TINY,
        cwd=cwd,
    )
    assert f"Loading hyperparameters from: {hyperparams_path('vsmbrl')}" in out
    assert "planning with N=3, H=2" in out
    assert (cwd / "logs/vsmbrl/Pendulum-v1_1/Pendulum-v1.zip").is_file()
    return cwd


def test_enjoy(trained: Path, in_process: Callable[..., str]) -> None:
    args = ["--algo", "vsmbrl", "--env", "Pendulum-v1", "-f", "logs/", "--exp-id", "1", "-n", "300", "--no-render"]
    out = in_process(ZOO_ENJOY, *args, cwd=trained)
    assert "Episode Length 200" in out and "Mean reward" in out


def test_continue_training(trained: Path, tmp_path: Path, in_process: Callable[..., str]) -> None:
    agent = str(trained / "logs/vsmbrl/Pendulum-v1_1/Pendulum-v1.zip")
    args = ["--algo", "vsmbrl", "--env", "Pendulum-v1", "-n", "100", "-i", agent, "--seed", "1", "-params", *VSMBRL_TINY]
    out = in_process(ZOO_TRAIN, *args, cwd=tmp_path)
    assert "Loading pretrained agent" in out
    # The loaded on-board model is trained already, so it plans from the first step.
    assert "planning with N=3, H=2" in out
    continued = VSMBRL.load(tmp_path / "logs/vsmbrl/Pendulum-v1_1/Pendulum-v1.zip")
    assert continued.dynamics_model is not None and continued.dynamics_model.ready()


def test_eval_freq_on_the_dense_reward(tmp_path: Path, in_process: Callable[..., str]) -> None:
    """Train on SparseReacher-v5, evaluate on its dense reward: one --eval-env-kwargs away."""
    args = ["--algo", "vsmbrl", "--env", "SparseReacher-v5", "-n", "150", "--seed", "0", "--eval-freq", "50"]
    args += ["--eval-episodes", "1", "--eval-env-kwargs", "mode:'dense'", "-params", *VSMBRL_TINY]
    out = in_process(ZOO_TRAIN, *args, cwd=tmp_path)
    assert "eval_env_kwargs={'mode': 'dense'}" in out
    run_dir = tmp_path / "logs/vsmbrl/SparseReacher-v5_1"
    evaluations = np.load(run_dir / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [50, 100, 150])
    assert (run_dir / "best_model.zip").is_file()
    # Training episodes pay one step's reward; the evaluation sums all 50 (every step of Reacher costs > 0).
    train_returns = np.loadtxt(run_dir / "0.monitor.csv", delimiter=",", skiprows=2, usecols=0, ndmin=1)
    assert evaluations["results"].max() < train_returns.min() - 1.0


def test_an_env_the_file_does_not_name_trains_on_the_default_entry(tmp_path: Path, in_process: Callable[..., str]) -> None:
    """Any env with a flat Box observation: ``--algo vsmbrl`` takes the file's ``default`` entry (the paper's
    settings, the learned ensemble) where the file has no entry of its own for the id."""
    args = ["--algo", "vsmbrl", "--env", "MountainCarContinuous-v0", "-n", "150", "--seed", "0", "-params", *VSMBRL_TINY]
    out = in_process(ZOO_TRAIN, *args, cwd=tmp_path)
    assert "Using 'default' hyperparameters" in out
    assert "planning with N=3, H=2" in out
    assert (tmp_path / "logs/vsmbrl/MountainCarContinuous-v0_1/MountainCarContinuous-v0.zip").is_file()


def test_optimize(tmp_path: Path, in_process: Callable[..., str], monkeypatch: pytest.MonkeyPatch) -> None:
    # The sampled model sizes replace -params' dynamics_kwargs: tiny ones keep the two trials' model fits short.
    monkeypatch.setattr(zoo, "MODEL_SIZES", dict.fromkeys(zoo.MODEL_SIZES, (32, 2)))
    args = ["--algo", "vsmbrl", "--env", "Pendulum-v1", "-n", "150", "--seed", "0", "-optimize", "--n-trials", "2"]
    args += ["--n-evaluations", "1", "--eval-episodes", "1", "--no-optim-plots", "--sampler", "random", "--pruner", "none"]
    out = in_process(ZOO_TRAIN, *args, "-params", *VSMBRL_TINY, cwd=tmp_path)
    assert "Number of finished trials:  2" in out
    (report,) = (tmp_path / "logs/vsmbrl").glob("report_Pendulum-v1_*.csv")
    columns = report.read_text().splitlines()[0].split(",")
    assert {"params_n_trajectories", "params_horizon", "params_scoring", "params_model_size"} <= set(columns)


def test_wrappers_need_no_hook(
    trained: Path,
    tmp_path: Path,
    in_process: Callable[..., str],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Without registration the zoo rejects ``--algo vsmbrl``; ``sb3-vsmbrl-train`` and ``-enjoy`` register first."""
    unregister(monkeypatch)
    with pytest.raises(SystemExit):
        in_process(ZOO_TRAIN, "--algo", "vsmbrl", "--env", "Pendulum-v1", cwd=tmp_path)
    assert "invalid choice: 'vsmbrl'" in capsys.readouterr().err  # what the hook is for
    args = ["--algo", "vsmbrl", "--env", "Pendulum-v1", "-n", "150", "--seed", "0", "-params", *VSMBRL_TINY]
    out = in_process(sb3_vsmbrl.train.main, *args, cwd=tmp_path)
    assert f"Loading hyperparameters from: {hyperparams_path('vsmbrl')}" in out and "planning with N=3" in out
    unregister(monkeypatch)
    args = ["--algo", "vsmbrl", "--env", "Pendulum-v1", "-f", str(trained / "logs"), "--exp-id", "1", "-n", "200"]
    out = in_process(zoo.enjoy, *args, "--no-render", cwd=tmp_path)
    assert "Episode Length 200" in out


def test_sac_baseline(tmp_path: Path, in_process: Callable[..., str]) -> None:
    """The paper's model-free baseline: ``--algo sac`` with the packaged sac.yml, here through the wrapper."""
    args = ["--algo", "sac", "--env", "SparseReacher-v5", "-n", "100", "--seed", "0", "-conf", str(hyperparams_path("sac"))]
    out = in_process(sb3_vsmbrl.train.main, *args, "-params", *SAC_TINY, cwd=tmp_path)
    assert f"Loading hyperparameters from: {hyperparams_path('sac')}" in out
    assert (tmp_path / "logs/sac/SparseReacher-v5_1/SparseReacher-v5.zip").is_file()


# ---------------------------------------------------------------- install paths
def copy_source(tmp_path: Path) -> Path:
    """The working tree without its venv and caches, so builds leave the checkout alone."""
    source = tmp_path / "src"
    ignore = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info", "logs", "__pycache__", ".*_cache")
    shutil.copytree(ROOT, source, ignore=ignore, symlinks=True)
    return source


def test_sdist_wheel_and_regular_install(tmp_path: Path) -> None:
    """The sdist carries what its tests and its build need; the wheel built from it carries the hook and the data
    (and no build step), and in a fresh venv the literal zoo command sees the hook."""
    source = copy_source(tmp_path)
    # package_data takes every YAML of the benchmark folder (a file a later change adds included).
    (source / "sb3_vsmbrl/benchmark/_probe.yml").write_text("probe: 1\n")
    dist = tmp_path / "dist"
    run("-c", f"from setuptools import build_meta; build_meta.build_sdist(r'{dist}')", cwd=source)
    (sdist,) = dist.glob("sb3_vsmbrl-*.tar.gz")
    with tarfile.open(sdist) as archive:
        # The "data" filter where this Python has it (3.10.12, 3.11.4 and later).
        archive.extractall(tmp_path, **({"filter": "data"} if hasattr(tarfile, "data_filter") else {}))
        names = {name.split("/", 1)[1] for name in archive.getnames() if "/" in name}
    assert {"tests/conftest.py", "tests/test_zoo.py", "_sb3_vsmbrl_build.py", "MANIFEST.in", "CITATION.cff"} <= names
    assert {"sb3_vsmbrl/hyperparams/vsmbrl.yml", "docs/rl_zoo.md"} <= names
    unpacked = tmp_path / sdist.name.removesuffix(".tar.gz")
    run("-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(dist), str(unpacked), cwd=tmp_path)
    (wheel,) = dist.glob("sb3_vsmbrl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert {
        *STARTUP_FILES,
        "_sb3_vsmbrl_zoo_hook.py",
        "sb3_vsmbrl/hyperparams/vsmbrl.yml",
        "sb3_vsmbrl/hyperparams/sac.yml",
    } <= names
    assert "sb3_vsmbrl/benchmark/_probe.yml" in names
    assert not {name for name in names if "_build" in name or name.startswith("tests/")}
    # A fresh venv with only this wheel installed; the dependencies come from the current env as a plain path
    # entry, so none of the current env's .pth files (and so neither its sb3_vsmbrl nor its hook) are active.
    venv = tmp_path / "venv"
    run("-m", "venv", "--without-pip", str(venv), cwd=tmp_path, python=getattr(sys, "_base_executable", sys.executable))
    python = str(venv / "bin" / "python")
    run("-m", "pip", "--python", python, "install", "--no-deps", "-q", str(wheel), cwd=tmp_path)
    venv_site = Path(
        run("-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])", cwd=tmp_path, python=python).strip()
    )
    assert {name: (venv_site / name).read_text() for name in STARTUP_FILES} == STARTUP_FILES
    (venv_site / "_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    probe = (
        "import rl_zoo3, sb3_vsmbrl, argparse; from rl_zoo3.exp_manager import ExperimentManager as M; "
        "print(rl_zoo3.ALGOS['vsmbrl'].__module__, sb3_vsmbrl.__file__, "
        "M(argparse.Namespace(), 'vsmbrl', 'SparseHopper-v5', 'logs').config)"
    )
    module, package, config = run("-c", probe, cwd=tmp_path, python=python).split()[-3:]
    assert module == "sb3_vsmbrl.vsmbrl.vsmbrl"
    assert Path(package).is_relative_to(venv_site) and Path(config).is_relative_to(venv_site) and Path(config).is_file()


def test_editable_install_ships_the_hook(tmp_path: Path) -> None:
    """``pip install -e .`` builds an editable wheel; it must carry the hook too (setuptools drops build_py's tree)."""
    source = copy_source(tmp_path)
    run("-c", f"from setuptools import build_meta; build_meta.build_editable(r'{tmp_path / 'dist'}')", cwd=source)
    (wheel,) = (tmp_path / "dist").glob("sb3_vsmbrl-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        assert {name: archive.read(name).decode() for name in STARTUP_FILES} == STARTUP_FILES
        finder = next(name for name in archive.namelist() if name.endswith("_finder.py"))
        assert "'_sb3_vsmbrl_zoo_hook'" in archive.read(finder).decode()
        (editable_pth,) = (name for name in archive.namelist() if name.startswith("__editable__") and name.endswith(".pth"))
    # site runs .pth files in name order: the editable finder, which makes the hook importable, comes first.
    assert sorted([*STARTUP_FILES, editable_pth])[0] == editable_pth
