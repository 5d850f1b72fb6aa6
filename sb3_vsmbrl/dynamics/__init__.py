from sb3_vsmbrl.dynamics.base import ModelStep, OnboardModel

#: The on-board models ``VSMBRL(dynamics=...)`` builds: the learned ensemble (:mod:`sb3_vsmbrl.dynamics.ensemble`) and
#: the exact simulator (:mod:`sb3_vsmbrl.dynamics.simulator`).
DYNAMICS = ("ensemble", "simulator")

__all__ = ["DYNAMICS", "ModelStep", "OnboardModel"]
