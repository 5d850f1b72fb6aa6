import json
import math

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from torch.nn import functional as F
from torch.utils.flop_counter import FlopCounterMode

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.benchmark import speed
from sb3_vsmbrl.benchmark.speed import main
from sb3_vsmbrl.optim import fused_adam_supported


def test_speed_benchmark_writes_finite_figures(tmp_path):
    args = "--env InvertedPendulum-v5 --dynamics ensemble --warmup 160 --block 30 --blocks 1"
    args += " --n 1 4 --h 4 --n-envs 1 2 --repeats 2 --ab-rounds 2"
    main([*args.split(), "--out", str(tmp_path)])
    result = json.loads((tmp_path / "speed.json").read_text())
    for key in ("latency", "latency_stochastic"):
        assert {(r["n_envs"], r["N"], r["H"]) for r in result[key]} == {(e, n, 4) for e in (1, 2) for n in (1, 4)}
        assert all(math.isfinite(r["ms"]) and r["ms"] > 0 and r["cpu_ms"] > 0 for r in result[key])
    tp = result["throughput"]
    fused = fused_adam_supported("cpu")
    assert set(tp["median_steps_per_s"]) == {"sac", "vsmbrl_ensemble"} | ({"sac_fused_adam"} if fused else set())
    assert math.isfinite(tp["ratio_to_sac"]["vsmbrl_ensemble"]) and tp["ratio_to_sac"]["vsmbrl_ensemble"] > 0
    if fused:
        assert math.isfinite(tp["ratio_to_sac_fused_adam"]["vsmbrl_ensemble"])
    parts = set(speed.PARTS)
    assert set(tp["breakdown_ms"]["vsmbrl_ensemble"]) == parts
    assert set(tp["breakdown_ms"]["sac"]) == parts - {"imagined_critic_updates", "model_fit_per_step"}
    for name, part in tp["breakdown_ms"].items():
        # timed in place: the parts of a block add up to the block (one block here, so the medians are its figures)
        assert sum(part.values()) == pytest.approx(tp["step_ms"][name])
        assert all(ms >= 0 for ms in part.values())
        assert set(tp["floor_ms"][name]) == set(part)
        assert all(math.isfinite(ms) and ms >= 0 for ms in tp["floor_ms"][name].values())
        # (the imagined updates may not run yet in so short a run: D1 fills only with live imagined steps)
        assert all(math.isfinite(ms) and ms >= 0 for ms in tp["matmul_in_situ_ms"][name].values())
        assert tp["matmul_in_situ_ms"][name]["sac_update"] > 0
    assert tp["flops"]["vsmbrl_ensemble"]["imagined_critic_updates"] > tp["flops"]["vsmbrl_ensemble"]["sac_update"] > 0
    assert tp["step_floor_ms"]["vsmbrl_ensemble"] > tp["step_floor_ms"]["sac"] > 0
    assert all(rate > 0 for rate in result["matmul_peak_gflops"].values())
    floor = {r["N"]: r for r in result["latency_floor_ms"]}
    assert floor[4]["flops"] == 4 * floor[1]["flops"] and 0 < floor[1]["float32"] and 0 < floor[4]["bfloat16"]
    for mode in ("deterministic", "stochastic"):
        assert result["profile"][mode]["ops_per_call"] > 0 and result["profile"][mode]["top_tottime"]
    assert "== deterministic" in (tmp_path / "predict_profile.txt").read_text()
    ab = result["critic_ab"]
    assert ab["q_max_abs_diff"] < 1e-5
    assert all(ab[k]["median_ratio"] > 0 for k in ("critic_update", "imagined_loop", "imagined_loop_hand"))
    table = (tmp_path / "speed.md").read_text()
    assert (
        "ratio to SAC" in table
        and "predict() latency" in table
        and "floor" in table
        and "Stacked twin critic" in table
        and "by hand" in table
    )


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


def test_flop_model_counts_what_torch_runs(tiny):
    """The analytic matmul lists give the FLOPs torch's own counter sees, part by part."""
    model = VSMBRL("MlpPolicy", "InvertedPendulum-v5", seed=0, **tiny)
    model.learn(200)
    batch, per_step = model.batch_size, model.n_imagined_updates(1)
    assert _flops(lambda: SAC.train(model, 1, batch)) == speed.gemm_flops(speed.sac_update_gemms(model, batch))
    assert _flops(lambda: model._train_critic_imagined(per_step, batch)) == speed.gemm_flops(
        speed.imagined_gemms(model, per_step, batch)
    )
    obs = model._last_obs
    model.predict(obs)  # the elite cache is built once after a fit, outside the plan's own matmuls
    plan = speed.gemm_flops(speed.predict_gemms(model, model.n_trajectories, model.horizon, True, rollout=False))
    assert _flops(lambda: model.predict(obs, deterministic=True)) == plan
    assert _flops(lambda: model.predict(obs, deterministic=False)) == plan
    # A training rollout's plan steps the model once more (the transitions D1 gets from s_H).
    rollout = speed.gemm_flops(speed.predict_gemms(model, model.n_trajectories, model.horizon, True))
    assert rollout - plan == speed.gemm_flops(speed.mlp_gemms(model.n_trajectories, speed.ensemble_layers(model)[0]))
    assert _flops(lambda: speed.rollout_predict(model, obs)) == rollout
    assert not model._collecting
    assert model.dynamics_model is not None
    fit = _flops(lambda: model.dynamics_model.fit(model.replay_buffer))  # type: ignore[union-attr]
    assert fit == speed.gemm_flops(speed.fit_gemms(model, model.dynamics_model.last_losses))  # type: ignore[attr-defined]
    sac = SAC("MlpPolicy", "InvertedPendulum-v5", learning_starts=50, batch_size=32, policy_kwargs=dict(net_arch=[32, 32]))
    sac.learn(80)
    assert _flops(lambda: sac.train(1, 32)) == speed.gemm_flops(speed.sac_update_gemms(sac, 32))
    assert _flops(lambda: sac.predict(sac._last_obs)) == speed.gemm_flops(speed.mlp_gemms(1, speed.actor_layers(sac)))


