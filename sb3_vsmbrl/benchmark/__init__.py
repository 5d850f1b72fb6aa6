"""Benchmarks: the paper's learning comparison (:mod:`sb3_vsmbrl.benchmark.learn`; its runs' settings in
:mod:`~sb3_vsmbrl.benchmark.specs`, their files in :mod:`~sb3_vsmbrl.benchmark.storage`; aggregated by
:mod:`sb3_vsmbrl.benchmark.report`) and throughput/latency (:mod:`sb3_vsmbrl.benchmark.speed`).

Command line: ``python -m sb3_vsmbrl.benchmark learn --preset cpu`` and ``python -m sb3_vsmbrl.benchmark speed``.
"""

from sb3_vsmbrl.benchmark.learn import METHODS, PRESETS, Preset, RunSpec, plan_runs, run_job, run_sweep

__all__ = ["METHODS", "PRESETS", "Preset", "RunSpec", "plan_runs", "run_job", "run_sweep"]
