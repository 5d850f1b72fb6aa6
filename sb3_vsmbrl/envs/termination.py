"""Batched termination functions for imagined rollouts of a learned model.

Each function maps ``(obs (M, S), actions (M, A), next_obs (M, S)) -> (M,) bool`` and reproduces the
``terminated`` flag of one Gymnasium v5 MuJoCo env with its default constructor arguments, read off the v5
observation layout (``exclude_current_positions_from_observation=True``). ``tests/test_termination.py``
checks each against the real env on real rollouts.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import torch as th

from sb3_vsmbrl.envs.kwargs import same_value
from sb3_vsmbrl.envs.sparse import base_env_id

TerminationFn = Callable[[th.Tensor, th.Tensor, th.Tensor], th.Tensor]


def never_terminates(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """HalfCheetah, Reacher, Swimmer, Pendulum: episodes only end by the time limit."""
    return th.zeros(next_obs.shape[0], dtype=th.bool, device=next_obs.device)


class _Inside:
    """(M, S) -> (M,) bool: each of the first columns strictly inside its bounds, ``low < x < high``, as one
    comparison per bound (NaN is never inside). The bounds are made once per device and dtype, so a call is five
    operators (six with a slice).

    :param env_id: the env whose default v5 observation layout the bounds read
    :param width: S of that layout; another width is a ValueError, not a misread column
    :param low: lower bounds of the first ``len(low)`` columns
    :param high: their upper bounds
    """

    def __init__(self, env_id: str, width: int, low: list[float], high: list[float]) -> None:
        self.env_id, self.width, self.low, self.high = env_id, width, low, high
        self._tensors: dict[tuple[th.device, th.dtype], tuple[th.Tensor, th.Tensor]] = {}

    def __call__(self, x: th.Tensor) -> th.Tensor:
        if x.shape[-1] != self.width:
            raise ValueError(
                f"next_obs: the {self.env_id} termination function reads the default v5 observation of {self.width} "
                f"columns, got {x.shape[-1]}: pass termination_fn= for this observation layout"
            )
        bounds = self._tensors.get((x.device, x.dtype))
        if bounds is None:
            low, high = (th.tensor(b, dtype=x.dtype, device=x.device) for b in (self.low, self.high))  # each (len(low),)
            bounds = self._tensors[(x.device, x.dtype)] = (low, high)
        checked = x if len(self.low) == self.width else x[:, : len(self.low)]
        return ((checked > bounds[0]) & (checked < bounds[1])).all(dim=1)


# Hopper-v5: [z, angle, 3 joints, 6 velocities]; Walker2d-v5: [z, angle, 6 joints, 9 velocities], the first two read
_HOPPER_HEALTHY = _Inside("Hopper-v5", 11, [0.7, -0.2] + [-100.0] * 9, [math.inf, 0.2] + [100.0] * 9)
_WALKER2D_HEALTHY = _Inside("Walker2d-v5", 17, [0.8, -1.0], [2.0, 1.0])


def hopper_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Hopper-v5: obs = [z, angle, 3 joints, 6 clipped velocities]; healthy iff 0.7 < z, |angle| < 0.2 and
    every entry of obs[1:] is inside (-100, 100), as the env checks ``0.7 < z < inf`` (so an infinite or NaN
    entry anywhere terminates). The env checks unclipped velocities; the observation clips them to ±10, so that
    part of the check can never fire on observations (it does not in practice either: a velocity of 100 is far
    outside what the hopper reaches)."""
    return ~_HOPPER_HEALTHY(next_obs)


def walker2d_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Walker2d-v5: obs = [z, angle, ...]; healthy iff 0.8 < z < 2.0 and -1 < angle < 1."""
    return ~_WALKER2D_HEALTHY(next_obs)


def ant_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Ant-v5: obs[0] is the torso height; healthy iff the state is finite and 0.2 <= z <= 1.0."""
    z = next_obs[:, 0]
    return ~(th.isfinite(next_obs).all(dim=1) & (z >= 0.2) & (z <= 1.0))


def humanoid_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """Humanoid-v5: obs[0] is the torso height; healthy iff 1.0 < z < 2.0."""
    z = next_obs[:, 0]
    return ~((z > 1.0) & (z < 2.0))


