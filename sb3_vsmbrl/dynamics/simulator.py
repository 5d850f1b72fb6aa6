"""The exact-simulator on-board model: plan on the env's own MuJoCo physics (``VSMBRL(dynamics="simulator")``).

The paper's experiments did not learn a model: they copied the real simulator's state into a second env and
stepped it. Here the copy does the same during ``learn``: VSMBRL hands the model the training envs' own ``MjData``
(:meth:`SimulatorModel.plan_next_from_env`) right before each planning call. An observation that comes without an
env (``predict(obs)`` on evaluation envs, ``evaluate_policy``, ``rl_zoo3.enjoy``) is decoded into a MuJoCo state
instead. Either way ``step`` advances every row through the env's own ``step`` (its physics, reward and
termination code, not a copy of its formulas) on one ``MjData`` per row.

Letters: ``M`` rows, ``S`` obs dim, ``A`` action dim, ``Z`` state dim (the layout below).

A row of the state ``Z`` (float64, so the horizon keeps MuJoCo's precision)::

    [ qpos (nq) | qvel (nv) | act (na) | qacc_warmstart (nv) | pre-step fields | steps left (1) ]

The first four are what ``mj_step`` reads (``mj_getState`` order). The constraint solver's warm start matters
for Humanoid (PGS solver, 50 iterations: the result depends on where it starts), so it rides along through the
horizon. "Pre-step fields" are derived quantities that an env's ``step`` reads *before* it simulates: Ant reads
the torso's ``xpos`` and Humanoid the bodies' ``xipos`` for their forward velocity. After a real step those hold
the kinematics of the last RK4 stage, not of the final state, so they cannot be recomputed from qpos; the model
carries them from one imagined step to the next exactly as the real env keeps them in its ``MjData``. "Steps left"
counts the steps before the env's time limit truncates the episode (``inf`` where unknown: an observation carries no
step count); a sparse id pays the truncating step's reward, as its wrapper does.

Adding an env: :func:`register_decoder` (defined with the decoders in :mod:`sb3_vsmbrl.envs.decoders`, importable
from here too; see ``docs/simulator.md``).
"""

from __future__ import annotations

import inspect
import itertools
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import torch as th
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.registration import load_env_creator
from gymnasium.wrappers import (
    HumanRendering,
    OrderEnforcing,
    PassiveEnvChecker,
    RecordEpisodeStatistics,
    RecordVideo,
    RenderCollection,
    TimeLimit,
)
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecCheckNan,
    VecEnv,
    VecEnvWrapper,
    VecMonitor,
    VecNormalize,
    VecVideoRecorder,
    unwrap_vec_normalize,
)

from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel, check_kwargs, is_int
from sb3_vsmbrl.envs.decoders import (
    SUPPORTED_ENV_IDS,
    DecodeFn,
    LossyFn,
    ObsDecoder,
    find_decoder,
    register_decoder,
    registered_env_ids,
)
from sb3_vsmbrl.envs.kwargs import same_value
from sb3_vsmbrl.envs.sparse import SparseReward

# The decoders are env knowledge (sb3_vsmbrl.envs.decoders); their names stay importable from here, where the docs
# show them.
__all__ = [
    "NEUTRAL_KWARGS",
    "NEUTRAL_VEC_WRAPPERS",
    "NEUTRAL_WRAPPERS",
    "SIMULATOR_SPARSE_MODES",
    "SUPPORTED_ENV_IDS",
    "DecodeFn",
    "LossyFn",
    "ObsDecoder",
    "SimulatorModel",
    "register_decoder",
    "registered_env_ids",
]

# What mj_step reads of a state besides the model; ctrl is set by env.step, applied forces stay zero.
_STATE_SPEC = mujoco.mjtState.mjSTATE_QPOS | mujoco.mjtState.mjSTATE_QVEL | mujoco.mjtState.mjSTATE_ACT
_STATE_SPEC |= mujoco.mjtState.mjSTATE_WARMSTART
_UNSTABLE = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQACC)

#: How an episode's reward is paid by the model of a sparse id: "last" is the wrapper's default (the step that
#: ends the episode pays its dense reward); "dense" plans on the base env's dense reward.
SIMULATOR_SPARSE_MODES = ("last", "dense")

