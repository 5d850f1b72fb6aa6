"""How an env's observation maps to its MuJoCo state: the decoders the exact-simulator on-board model
(:mod:`sb3_vsmbrl.dynamics.simulator`) rebuilds ``MjData`` with when it plans from an observation alone.

What an observation leaves out and why that is harmless is a fact about the env, so it is written here, next to
the envs, once: the built-in Gymnasium v5 ids below, the sparse ids (their base env's decoder), and
``CassieWalk-v0`` (:mod:`sb3_vsmbrl.envs.cassie` registers its own). Adding an env: :func:`register_decoder`
(see ``docs/simulator.md``).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from sb3_vsmbrl.envs.sparse import SPARSE_BASE_IDS

# (M, S) float64 observations -> qpos (M, nq), qvel (M, nv)
DecodeFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
# (M, S) float64 observations -> (M,) bool, rows the observation cannot describe exactly
LossyFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class ObsDecoder:
    """How to rebuild the MuJoCo state of one env id from its observations.

    :param decode: (M, S) observations -> qpos (M, nq), qvel (M, nv); ``act`` starts at 0
    :param obs_dim: S, checked against the env's observation space at construction
    :param base_env_id: the Gymnasium id whose unwrapped env gives physics, reward and termination
    :param lossy: rows whose observation the env made inexact (e.g. clipped velocities), counted under
        ``lossy_name`` in :meth:`sb3_vsmbrl.dynamics.simulator.SimulatorModel.diagnostics`
    :param lossy_name: the counter's name
    :param pre_step_fields: ``MjData`` fields the env's ``step`` reads before it simulates (see
        :mod:`sb3_vsmbrl.dynamics.simulator`)
    :param sparse: the id pays its reward only on the episode's last step (:mod:`sb3_vsmbrl.envs.sparse`)
    :param neutral_kwargs: constructor arguments of the env, besides the simulator's ``NEUTRAL_KWARGS``, that
        change no step
    """

    decode: DecodeFn
    obs_dim: int
    base_env_id: str
    lossy: LossyFn | None = None
    lossy_name: str = "lossy_obs"
    pre_step_fields: tuple[str, ...] = ()
    sparse: bool = False
    neutral_kwargs: frozenset[str] = frozenset()


_DECODERS: dict[str, ObsDecoder] = {}


def register_decoder(
    env_id: str,
    decode: DecodeFn,
    obs_dim: int,
    *,
    base_env_id: str | None = None,
    lossy: LossyFn | None = None,
    lossy_name: str = "lossy_obs",
    pre_step_fields: Sequence[str] = (),
    sparse: bool = False,
    neutral_kwargs: Iterable[str] = (),
) -> None:
    """Teach the exact simulator (:class:`sb3_vsmbrl.dynamics.simulator.SimulatorModel`) a new env id (or replace
    the decoder of a known one).

    The env must be a Gymnasium ``MujocoEnv`` whose ``step`` depends on nothing but its ``MjData`` (state and the
    listed pre-step fields): the model swaps one ``MjData`` per row into a single unwrapped instance of it.

    :param env_id: the id VSMBRL is given (``VSMBRL(..., env_id=...)`` or the env's registered id)
    :param decode: (M, S) float64 observations -> qpos (M, nq), qvel (M, nv); coordinates the observation
        leaves out must be ones that neither dynamics nor reward depend on (set them to 0)
    :param obs_dim: S
    :param base_env_id: the Gymnasium id built with ``gym.make(...).unwrapped`` to step; default ``env_id``
    :param lossy: optional (M, S) -> (M,) bool, rows the observation cannot describe exactly
    :param lossy_name: name of the diagnostics counter of ``lossy`` rows
    :param pre_step_fields: ``MjData`` fields (e.g. ``"xpos"``) that ``env.step`` reads before simulating
    :param sparse: pay the reward only on the episode's last step (the simulator's ``sparse_mode``)
    :param neutral_kwargs: constructor arguments, besides the simulator's ``NEUTRAL_KWARGS``, that only change how an
        episode starts (e.g. the range a command is drawn from at reset): a training env may set them to anything.
        Any other argument must keep the value the model's own env (``gym.make(base_env_id)``) has.
    """
    for field in pre_step_fields:
        if not hasattr(mujoco.MjData, field):
            raise ValueError(f"register_decoder({env_id!r}): MjData has no field {field!r}")
    _DECODERS[env_id] = ObsDecoder(
        decode,
        int(obs_dim),
        base_env_id or env_id,
        lossy,
        lossy_name,
        tuple(pre_step_fields),
        sparse,
        frozenset(neutral_kwargs),
    )


def find_decoder(env_id: str) -> ObsDecoder | None:
    """The decoder of ``env_id``, None if there is none.

    For a Gymnasium id without a decoder yet, the module of its entry point is imported first (the import
    ``gym.make`` of that id would make), so an env module that registers its decoder next to its class is found
    before any env of it was built, e.g. by ``VSMBRL.load`` without an env.
    """
    if env_id not in _DECODERS and env_id in gym.registry:
        entry_point = gym.registry[env_id].entry_point
        if isinstance(entry_point, str):
            importlib.import_module(entry_point.split(":")[0])
    return _DECODERS.get(env_id)


def registered_env_ids() -> list[str]:
    """Every id that has a decoder now: the built-in ones and those added by :func:`register_decoder`."""
    return sorted(_DECODERS)


# ------------------------------------------------------------------ built-in decoders (Gymnasium v5, default args)
#
# Why the left-out coordinates may be 0: the observations drop the root's x (and y for Ant and Humanoid). The
# floor is a MuJoCo plane, which collides as an infinite plane whatever its ``size`` (that only draws it),
# gravity is uniform and nothing else in these models depends on where the body stands. A shift in x/y moves the
# whole future trajectory by the same shift; rewards read x/y only as the displacement over one step (forward
# velocity) and terminations read z and angles. tests/test_simulator.py checks this by shifting real states.


def _planar(nq: int) -> DecodeFn:
    """Hopper, Walker2d, HalfCheetah: obs = qpos[1:], qvel (rootx left out)."""

    def decode(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.concatenate([np.zeros((obs.shape[0], 1)), obs[:, : nq - 1]], axis=1)  # (M, nq) x = 0
        return qpos, obs[:, nq - 1 : 2 * nq - 1]

    return decode


def _free_root(nq: int, nv: int) -> DecodeFn:
    """Ant, Humanoid: obs = qpos[2:], qvel, then derived forces the next step recomputes (x, y left out)."""

    def decode(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qpos = np.concatenate([np.zeros((obs.shape[0], 2)), obs[:, : nq - 2]], axis=1)  # (M, nq) x = y = 0
        return qpos, obs[:, nq - 2 : nq - 2 + nv]

    return decode


def _clipped(start: int, stop: int) -> LossyFn:
    """The env clips ``obs[:, start:stop]`` (velocities) to [-10, 10]: a component at the bound may be clipped."""

    def lossy(obs: np.ndarray) -> np.ndarray:
        return np.asarray((np.abs(obs[:, start:stop]) >= 10.0).any(axis=1))

    return lossy


def _decode_inverted_pendulum(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return obs[:, :2], obs[:, 2:4]  # obs = qpos, qvel: nothing left out


def _decode_inverted_double_pendulum(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # obs = x, sin(q1, q2), cos(q1, q2), clip(qvel), clip(qfrc_constraint[0]). Both hinges are unlimited and have
    # no spring, so physics and reward see the angles only through sin/cos: the atan2 branch is as good as any.
    qpos = np.concatenate([obs[:, :1], np.arctan2(obs[:, 1:3], obs[:, 3:5])], axis=1)  # (M, 3)
    return qpos, obs[:, 5:8]


# Reacher's elbow is limited to [-3, 3] rad (reacher.xml). Inside the limit atan2 returns the true angle; a soft
# limit can be overrun, and an elbow beyond +-3 could be the atan2 value or its 2*pi twin beyond the other limit.
_REACHER_ELBOW_LIMIT = 3.0


def _decode_reacher(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # obs = cos(q0, q1), sin(q0, q1), target x/y (qpos[2:]), qvel[:2], fingertip - target (derived).
    # The shoulder is unlimited without a spring, so its 2*pi branch does not matter. The target's slide joints
    # have no actuator, damping, contact or gravity along them and start at rest (reset_model), so their qvel is 0.
    qpos = np.concatenate([np.arctan2(obs[:, 2:4], obs[:, 0:2]), obs[:, 4:6]], axis=1)  # (M, 4)
    qvel = np.concatenate([obs[:, 6:8], np.zeros((obs.shape[0], 2))], axis=1)  # (M, 4)
    return qpos, qvel


def _reacher_ambiguous(obs: np.ndarray) -> np.ndarray:
    return np.asarray(np.abs(np.arctan2(obs[:, 3], obs[:, 1])) > _REACHER_ELBOW_LIMIT)


register_decoder("Hopper-v5", _planar(6), 11, lossy=_clipped(5, 11), lossy_name="clipped_obs")
register_decoder("Walker2d-v5", _planar(9), 17, lossy=_clipped(8, 17), lossy_name="clipped_obs")
register_decoder("HalfCheetah-v5", _planar(9), 17)
# Ant's step reads the torso's xpos, Humanoid's its mass centre (xipos) before simulating: carried fields.
register_decoder("Ant-v5", _free_root(15, 14), 105, pre_step_fields=("xpos",))
register_decoder("Humanoid-v5", _free_root(24, 23), 348, pre_step_fields=("xipos",))
register_decoder("InvertedPendulum-v5", _decode_inverted_pendulum, 4)
register_decoder(
    "InvertedDoublePendulum-v5", _decode_inverted_double_pendulum, 9, lossy=_clipped(5, 8), lossy_name="clipped_obs"
)
register_decoder("Reacher-v5", _decode_reacher, 10, lossy=_reacher_ambiguous, lossy_name="ambiguous_angle_obs")
# A sparse id plans on its base env's dense physics; only the reward convention changes (SimulatorModel.step).
for _sparse_id, _base_id in SPARSE_BASE_IDS.items():
    _base = _DECODERS[_base_id]
    register_decoder(
        _sparse_id,
        _base.decode,
        _base.obs_dim,
        base_env_id=_base_id,
        lossy=_base.lossy,
        lossy_name=_base.lossy_name,
        pre_step_fields=_base.pre_step_fields,
        sparse=True,
        neutral_kwargs=_base.neutral_kwargs,
    )

#: The ids supported out of the box; :func:`registered_env_ids` adds those registered later.
SUPPORTED_ENV_IDS: tuple[str, ...] = tuple(registered_env_ids())