def inverted_pendulum_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedPendulum-v5: obs = [cart x, pole angle, velocities]; ends when |angle| > 0.2 or obs is not finite."""
    return ~th.isfinite(next_obs).all(dim=1) | (next_obs[:, 1].abs() > 0.2)


def inverted_double_pendulum_v5(obs: th.Tensor, actions: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
    """InvertedDoublePendulum-v5: obs = [x, sin q1, sin q2, cos q1, cos q2, ...]; ends when the tip height
    y = 0.6 cos(q1) + 0.6 cos(q1 + q2) is <= 1 (both poles are 0.6 long, hinged at the cart, z = 0). The env reads
    y from the kinematics of its last sub-step, a few 1e-5 away from the returned state's: within that of the limit
    the two can disagree."""
    sin1, sin2, cos1, cos2 = next_obs[:, 1], next_obs[:, 2], next_obs[:, 3], next_obs[:, 4]
    tip_height = 0.6 * cos1 + 0.6 * (cos1 * cos2 - sin1 * sin2)
    return tip_height <= 1.0


TERMINATION_FNS: dict[str, TerminationFn] = {
    "Hopper-v5": hopper_v5,
    "Walker2d-v5": walker2d_v5,
    "Ant-v5": ant_v5,
    "Humanoid-v5": humanoid_v5,
    "InvertedPendulum-v5": inverted_pendulum_v5,
    "InvertedDoublePendulum-v5": inverted_double_pendulum_v5,
    "HalfCheetah-v5": never_terminates,
    "Reacher-v5": never_terminates,
    "Swimmer-v5": never_terminates,
    "Pusher-v5": never_terminates,
    "Pendulum-v1": never_terminates,
    "MountainCarContinuous-v0": never_terminates,
}


def register_termination_fn(env_id: str, fn: TerminationFn) -> None:
    """Make ``fn`` the termination function of ``env_id`` for every model built afterwards."""
    TERMINATION_FNS[env_id] = fn


def _termination_id(env_id: str | None) -> str | None:
    """The id whose function :data:`TERMINATION_FNS` has for ``env_id``: itself, or a sparse id's base; None if none."""
    if env_id is None:
        return None
    for key in (env_id, base_env_id(env_id)):
        if key in TERMINATION_FNS:
            return key
    return None


def get_termination_fn(env_id: str | None) -> TerminationFn:
    """The termination function for ``env_id``; a sparse id (a reward-only variant, see
    :data:`sb3_vsmbrl.envs.sparse.SPARSE_BASE_IDS`) has its base id's.

    Unknown ids get :func:`never_terminates`, with a warning: pass ``termination_fn=`` to VSMBRL instead.
    """
    key = _termination_id(env_id)
    if key is not None:
        return TERMINATION_FNS[key]
    warnings.warn(
        f"No termination function is known for env id {env_id!r}: imagined rollouts will never terminate. "
        "Pass termination_fn=fn(obs, actions, next_obs) -> bool tensor to VSMBRL if the env has terminal states."
    )
    return never_terminates


def nondefault_kwargs(env_id: str | None, kwargs: dict[str, object]) -> dict[str, object]:
    """The constructor arguments in ``kwargs`` (an env's ``spec.kwargs``) that change what ``env_id``'s built-in
    termination function assumes (healthy ranges, whether unhealthy states end the episode, the observation
    layout, the model file) from their defaults. Empty for ids without a built-in function."""
    base = _termination_id(env_id)
    if base is None or TERMINATION_FNS[base] is never_terminates:
        return {}
    import inspect

    import gymnasium as gym

    try:
        entry = gym.spec(base).entry_point
        cls: Any = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
        defaults = {k: p.default for k, p in inspect.signature(cls).parameters.items()}
        registered = dict(gym.spec(base).kwargs)
    except Exception:  # an id that cannot be inspected: nothing to compare
        return {}
    relevant = {"terminate_when_unhealthy", "exclude_current_positions_from_observation", "xml_file"}
    out = {}
    for key, value in kwargs.items():
        if key not in relevant and not (key.startswith("healthy_") and key.endswith("_range")):
            continue
        default = registered.get(key, defaults.get(key, inspect.Parameter.empty))
        if default is inspect.Parameter.empty or not same_value(value, default):
            out[key] = value
    return out
