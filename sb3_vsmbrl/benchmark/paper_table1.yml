# Copied from the project's shared/paper/table1.yml (the paper's full text is beside that file, not this one). The
# paper's columns Sum-Val, Sum-R-Val and Sum-R are our scorings value_sum, reward_value and reward_sum. One line is
# added: `model: simulator`, the on-board model the numbers belong to; beside another model's runs the report marks
# them with it.
# The paper's Table I ("Performance of Scoring Functions in Different Gym Environments"), mean ± std over
# three trials, in the layout of `python -m sb3_vsmbrl.benchmark learn --paper-results`.
# Source: Raisi et al., "Value Summation: A Novel Scoring Function for MPC-based Reinforcement Learning",
# arXiv 2209.08169, Table I; the full text is beside this file (000_66a2e33d71ccb46a.txt).
# The paper ran gym v3/v2 envs (Ant-v3, Hopper-v3, ..., InvertedDoublePendulum-v2, Reacher-v2); the keys below
# are the v5 ids that stand for them here. The paper does not state the budget in its text (it mentions "the first
# 200,000 time steps" of HalfCheetah); `steps: 1000000` is an assumption, the common MuJoCo budget.
# Its on-board model was an exact simulator copy (its published code), so these compare to `*-simulator` runs.
# It reports no SAC row.
source: "Raisi et al., arXiv 2209.08169, Table I (3 trials; budget not stated, 1M assumed)"
model: simulator
entries:
  Ant-v5:
    value_sum: {mean: 7284, std: 183, steps: 1000000}
    reward_value: {mean: 7177, std: 56, steps: 1000000}
    reward_sum: {mean: 289, std: 41, steps: 1000000}
  Hopper-v5:
    value_sum: {mean: 3427, std: 59, steps: 1000000}
    reward_value: {mean: 3227, std: 206, steps: 1000000}
    reward_sum: {mean: 2507, std: 282, steps: 1000000}
  HalfCheetah-v5:
    value_sum: {mean: 13839, std: 689, steps: 1000000}
    reward_value: {mean: 14659, std: 382, steps: 1000000}
    reward_sum: {mean: 3744, std: 1649, steps: 1000000}
  Walker2d-v5:
    value_sum: {mean: 4887, std: 409, steps: 1000000}
    reward_value: {mean: 4621, std: 241, steps: 1000000}
    reward_sum: {mean: 4826, std: 6, steps: 1000000}
  Humanoid-v5:
    value_sum: {mean: 5023, std: 353, steps: 1000000}
    reward_value: {mean: 4265, std: 41, steps: 1000000}
    reward_sum: {mean: 4547, std: 314, steps: 1000000}
  InvertedDoublePendulum-v5:
    value_sum: {mean: 9355, std: 3.5, steps: 1000000}
    reward_value: {mean: 9347, std: 0.1, steps: 1000000}
    reward_sum: {mean: 9355, std: 1.8, steps: 1000000}
  SparseInvertedDoublePendulum-v5:
    value_sum: {mean: 325, std: 39, steps: 1000000}
    reward_value: {mean: 62, std: 10.9, steps: 1000000}
    reward_sum: {mean: 69, std: 11.2, steps: 1000000}
  SparseReacher-v5:
    value_sum: {mean: -35.4, std: 2.8, steps: 1000000}
    reward_value: {mean: -41.4, std: 1.2, steps: 1000000}
    reward_sum: {mean: -43.5, std: 1.3, steps: 1000000}
  SparseHopper-v5:
    value_sum: {mean: 1014, std: 12.2, steps: 1000000}
    reward_value: {mean: 1006, std: 16.4, steps: 1000000}
    reward_sum: {mean: 995, std: 36.4, steps: 1000000}
