"""Sparse-reward variants of Gymnasium envs, as in the paper's sparse experiments: "we only consider the reward
of the last step of an episode and assume that other rewards are zero".

The registered ids (``SparseHopper-v5`` ...) are the base env with :class:`SparseReward` as its outermost
wrapper, outside the time limit ``gym.make`` applies, so the step that truncates the episode is its last step
whether the limit is the registered one or ``gym.make(id, max_episode_steps=...)``. The wrapper itself works on any
env. Every step carries the original reward in ``info["dense_reward"]``, and ``mode="dense"`` pays that reward
back, so an agent trained on a sparse id can be evaluated on the dense reward through the very same id and wrapper
stack (the paper reports sparse-trained agents on the dense reward).
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
from gymnasium.core import ActType, ObsType
from gymnasium.envs.registration import EnvSpec, WrapperSpec, load_env_creator

#: How the reward of an episode's last step (the one that terminates or truncates it) is formed.
#: "last": that step's own reward (the paper), "cumulative": the episode's summed reward paid at once,
#: "dense": the original reward on every step (for evaluation).
SPARSE_MODES = ("last", "cumulative", "dense")

#: Sparse id -> the Gymnasium id it is built from.
SPARSE_BASE_IDS: dict[str, str] = {
    "SparseInvertedDoublePendulum-v5": "InvertedDoublePendulum-v5",
    "SparseReacher-v5": "Reacher-v5",
    "SparseHopper-v5": "Hopper-v5",
}


class SparseReward(gym.Wrapper[ObsType, ActType, ObsType, ActType], gym.utils.RecordConstructorArgs):
    """Pay the reward only on the last step of an episode.

    The last step is the one that returns ``terminated`` or ``truncated``, so the wrapper must sit outside the
    env's time limit (:func:`make_sparse_env` and ``gym.make`` of a sparse id take care of that; a ``TimeLimit``
    put around it would end episodes on steps it pays 0). Observations, actions and episode ends are untouched;
    only the reward changes.

    :param env: the env to wrap, time limit included
    :param mode: "last" (the last step's own reward, the paper's definition), "cumulative" (the sum of the
        episode's rewards, paid on the last step) or "dense" (the original reward on every step)
    """

    def __init__(self, env: gym.Env[ObsType, ActType], mode: str = "last") -> None:
        if mode not in SPARSE_MODES:
            raise ValueError(f"SparseReward: mode={mode!r} is unknown, use one of {list(SPARSE_MODES)}")
        gym.utils.RecordConstructorArgs.__init__(self, mode=mode)
        gym.Wrapper.__init__(self, env)
        self.mode = mode
        self._episode_return = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[ObsType, dict[str, Any]]:
        self._episode_return = 0.0
        return self.env.reset(seed=seed, options=options)

    def step(self, action: ActType) -> tuple[ObsType, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        dense = float(reward)
        self._episode_return += dense
        # A new dict, so an env that reuses its info dict between steps never sees our key.
        info = {**info, "dense_reward": dense}
        if self.mode == "dense":
            return obs, dense, terminated, truncated, info
        if terminated or truncated:
            return obs, dense if self.mode == "last" else self._episode_return, terminated, truncated, info
        return obs, 0.0, terminated, truncated, info


def make_sparse_env(base_id: str, mode: str = "last", **kwargs: Any) -> gym.Env:
    """``SparseReward(gym.make(base_id, **kwargs), mode)``: the same env as ``gym.make`` of the sparse id, for any
    base id.

    :param base_id: the Gymnasium id to build
    :param mode: see :class:`SparseReward`
    :param kwargs: forwarded to ``gym.make(base_id, ...)`` (``render_mode``, ``max_episode_steps``, env arguments)
    """
    return SparseReward(gym.make(base_id, **kwargs), mode=mode)


def make_base_env(base_id: str, mode: str = "last", **kwargs: Any) -> gym.Env:
    """Entry point of the sparse ids: the base id's env itself, without the wrappers ``gym.make`` adds.

    ``gym.make`` of a sparse id then adds the env checker and the time limit (the registered one, the base id's,
    or ``max_episode_steps=``) and, outside them, :class:`SparseReward` (:func:`sparse_spec`), which reads
    ``mode`` from the env's spec: ``gym.make("SparseHopper-v5", mode="dense")`` is the dense-reward twin.

    :param base_id: the Gymnasium id whose env to build
    :param mode: see :class:`SparseReward`; checked here, used by the wrapper
    :param kwargs: the base env's constructor arguments (``render_mode`` and the like included)
    """
    if mode not in SPARSE_MODES:
        raise ValueError(f"SparseReward: mode={mode!r} is unknown, use one of {list(SPARSE_MODES)}")
    spec = gym.spec(base_id)
    creator = load_env_creator(spec.entry_point) if isinstance(spec.entry_point, str) else spec.entry_point
    assert creator is not None, f"{base_id} has no entry point"
    env = creator(**{**spec.kwargs, **kwargs})
    assert isinstance(env, gym.Env), f"{base_id} is not a gymnasium.Env"
    return env


def sparse_reward_from_spec(env: gym.Env) -> SparseReward:
    """The outermost wrapper of the sparse ids: :class:`SparseReward` with the ``mode`` the id was made with."""
    spec = env.unwrapped.spec
    return SparseReward(env, mode=spec.kwargs.get("mode", "last") if spec is not None else "last")


def sparse_spec(sparse_id: str, base_id: str) -> EnvSpec:
    """The registration of a sparse id: :func:`make_base_env` with the base id's time limit, and
    :func:`sparse_reward_from_spec` as an additional wrapper, which ``gym.make`` applies after the time limit."""
    base = gym.spec(base_id)
    wrapper = WrapperSpec("SparseReward", f"{__name__}:sparse_reward_from_spec", kwargs={})
    return EnvSpec(
        id=sparse_id,
        entry_point=f"{__name__}:make_base_env",
        max_episode_steps=base.max_episode_steps,
        kwargs={"base_id": base_id},
        additional_wrappers=(wrapper,),
    )


def base_env_id(env_id: str) -> str:
    """The id a sparse id is built from; any other id is its own base."""
    return SPARSE_BASE_IDS.get(env_id, env_id)


def dense_eval_kwargs(env_id: str) -> dict[str, Any]:
    """Env keyword arguments that make ``env_id`` pay the dense reward: ``{"mode": "dense"}`` for a sparse id,
    ``{}`` for any other id. Use them for evaluation envs, e.g. ``gym.make(env_id, **dense_eval_kwargs(env_id))``
    or ``make_vec_env(env_id, env_kwargs=dense_eval_kwargs(env_id))``."""
    return {"mode": "dense"} if env_id in SPARSE_BASE_IDS else {}
