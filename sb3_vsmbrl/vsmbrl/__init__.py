from sb3_vsmbrl.vsmbrl.policies import MlpPolicy
from sb3_vsmbrl.vsmbrl.vsmbrl import VSMBRL

__all__ = ["VSMBRL", "MlpPolicy"]
