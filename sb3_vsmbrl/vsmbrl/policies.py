"""VSMBRL plans with SAC's own actor and critics, so its policy is SAC's ``MlpPolicy``.

Only flat ``Box`` observations can be planned on (the on-board models step vectors), so SAC's ``CnnPolicy`` and
``MultiInputPolicy`` are not offered: flatten image or ``Dict`` observations with a wrapper.
"""

from stable_baselines3.sac.policies import MlpPolicy, SACPolicy

__all__ = ["MlpPolicy", "SACPolicy"]
