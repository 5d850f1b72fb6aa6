import json
import math

from sb3_vsmbrl.benchmark.speed import main
from sb3_vsmbrl.optim import fused_adam_supported


def test_speed_benchmark_writes_finite_figures(tmp_path):
    args = "--env InvertedPendulum-v5 --dynamics ensemble --warmup 160 --block 30 --blocks 1"
    args += " --n 1 4 --h 1 --n-envs 1 2 --repeats 2"
    main([*args.split(), "--out", str(tmp_path)])
    result = json.loads((tmp_path / "speed.json").read_text())
    assert {(r["n_envs"], r["N"], r["H"]) for r in result["latency"]} == {(e, n, 1) for e in (1, 2) for n in (1, 4)}
    assert all(math.isfinite(r["ms"]) and r["ms"] > 0 for r in result["latency"])
    tp = result["throughput"]
    fused = fused_adam_supported("cpu")
    assert set(tp["median_steps_per_s"]) == {"sac", "vsmbrl_ensemble"} | ({"sac_fused_adam"} if fused else set())
    assert math.isfinite(tp["ratio_to_sac"]["vsmbrl_ensemble"]) and tp["ratio_to_sac"]["vsmbrl_ensemble"] > 0
    if fused:
        assert math.isfinite(tp["ratio_to_sac_fused_adam"]["vsmbrl_ensemble"])
    assert set(tp["breakdown_ms"]["vsmbrl_ensemble"]) == {
        "sac_update",
        "imagined_critic_updates",
        "predict",
        "model_fit_per_step",
    }
    table = (tmp_path / "speed.md").read_text()
    assert "ratio to SAC" in table and "predict() latency" in table
