"""A model saved by SB3, sb3-contrib or VSMBRL as an expert policy for an env that takes one (``CassieWalk-v0``).

The envs import no algorithm: an env takes its expert as a callable ``obs -> action`` or a loaded model or policy,
and this module, above the algorithm, turns a saved ``.zip`` into one::

    from sb3_vsmbrl.experts import load_expert

    env = gym.make("CassieWalk-v0", expert=load_expert("logs/sac/CassieWalk-v0_1/CassieWalk-v0.zip", "SAC"))
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["algorithm_class", "load_expert"]


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """An SB3-style algorithm class by (case-insensitive) name: SB3's, sb3-contrib's, or VSMBRL."""
    if name.upper() == "VSMBRL":
        from sb3_vsmbrl.vsmbrl import VSMBRL

        return VSMBRL
    for module_name in ("stable_baselines3", "sb3_contrib"):
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        for attr in getattr(module, "__all__", dir(module)):
            if attr.lower() == name.lower():
                return getattr(module, attr)
    try:
        importlib.import_module("sb3_contrib")
        hint = ""
    except ImportError:
        hint = ' (sb3_contrib is not installed: pip install "sb3-vsmbrl[cassie]" for its algorithms)'
    raise ValueError(f"algo={name!r} is neither VSMBRL nor an algorithm of stable_baselines3 or sb3_contrib{hint}")


def load_expert(
    path: str | os.PathLike[str], algo: str | type[BaseAlgorithm] = "SAC"
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """A saved SB3 model as an expert: ``obs -> model.predict(obs, deterministic=True)[0]`` on the CPU.

    :param path: the ``.zip`` written by ``model.save``
    :param algo: its algorithm, a class or a name ("SAC", "TD3", "PPO", "VSMBRL", "TQC", ...); a zip does not say
    """
    algo_class = algorithm_class(algo) if isinstance(algo, str) else algo
    model = algo_class.load(Path(path), device="cpu")

    def expert(obs: NDArray[np.float64]) -> NDArray[np.float64]:
        return model.predict(obs, deterministic=True)[0]

    return expert
