import os
from pathlib import Path

import gymnasium as gym
import pytest
import torch as th

# Two shared cores: one intra-op thread per process keeps timings stable and avoids oversubscription.
th.set_num_threads(1)
_menagerie = Path(__file__).resolve().parents[1].parent / "shared" / "menagerie"
if "MENAGERIE_ROOT" not in os.environ and _menagerie.is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_menagerie)


@pytest.fixture
def tiny() -> dict:
    """Keyword arguments that keep a VSMBRL run to a few seconds while still reaching train() and the planner."""
    return dict(
        learning_starts=64,
        batch_size=32,
        model_learning_starts=96,
        model_train_freq=64,
        n_trajectories=3,
        horizon=2,
        policy_kwargs=dict(net_arch=[32, 32]),
        dynamics_kwargs=dict(n_members=3, n_elites=2, hidden_size=32, n_layers=2, max_epochs=2, batch_size=64),
        imagined_buffer_size=2000,
        imagined_warmup=0,
    )


@pytest.fixture
def make_env():
    """``gym.make`` that skips the test when the id needs the Menagerie Cassie model and no copy is available (the
    tests never download it)."""
    from sb3_vsmbrl.envs.cassie import CassieModelNotFoundError

    def make(env_id: str, **kwargs) -> gym.Env:
        try:
            return gym.make(env_id, **kwargs)
        except CassieModelNotFoundError:
            pytest.skip("the Menagerie Cassie model is not available")

    return make
