"""VSMBRL plans with SAC's own actor and critics, so its policy is SAC's ``MlpPolicy``, with one opt-in addition:
``policy_kwargs=dict(critic_layer_norm=True)`` puts a LayerNorm after each hidden layer of the twin critics (and of
their target copies), the usual remedy for critics trained many times per env step (VSMBRL's imagined updates make
N + 1 critic updates per SAC update). Left False, the policy is SAC's to the bit.

Only flat ``Box`` observations can be planned on (the on-board models step vectors), so SAC's ``CnnPolicy`` and
``MultiInputPolicy`` are not offered: flatten image or ``Dict`` observations with a wrapper.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

__all__ = ["MlpPolicy", "PlannerPolicy", "SACPolicy"]


class MlpPolicy(SACPolicy):
    """SAC's ``MlpPolicy``, plus ``critic_layer_norm``.

    :param critic_layer_norm: a LayerNorm (with its affine weights) between each hidden Linear layer of every
        Q-net and its activation; False (the default) builds exactly SAC's networks, from the same random draws
    """

    def __init__(self, *args: Any, critic_layer_norm: bool = False, **kwargs: Any) -> None:
        if not isinstance(critic_layer_norm, bool):
            raise TypeError(f"critic_layer_norm must be a bool, got {critic_layer_norm!r}")
        self.critic_layer_norm = critic_layer_norm
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> ContinuousCritic:
        critic = super().make_critic(features_extractor)
        if self.critic_layer_norm:
            for i, q_net in enumerate(critic.q_networks):
                assert isinstance(q_net, nn.Sequential)  # SB3 builds each Q-net as one
                layers: list[nn.Module] = []
                for module in q_net:
                    layers.append(module)
                    if isinstance(module, nn.Linear) and module is not q_net[-1]:
                        layers.append(nn.LayerNorm(module.out_features))
                new = nn.Sequential(*layers).to(self.device)
                critic.q_networks[i] = new
                critic.add_module(f"qf{i}", new)  # SB3 registers each Q-net under this name too
        return critic

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "critic_layer_norm": self.critic_layer_norm}


class PlannerPolicy(BasePolicy):
    """SB3's ``BasePolicy.predict`` around the planner: not a policy to train, but the way ``VSMBRL.predict`` hands
    its observations and planned actions through exactly the conversions SB3 applies to SAC's own policy (eval mode,
    observation to tensor on the policy's device, squashed actions rescaled to the action space, the batch dimension
    dropped for a single observation); only ``_predict`` differs.

    :param policy: the agent's SAC policy (a submodule here: device and training mode are its own)
    :param plan: (B, S) observations and ``deterministic`` -> (B, A) planned actions in [-1, 1]
    """

    def __init__(self, policy: BasePolicy, plan: Callable[[th.Tensor, bool], th.Tensor]) -> None:
        super().__init__(policy.observation_space, policy.action_space, squash_output=True)
        self.policy = policy
        self._plan = plan

    def set_training_mode(self, mode: bool) -> None:
        if mode is self.training and mode is self.policy.training:
            return  # (every predict asks for eval mode; the modules' walk costs about 0.2 ms)
        self.policy.set_training_mode(mode)
        self.training = mode

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)  # Box observations only, checked at construction
        return self._plan(observation, deterministic)

    def unscale_action(self, scaled_action: np.ndarray) -> np.ndarray:
        # A tanh action of exactly +-1 may land an ulp outside the bounds once rescaled: keep it inside.
        assert isinstance(self.action_space, spaces.Box)
        return np.clip(super().unscale_action(scaled_action), self.action_space.low, self.action_space.high)
