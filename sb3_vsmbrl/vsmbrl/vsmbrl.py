"""VSMBRL: SAC that acts by shooting policy-proposed trajectories through an on-board model and scoring them
by value summation (Raisi et al., "Value Summation: A Novel Scoring Function for MPC-based RL")."""

from __future__ import annotations

import inspect
import math
import time
import warnings
from typing import Any, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file, recursive_getattr
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_vsmbrl.buffers import ImaginedReplayBuffer
from sb3_vsmbrl.dynamics import DYNAMICS
from sb3_vsmbrl.dynamics.base import OnboardModel, check_kwargs, did_you_mean, is_int, is_real, resolved_kwargs
from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics, host_reads_free
from sb3_vsmbrl.dynamics.error import error_horizon, open_loop_error, recent_segments
from sb3_vsmbrl.envs.decoders import registered_env_ids
from sb3_vsmbrl.envs.termination import TERMINATION_FNS, TerminationFn, get_termination_fn, nondefault_kwargs
from sb3_vsmbrl.optim import fused_adam_supported
from sb3_vsmbrl.planning import Plan, PolicyFn, ValueFn, shoot
from sb3_vsmbrl.scoring import Scorer, get_scorer, reads_rewards
from sb3_vsmbrl.vsmbrl.diagnostics import LossWindow, PlanCounts, log_counts, log_plan
from sb3_vsmbrl.vsmbrl.nets import CriticRegression, PlannerNets
from sb3_vsmbrl.vsmbrl.policies import MlpPolicy, PlannerPolicy

SelfVSMBRL = TypeVar("SelfVSMBRL", bound="VSMBRL")


def _env_id_of(env: Any) -> str | None:
    """Best-effort registered id of a gym env or a VecEnv's first env."""
    try:
        spec = env.get_attr("spec", 0)[0] if isinstance(env, VecEnv) else env.spec
    except Exception:  # a VecEnv whose envs cannot report a spec
        return None
    return getattr(spec, "id", None)


def _spec_kwargs_of(env: Any) -> dict[str, Any]:
    """The constructor arguments a gym env or a VecEnv's first env was made with (empty when unknown)."""
    try:
        spec = env.get_attr("spec", 0)[0] if isinstance(env, VecEnv) else getattr(env, "spec", None)
    except Exception:
        return {}
    return dict(getattr(spec, "kwargs", None) or {})


def _finite_actions(actions: np.ndarray) -> np.ndarray:
    """The actions, unless one is not finite: then a clear error, since the env must never get one."""
    if not np.isfinite(actions).all():
        raise ValueError(
            "the policy's action is not finite: the actor's weights or outputs hold NaN or inf (no candidate or "
            "fallback action was finite); no action was sent to the env"
        )
    return actions


def _flat_dim(space: spaces.Space) -> int:
    assert space.shape is not None
    return math.prod(space.shape)


def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"env: VSMBRL needs a continuous gymnasium.spaces.Box action space, got {action_space}")
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(
            "env: the on-board model needs a flat gymnasium.spaces.Box observation space of shape (S,); "
            f"got {observation_space} (Dict and image observations are not supported: flatten them with a wrapper)"
        )


def _check_env_id(env_id: str) -> None:
    """An ``env_id`` given by hand names an env Gymnasium knows, or one with a registered termination function or
    simulator decoder: a typo would otherwise leave the on-board model without its termination function, with a
    warning only.

    :raises ValueError: naming the argument, with the closest known id
    """
    known = set(gym.registry) | set(TERMINATION_FNS) | set(registered_env_ids())
    if env_id in known:  # (the sparse ids are registered with Gymnasium on import)
        return
    hint = did_you_mean([env_id], known)
    raise ValueError(f"env_id={env_id!r} is not a registered env id{hint}; leave it None to take the env's own id")


#: VSMBRL's own constructor arguments that :func:`check_settings` checks (with SAC's ``gamma``, ``batch_size``,
#: ``use_sde``); the constructor passes its arguments, ``_setup_model`` the attributes of the same names.
SETTINGS = (
    "n_trajectories",
    "horizon",
    "gamma",
    "batch_size",
    "scoring",
    "dynamics",
    "q_reduction",
    "model_learning_starts",
    "model_train_freq",
    "imagined_buffer_size",
    "imagined_updates_per_step",
    "imagined_batch_size",
    "imagined_warmup",
    "imagined_updates_until",
    "planning",
    "use_sde",
    "termination_fn",
    "common_noise",
    "consensus_draws",
    "critic_margin",
    "train_critic_margin",
    "eval_n_trajectories",
    "eval_horizon",
    "eval_proposal_scale",
    "imagined_horizon",
    "imagined_error_bound",
    "dynamics_kwargs",
    "env_id",
)

#: The settings only the planner and its on-board model read, which ``planning=False`` ignores (a warning names each
#: one changed from its default).
PLANNER_SETTINGS = tuple(name for name in SETTINGS if name not in ("gamma", "batch_size", "planning", "use_sde"))