#: The only wrappers a training env may have: they leave observations, actions and the physics as the env makes
#: them, and rewards too but for SparseReward, whose convention the model follows (its mode is checked by VSMBRL).
NEUTRAL_WRAPPERS: tuple[type, ...] = (
    TimeLimit,
    OrderEnforcing,
    PassiveEnvChecker,
    RecordEpisodeStatistics,
    RecordVideo,
    HumanRendering,
    RenderCollection,
    Monitor,
    SparseReward,
)
#: The same for VecEnv wrappers (VecNormalize, VecFrameStack ... change the observations the model decodes).
NEUTRAL_VEC_WRAPPERS: tuple[type, ...] = (VecMonitor, VecCheckNan, VecVideoRecorder)
#: Constructor arguments of Gymnasium's MuJoCo envs that change how an episode starts or how it is drawn, never what
#: a step does: the model plans from whatever state it is given, so they may differ from the defaults.
NEUTRAL_KWARGS: frozenset[str] = frozenset(
    {
        "render_mode",
        "width",
        "height",
        "camera_id",
        "camera_name",
        "default_camera_config",
        "max_geom",
        "visual_options",
        "reset_noise_scale",
    }
)


# ------------------------------------------------------------------ what a training env is (SimulatorModel.check_env)
@dataclass
class _EnvFacts:
    """What :meth:`SimulatorModel.check_env` reads of one training env, in this process or through VecEnv calls.

    ``wrappers`` outermost first (a class, or the entry point of one that could not be imported); None where they
    cannot be seen. ``unwrapped``: its class, None if unknown; ``args``: its constructor arguments (from
    ``EzPickle``, which every Gymnasium MuJoCo env records), None if not recorded; ``sparse_mode``: the mode of its
    outermost SparseReward, None without one.
    """

    wrappers: list[type | str] | None
    sparse_mode: str | None
    unwrapped: type | None
    args: tuple[tuple[Any, ...], dict[str, Any]] | None
    frame_skip: Any
    dt: Any
    fullpath: Any


def _recorded_args(env: gym.Env) -> tuple[tuple[Any, ...], dict[str, Any]] | None:
    """The (positional, keyword) constructor arguments ``EzPickle`` recorded on ``env``; None if it did not."""
    recorded = vars(env)
    return (recorded["_ezpickle_args"], recorded["_ezpickle_kwargs"]) if "_ezpickle_args" in recorded else None


def _local_facts(env: gym.Env) -> _EnvFacts:
    wrappers: list[type | str] = []
    modes: list[str] = []
    inner = env
    while isinstance(inner, gym.Wrapper):
        wrappers.append(type(inner))
        modes += [inner.mode] if isinstance(inner, SparseReward) else []
        inner = inner.env
    args = _recorded_args(inner)
    return _EnvFacts(
        wrappers,
        modes[0] if modes else None,
        type(inner),
        args,
        getattr(inner, "frame_skip", None),
        getattr(inner, "dt", None),
        getattr(inner, "fullpath", None),
    )


def _wrapper_class(entry_point: Any) -> type | str:
    try:
        creator = load_env_creator(entry_point) if isinstance(entry_point, str) else entry_point
    except Exception:  # not importable here: keep the name for the message
        return str(entry_point)
    return creator if isinstance(creator, type) else str(entry_point)


def _remote_facts(env: VecEnv) -> list[_EnvFacts]:
    """The facts of envs that live elsewhere (SubprocVecEnv), through ``get_attr``: the wrappers from each env's
    ``spec`` (those ``gym.make`` applies, then ``additional_wrappers``), the rest from the unwrapped env."""

    def attr(name: str) -> list[Any]:
        # get_attr of a missing attribute would kill a SubprocVecEnv worker: ask first.
        return env.get_attr(name) if env.has_attr(name) else [None] * env.num_envs

    facts = []
    specs, args, kwargs = attr("spec"), attr("_ezpickle_args"), attr("_ezpickle_kwargs")
    sparse = env.env_is_wrapped(SparseReward)
    modes = env.get_attr("mode") if all(sparse) else [None] * env.num_envs
    columns = zip(specs, attr("frame_skip"), attr("dt"), attr("fullpath"), strict=True)
    for i, (spec, frame_skip, dt, fullpath) in enumerate(columns):
        wrappers: list[type | str] | None = None
        unwrapped = None
        if spec is not None:
            wrappers = [_wrapper_class(w.entry_point) for w in reversed(spec.additional_wrappers)]
            wrappers += [TimeLimit] if spec.max_episode_steps is not None else []
            wrappers += [OrderEnforcing] if spec.order_enforce else []
            wrappers += [] if spec.disable_env_checker else [PassiveEnvChecker]
            entry = _wrapper_class(spec.entry_point)
            unwrapped = entry if isinstance(entry, type) else None
        recorded = (args[i], kwargs[i] or {}) if args[i] is not None else None
        mode = modes[i] if sparse[i] else None
        if sparse[i] and not all(sparse):
            mode = "<one of several envs>"  # get_attr("mode") of an env without SparseReward would fail: refuse
        facts.append(_EnvFacts(wrappers, mode, unwrapped, recorded, frame_skip, dt, fullpath))
    return facts


