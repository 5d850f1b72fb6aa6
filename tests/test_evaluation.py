"""The learning-curve schedule shared by the benchmark and the demo."""

from stable_baselines3 import SAC

from sb3_vsmbrl.evaluation import PeriodicEvaluation


def test_points_at_the_start_every_eval_freq_steps_and_at_the_end():
    points = []
    model = SAC("MlpPolicy", "Pendulum-v1", learning_starts=1000, policy_kwargs=dict(net_arch=[8]), seed=0)
    model.learn(25, callback=PeriodicEvaluation(lambda m: points.append(m.num_timesteps), 10))
    assert points == [0, 10, 20, 25]
    # A budget that ends on a point is evaluated once there.
    points.clear()
    model.learn(20, callback=PeriodicEvaluation(lambda m: points.append(m.num_timesteps), 10))
    assert points == [0, 10, 20]


def test_the_demo_evaluates_sparse_ids_on_the_dense_reward():
    import numpy as np

    from sb3_vsmbrl.demo import eval_vec_env

    env = eval_vec_env("SparseInvertedDoublePendulum-v5", 0)
    env.reset()
    _, rewards, _, _ = env.step(np.zeros((1, 1), dtype=np.float32))
    assert rewards[0] > 5  # the dense reward of a step upright (about 9.3), not the sparse 0 of a step that is not last