def check_settings(**settings: Any) -> None:
    """Check VSMBRL's own settings (the names of :data:`SETTINGS`); run by the constructor and again by
    ``_setup_model`` (so ``load`` with overrides checks them too).

    :raises ValueError: naming the argument
    """
    for name, low in (
        ("n_trajectories", 1),
        ("horizon", 0),
        ("model_learning_starts", 0),
        ("model_train_freq", 1),
        ("imagined_buffer_size", 1),
        ("imagined_warmup", 0),
        ("consensus_draws", 0),
    ):
        value = settings[name]
        if not is_int(value) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    # None means SAC's batch_size, checked the same way since the imagined updates use it then.
    batch = settings["batch_size"] if settings["imagined_batch_size"] is None else settings["imagined_batch_size"]
    if not is_int(batch) or batch < 1:
        raise ValueError(f"imagined_batch_size must be an integer >= 1, got {batch!r}")
    for name, low in (
        ("imagined_updates_per_step", 0),
        ("imagined_updates_until", 0),
        ("eval_n_trajectories", 1),
        ("eval_horizon", 0),
        ("imagined_horizon", settings["horizon"]),
    ):  # None: a default
        value = settings[name]
        if value is not None and (not is_int(value) or value < low):
            bound = f"{low} (horizon)" if name == "imagined_horizon" else f"{low}"
            raise ValueError(f"{name} must be None or an integer >= {bound}, got {value!r}")
    if batch > settings["imagined_buffer_size"]:
        raise ValueError(
            f"imagined_batch_size={batch} is larger than imagined_buffer_size="
            f"{settings['imagined_buffer_size']}: D1 could never fill a minibatch and no imagined update would run"
        )
    gamma = settings["gamma"]
    if not is_real(gamma) or not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be a number in [0, 1), got {gamma!r}")
    get_scorer(settings["scoring"])
    if settings["dynamics"] not in DYNAMICS:
        raise ValueError(f"dynamics={settings['dynamics']!r} is unknown: use one of {list(DYNAMICS)}")
    if settings["q_reduction"] not in ("min", "mean"):
        raise ValueError(f"q_reduction={settings['q_reduction']!r} is unknown: use 'min' or 'mean'")
    for name in ("critic_margin", "train_critic_margin"):
        margin = settings[name]
        if not is_real(margin) or not 0.0 <= margin < np.inf:
            raise ValueError(f"{name} must be a finite number >= 0, got {margin!r}")
    for name in ("planning", "common_noise"):
        if not isinstance(settings[name], (bool, np.bool_)):
            raise ValueError(f"{name} must be True or False, got {settings[name]!r}")
    if settings["dynamics_kwargs"] is not None and not isinstance(settings["dynamics_kwargs"], dict):
        raise ValueError(f"dynamics_kwargs must be a dict or None, got {settings['dynamics_kwargs']!r}")
    if settings["env_id"] is not None and not isinstance(settings["env_id"], str):
        raise ValueError(f"env_id must be a registered env id (a str) or None, got {settings['env_id']!r}")
    if settings["planning"] and settings["use_sde"]:
        raise ValueError("use_sde=True is not supported with planning=True: the planner draws its own Gaussian noise")
    scale = settings["eval_proposal_scale"]
    if scale is not None and (not is_real(scale) or not 0.0 <= scale < np.inf):
        raise ValueError(f"eval_proposal_scale must be None or a finite number >= 0, got {scale!r}")
    bound = settings["imagined_error_bound"]
    if bound is not None:
        if not is_real(bound) or not 0.0 < bound < np.inf:
            raise ValueError(f"imagined_error_bound must be None or a finite number > 0, got {bound!r}")
        if settings["imagined_horizon"] is None or settings["imagined_horizon"] <= settings["horizon"]:
            raise ValueError(
                f"imagined_error_bound={bound!r} needs imagined_horizon > horizon={settings['horizon']}, got "
                f"imagined_horizon={settings['imagined_horizon']!r}: it sets the training rollouts' length between the two"
            )
        if settings["dynamics"] != "ensemble":
            raise ValueError(
                f"imagined_error_bound={bound!r} is for a learned model (dynamics='ensemble'), got "
                f"dynamics={settings['dynamics']!r}: the exact simulator has no error to measure (set imagined_horizon alone)"
            )
    termination_fn = settings["termination_fn"]
    if termination_fn is not None and not callable(termination_fn):
        raise ValueError(f"termination_fn must be a callable (obs, actions, next_obs) -> bool tensor, got {termination_fn!r}")