def _sparse_mode_of(env: VecEnv | None) -> str | None:
    """The ``SparseReward`` mode a VecEnv's envs pay their reward with; None when they are not wrapped in it."""
    if not isinstance(env, VecEnv):
        return None
    wrapped = env.env_is_wrapped(SparseReward)
    if not any(wrapped):
        return None
    modes = set(env.get_attr("mode")) if all(wrapped) else set()
    if len(modes) != 1:
        raise ValueError(
            "env: dynamics='simulator' needs every env wrapped in SparseReward with one mode, or none of them wrapped"
        )
    return str(modes.pop())


def _named_args(cls: type, args: tuple[tuple[Any, ...], dict[str, Any]]) -> dict[str, Any]:
    """``EzPickle``'s (positional, keyword) constructor arguments of ``cls``, by parameter name."""
    positional, keywords = args
    names = [
        p.name for p in inspect.signature(cls).parameters.values() if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)
    ]
    named = {names[i] if i < len(names) else f"<argument {i}>": value for i, value in enumerate(positional)}
    return {**named, **keywords}


class SimulatorModel(OnboardModel):
    """Exact on-board model: every row is a copy of the env's MuJoCo state, stepped by the env's own code.

    One unwrapped env instance provides ``step`` (physics, reward, termination); a pool of ``MjData``, one per
    row and grown on demand, holds the rows, and each row's ``MjData`` is swapped into the env for its step.
    Nothing is kept between calls but that scratch memory, the diagnostics counters and the env states offered
    for the next ``reset`` (:meth:`plan_next_from_env`): each ``step`` writes the full state from ``Z`` before
    simulating. The physics is deterministic, so the third argument of ``step`` is unused.

    :param env_id: a registered id (:data:`SUPPORTED_ENV_IDS`, or one added with :func:`register_decoder`)
    :param action_space: the agent's action space; actions in [-1, 1] are mapped to its bounds as SB3's
        ``policy.unscale_action`` does
    :param device: where ``state_from_mjdata`` puts its tensor; ``reset``/``step`` answer on their input's device
    :param sparse_mode: reward convention of a sparse id (ignored otherwise): "last" (0 per step, a terminating
        step pays its dense reward, as ``SparseReward(mode="last")``) or "dense" (the base env's reward)
    :param n_threads: split the rows of a step over this many threads, each with its own env instance. MuJoCo
        releases the GIL while it simulates, so heavy models (Ant, Humanoid) gain where cores are free; the
        env's Python code still runs one thread at a time, so on busy cores they gain nothing (measured in
        docs/simulator.md). Default 1, no threads.
    :raises ValueError: for an unknown env id (listing the supported ones) or an action space other than the env's
    """

    def __init__(
        self,
        env_id: str,
        action_space: spaces.Box,
        device: th.device | str = "cpu",
        sparse_mode: str = "last",
        n_threads: int = 1,
    ) -> None:
        decoder = find_decoder(env_id)
        if decoder is None:
            raise ValueError(
                f"dynamics='simulator' does not know env id {env_id!r}. Supported: {registered_env_ids()}. "
                "Teach it a new env with sb3_vsmbrl.dynamics.simulator.register_decoder (see docs/simulator.md)."
            )
        if sparse_mode not in SIMULATOR_SPARSE_MODES:
            raise ValueError(
                f"sparse_mode={sparse_mode!r} is unknown: use one of {list(SIMULATOR_SPARSE_MODES)} "
                "(a 'cumulative' sparse reward needs the episode's past return, which no on-board model can know)"
            )
        if not is_int(n_threads) or n_threads < 1:
            raise ValueError(f"n_threads must be an integer >= 1, got {n_threads!r}")
        self.env_id, self.action_space, self.device, self.sparse_mode = env_id, action_space, th.device(device), sparse_mode
        self.n_threads = int(n_threads)
        self.decoder = decoder
        env = gym.make(self.decoder.base_env_id).unwrapped
        if not isinstance(env, MujocoEnv):
            raise ValueError(f"dynamics='simulator': {self.decoder.base_env_id!r} is not a Gymnasium MujocoEnv")
        self.env: MujocoEnv = env
        env_space = self.env.action_space
        # The model steps the unwrapped env, so the agent's actions must be in its units: an action wrapper
        # (e.g. RescaleAction) would make the same numbers mean different forces here and in the real env.
        if (
            not isinstance(action_space, spaces.Box)
            or not isinstance(env_space, spaces.Box)
            or action_space.shape != env_space.shape
            or not np.allclose(action_space.low, env_space.low)
            or not np.allclose(action_space.high, env_space.high)
        ):
            raise ValueError(
                f"SimulatorModel({env_id!r}): action space {action_space} does not match the env's {env_space} "
                "(action wrappers are not supported)"
            )
        obs_shape = self.env.observation_space.shape
        if obs_shape != (self.decoder.obs_dim,):
            raise ValueError(
                f"SimulatorModel({env_id!r}): the decoder expects observations of size {self.decoder.obs_dim}, "
                f"the env emits {obs_shape} (non-default env arguments are not supported)"
            )
        self.model: mujoco.MjModel = self.env.model
        self._low = action_space.low.astype(np.float64)  # (A,)
        self._span = action_space.high.astype(np.float64) - self._low  # (A,)
        m = self.model
        self._n_mj_state = mujoco.mj_stateSize(m, _STATE_SPEC)
        probe = mujoco.MjData(m)
        self._fields: list[tuple[str, slice, tuple[int, ...]]] = []  # (name, columns of Z, shape in MjData)
        start = self._n_mj_state
        for name in self.decoder.pre_step_fields:
            shape = getattr(probe, name).shape
            self._fields.append((name, slice(start, start + int(np.prod(shape))), shape))
            start += int(np.prod(shape))
        self._steps_left = start  # the column of Z that counts the steps before the time limit
        self.state_dim = start + 1
        self._pool: list[mujoco.MjData] = []
        # Each pool row's instability counters, held as views: reading them costs far less than data.warning[...].
        self._warnings: list[tuple[mujoco.MjWarningStat, ...]] = []
        self._counts = {
            "env_states": 0,
            "unmatched_env_states": 0,
            "decoded_obs": 0,
            self.decoder.lossy_name: 0,
            "unstable_steps": 0,
        }
        # (B, S) observations and the (B, Z) env states they were made from, for the next reset (plan_next_from_env)
        self._offered: tuple[np.ndarray, np.ndarray] | None = None
        # env.step runs on the env's ``data`` attribute, so each thread swaps rows into its own instance.
        self._thread_envs = [self.env] + [gym.make(self.decoder.base_env_id).unwrapped for _ in range(n_threads - 1)]
        self._executor = ThreadPoolExecutor(n_threads) if n_threads > 1 else None

    @classmethod
    def for_env(
        cls,
        env: VecEnv | None,
        env_id: str | None,
        action_space: spaces.Box,
        device: th.device | str = "cpu",
        dynamics_kwargs: dict[str, Any] | None = None,
    ) -> SimulatorModel:
        """The model of a training env, paying rewards the way it does (``VSMBRL(dynamics="simulator")``).

        A sparse id's model follows ``SparseReward(mode="last")`` unless told otherwise; when the env is wrapped in
        ``SparseReward``, its mode is read from the env, so an env built with ``mode="dense"`` is planned on the
        dense reward without ``dynamics_kwargs``. A ``sparse_mode`` that contradicts the env is an error, and so is
        an env the model does not copy (:meth:`check_env`: wrappers, constructor arguments).

        :param env: the training VecEnv; None (a model loaded without one) checks nothing about it
        :param env_id: the id to copy (the env's registered id, or the sparse id of an env wrapped by hand)
        :param action_space: the agent's action space
        :param device: see the class
        :param dynamics_kwargs: the remaining constructor arguments (``sparse_mode``, ``n_threads``)
        :raises ValueError: naming the argument or the env's wrapper
        """
        if env is not None and unwrap_vec_normalize(env) is not None:
            raise ValueError("dynamics='simulator' rebuilds MuJoCo states from raw observations: do not use VecNormalize")
        if env_id is None:
            raise ValueError("dynamics='simulator' needs env_id: pass env as a registered id string or env_id=")
        # Before the settings: with an env it cannot copy, dynamics_kwargs meant for the ensemble are not the problem.
        if find_decoder(env_id) is None:
            raise ValueError(
                f"dynamics='simulator': env_id={env_id!r} has no exact simulator copy; supported ids: "
                f"{registered_env_ids()} (use dynamics='ensemble' for other envs)"
            )
        kwargs = dict(dynamics_kwargs or {})
        hint = (
            ". The learned ensemble's settings do not apply: with dynamics='simulator' pass dynamics_kwargs=dict() (in "
            'the RL Zoo, whose vsmbrl.yml sets the ensemble\'s: -params dynamics:"\'simulator\'" dynamics_kwargs:"dict()")'
        )
        check_kwargs(cls, kwargs, fixed=("env_id", "action_space", "device"), hint=hint)
        env_mode = _sparse_mode_of(env)
        if env_mode == "cumulative":
            raise ValueError(
                "env: SparseReward(mode='cumulative') pays the episode's summed reward, which needs the episode's past "
                "return; dynamics='simulator' cannot know it (use mode='last', the paper's, or 'dense')"
            )
        if env_mode is not None:
            given = kwargs.setdefault("sparse_mode", env_mode)
            if given != env_mode:
                raise ValueError(
                    f"dynamics_kwargs: sparse_mode={given!r}, but the env pays its reward with SparseReward(mode={env_mode!r})"
                )
        model = cls(env_id, action_space, device, **kwargs)
        if env_mode not in (None, "dense") and not model.decoder.sparse:
            raise ValueError(
                f"env: wrapped in SparseReward(mode={env_mode!r}), but env_id={env_id!r} is a dense id, so the "
                "simulator would plan on dense rewards: pass the sparse id as env_id (e.g. 'SparseHopper-v5')"
            )
        if env is not None:
            model.check_env(env)
        return model

    def __reduce__(self) -> tuple[type, tuple]:
        # MuJoCo handles do not travel; the constructor arguments rebuild everything on the other side.
        return (SimulatorModel, (self.env_id, self.action_space, self.device, self.sparse_mode, self.n_threads))

    #: Rows kept in the MjData pool whatever the batch (each MjData holds a full copy of the env's simulation memory).
    POOL_KEEP = 64

    def _datas(self, n: int) -> list[mujoco.MjData]:
        if len(self._pool) > max(4 * n, self.POOL_KEEP):
            # A large batch (a 256-observation predict adds 768 rows) must not keep its memory for good.
            keep = max(n, self.POOL_KEEP)
            del self._pool[keep:], self._warnings[keep:]
        while len(self._pool) < n:
            data = mujoco.MjData(self.model)
            self._pool.append(data)
            self._warnings.append(tuple(data.warning[w] for w in _UNSTABLE))
        return self._pool[:n]

    def _encode(self, data: mujoco.MjData, out: np.ndarray) -> None:
        """Write one row of Z (out, shape (Z,)) from ``data``."""
        mujoco.mj_getState(self.model, data, out[: self._n_mj_state], _STATE_SPEC)
        for name, columns, _ in self._fields:
            out[columns] = getattr(data, name).reshape(-1)

    def state_from_mjdata(self, datas: Sequence[mujoco.MjData], steps_left: Sequence[float] | None = None) -> th.Tensor:
        """(M, Z) states of real ``MjData`` (e.g. a real env's ``env.unwrapped.data``): exact, with the warm start
        and the pre-step fields that an observation cannot carry.

        :param steps_left: per row, the steps before the env's time limit truncates the episode; default unknown
        """
        z = np.zeros((len(datas), self.state_dim))  # (M, Z)
        for row, data in zip(z, datas, strict=True):
            self._encode(data, row)
        z[:, self._steps_left] = np.inf if steps_left is None else np.asarray(steps_left, dtype=np.float64)
        return th.as_tensor(z, device=self.device)

    def env_states(self, env: VecEnv) -> th.Tensor:
        """(B, Z) states of a VecEnv's envs, read from their own ``MjData`` (through ``get_attr``, so a
        ``SubprocVecEnv`` works too, at the cost of pickling each ``MjData``: docs/simulator.md).

        The steps left before the time limit are read from each env's ``TimeLimit`` where the model pays a sparse
        reward (the only use it has); elsewhere they stay unknown.
        """
        steps_left: list[float] | None = None
        if self.decoder.sparse and self.sparse_mode == "last":
            limited = env.env_is_wrapped(TimeLimit)
            steps_left = [np.inf] * env.num_envs
            indices = [i for i, wrapped in enumerate(limited) if wrapped]
            if indices:
                # The outermost TimeLimit (check_env makes sure no TimeLimit sits outside the SparseReward).
                limits = env.get_attr("_max_episode_steps", indices)
                elapsed = env.get_attr("_elapsed_steps", indices)
                for i, limit, done in zip(indices, limits, elapsed, strict=True):
                    steps_left[i] = float(limit - done)
        return self.state_from_mjdata(env.get_attr("data"), steps_left)

    def plan_next_from_env(self, env: VecEnv, obs: np.ndarray) -> None:
        """Offer the env's own states for the next :meth:`reset`, which is given ``obs`` (B, S), the observations
        ``env`` last returned, each repeated once per candidate; VSMBRL calls this before every planning call of
        ``learn``. That reset then starts from the true states instead of decoding: exact where the observation is
        lossy (clipped velocities), with the solver's warm start and the pre-step fields of the real ``MjData``.

        The offer is used by the next reset only, and only if that reset's observations are ``obs`` row for row
        (otherwise the reset decodes as usual and counts the rows as ``unmatched_env_states``).
        """
        o = np.array(obs, dtype=np.float64)  # (B, S) a copy: the VecEnv reuses its observation buffer
        if o.ndim != 2 or o.shape[0] != env.num_envs:
            raise ValueError(f"plan_next_from_env: expected ({env.num_envs}, S) observations, got {o.shape}")
        self._offered = (o, self.env_states(env).cpu().numpy())

    def _take_offer(self, o: np.ndarray) -> np.ndarray | None:
        """(M, Z) states of the offered env states if ``o`` (M, S) are their observations, each repeated; else None."""
        offered, self._offered = self._offered, None
        if offered is None:
            return None
        obs, z = offered  # (B, S), (B, Z)
        repeats = o.shape[0] // obs.shape[0]
        if repeats * obs.shape[0] != o.shape[0] or not np.array_equal(np.repeat(obs, repeats, axis=0), o):
            self._counts["unmatched_env_states"] += o.shape[0]
            return None
        self._counts["env_states"] += o.shape[0]
        return np.repeat(z, repeats, axis=0)

    def reset(self, obs: th.Tensor) -> th.Tensor:
        """(M, S) observations -> (M, Z) float64 states.

        Offered env states (:meth:`plan_next_from_env`) are used as they are when ``obs`` are their observations.
        Otherwise each row becomes the ``MjData`` a just-reset env with that observation holds: qpos/qvel from
        the decoder, ``act`` and warm start 0, pre-step fields from ``mj_forward``, steps left unknown. After a real
        step the env would instead hold the last RK4 stage's kinematics and the solver's warm start; see
        docs/simulator.md for what that changes (Ant's and Humanoid's first imagined step, Humanoid's and
        Cassie's warm start) besides clipped velocities.
        """
        if obs.ndim != 2 or obs.shape[1] != self.decoder.obs_dim:
            raise ValueError(
                f"SimulatorModel({self.env_id!r}).reset: expected raw observations of shape (M, {self.decoder.obs_dim}), "
                f"got {tuple(obs.shape)}"
            )
        o = obs.detach().to("cpu", th.float64).numpy()  # (M, S)
        offered = self._take_offer(o)
        if offered is not None:
            return th.as_tensor(offered, device=obs.device)
        qpos, qvel = self.decoder.decode(o)  # (M, nq), (M, nv)
        m = self.model
        z = np.zeros((o.shape[0], self.state_dim))  # (M, Z) act and warm start stay 0
        z[:, : m.nq] = qpos
        z[:, m.nq : m.nq + m.nv] = qvel
        z[:, self._steps_left] = np.inf
        if self._fields:
            for row, data in zip(z, self._datas(o.shape[0]), strict=True):
                mujoco.mj_setState(m, data, row[: self._n_mj_state], _STATE_SPEC)
                mujoco.mj_forward(m, data)
                self._encode(data, row)
        self._counts["decoded_obs"] += o.shape[0]
        if self.decoder.lossy is not None:
            self._counts[self.decoder.lossy_name] += int(self.decoder.lossy(o).sum())
        return th.as_tensor(z, device=obs.device)

    def step(self, state: th.Tensor, actions: th.Tensor, noise: Any = None) -> ModelStep:
        """(M, Z) states, (M, A) actions in [-1, 1] -> next states (float64), obs and rewards (float32), terminated.

        A row whose physics MuJoCo flags as unstable (it then resets that ``MjData``) comes back as NaN, so the
        planner scores it -inf instead of trusting a silently reset state; it is counted as ``unstable_steps``.
        """
        z = state.detach().to("cpu", th.float64).numpy()  # (M, Z)
        a = self._low + 0.5 * (actions.detach().to("cpu", th.float64).numpy() + 1.0) * self._span  # (M, A) env units
        rows = z.shape[0]
        z_next = np.empty_like(z)  # (M, Z)
        obs = np.empty((rows, self.decoder.obs_dim))  # (M, S)
        reward = np.empty(rows)  # (M,)
        terminated = np.zeros(rows, dtype=bool)  # (M,)
        z_next[:, self._steps_left] = z[:, self._steps_left] - 1.0  # before the rows: an unstable row becomes all NaN
        out = (z_next, obs, reward, terminated)
        self._datas(rows)  # grow the pool here, never from two threads at once
        if self._executor is None:
            unstable = self._step_rows(self.env, range(rows), z, a, out)
        else:
            # Contiguous chunks, one per thread and env instance; each writes only its own rows of ``out``.
            bounds = np.linspace(0, rows, self.n_threads + 1).astype(int)
            chunks = [range(lo, hi) for lo, hi in itertools.pairwise(bounds)]
            unstable = sum(
                self._executor.map(lambda env, chunk: self._step_rows(env, chunk, z, a, out), self._thread_envs, chunks)
            )
        self._counts["unstable_steps"] += unstable
        if self.decoder.sparse and self.sparse_mode == "last":
            # SparseReward(mode="last") pays a step's dense reward only when the episode ends there: by termination,
            # or by truncation where the state knows the steps left (an env state does, a decoded observation does
            # not: from an observation alone a truncating step is paid 0).
            reward = np.where(terminated | (z_next[:, self._steps_left] == 0.0), reward, 0.0)
        device = state.device
        return ModelStep(
            th.as_tensor(z_next, device=device),
            th.as_tensor(obs, dtype=th.float32, device=device),
            th.as_tensor(reward, dtype=th.float32, device=device),
            th.as_tensor(terminated, device=device),
        )

    def _step_rows(self, env: MujocoEnv, rows: range, z: np.ndarray, a: np.ndarray, out: tuple[np.ndarray, ...]) -> int:
        """Step ``rows`` of ``z`` with env-unit actions ``a`` through ``env``, writing into ``out``; returns how many
        rows MuJoCo found unstable."""
        z_next, obs, reward, terminated = out
        m, n_mj, unstable = self.model, self._n_mj_state, 0
        for i in rows:
            data = self._pool[i]
            mujoco.mj_setState(m, data, z[i, :n_mj], _STATE_SPEC)
            for name, columns, shape in self._fields:
                getattr(data, name)[:] = z[i, columns].reshape(shape)
            env.data = data
            obs[i], reward[i], terminated[i], _, _ = env.step(a[i])
            self._encode(data, z_next[i])
            bad_pos, bad_vel, bad_acc = self._warnings[i]
            if bad_pos.number or bad_vel.number or bad_acc.number:
                bad_pos.number = bad_vel.number = bad_acc.number = 0
                obs[i], reward[i], z_next[i] = np.nan, np.nan, np.nan
                unstable += 1
        return unstable

    def check_env(self, env: VecEnv | gym.Env) -> None:
        """Refuse a training env the model does not copy: planned on other physics, rewards or observations.

        Checked, for every env of a VecEnv: its VecEnv and gym wrappers (only :data:`NEUTRAL_VEC_WRAPPERS` and
        :data:`NEUTRAL_WRAPPERS`; a SparseReward must sit outside the time limit), the observation shape, the
        unwrapped env's class and its constructor arguments against the model's own env (those in
        :data:`NEUTRAL_KWARGS` and the decoder's ``neutral_kwargs`` may differ), and its ``frame_skip``, ``dt``
        and model file. Envs in a subprocess are seen through their ``spec`` and ``get_attr``.

        :raises ValueError: naming the wrapper or the constructor argument
        """
        where = f"env: dynamics='simulator' models {self.env_id!r} as gym.make({self.decoder.base_env_id!r}) builds it"
        if isinstance(env, VecEnv):
            inner = env
            while isinstance(inner, VecEnvWrapper):
                if isinstance(inner, VecNormalize):
                    raise ValueError(
                        "dynamics='simulator' rebuilds MuJoCo states from raw observations: do not use VecNormalize"
                    )
                if not isinstance(inner, NEUTRAL_VEC_WRAPPERS):
                    raise ValueError(
                        f"{where}; the VecEnv wrapper {type(inner).__name__} changes what it sees "
                        f"(allowed: {[w.__name__ for w in NEUTRAL_VEC_WRAPPERS]})"
                    )
                inner = inner.venv
            facts = [_local_facts(e) for e in inner.envs] if isinstance(inner, DummyVecEnv) else _remote_facts(env)
        else:
            facts = [_local_facts(env)]
        for i, fact in enumerate(facts):
            self._check_facts(fact, f"{where}; env {i}")
        if env.observation_space.shape != (self.decoder.obs_dim,):
            raise ValueError(f"{where}: observations of shape ({self.decoder.obs_dim},), got {env.observation_space.shape}")

    def _check_facts(self, fact: _EnvFacts, where: str) -> None:
        if fact.wrappers is None:
            raise ValueError(
                f"{where} has no spec, so its wrappers cannot be seen from this process: build it with gym.make, "
                "or use a DummyVecEnv"
            )
        names = [w.__name__ if isinstance(w, type) else w for w in fact.wrappers]
        for wrapper, name in zip(fact.wrappers, names, strict=True):
            if not (isinstance(wrapper, type) and issubclass(wrapper, NEUTRAL_WRAPPERS)):
                raise ValueError(
                    f"{where} is wrapped in {name}, which may change its observations, rewards, actions or dynamics "
                    f"(wrappers: {names}; allowed: {[w.__name__ for w in NEUTRAL_WRAPPERS]})"
                )
        classes = [w for w in fact.wrappers if isinstance(w, type)]
        sparse = [i for i, w in enumerate(classes) if issubclass(w, SparseReward)]
        if sparse and any(issubclass(w, TimeLimit) for w in classes[: sparse[0]]):
            raise ValueError(
                f"{where}: a TimeLimit outside SparseReward hides the episode's last step from it (wrappers: {names}); "
                "pass max_episode_steps to gym.make of the sparse id instead"
            )
        if (fact.sparse_mode or "dense") != (self.sparse_mode if self.decoder.sparse else "dense"):
            env_pays = "the dense reward" if fact.sparse_mode is None else f"SparseReward(mode={fact.sparse_mode!r})"
            model_pays = f"sparse_mode={self.sparse_mode!r}" if self.decoder.sparse else "the dense reward"
            raise ValueError(f"{where}: the env pays {env_pays}, the model {model_pays}")
        own = self.env
        if fact.unwrapped is not None and fact.unwrapped is not type(own):
            raise ValueError(f"{where}: the env is a {fact.unwrapped.__name__}, the model steps a {type(own).__name__}")
        if fact.args is not None and _recorded_args(own) is not None:
            cls = type(own)
            theirs = _named_args(cls, fact.args)
            ours = _named_args(cls, _recorded_args(own) or ((), {}))
            neutral = NEUTRAL_KWARGS | self.decoder.neutral_kwargs
            for name in sorted(set(theirs) | set(ours)):
                if name not in neutral and not same_value(theirs.get(name), ours.get(name)):
                    raise ValueError(
                        f"{where}: the env was built with {name}={theirs.get(name)!r}, the model with "
                        f"{name}={ours.get(name)!r} (non-default env arguments are not supported)"
                    )
        for name, value in (("frame_skip", fact.frame_skip), ("dt", fact.dt), ("fullpath", fact.fullpath)):
            if value is not None and not same_value(value, getattr(own, name)):
                raise ValueError(f"{where}: the env has {name}={value!r}, the model {name}={getattr(own, name)!r}")

    def diagnostics(self) -> dict[str, float]:
        """Running counts, in rows (the planner resets each real observation once per candidate, B * N per call):
        rows planned from an env's own state (``env_states``) and offers whose observations did not match
        (``unmatched_env_states``, 0 unless the pairing is broken); decoded rows, the lossy ones among them
        (clipped velocities or an ambiguous angle); unstable steps.
        """
        return {key: float(value) for key, value in self._counts.items()}
