"""VSMBRL: SAC that acts by shooting policy-proposed trajectories through an on-board model and scoring them
by value summation (Raisi et al., "Value Summation: A Novel Scoring Function for MPC-based RL")."""

from __future__ import annotations

import inspect
import time
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from sb3_vsmbrl.buffers import ImaginedReplayBuffer
from sb3_vsmbrl.dynamics.base import OnboardModel
from sb3_vsmbrl.envs.sparse import SparseReward
from sb3_vsmbrl.envs.termination import TerminationFn, get_termination_fn
from sb3_vsmbrl.optim import fused_adam_supported
from sb3_vsmbrl.planning import Plan, PolicyFn, ValueFn, shoot
from sb3_vsmbrl.scoring import SCORERS, Scorer, get_scorer
from sb3_vsmbrl.vsmbrl.nets import FastActor, FastCritics
from sb3_vsmbrl.vsmbrl.policies import CnnPolicy, MlpPolicy, MultiInputPolicy

SelfVSMBRL = TypeVar("SelfVSMBRL", bound="VSMBRL")

DYNAMICS = ("ensemble", "simulator")


def _env_id_of(env: Any) -> str | None:
    """Best-effort registered id of a gym env or a VecEnv's first env."""
    try:
        spec = env.get_attr("spec", 0)[0] if isinstance(env, VecEnv) else env.spec
    except Exception:  # a VecEnv whose envs cannot report a spec
        return None
    return getattr(spec, "id", None)


def _sparse_mode_of(env: Any) -> str | None:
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


def unknown_arguments(cls: type, kwargs: dict[str, Any], fixed: tuple[str, ...]) -> tuple[list[str], list[str]]:
    """The keys of ``kwargs`` that ``cls``'s constructor does not take, and the ones it takes (less ``fixed``)."""
    allowed = [name for name in inspect.signature(cls).parameters if name not in fixed]
    return sorted(set(kwargs) - set(allowed)), allowed


def _check_kwargs(cls: type, kwargs: dict[str, Any], fixed: tuple[str, ...]) -> None:
    """Unknown ``dynamics_kwargs`` keys are an error naming the keys the chosen model takes."""
    unknown, allowed = unknown_arguments(cls, kwargs, fixed)
    if unknown:
        raise ValueError(f"dynamics_kwargs: {unknown} are not settings of {cls.__name__}; it takes {allowed}")


def _flat_dim(space: spaces.Space) -> int:
    assert space.shape is not None
    return int(np.prod(space.shape))


