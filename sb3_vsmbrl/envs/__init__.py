"""The package's Gymnasium ids, registered on ``import sb3_vsmbrl`` (or ``--gym-packages sb3_vsmbrl`` in the zoo).

What an env is lives here, once, and nothing here imports the on-board models or the algorithm: its registration
and time limit (below), its termination function for learned-model rollouts (:mod:`sb3_vsmbrl.envs.termination`),
how its observation maps to a MuJoCo state (:mod:`sb3_vsmbrl.envs.decoders`), and the sparse-reward variants
(:mod:`sb3_vsmbrl.envs.sparse`).
"""

from __future__ import annotations

from typing import Any

from gymnasium.envs.registration import register, registry

from sb3_vsmbrl.envs import cassie
from sb3_vsmbrl.envs.sparse import (
    SPARSE_BASE_IDS,
    SparseReward,
    base_env_id,
    dense_eval_kwargs,
    make_sparse_env,
    sparse_spec,
)

__all__ = ["SPARSE_BASE_IDS", "SparseReward", "base_env_id", "dense_eval_kwargs", "make_sparse_env", "register_env"]


def register_env(env_id: str, entry_point: str, **kwargs: Any) -> None:
    """Register ``env_id`` unless it already is, so importing the package twice (or from a subprocess that
    unpickled the registry) never trips Gymnasium's re-registration warning."""
    if env_id not in registry:
        register(id=env_id, entry_point=entry_point, **kwargs)


# The base env with its time limit, then SparseReward outside it (an additional wrapper), which so sees the step
# that truncates the episode, also when gym.make is given max_episode_steps.
for _sparse_id, _base_id in SPARSE_BASE_IDS.items():
    _spec = sparse_spec(_sparse_id, _base_id)
    register_env(
        _sparse_id,
        str(_spec.entry_point),
        max_episode_steps=_spec.max_episode_steps,
        kwargs=_spec.kwargs,
        additional_wrappers=_spec.additional_wrappers,
    )

# Cassie (docs/cassie.md): its module also registers its decoder and termination function. The Menagerie model is
# looked up when an env is built, so registering needs neither the model nor mujoco-menagerie.
register_env(cassie.CASSIE_ENV_ID, f"{cassie.__name__}:CassieWalkEnv", max_episode_steps=cassie.MAX_EPISODE_STEPS)
