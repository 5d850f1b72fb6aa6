# VSMBRL hyperparameters for the RL Zoo (`python -m rl_zoo3.train --algo vsmbrl --env ENV_ID`), keyed by env id.
#
# The paper's settings are shared through the `&paper` anchor: N = 4 trajectories of H = 4 steps scored by value
# summation (eq. 6), SAC with gamma 0.99, two 256x256 ReLU layers (ReLU is SB3 SAC's default activation), learning
# rate 3e-4, batch 256, tau 0.002, 1M steps, and a 7-member probabilistic ensemble (5 elites, 4x200) as on-board
# model. Entries override only what differs. Planner and model settings are plain YAML, so `-params` can replace
# any of them, e.g. `-params horizon:8 dynamics_kwargs:"dict(n_members=5, n_elites=3)"` (a mapping given on the
# command line replaces the whole mapping; unnamed keys take the constructor defaults).
#
# Sparse ids pay the reward of the last step only (sb3_vsmbrl.envs.SparseReward). The paper reports them on the
# dense reward: add `--eval-env-kwargs mode:"'dense'"` to evaluate on it during training, and
# `--env-kwargs mode:"'dense'"` to `rl_zoo3.enjoy`.

Hopper-v5: &paper
  n_timesteps: !!float 1e6
  policy: MlpPolicy
  learning_rate: !!float 3e-4
  buffer_size: 1000000
  batch_size: 256
  tau: 0.002
  gamma: 0.99
  policy_kwargs:
    net_arch: [256, 256]
  # Planner (paper section III)
  n_trajectories: 4
  horizon: 4
  scoring: value_sum
  q_reduction: min
  dynamics: ensemble
  # On-board model (the constructor's defaults, written out): refit on the real data (D2) every 250 steps;
  # imagined transitions (D1) feed N extra critic updates per SAC update. D1 holds the newest 10000, about two
  # refit periods (N(H+1) = 20 per step), and the imagined updates ramp up over the 2000 steps after the first
  # fit: both measured against the paper-like 100000 / 0 in docs/benchmarks.md
  model_learning_starts: 1000
  model_train_freq: 250
  imagined_buffer_size: 10000
  imagined_warmup: 2000
  dynamics_kwargs:
    n_members: 7
    n_elites: 5
    hidden_size: 200
    n_layers: 4
    learning_rate: !!float 1e-3
    nll_beta: 1.0  # beta-NLL (0: the plain Gaussian NLL), measured in docs/benchmarks.md, table R

Ant-v5:
  <<: *paper

HalfCheetah-v5:
  <<: *paper

Walker2d-v5:
  <<: *paper

Humanoid-v5:
  <<: *paper

InvertedDoublePendulum-v5:
  <<: *paper

InvertedPendulum-v5:
  <<: *paper
  n_timesteps: !!float 1e5

Reacher-v5:
  <<: *paper

SparseInvertedDoublePendulum-v5:
  <<: *paper

SparseReacher-v5:
  <<: *paper

SparseHopper-v5:
  <<: *paper

# Small budget for a quick check on a laptop.
Pendulum-v1:
  <<: *paper
  n_timesteps: 20000

# Cassie walking (docs/cassie.md): the paper plans with N = 3 trajectories of H = 3 steps here to keep the cost of
# an action low; each env step is 60 MuJoCo steps (30 ms of 2 kHz PD control).
CassieWalk-v0:
  <<: *paper
  n_trajectories: 3
  horizon: 3

# Any other env id (`rl_zoo3.train` reads `default` when the file has no entry for the id): the paper's settings
# with the learned ensemble, which needs a flat Box observation. An env without a built-in termination function
# warns, and its imagined rollouts never terminate; pass `termination_fn` in Python where the env can end.
default:
  <<: *paper