def test_mlp_gemms_closed_form():
    layers = [(3, 5, True), (5, 2, False)]
    assert speed.mlp_gemms(7, layers) == [(1, 7, 3, 5), (1, 7, 5, 2)]
    assert speed.mlp_gemms(7, layers, g=4, backward=True) == [
        (4, 7, 3, 5),
        (4, 7, 5, 2),
        (4, 3, 7, 5),  # dW of the first layer; its input needs no gradient
        (4, 5, 7, 2),
        (4, 7, 2, 5),  # dx of the second layer
    ]
    assert (1, 7, 5, 3) in speed.mlp_gemms(7, layers, backward=True, input_grad=True)
    assert speed.gemm_flops([(2, 3, 4, 5)]) == 2 * 2 * 3 * 4 * 5


def test_stacked_twin_critic_matches_sb3():
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16, 16]), seed=0)
    critic = model.critic
    stacked = speed.StackedTwinCritic(critic)
    obs, actions, target = th.randn(9, 3), th.rand(9, 1) * 2 - 1, th.randn(9, 1)
    ours, theirs = stacked(obs, actions), critic(obs, actions)
    assert len(ours) == critic.n_critics and all(q.shape == (9, 1) for q in ours)
    for q_ours, q_theirs in zip(ours, theirs, strict=True):
        th.testing.assert_close(q_ours, q_theirs)
    th.testing.assert_close(stacked.q1_forward(obs, actions), critic.q1_forward(obs, actions))
    # The same loss has the same gradients, layer by layer and Q-net by Q-net.
    (0.5 * ((stacked.q_all(obs, actions) - target) ** 2).mean(dim=(1, 2)).sum()).backward()
    (0.5 * sum(F.mse_loss(q, target) for q in critic(obs, actions))).backward()  # type: ignore[union-attr]
    for c, q_net in enumerate(critic.q_networks):
        linears = [m for m in q_net.children() if isinstance(m, th.nn.Linear)]
        for depth, linear in enumerate(linears):
            th.testing.assert_close(stacked.weights[depth].grad[c], linear.weight.grad.t())
            th.testing.assert_close(stacked.biases[depth].grad[c, 0], linear.bias.grad)


def _write_eval(path, rows):
    path.mkdir(parents=True)
    lines = ["timesteps,return_mean,return_std,length_mean,policy_return_mean,train_time_s,eval_time_s"]
    lines += [f"{step},{ret},0,10,{ret},{seconds},1" for step, ret, seconds in rows]
    (path / "eval.csv").write_text("\n".join(lines) + "\n")


def test_time_to_return_on_a_synthetic_sweep(tmp_path):
    runs = tmp_path / "runs" / "Toy-v0"
    _write_eval(runs / "sac" / "seed0", [(0, 0, 0), (100, 50, 10), (200, 90, 20)])
    _write_eval(runs / "sac" / "seed1", [(0, 0, 0), (100, 60, 12), (200, 110, 24)])  # SAC's final return: 100
    _write_eval(runs / "value_sum-ensemble" / "seed0", [(0, 0, 0), (100, 100, 30), (200, 120, 60)])
    _write_eval(runs / "value_sum-ensemble" / "seed1", [(0, 0, 0), (100, 80, 40), (200, 105, 80)])
    _write_eval(runs / "value_sum-ensemble" / "seed2", [(0, 0, 0), (100, 80, 40), (200, 99, 80), (300, 200, 90)])
    _write_eval(runs / "reward_sum-simulator" / "seed0", [(0, 0, 0), (100, 10, 5), (200, 20, 10)])
    rows = {r["method"]: r for r in speed.time_to_return(tmp_path)}
    assert set(rows) == {"value_sum-ensemble", "reward_sum-simulator"}
    vs = rows["value_sum-ensemble"]
    assert vs["sac_final_return"] == 100 and vs["budget"] == 200 and vs["sac_train_time_s"] == 22
    # seed2 reaches 200 only after SAC's budget: not reached within it
    assert {s: v["train_time_s"] for s, v in vs["seeds"].items()} == {"seed0": 30, "seed1": 80, "seed2": math.inf}
    assert vs["seeds"]["seed0"]["timesteps"] == 100
    assert vs["median_train_time_s"] == 80 and vs["sac_time_over_method_time"] == pytest.approx(22 / 80)
    assert math.isinf(rows["reward_sum-simulator"]["median_train_time_s"])
    main(["--from-sweep", str(tmp_path), "--out", str(tmp_path / "out")])
    table = (tmp_path / "out" / "time_to_return.md").read_text()
    assert "not reached" in table and "value_sum-ensemble" in table
    assert json.loads((tmp_path / "out" / "time_to_return.json").read_text())["time_to_return"][0]["env_id"] == "Toy-v0"


def test_median_counts_not_reached_as_largest():
    assert speed._median([1.0, math.inf, math.inf]) == math.inf
    assert speed._median([1.0, 3.0, math.inf]) == 3.0
    assert np.isnan(speed._median([]))
