# Model-free SAC baseline for side-by-side runs with hyperparams/vsmbrl.yml: the same env ids, budgets and SAC
# settings, without the planner or the on-board model. `python -m sb3_vsmbrl.train --algo sac --env ENV_ID` reads
# this file; with the zoo's own script pass `-conf` (the zoo's bundled sac.yml has none of the v5 or sparse ids):
#   python -m rl_zoo3.train --algo sac --env Hopper-v5 \
#     -conf "$(python -c 'import sb3_vsmbrl.zoo as z; print(z.hyperparams_path("sac"))')"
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