class VSMBRL(SAC):
    """Value Summation MBRL on top of SAC.

    ``predict`` shoots ``n_trajectories`` trajectories of ``horizon`` steps from the current observation through the
    on-board model, each action drawn from the SAC policy at the imagined state, scores them with ``scoring``
    (paper eq. 6 by default) and returns the first action of the best one. Every imagined transition of a training
    rollout goes into a second buffer D1, which feeds ``imagined_updates_per_step`` extra critic updates per SAC
    update, so the actor is updated 1/(N+1) as often as the critic (paper §III-B).

    All SAC arguments keep SAC's meaning and defaults; the new ones are:

    :param n_trajectories: N, candidates per real step
    :param horizon: H, model steps per candidate; each rollout has H + 1 (state, action) pairs
    :param scoring: "value_sum" (paper eq. 6), "reward_sum", "reward_value", or a callable
        ``(rewards, q_values, alive, gamma) -> scores`` on (..., H+1) tensors (see :mod:`sb3_vsmbrl.scoring`)
    :param dynamics: on-board model, "ensemble" (learned probabilistic ensemble) or "simulator" (exact MuJoCo copy)
    :param planning: False turns VSMBRL into plain SAC (no model, no planning, no imagined updates) for ablations
    :param q_reduction: how the twin critics make Q for scoring, "min" (SAC's target convention) or "mean"
    :param model_learning_starts: env steps of real data before the learned model is first trained; until then
        ``predict`` acts with the SAC policy. The exact simulator plans from ``learning_starts`` on, yet its imagined
        critic updates also wait for this step (its fit is a no-op) and ramp up over ``imagined_warmup`` from it
    :param model_train_freq: train the learned model every this many env steps
    :param imagined_buffer_size: capacity of D1; the default keeps about two model refit periods of imagined data
        (N(H+1) = 20 transitions per step, a refit every 250 steps), so the critic trains on the recent models only
    :param imagined_updates_per_step: critic updates from D1 per SAC gradient step; None means N (the paper)
    :param imagined_batch_size: minibatch size of those updates; None means ``batch_size``
    :param imagined_warmup: env steps after the model's first fit over which the imagined updates per SAC update
        ramp up linearly from 0 to ``imagined_updates_per_step``, so the first, poor models teach the critic
        little; 0 starts them all at once (the paper). Defaults measured in docs/benchmarks.md
    :param imagined_updates_until: env steps after which the imagined updates stop (the planner goes on planning
        and D1 on filling); None (the default, the paper) makes them to the end. Opt-in: the imagined updates'
        gain can come early in training and their cost late (docs/benchmarks.md, table P)
    :param common_noise: common random numbers: the N candidates of an env share the policy noise of a_1..a_H and
        the model's draws, so they differ by their first action (see :func:`sb3_vsmbrl.planning.shoot`); False
        draws independent noise for every candidate and step
    :param consensus_draws: 0 (the paper) takes the best-scoring candidate in deterministic plans too; R >= 1 rolls
        every candidate of a deterministic plan out under R draws of the learned model (which elite, which
        aleatoric sample; with ``common_noise`` the policy's mean continues every candidate after a_0, otherwise
        its noise is drawn anew too), scores it by their mean, and overrides the policy's mean action only with a
        candidate that beats it under every draw (see ``consensus`` in :func:`sb3_vsmbrl.planning.shoot`). Training
        plans are unchanged, so ``VSMBRL.load(path, consensus_draws=R)`` switches it on a trained model. For
        learned models: the exact simulator has no draws, so its R rollouts are the same one at R times the cost.
        Opt-in; measured in docs/benchmarks.md
    :param critic_margin: kappa, for value_sum scoring (the unit sums Q-ranges as eq. 6 sums Q-values, which a
        reward scorer's gaps are not measured in); 0 (the paper) takes the best-scoring candidate in deterministic
        plans; kappa > 0
        overrides the policy's mean action only with a candidate whose score beats the mean candidate's by more than
        kappa times their twin critics' disagreement (max - min over the critics, summed over each rollout as eq. 6
        sums its Q-values, the mean of the two candidates'; see ``margin`` in :func:`sb3_vsmbrl.planning.shoot`),
        so the planner overrides its policy only by more than the critics are unsure of. One more critic pass per
        plan; training plans are unchanged, so ``VSMBRL.load(path, critic_margin=1.0)`` switches it on a trained
        model, and it combines with ``consensus_draws``. Needs ``n_critics >= 2`` to have a disagreement (with one
        critic every candidate's U is 0 and the margin is 0). Opt-in; measured in docs/benchmarks.md
    :param train_critic_margin: kappa for the training plans, which choose the actions that collect the data: 0
        (the paper) takes the best-scoring candidate; kappa > 0 takes another candidate than the policy's own first
        sample (candidate 0, the action SAC alone would take) only if it wins by more than kappa times the twin
        critics' disagreement, as ``critic_margin`` does for the mean action. Changes what the agent learns from;
        one more critic pass per training plan. Opt-in; measured in docs/benchmarks.md
    :param eval_n_trajectories: candidates of a deterministic plan (evaluation, deployment); None uses
        ``n_trajectories`` (the paper). Training plans and the imagined updates keep ``n_trajectories``, so
        ``VSMBRL.load(path, eval_n_trajectories=16)`` changes how a trained agent acts and nothing of how it learns.
        Opt-in; measured in docs/benchmarks.md
    :param imagined_horizon: model steps of a training rollout, whose transitions fill D1; None uses ``horizon``
        (the paper). Larger, each training plan rolls its candidates out this far but scores and chooses them on
        their first ``horizon`` + 1 pairs as before, so the action taken is still an H-step plan's while D1 gets
        N (``imagined_horizon`` + 1) transitions per env step, reaching further from the real states, for the
        model steps and critic pass of the longer rollout. Deterministic plans (evaluation, deployment) are
        unchanged. Opt-in; it separates longer imagined data from longer plans (``horizon=8`` changes both)
    :param imagined_error_bound: epsilon > 0, with ``imagined_horizon`` > ``horizon`` and the learned ensemble: the
        training rollouts go only as far beyond ``horizon`` (up to ``imagined_horizon``) as the model's measured
        open-loop error stays within epsilon. Before each refit, the model is stepped from the real states of the
        transitions collected since the last one, with the actions actually taken, and compared with the real
        states: the median RMS error over the observation's dims, each in units of its std in the replay buffer
        (:mod:`sb3_vsmbrl.dynamics.error`). The rollouts then take the largest h whose errors after
        ``horizon`` + 1..h steps are all within epsilon, until the next refit; ``horizon`` until the first
        measurement. None (the default) keeps ``imagined_horizon`` fixed. Opt-in; measured in docs/benchmarks.md
    :param eval_horizon: model steps of a deterministic plan (evaluation, deployment); None uses ``horizon`` (the
        paper). Training plans, D1 and the imagined updates keep ``horizon``, so ``VSMBRL.load(path, eval_horizon=8)``
        sets how far a trained agent looks ahead when it acts (H = 8 takes 1.6x the latency of H = 4 at N = 4 in
        docs/benchmarks.md's latency grid) and changes nothing of how it learns. Once set, it takes precedence over
        ``horizon`` for deterministic plans (``load(path, horizon=8)`` then changes only the training plans).
        Opt-in; measured in docs/benchmarks.md
    :param eval_proposal_scale: c >= 0, the width of a deterministic plan's first-action proposals (evaluation,
        deployment): a_0 = tanh(mu + c sigma eps), with the policy's mean mu and std sigma at the observation; None
        (the paper) samples a_0 from the policy itself (c = 1). Below 1 the candidates stay nearer the policy's mean
        action, candidate 0; 0 makes the plan the actor's mean action. Training plans keep the policy's own width,
        so ``VSMBRL.load(path, eval_proposal_scale=0.25)`` changes how a trained agent acts and nothing of how it
        learns. Opt-in; measured in docs/benchmarks.md
    :param termination_fn: ``(obs, actions, next_obs) -> bool tensor`` for learned-model rollouts; None looks the
        env id up in :mod:`sb3_vsmbrl.envs.termination`
    :param env_id: registered id of the env, used to pick the termination function and the simulator; inferred
        from ``env`` when it is a string or a registered env
    :param dynamics_kwargs: keyword arguments of the on-board model (for the ensemble:
        :class:`sb3_vsmbrl.dynamics.ensemble.EnsembleDynamics`, completed with its defaults when the model is built,
        so that the zip records every setting and a later change of a default does not change a saved agent)
    """

    # Flat Box observations only (_check_spaces), so SAC's CnnPolicy and MultiInputPolicy have nothing to plan on.
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": MlpPolicy}

    def __init__(
        self,
        policy: str | type[MlpPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 100,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: Any = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        n_trajectories: int = 4,
        horizon: int = 4,
        scoring: str | Scorer = "value_sum",
        dynamics: str = "ensemble",
        planning: bool = True,
        q_reduction: str = "min",
        model_learning_starts: int = 1000,
        model_train_freq: int = 250,
        imagined_buffer_size: int = 10_000,
        imagined_updates_per_step: int | None = None,
        imagined_batch_size: int | None = None,
        imagined_warmup: int = 2_000,
        imagined_updates_until: int | None = None,
        common_noise: bool = True,
        consensus_draws: int = 0,
        critic_margin: float = 0.0,
        train_critic_margin: float = 0.0,
        eval_n_trajectories: int | None = None,
        eval_horizon: int | None = None,
        eval_proposal_scale: float | None = None,
        imagined_horizon: int | None = None,
        imagined_error_bound: float | None = None,
        termination_fn: TerminationFn | None = None,
        env_id: str | None = None,
        dynamics_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        # Every check runs before SAC builds anything, so bad input costs nothing.
        arguments = locals()
        check_settings(**{name: arguments[name] for name in SETTINGS})
        if env_id is not None:
            _check_env_id(env_id)
        if not planning:
            defaults = inspect.signature(VSMBRL.__init__).parameters
            ignored = [f"{name}={arguments[name]!r}" for name in PLANNER_SETTINGS if arguments[name] != defaults[name].default]
            if ignored:
                warnings.warn(f"planning=False: {', '.join(ignored)} ignored (no model, no planner)", stacklevel=2)
        if isinstance(env, str):
            env_id = env_id or env
            env = maybe_make_env(env, verbose)
        if env is not None:
            _check_spaces(env.observation_space, env.action_space)
            env_id = env_id or _env_id_of(env)

        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            n_steps=n_steps,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            use_sde=use_sde,
            sde_sample_freq=sde_sample_freq,
            use_sde_at_warmup=use_sde_at_warmup,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        self.n_trajectories = int(n_trajectories)
        self.horizon = int(horizon)
        self.scoring = scoring
        self.dynamics = dynamics
        self.planning = bool(planning)
        self.q_reduction = q_reduction
        self.model_learning_starts = model_learning_starts
        self.model_train_freq = model_train_freq
        self.imagined_buffer_size = imagined_buffer_size
        self.imagined_updates_per_step = imagined_updates_per_step
        self.imagined_batch_size = imagined_batch_size
        self.imagined_warmup = imagined_warmup
        self.imagined_updates_until = imagined_updates_until
        self.common_noise = bool(common_noise)
        self.consensus_draws = consensus_draws
        self.critic_margin = critic_margin
        self.train_critic_margin = train_critic_margin
        self.eval_n_trajectories = eval_n_trajectories
        self.eval_horizon = eval_horizon
        self.eval_proposal_scale = eval_proposal_scale
        self.imagined_horizon = imagined_horizon
        self.imagined_error_bound = imagined_error_bound
        self.termination_fn = termination_fn
        self.env_id = env_id
        self.dynamics_kwargs = dynamics_kwargs or {}
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
        # Again here: ``load(path, **overrides)`` sets attributes without going through the constructor.
        check_settings(**{name: getattr(self, name) for name in SETTINGS})
        # Python ints, also from a load override, so that the zip's JSON holds numbers (not pickled numpy scalars).
        for name in ("eval_n_trajectories", "eval_horizon", "imagined_horizon"):
            if getattr(self, name) is not None:
                setattr(self, name, int(getattr(self, name)))
        super()._setup_model()
        if self.planning:
            self._fuse_adam()
        self.scorer = get_scorer(self.scoring)
        self.dynamics_model: OnboardModel | None = self._make_dynamics() if self.planning else None
        obs_dim, action_dim = _flat_dim(self.observation_space), _flat_dim(self.action_space)
        self.imagined_buffer = ImaginedReplayBuffer(self.imagined_buffer_size, obs_dim, action_dim, self.device)
        # Training rollouts draw from one seeded stream; deterministic predictions restart a fixed one each call,
        # so predict(obs, deterministic=True) is a function of the observation and the weights alone.
        self._plan_seed = 0 if self.seed is None else int(self.seed)
        self._train_generator = th.Generator(device=self.device)
        self._train_generator.manual_seed(self._plan_seed if self.seed is not None else int(th.randint(2**62, ()).item()))
        # What the schedule and the counters need survives save -> load (``load`` sets these before calling here).
        rng_state = self.__dict__.pop("_train_rng_state", None)
        if rng_state is not None:
            self._train_generator.set_state(rng_state)
        self._collecting = False
        self._last_model_fit: int = getattr(self, "_last_model_fit", -(10**18))
        self._first_model_fit: int | None = getattr(self, "_first_model_fit", None)
        #: the training rollouts' horizon that ``imagined_error_bound`` chose at the last refit (None: not yet)
        self._error_horizon: int | None = getattr(self, "_error_horizon", None)
        #: the VecNormalize observation (mean, std), each (S,) float32, of the env the agent last planned or saved
        #: with (None: raw observations); saved, so an agent loaded without an env plans as it did in training
        self._obs_normalization: tuple[np.ndarray, np.ndarray] | None = getattr(self, "_obs_normalization", None)
        #: (K,) the learned model's open-loop error after 1..K steps, measured before the last refit (None: not yet)
        self._open_loop_error: np.ndarray | None = None
        # Its own stream, so measuring draws nothing from the streams training uses.
        self._error_generator = th.Generator(device=self.device)
        self._error_generator.manual_seed(self._plan_seed + 1)
        self._announced_ready: bool | None = None
        self._warned_fallback = False
        self._planned_since_dump = False
        # (a zip saved before a counter existed gets it at 0); off the CPU a plan's counts stay on the device until read
        self._plan_counts = PlanCounts(self.__dict__.pop("plan_stats", {}), lazy=not host_reads_free(self.device))
        self._fast_nets = PlannerNets()
        self._planner_policy = PlannerPolicy(self.policy, self._planned_actions)
        # The critic losses over the last 1000 SAC updates, on real (D2) and imagined (D1) minibatches
        self._losses = {"critic_loss": LossWindow(1000), "imagined_critic_loss": LossWindow(1000)}

    def _fuse_adam(self) -> None:
        """Rebuild the actor's and critic's Adam with its fused kernel, when the user chose no optimizer settings.

        Same update rule, one kernel per step instead of a Python loop over the parameter tensors; VSMBRL makes
        N + 1 critic updates per env step, so the optimizer step counts (measured in docs/benchmarks.md).
        ``planning=False`` keeps SB3's optimizer exactly, so it stays bit-for-bit SAC.
        """
        policy = self.policy
        if policy.optimizer_class is not th.optim.Adam or policy.optimizer_kwargs or not fused_adam_supported(self.device):
            return
        for net in (self.actor, self.critic):
            params = [p for group in net.optimizer.param_groups for p in group["params"]]
            net.optimizer = th.optim.Adam(params, lr=net.optimizer.param_groups[0]["lr"], fused=True)

    def _make_dynamics(self) -> OnboardModel:
        if self.dynamics == "simulator":
            from sb3_vsmbrl.dynamics.simulator import SimulatorModel

            # The exact simulator reads what it needs of the env itself (its id, wrappers, reward convention).
            return SimulatorModel.for_env(self.env, self.env_id, self.action_space, self.device, self.dynamics_kwargs)  # type: ignore[arg-type]
        obs_dim, action_dim = _flat_dim(self.observation_space), _flat_dim(self.action_space)
        fixed = ("obs_dim", "action_dim", "termination_fn", "device")
        check_kwargs(EnsembleDynamics, self.dynamics_kwargs, fixed=fixed)
        # Every setting of the ensemble, its defaults included, goes into the zip: a later release that changes a
        # default does not change how a saved agent plans once loaded. (A zip saved before this holds only the keys
        # its user set, and takes today's defaults for the others.)
        self.dynamics_kwargs = resolved_kwargs(EnsembleDynamics, self.dynamics_kwargs, fixed)
        termination = self.termination_fn
        if termination is None:
            termination = get_termination_fn(self.env_id)
            changed = nondefault_kwargs(self.env_id, _spec_kwargs_of(self.env))
            if changed:
                warnings.warn(
                    f"env: built with {changed}, but the built-in termination function of {self.env_id!r} assumes the "
                    "defaults of these arguments: imagined rollouts may end at the wrong states. Pass termination_fn= "
                    "for this env",
                    stacklevel=3,
                )
            try:  # a built-in function that cannot read this observation layout says so now, not at the first plan
                termination(th.zeros(1, obs_dim), th.zeros(1, action_dim), th.zeros(1, obs_dim))
            except ValueError as error:
                raise ValueError(f"env: {error}") from None
        return EnsembleDynamics(obs_dim, action_dim, termination, self.device, **self.dynamics_kwargs)

    # ------------------------------------------------------------------ acting
    def _nets(self) -> tuple[Any, Any]:
        """The planner's forward passes (:class:`sb3_vsmbrl.vsmbrl.nets.PlannerNets`): plain-tensor ones for SB3's MLP
        actor and critics, the modules otherwise.

        :return: ``actor_fn`` (M, S) -> mean, log_std (M, A) and ``critics_fn`` (M, S), (M, A) -> (C, M)
        """
        return self._fast_nets.get(self.actor, self.critic)

    def _planner_fns(self) -> tuple[PolicyFn, ValueFn, ValueFn]:
        """The planner's policy and value functions, resolved once per :meth:`plan` call (not per horizon step).

        ``policy_fn``: (M, S), (M, A) standard normal noise -> sampled and mean squashed-Gaussian actions (M, A)
        (noise None: the mean twice);
        ``value_fn``: (M, S), (M, A) -> (M,) the twin critics reduced by ``q_reduction``;
        ``spread_fn``: (M, S), (M, A) -> (M,) their range, max - min (``critic_margin``'s unit).
        """
        actor_fn, critics_fn = self._fast_nets.bound(self.actor, self.critic)
        use_min = self.q_reduction == "min"

        def policy_fn(obs: th.Tensor, noise: th.Tensor | None) -> tuple[th.Tensor, th.Tensor]:
            mean, log_std = actor_fn(obs)
            mean_action = th.tanh(mean)
            if noise is None:  # only the mean is read
                return mean_action, mean_action
            return th.tanh(mean + log_std.exp() * noise), mean_action

        def value_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            q = critics_fn(obs, actions)  # (n_critics, M)
            return q.min(dim=0).values if use_min else q.mean(dim=0)

        def spread_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            q = critics_fn(obs, actions)  # (n_critics, M)
            return q.max(dim=0).values - q.min(dim=0).values

        return policy_fn, value_fn, spread_fn

    def plan(self, obs: th.Tensor, deterministic: bool = False) -> Plan:
        """Run the planner on (B, S) observations already on ``self.device``; see :func:`sb3_vsmbrl.planning.shoot`.

        Outside a training rollout, a value_sum plan steps the model H times, not H + 1: eq. 6 reads s_0..s_H, and
        only D1 and the reward scorers need r_H and s_{H+1}, so the rollout's last transition is then a placeholder
        (``shoot``'s ``last_step``).
        """
        assert self.dynamics_model is not None
        if deterministic:
            generator = th.Generator(device=self.device)
            generator.manual_seed(self._plan_seed)
        else:
            generator = self._train_generator
        policy_fn, value_fn, spread_fn = self._planner_fns()
        self._sync_normalization()
        n_candidates, horizon, score_steps = self.n_trajectories, self.horizon, None
        if deterministic and self.eval_n_trajectories is not None:
            n_candidates = self.eval_n_trajectories
        if deterministic and self.eval_horizon is not None:
            horizon = self.eval_horizon
        proposal_scale = 1.0
        if deterministic and self.eval_proposal_scale is not None:
            proposal_scale = float(self.eval_proposal_scale)
        if self._collecting and not deterministic and self.rollout_horizon > self.horizon:
            horizon, score_steps = self.rollout_horizon, self.horizon  # D1 gets the longer rollout
        return shoot(
            obs,
            self.dynamics_model,
            policy_fn,
            value_fn,
            self.scorer,
            n_candidates,
            horizon,
            self.gamma,
            generator=generator,
            include_mean=deterministic,
            action_dim=_flat_dim(self.action_space),
            common_noise=self.common_noise,
            # A deterministic action is a function of its own observation, not of the rest of the batch.
            batch_invariant=deterministic,
            draws=int(self.consensus_draws) if deterministic and self.consensus_draws > 0 else 1,
            consensus=deterministic and self.consensus_draws > 0,
            margin=float(self.critic_margin if deterministic else self.train_critic_margin),
            spread_fn=spread_fn,
            last_step=self._collecting or reads_rewards(self.scorer),
            score_steps=score_steps,
            proposal_scale=proposal_scale,
        )

    @property
    def rollout_horizon(self) -> int:
        """Model steps of a training rollout's plan: ``imagined_horizon``, or ``horizon`` when that is None; with
        ``imagined_error_bound``, the horizon between the two that the last measurement allowed."""
        if self.imagined_horizon is None:
            return self.horizon
        if self.imagined_error_bound is None:
            return self.imagined_horizon
        if self._error_horizon is None:
            return self.horizon
        return max(self.horizon, min(self._error_horizon, self.imagined_horizon))

    def _normalization_stats(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The VecNormalize observation ``(mean, std)`` the agent's observations are in, or None for raw ones.

        The attached env decides: its VecNormalize's current statistics, or None without one (or with ``norm_obs``
        off). Without an env (an agent loaded for ``predict``, as ``rl_zoo3.enjoy`` loads it), the statistics of the
        env it last planned or was saved with, which the zip keeps.
        """
        vec_normalize = self._vec_normalize_env
        if vec_normalize is not None and vec_normalize.norm_obs:
            rms = vec_normalize.obs_rms
            assert not isinstance(rms, dict)  # flat Box observations only, checked at construction
            mean = np.asarray(rms.mean, dtype=np.float32)
            std = np.sqrt(rms.var + vec_normalize.epsilon).astype(np.float32)
            self._obs_normalization = (mean, std)
        elif self.env is not None:
            self._obs_normalization = None
        return self._obs_normalization

    def _sync_normalization(self) -> None:
        """Hand the on-board model the VecNormalize statistics (:meth:`_normalization_stats`), so a learned model's
        termination functions read raw observations."""
        model, stats = self.dynamics_model, self._normalization_stats()
        assert model is not None
        if stats is None:
            model.set_obs_normalization(None)
            return
        mean, std = (th.as_tensor(x, device=self.device) for x in stats)
        model.set_obs_normalization((mean, std))

    def _announce(self, ready: bool) -> None:
        if self._announced_ready is ready:
            return
        self._announced_ready = ready
        if self.verbose >= 1:
            if ready:
                acting = "" if self.eval_horizon is None else f" (deterministic plans H={self.eval_horizon})"
                if self.rollout_horizon > self.horizon:
                    acting += f" (training rollouts of {self.rollout_horizon} steps for D1)"
                print(f"VSMBRL: on-board model ready, planning with N={self.n_trajectories}, H={self.horizon}{acting}")
            else:
                print(
                    f"VSMBRL: on-board model not ready (model_learning_starts={self.model_learning_starts}): "
                    "acting with the SAC policy"
                )

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Plan an action for each observation; falls back to SAC's policy while the model is not ready.

        :raises ValueError: when an observation is not finite, or the policy's own action is not (non-finite
            network weights): no non-finite action ever reaches the env
        """
        if isinstance(observation, np.ndarray):
            if observation.size == 0:
                raise ValueError(f"observation: empty (shape {observation.shape}): give one observation or a batch of them")
            if not np.isfinite(observation).all():
                raise ValueError(f"observation: not finite ({np.count_nonzero(~np.isfinite(observation))} non-finite entries)")
        deterministic = bool(deterministic)  # as SB3's own predict reads it (None is False)
        model = self.dynamics_model
        if model is None or not model.ready():
            if self._collecting and model is not None:
                self._announce(False)
                self.logger.record("planner/active", 0.0)
            actions, state = self.policy.predict(observation, state, episode_start, deterministic)
        else:
            # SB3's own predict converts observations and actions, with the planner in place of the actor.
            if self._planner_policy.policy is not self.policy:
                self._planner_policy = PlannerPolicy(self.policy, self._planned_actions)
            actions, state = self._planner_policy.predict(observation, state, episode_start, deterministic)
        return _finite_actions(actions), state

    @property
    def plan_stats(self) -> dict[str, int]:
        """The planner's counters since the agent was made (saved with it): ``calls`` (plans made), the
        ``invalid_candidates`` and ``fallbacks`` (envs where every candidate was invalid and the policy's own action
        was used) among them, and of the ``deterministic_plans`` (one per env) those where the planner did not take
        the policy's mean action (``mean_overridden``). Off the CPU, reading them reads the device once."""
        self._warn_fallbacks(self._plan_counts.fold(), stacklevel=3)
        return self._plan_counts.counts

    def _warn_fallbacks(self, fallbacks: int, stacklevel: int) -> None:
        if fallbacks and not self._warned_fallback:
            self._warned_fallback = True
            warnings.warn(
                "VSMBRL: every candidate of a plan scored -inf or NaN (non-finite model outputs, Q-values or scores), "
                "so the policy's own action was used; this is counted in planner/fallbacks and warned only once",
                stacklevel=stacklevel,
            )

    def _log_plan_counts(self) -> None:
        # Off the CPU the counters reach the logger here, once per log dump: they are cumulative, so one record per dump
        # says what one per plan did, with no read of the device per plan. (Dumps by callbacks, EvalCallback's, lack
        # them there.)
        if self._planned_since_dump:
            log_counts(self.logger, self.plan_stats)
            self._planned_since_dump = False

    def dump_logs(self) -> None:
        """SB3's log dump, the planner's counters recorded first."""
        self._log_plan_counts()
        super().dump_logs()

    def _dump_logs(self) -> None:
        """The same for SB3 < 2.6, where the dump had this name."""
        self._log_plan_counts()
        super()._dump_logs()

    def _planned_actions(self, obs: th.Tensor, deterministic: bool) -> th.Tensor:
        """(B, S) observations on ``self.device`` -> (B, A) planned actions in [-1, 1]; a training rollout's plan
        also feeds D1 and the logger."""
        start = time.perf_counter()
        with th.inference_mode():
            plan = self.plan(obs, deterministic)
            if self._collecting:
                self._store_imagined(plan)
        elapsed = time.perf_counter() - start
        self._warn_fallbacks(self._plan_counts.add(plan, deterministic), stacklevel=6)
        if self._collecting:
            self._announce(True)
            assert self.dynamics_model is not None
            log_plan(self.logger, plan, elapsed, self.gamma, self.dynamics_model.diagnostics())
            if self._plan_counts.lazy:
                self._planned_since_dump = True  # recorded at the next log dump, read from the device then
            else:
                log_counts(self.logger, self._plan_counts.counts)  # read already: every dump has them (EvalCallback's too)
        return plan.actions

    def _store_imagined(self, plan: Plan) -> None:
        """Every live, finite imagined transition of the plan goes to D1."""
        r = plan.rollout
        if not r.last_step:
            raise ValueError("plan: its rollout's last transition is a placeholder (shoot(..., last_step=False)), not for D1")
        ok = r.ok.reshape(-1)  # ((H+1) * B * N,)
        kept = ok.nonzero().squeeze(1)  # (K,) one read of the device: how many rows D1 gets
        flat = [
            x.reshape(ok.shape[0], -1).index_select(0, kept) for x in (r.obs, r.actions, r.next_obs, r.rewards, r.terminated)
        ]
        self.imagined_buffer.add(flat[0], flat[1], flat[2], flat[3].squeeze(1), flat[4].squeeze(1))

    # ------------------------------------------------------------------ learning
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        # Only the action that drives a training rollout marks the plan for D1; evaluation calls do not.
        self._collecting = True
        model = self.dynamics_model
        if model is not None and self.env is not None and self._last_obs is not None and self.num_timesteps >= learning_starts:
            # SAC's _sample_action plans for _last_obs: a model that reads the training envs' own state (the exact
            # simulator's MjData) starts the rollout from it. The two match: after an episode end _last_obs is the
            # reset observation and the VecEnv has already reset the env.
            model.plan_next_from_env(self.env, self._last_obs)
        try:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        finally:
            self._collecting = False

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        """SB3's ``set_env``, once the on-board model has accepted the env (the exact simulator refuses envs it does
        not copy, VecNormalize included)."""
        env = self._wrap_env(env, self.verbose)
        if self.dynamics_model is not None:
            self.dynamics_model.check_env(env)
        super().set_env(env, force_reset)

    def _on_step(self) -> None:
        super()._on_step()
        if (
            self.dynamics_model is not None
            and self.num_timesteps >= self.model_learning_starts
            # (a learn() call that resets num_timesteps starts the schedule over)
            and not 0 <= self.num_timesteps - self._last_model_fit < self.model_train_freq
        ):
            if self.dynamics == "ensemble" and self.dynamics_model.ready():
                self._measure_open_loop_error()
            self.dynamics_model.fit(self.replay_buffer, self.logger, self._vec_normalize_env)
            self._last_model_fit = self.num_timesteps
            if self._first_model_fit is None:
                self._first_model_fit = self.num_timesteps

    def _measure_open_loop_error(self) -> None:
        """The learned model's open-loop error on the real transitions collected since its last refit, which it has
        not been fitted on (:mod:`sb3_vsmbrl.dynamics.error`), after 1..K steps, K the longest training rollout
        allowed; with ``imagined_error_bound``, the training rollouts' horizon until the next refit."""
        assert self.dynamics_model is not None
        longest = max(self.horizon, self.imagined_horizon or 0, 1)
        segments = recent_segments(
            self.replay_buffer, (self.num_timesteps - self._last_model_fit) // self.n_envs, longest, self._vec_normalize_env
        )
        if segments is None:
            return
        errors = open_loop_error(self.dynamics_model, segments, self._error_generator, self.device)  # (K,)
        self._open_loop_error = errors
        self.logger.record("dynamics/open_loop_error_h", float(errors[max(self.horizon, 1) - 1]))
        self.logger.record("dynamics/open_loop_error_max", float(errors[-1]))
        if self.imagined_error_bound is not None and self.imagined_horizon is not None:
            self._error_horizon = error_horizon(errors, float(self.imagined_error_bound), self.horizon, self.imagined_horizon)
            self.logger.record("train/rollout_horizon", self.rollout_horizon)

    def training_diagnostics(self) -> dict[str, float]:
        """What explains a run, for benchmarks and callbacks: the critic loss on real (D2) minibatches, its mean over
        the last 1000 SAC updates, and on imagined (D1) ones, over the imagined updates of the same 1000 SAC updates,
        absent before the first update of each kind; the on-board model's latest fit figures
        (``val_mse``: held-out error of the elites, in normalised units), the imagined updates per SAC update now,
        the training rollouts' horizon (``rollout_horizon``), the model's open-loop error after H steps and after the
        longest training rollout allowed (``open_loop_error_h``, ``open_loop_error_max``, once measured),
        and the planner's counters (``mean_overridden`` of ``deterministic_plans``: how often a deterministic plan
        did not take the policy's mean action)."""
        out = {key: mean for key, window in self._losses.items() if (mean := window.mean()) is not None}
        if self.dynamics_model is not None:
            out.update({f"model_{k}": float(v) for k, v in self.dynamics_model.diagnostics().items()})
            out["imagined_updates_per_step"] = float(self.n_imagined_updates(1))
            out["rollout_horizon"] = float(self.rollout_horizon)
            if self._open_loop_error is not None:
                out["open_loop_error_h"] = float(self._open_loop_error[max(self.horizon, 1) - 1])
                out["open_loop_error_max"] = float(self._open_loop_error[-1])
        out.update({k: float(v) for k, v in self.plan_stats.items()})
        return out

    def _store_transition(
        self,
        replay_buffer: Any,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """SAC's, after checking that nothing non-finite would enter the replay buffer (stricter than SB3)."""
        ends = zip(dones, infos, strict=True)
        terminal = [info["terminal_observation"] for done, info in ends if done and "terminal_observation" in info]
        for name, value in (("observation", new_obs), ("terminal observation", terminal), ("reward", reward)):
            if not np.isfinite(np.asarray(value, dtype=np.float64)).all():
                raise ValueError(
                    f"env: returned a non-finite {name} at step {self.num_timesteps}; nothing of this step was stored "
                    "(wrap the env in stable_baselines3.common.vec_env.VecCheckNan to find where it comes from)"
                )
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[arg-type]

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if "train/critic_loss" in self.logger.name_to_value:  # SB3's mean over this call's gradient steps
            self._losses["critic_loss"].add(float(self.logger.name_to_value["train/critic_loss"]), gradient_steps)
        if self.dynamics_model is None:
            return
        n_updates = self.n_imagined_updates(gradient_steps)
        loss = self._train_critic_imagined(n_updates, self.imagined_batch_size or batch_size)
        if loss is not None:
            self._losses["imagined_critic_loss"].add(loss, n_updates, span=gradient_steps)

    def n_imagined_updates(self, gradient_steps: int) -> int:
        """Imagined critic updates for ``gradient_steps`` SAC updates: N each (paper §III-B), or
        ``imagined_updates_per_step``, ramped up over ``imagined_warmup`` env steps after the model's first fit;
        none from ``imagined_updates_until`` env steps on."""
        if self._first_model_fit is None or (
            self.imagined_updates_until is not None and self.num_timesteps >= self.imagined_updates_until
        ):
            return 0  # before the first fit (the simulator's: at model_learning_starts), whatever the warm-up
        per_step = self.n_trajectories if self.imagined_updates_per_step is None else self.imagined_updates_per_step
        if self.imagined_warmup > 0:
            since = max(self.num_timesteps - self._first_model_fit, 0)
            share = min(since / self.imagined_warmup, 1.0)
            return round(per_step * gradient_steps * share)
        return per_step * gradient_steps

    def _critic_regression(self) -> CriticRegression | None:
        """The critic loss's gradient by hand for SB3's ReLU MLP critics (the same bits as autograd, without its
        bookkeeping), None where autograd must do it (other critics)."""
        try:
            return CriticRegression(self.critic)
        except TypeError:
            return None

    def _train_critic_imagined(self, n_updates: int, batch_size: int) -> float | None:
        """``n_updates`` critic-only SAC updates on D1 (paper §III-B); targets use the model's reward and termination.

        The actor, the target critic and the entropy coefficient do not change during these updates, so all
        ``n_updates`` minibatches are drawn and their targets computed in one batched forward pass; the critic
        then takes its ``n_updates`` sequential gradient steps. This is the same computation as drawing and
        targeting each minibatch just before its step, only with fewer, larger matmuls.

        :return: the updates' mean critic loss, None where none ran (no update asked for, or D1 short of a minibatch)
        """
        if n_updates == 0 or self.imagined_buffer.size() < batch_size:
            return None
        if self.log_ent_coef is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
        else:
            ent_coef = self.ent_coef_tensor
        data = self.imagined_buffer.sample(n_updates * batch_size)  # (n_updates * b, ...)
        with th.no_grad():
            next_actions, next_log_prob = self.actor.action_log_prob(data.next_observations)
            next_q = th.cat(self.critic_target(data.next_observations, next_actions), dim=1)
            next_q = next_q.min(dim=1, keepdim=True).values - ent_coef * next_log_prob.reshape(-1, 1)
            targets = data.rewards + (1 - data.dones) * self.gamma * next_q  # (n_updates * b, 1)
        regression = self._critic_regression()
        losses = th.zeros(n_updates, device=self.device)  # read once, after the last update
        for i in range(n_updates):
            batch = slice(i * batch_size, (i + 1) * batch_size)
            if regression is not None:
                loss = regression(data.observations[batch], data.actions[batch], targets[batch])
            else:
                current = self.critic(data.observations[batch], data.actions[batch])
                loss = 0.5 * th.stack([F.mse_loss(q, targets[batch]) for q in current]).sum()
                self.critic.optimizer.zero_grad()
                loss.backward()
            self.critic.optimizer.step()
            losses[i] = loss.detach()
        mean_loss = float(losses.mean())
        self.logger.record("train/imagined_critic_loss", mean_loss)
        self.logger.record("train/n_imagined_updates", n_updates, exclude="tensorboard")
        return mean_loss

    def learn(
        self: SelfVSMBRL,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 4,
        tb_log_name: str = "VSMBRL",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfVSMBRL:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    # ------------------------------------------------------------------ saving
    def _excluded_save_params(self) -> list[str]:
        # D1 is cheap to refill; the on-board model's weights go through the state dicts below.
        return [
            *super()._excluded_save_params(),
            "dynamics_model",
            "imagined_buffer",
            "scorer",
            "_train_generator",
            "_error_generator",
            "_open_loop_error",
            "_collecting",
            "_announced_ready",
            "_fast_nets",
            "_planner_policy",
            "_warned_fallback",
            "_planned_since_dump",
            "_plan_counts",
            "_losses",
        ]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        # The training generator's state goes with the zip, so a resumed run draws what an uninterrupted one would.
        self._train_rng_state = self._train_generator.get_state()
        self._normalization_stats()  # the env's statistics as they are now, for an agent loaded without an env
        self.__dict__["plan_stats"] = dict(self.plan_stats)  # saved under its own name, as a plain dict
        try:
            super().save(path, exclude=exclude, include=include)
        finally:
            del self._train_rng_state
            del self.__dict__["plan_stats"]

    @classmethod
    def load(cls: type[SelfVSMBRL], path: Any, env: GymEnv | None = None, **kwargs: Any) -> SelfVSMBRL:  # type: ignore[override]
        """SB3's ``load``, after checking that the zip holds a VSMBRL model (a SAC zip would fail deep inside).

        Every keyword replaces the saved attribute of that name, as in SB3, except ``dynamics_kwargs``, whose keys
        are merged into the saved ones: ``load(path, dynamics_kwargs=dict(aleatoric_noise=True))`` changes that
        setting and keeps the saved ensemble's sizes (which its saved weights need).
        """
        saved = _check_is_vsmbrl_zip(path)
        planning, dynamics = saved.get("planning", True), saved.get("dynamics", "ensemble")
        saved_model = _onboard_kind(planning, dynamics)
        new_model = _onboard_kind(kwargs.get("planning", planning), kwargs.get("dynamics", dynamics))
        if saved:
            _check_load_overrides(cls, saved, kwargs, same_model=saved_model == new_model)
        if saved and saved_model != new_model:
            # Another on-board model (or none): the saved one's settings and state do not apply to it.
            kwargs.setdefault("dynamics_kwargs", {})
            if new_model == "ensemble":
                warnings.warn(
                    f"VSMBRL.load: a new, unfitted ensemble in place of the saved agent's {saved_model or 'no'} on-board "
                    "model: predict acts with the SAC policy until learn() has fitted it",
                    stacklevel=2,
                )
        elif isinstance(kwargs.get("dynamics_kwargs"), dict) and isinstance(saved.get("dynamics_kwargs"), dict):
            kwargs["dynamics_kwargs"] = {**saved["dynamics_kwargs"], **kwargs["dynamics_kwargs"]}
        return super().load(path, env=env, **kwargs)

    def set_parameters(self, load_path_or_dict: Any, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``; the saved on-board model's state is skipped where this agent has another one (or
        none: ``load`` with ``planning`` or ``dynamics`` changed), which then keeps its own."""
        params = load_path_or_dict
        if not isinstance(params, dict):
            params = load_from_zip_file(params, device=device, load_data=False)[1]
        prefix = "dynamics_model."
        ours = {name for name in self._get_torch_save_params()[0] if name.startswith(prefix)}
        if ours != {name for name in params if name.startswith(prefix)}:
            params = {name: value for name, value in params.items() if not name.startswith(prefix)}
            params.update({name: recursive_getattr(self, name).state_dict() for name in ours})
        super().set_parameters(params, exact_match=exact_match, device=device)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.dynamics_model is not None:
            state_dicts = [*state_dicts, *(f"dynamics_model.{name}" for name in self.dynamics_model.saved_state)]
        return state_dicts, tensors


def _onboard_kind(planning: Any, dynamics: Any) -> str | None:
    """The on-board model an agent with these settings has: its ``dynamics``, or None without planning."""
    return str(dynamics) if planning else None


def _check_load_overrides(cls: type, saved: dict[str, Any], overrides: dict[str, Any], same_model: bool) -> None:
    """``load``'s keywords: each a constructor argument, one of SB3 ``load``'s own or a saved attribute, and no
    ``dynamics_kwargs`` key that would change the shapes of the saved model's weights (``same_model``: the loaded
    agent keeps the saved on-board model).

    :raises ValueError: naming the keyword
    """
    known = set(inspect.signature(cls.__init__).parameters) | set(saved)  # type: ignore[misc]
    known |= {"device", "custom_objects", "print_system_info", "force_reset"}
    for name in overrides:
        if name not in known:
            hint = did_you_mean([name], known)
            raise ValueError(f"{name}: not a setting of {cls.__name__}{hint}")
    new, old = overrides.get("dynamics_kwargs"), saved.get("dynamics_kwargs")
    # (a dynamics_kwargs that is not a dict gets check_settings' error when the loaded agent is set up)
    if not same_model or not isinstance(new, dict) or not isinstance(old, dict) or saved.get("dynamics") != "ensemble":
        return
    changed = {key: new[key] for key in EnsembleDynamics.shape_kwargs if key in new and key in old and new[key] != old[key]}
    if changed:
        raise ValueError(
            f"dynamics_kwargs: {changed} would change the shapes of the saved ensemble's weights "
            f"(saved {({key: old[key] for key in changed})}); {list(EnsembleDynamics.shape_kwargs)} keep their saved values "
            "on load: train a new agent for other sizes"
        )


def _check_is_vsmbrl_zip(path: Any) -> dict[str, Any]:
    """A clear error when ``path`` is a zip of another SB3 algorithm (SAC's has no planner settings).

    :return: the zip's saved attributes as stored (JSON), or {} where SB3's own load will say what is wrong
    """
    import io
    import json
    import pathlib
    import zipfile

    if isinstance(path, (str, pathlib.Path)):
        path = pathlib.Path(path)
        if not path.exists() and path.with_suffix(".zip").exists():
            path = path.with_suffix(".zip")
        if not path.exists():
            return {}  # SB3 raises its own FileNotFoundError
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, KeyError, ValueError, OSError):
        return {}  # not a readable SB3 zip: SB3's own error says so
    finally:
        if isinstance(path, io.IOBase) and path.seekable():
            path.seek(0)
    if "n_trajectories" not in data:
        raise ValueError(
            f"path: {path} is not a VSMBRL model (it has no planner settings: saved by another SB3 algorithm, e.g. "
            "SAC): load it with that algorithm's load()"
        )
    return data
