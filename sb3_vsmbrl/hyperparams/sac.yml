# Model-free SAC baseline for side-by-side runs with vsmbrl.yml beside it: the same env ids, budgets and SAC
# settings, without the planner or the on-board model. `--algo sac` reads the zoo's own sac.yml unless `-conf` names
# another file (the zoo's has Pendulum-v1 of these ids and runs the others with its `default` entry), so pass this one:
#   python -m rl_zoo3.train --algo sac --env Hopper-v5 -conf sb3_vsmbrl/hyperparams/sac.yml      # in a checkout
#   python -m rl_zoo3.train --algo sac --env Hopper-v5 -conf "$(python -m sb3_vsmbrl.zoo hyperparams sac)"
#
# Sparse ids: add `--eval-env-kwargs mode:"'dense'"` to evaluate on the dense reward, as the paper does.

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

Pendulum-v1:
  <<: *paper
  n_timesteps: 20000

CassieWalk-v0:
  <<: *paper

# Any other env id: the paper's SAC settings, the baseline of vsmbrl.yml's `default`.
default:
  <<: *paper