def _check_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> None:
    if not isinstance(action_space, spaces.Box):
        raise ValueError(f"env: VSMBRL needs a continuous gymnasium.spaces.Box action space, got {action_space}")
    if not isinstance(observation_space, spaces.Box) or len(observation_space.shape) != 1:
        raise ValueError(
            "env: the on-board model needs a flat gymnasium.spaces.Box observation space of shape (S,); "
            f"got {observation_space} (Dict and image observations are not supported: flatten them with a wrapper)"
        )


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
        ``predict`` acts with the SAC policy
    :param model_train_freq: train the learned model every this many env steps
    :param imagined_buffer_size: capacity of D1
    :param imagined_updates_per_step: critic updates from D1 per SAC gradient step; None means N (the paper)
    :param imagined_batch_size: minibatch size of those updates; None means ``batch_size``
    :param termination_fn: ``(obs, actions, next_obs) -> bool tensor`` for learned-model rollouts; None looks the
        env id up in :mod:`sb3_vsmbrl.envs.termination`
    :param env_id: registered id of the env, used to pick the termination function and the simulator; inferred
        from ``env`` when it is a string or a registered env
    :param dynamics_kwargs: keyword arguments of the on-board model (for the ensemble:
        :class:`sb3_vsmbrl.dynamics.ensemble.EnsembleDynamics`)
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }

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
        imagined_buffer_size: int = 100_000,
        imagined_updates_per_step: int | None = None,
        imagined_batch_size: int | None = None,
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
        for name, value, low in (("n_trajectories", n_trajectories, 1), ("horizon", horizon, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {gamma!r}")
        get_scorer(scoring)
        if dynamics not in DYNAMICS:
            raise ValueError(f"dynamics={dynamics!r} is unknown: use one of {list(DYNAMICS)}")
        if q_reduction not in ("min", "mean"):
            raise ValueError(f"q_reduction={q_reduction!r} is unknown: use 'min' or 'mean'")
        for name, value, low in (
            ("model_learning_starts", model_learning_starts, 0),
            ("model_train_freq", model_train_freq, 1),
            ("imagined_buffer_size", imagined_buffer_size, 1),
            ("imagined_updates_per_step", 0 if imagined_updates_per_step is None else imagined_updates_per_step, 0),
            ("imagined_batch_size", 1 if imagined_batch_size is None else imagined_batch_size, 1),
        ):
            if value < low:
                raise ValueError(f"{name} must be >= {low}, got {value!r}")
        if planning and use_sde:
            raise ValueError("use_sde=True is not supported with planning=True: the planner draws its own Gaussian noise")
        if termination_fn is not None and not callable(termination_fn):
            raise ValueError(
                f"termination_fn must be a callable (obs, actions, next_obs) -> bool tensor, got {termination_fn!r}"
            )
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
        self.planning = planning
        self.q_reduction = q_reduction
        self.model_learning_starts = model_learning_starts
        self.model_train_freq = model_train_freq
        self.imagined_buffer_size = imagined_buffer_size
        self.imagined_updates_per_step = imagined_updates_per_step
        self.imagined_batch_size = imagined_batch_size
        self.termination_fn = termination_fn
        self.env_id = env_id
        self.dynamics_kwargs = dynamics_kwargs or {}
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup
    def _setup_model(self) -> None:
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
        self._collecting = False
        self._last_model_fit = -(10**18)
        self._announced_ready: bool | None = None
        self.plan_stats = {"calls": 0, "invalid_candidates": 0, "fallbacks": 0}
        self._fast_nets: tuple[Any, ...] | None = None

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
            return self._make_simulator()
        from sb3_vsmbrl.dynamics.ensemble import EnsembleDynamics

        obs_dim, action_dim = _flat_dim(self.observation_space), _flat_dim(self.action_space)
        _check_kwargs(EnsembleDynamics, self.dynamics_kwargs, fixed=("obs_dim", "action_dim", "termination_fn", "device"))
        termination = self.termination_fn if self.termination_fn is not None else get_termination_fn(self.env_id)
        return EnsembleDynamics(obs_dim, action_dim, termination, self.device, **self.dynamics_kwargs)

    def _make_simulator(self) -> OnboardModel:
        """The exact simulator, paying rewards the way the training env does.

        A sparse id's model follows ``SparseReward(mode="last")`` unless told otherwise; when the env is wrapped in
        ``SparseReward``, its mode is read from the env, so an env built with ``mode="dense"`` is planned on the
        dense reward without ``dynamics_kwargs``. A ``sparse_mode`` that contradicts the env is an error.
        """
        from sb3_vsmbrl.dynamics.simulator import SimulatorModel

        if self._vec_normalize_env is not None:
            raise ValueError("dynamics='simulator' rebuilds MuJoCo states from raw observations: do not use VecNormalize")
        if self.env_id is None:
            raise ValueError("dynamics='simulator' needs env_id: pass env as a registered id string or env_id=")
        _check_kwargs(SimulatorModel, self.dynamics_kwargs, fixed=("env_id", "action_space", "device"))
        kwargs = dict(self.dynamics_kwargs)
        env_mode = _sparse_mode_of(self.env)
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
        model = SimulatorModel(self.env_id, self.action_space, self.device, **kwargs)  # type: ignore[arg-type]
        if env_mode not in (None, "dense") and not model.decoder.sparse:
            raise ValueError(
                f"env: wrapped in SparseReward(mode={env_mode!r}), but env_id={self.env_id!r} is a dense id, so the "
                "simulator would plan on dense rewards: pass the sparse id as env_id (e.g. 'SparseHopper-v5')"
            )
        return model

    # ------------------------------------------------------------------ acting
    def _nets(self) -> tuple[Any, Any]:
        """The planner's forward passes: plain-tensor ones for SB3's MLP actor and critics, the modules otherwise.

        :return: ``actor_fn`` (M, S) -> mean, log_std (M, A) and ``critics_fn`` (M, S), (M, A) -> (C, M)
        """
        actor, critic = self.actor, self.critic
        owners = (actor, critic, actor.optimizer, critic.optimizer)
        if self._fast_nets is None or any(a is not b for a, b in zip(self._fast_nets[:4], owners, strict=True)):
            for old in self._fast_nets[4:] if self._fast_nets is not None else ():
                if isinstance(old, (FastActor, FastCritics)):
                    old.close()
            actor_fn: Any
            critics_fn: Any
            try:
                actor_fn = FastActor(actor)
            except TypeError:
                actor_fn = lambda obs: actor.get_action_dist_params(obs)[:2]  # noqa: E731
            try:
                critics_fn = FastCritics(critic)
            except TypeError:
                critics_fn = lambda obs, actions: th.cat(critic(obs, actions), dim=1).t()  # noqa: E731
            self._fast_nets = (*owners, actor_fn, critics_fn)
        return self._fast_nets[4], self._fast_nets[5]

    def _planner_fns(self) -> tuple[PolicyFn, ValueFn]:
        """The planner's policy and value functions, resolved once per :meth:`plan` call (not per horizon step).

        ``policy_fn``: (M, S) -> sampled and mean squashed-Gaussian actions (M, A), with noise from the generator;
        ``value_fn``: (M, S), (M, A) -> (M,) the twin critics reduced by ``q_reduction``.
        """
        actor_fn, critics_fn = self._nets()
        use_min = self.q_reduction == "min"

        def policy_fn(obs: th.Tensor, generator: th.Generator | None) -> tuple[th.Tensor, th.Tensor]:
            mean, log_std = actor_fn(obs)
            noise = th.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            return th.tanh(mean + log_std.exp() * noise), th.tanh(mean)

        def value_fn(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
            q = critics_fn(obs, actions)  # (n_critics, M)
            return q.min(dim=0).values if use_min else q.mean(dim=0)

        return policy_fn, value_fn

    def plan(self, obs: th.Tensor, deterministic: bool = False) -> Plan:
        """Run the planner on (B, S) observations already on ``self.device``; see :func:`sb3_vsmbrl.planning.shoot`."""
        assert self.dynamics_model is not None
        if deterministic:
            generator = th.Generator(device=self.device)
            generator.manual_seed(self._plan_seed)
        else:
            generator = self._train_generator
        policy_fn, value_fn = self._planner_fns()
        return shoot(
            obs,
            self.dynamics_model,
            policy_fn,
            value_fn,
            self.scorer,
            self.n_trajectories,
            self.horizon,
            self.gamma,
            generator=generator,
            include_mean=deterministic,
        )

    def _announce(self, ready: bool) -> None:
        if self._announced_ready is ready:
            return
        self._announced_ready = ready
        if self.verbose >= 1:
            if ready:
                print(f"VSMBRL: on-board model ready, planning with N={self.n_trajectories}, H={self.horizon}")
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
        """Plan an action for each observation; falls back to SAC's policy while the model is not ready."""
        model = self.dynamics_model
        if model is None or not model.ready():
            if self._collecting and model is not None:
                self._announce(False)
                self.logger.record("planner/active", 0.0)
            return self.policy.predict(observation, state, episode_start, deterministic)
        if self.policy.training:
            self.policy.set_training_mode(False)
        obs_tensor, vectorized = self.policy.obs_to_tensor(observation)
        assert isinstance(obs_tensor, th.Tensor)  # Box observations only, checked at construction
        start = time.perf_counter()
        with th.inference_mode():
            plan = self.plan(obs_tensor, deterministic)
            if self._collecting:
                self._store_imagined(plan)
        elapsed = time.perf_counter() - start
        self._count(plan)
        if self._collecting:
            self._announce(True)
            self._log_plan(plan, elapsed)
        shape = self.action_space.shape
        assert shape is not None
        actions = plan.actions.cpu().numpy().reshape((-1, *shape))
        actions = np.clip(self.policy.unscale_action(actions), self.action_space.low, self.action_space.high)  # type: ignore[attr-defined]
        if not vectorized:
            actions = actions.squeeze(axis=0)
        return actions, state

    def _store_imagined(self, plan: Plan) -> None:
        """Every live, finite imagined transition of the plan goes to D1."""
        r = plan.rollout
        ok = r.ok.reshape(-1)  # (H+1 * B * N,)
        flat = [x.reshape(ok.shape[0], -1)[ok] for x in (r.obs, r.actions, r.next_obs, r.rewards, r.terminated)]
        self.imagined_buffer.add(flat[0], flat[1], flat[2], flat[3].squeeze(1), flat[4].squeeze(1))

    def _count(self, plan: Plan) -> None:
        self.plan_stats["calls"] += 1
        self.plan_stats["invalid_candidates"] += int((~plan.valid).sum())
        self.plan_stats["fallbacks"] += int(plan.fallback.sum())

    def _log_plan(self, plan: Plan, elapsed: float) -> None:
        log = self.logger
        log.record("planner/active", 1.0)
        log.record_mean("planner/time_ms", 1e3 * elapsed)
        finite = plan.scores[plan.valid]
        if finite.numel() > 0:
            log.record_mean("planner/score_mean", float(finite.mean()))
            log.record_mean("planner/score_std", float(finite.std(unbiased=False)))
        log.record_mean("planner/action_gap", float((plan.actions - plan.policy_mean).norm(dim=1).mean()))
        for key, value in scorer_disagreement(plan, self.gamma).items():
            log.record_mean(f"planner/disagree_{key}", value)
        for key, value in self.plan_stats.items():
            log.record(f"planner/{key}", value)
        for key, value in self.dynamics_model.diagnostics().items():  # type: ignore[union-attr]
            log.record(f"dynamics/{key}", value)

    # ------------------------------------------------------------------ learning
    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        # Only the action that drives a training rollout marks the plan for D1; evaluation calls do not.
        self._collecting = True
        try:
            return super()._sample_action(learning_starts, action_noise, n_envs)
        finally:
            self._collecting = False

    def _on_step(self) -> None:
        super()._on_step()
        if (
            self.dynamics_model is not None
            and self.num_timesteps >= self.model_learning_starts
            # (a learn() call that resets num_timesteps starts the schedule over)
            and not 0 <= self.num_timesteps - self._last_model_fit < self.model_train_freq
        ):
            self.dynamics_model.fit(self.replay_buffer, self.logger, self._vec_normalize_env)
            self._last_model_fit = self.num_timesteps

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        if self.dynamics_model is None:
            return
        per_step = self.n_trajectories if self.imagined_updates_per_step is None else self.imagined_updates_per_step
        self._train_critic_imagined(per_step * gradient_steps, self.imagined_batch_size or batch_size)

    def _train_critic_imagined(self, n_updates: int, batch_size: int) -> None:
        """``n_updates`` critic-only SAC updates on D1 (paper §III-B); targets use the model's reward and termination.

        The actor, the target critic and the entropy coefficient do not change during these updates, so all
        ``n_updates`` minibatches are drawn and their targets computed in one batched forward pass; the critic
        then takes its ``n_updates`` sequential gradient steps. This is the same computation as drawing and
        targeting each minibatch just before its step, only with fewer, larger matmuls.
        """
        if n_updates == 0 or self.imagined_buffer.size() < batch_size:
            return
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
        losses = th.zeros(n_updates)
        for i in range(n_updates):
            batch = slice(i * batch_size, (i + 1) * batch_size)
            current = self.critic(data.observations[batch], data.actions[batch])
            loss = 0.5 * th.stack([F.mse_loss(q, targets[batch]) for q in current]).sum()
            self.critic.optimizer.zero_grad()
            loss.backward()
            self.critic.optimizer.step()
            losses[i] = loss.detach()
        self.logger.record("train/imagined_critic_loss", float(losses.mean()))
        self.logger.record("train/n_imagined_updates", n_updates, exclude="tensorboard")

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
            "_collecting",
            "_announced_ready",
            "_fast_nets",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, tensors = super()._get_torch_save_params()
        if self.dynamics_model is not None and hasattr(self.dynamics_model, "ensemble"):
            state_dicts = [*state_dicts, "dynamics_model.ensemble", "dynamics_model.optimizer"]
        return state_dicts, tensors


def scorer_disagreement(plan: Plan, gamma: float) -> dict[str, float]:
    """Share of envs where two of the built-in scorers would pick different candidates on the same rollouts."""
    r = plan.rollout
    args = (r.rewards.permute(1, 2, 0), r.q_values.permute(1, 2, 0), r.alive.permute(1, 2, 0), gamma)
    neg_inf = th.full_like(plan.scores, -th.inf)
    picks = {name: th.where(plan.valid, fn(*args), neg_inf).argmax(dim=1) for name, fn in SCORERS.items()}
    names = list(SCORERS)
    return {f"{a}_vs_{b}": float((picks[a] != picks[b]).float().mean()) for i, a in enumerate(names) for b in names[i + 1 :]}
