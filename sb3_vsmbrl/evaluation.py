"""When a learning curve is evaluated, and on what: one callback for the benchmark's runs and the demo, and the
benchmark's evaluation env and episodes (its learning runs and ``reevaluate`` alike)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv


class PeriodicEvaluation(BaseCallback):
    """Evaluate the model when training starts, every ``eval_freq`` env steps and when training ends (unless that
    step was just evaluated): the points of a learning curve, from step 0 to the budget.

    :param evaluate: called with the model at each point; it evaluates and keeps what it wants
        (``model.num_timesteps`` is the point's step)
    :param eval_freq: env steps between two points
    """

    def __init__(self, evaluate: Callable[[Any], None], eval_freq: int) -> None:
        super().__init__()
        self.evaluate, self.eval_freq = evaluate, eval_freq
        #: The step of the latest point (None before the first).
        self.evaluated_at: int | None = None

    def _evaluate(self) -> None:
        self.evaluate(self.model)
        self.evaluated_at = self.model.num_timesteps

    def _on_training_start(self) -> None:
        self._evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps % self.eval_freq == 0:
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if self.evaluated_at != self.model.num_timesteps:
            self._evaluate()


def make_eval_env(env_id: str, seed: int) -> DummyVecEnv:
    """One Monitor-wrapped env of ``env_id`` paying the dense reward (a sparse id's evaluation), seeded with ``seed``."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    from sb3_vsmbrl.envs import dense_eval_kwargs

    env = DummyVecEnv([lambda: Monitor(gym.make(env_id, **dense_eval_kwargs(env_id)))])
    env.seed(seed)
    return env


def episodes(agent: Any, env: DummyVecEnv, n_episodes: int) -> tuple[list[float], list[int]]:
    """Every return and length of ``n_episodes`` deterministic episodes of ``agent`` (a model or a policy)."""
    from stable_baselines3.common.evaluation import evaluate_policy

    result = evaluate_policy(agent, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True)
    return cast(tuple[list[float], list[int]], result)
