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
