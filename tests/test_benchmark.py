"""The learning benchmark: the smoke preset end to end (runs, CSV, PNG, table), resume, Ray, and the aggregates
against closed-form values. No test here times anything."""

import csv
import importlib.util
import json
import math
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from sb3_vsmbrl.benchmark import __main__ as bench_main
from sb3_vsmbrl.benchmark import learn, report, specs, storage
from sb3_vsmbrl.benchmark.learn import METHODS, PRESETS, make_spec, parse_method, plan_runs, run_sweep

SMOKE = PRESETS["smoke"]


def _rows(path):
    with open(path, newline="") as file:
        return list(csv.DictReader(file))


def test_smoke_preset_end_to_end_then_resume(tmp_path, capsys):
    out = tmp_path / "smoke"
    assert learn.main(["--preset", "smoke", "--out", str(out), "--workers", "1"]) == 0
    specs = plan_runs(SMOKE)
    assert len(specs) == len(METHODS) * len(SMOKE.seeds) * len(SMOKE.envs)
    for spec in specs:
        rows = _rows(out / spec.relpath / "eval.csv")
        # Evaluations at step 0, every eval_freq steps, and at the end of the budget.
        assert [int(r["timesteps"]) for r in rows] == list(range(0, spec.n_timesteps + 1, spec.eval_freq))
        returns = np.array([float(r["return_mean"]) for r in rows])
        lengths = np.array([float(r["length_mean"]) for r in rows])
        policy = np.array([float(r["policy_return_mean"]) for r in rows])
        assert np.isfinite(returns).all() and np.isfinite(policy).all() and (lengths >= 1).all()
        if spec.algo == "sac":
            np.testing.assert_array_equal(policy, returns)  # SAC's actor is SAC
        # A sparse id pays about 9 per step on the dense reward and at most one step's reward on the sparse one:
        # these returns are the dense ones.
        assert (returns > 5 * lengths).all()
        done = json.loads((out / spec.relpath / "done.json").read_text())
        assert done["fingerprint"] == spec.fingerprint() and done["code"] == learn.code_fingerprint()
        assert done["source"] == learn.code_source()  # where the code came from: folder, commit, changes
        # and the machine: another CPU model can part two runs of the same code and seed at the last digits
        assert done["machine"] == learn.machine_description() and done["machine"]["torch_threads"] >= 1
        if spec.algo == "vsmbrl":
            assert done["plan_stats"]["calls"] > 0  # the planner really ran during training
        # Every episode, as SB3's EvalCallback stores them: one row per evaluation, the means are eval.csv's.
        with np.load(out / spec.relpath / "evaluations.npz") as npz:
            assert sorted(npz.files) == ["ep_lengths", "policy_results", "results", "timesteps"]
            np.testing.assert_array_equal(npz["timesteps"], [int(r["timesteps"]) for r in rows])
            assert npz["results"].shape == npz["ep_lengths"].shape == (len(rows), SMOKE.n_eval_episodes)
            np.testing.assert_allclose(npz["results"].mean(axis=1), returns)
            np.testing.assert_allclose(npz["ep_lengths"].mean(axis=1), lengths)
            np.testing.assert_allclose(npz["policy_results"].mean(axis=1), policy)
        diagnostics = out / spec.relpath / "diagnostics.csv"
        assert diagnostics.exists() == (spec.algo == "vsmbrl")  # SAC has none
        if spec.algo == "vsmbrl":
            diag = _rows(diagnostics)
            assert tuple(diag[0]) == learn.DIAGNOSTIC_FIELDS and [d["timesteps"] for d in diag] == [
                r["timesteps"] for r in rows
            ]
            last = diag[-1]
            # The last evaluation planned (every model is fitted by then), one plan per step of its episodes; only
            # evaluations plan deterministically.
            assert 0.0 <= float(last["override_share"]) <= 1.0
            assert float(last["eval_plans"]) == lengths[-1] * SMOKE.n_eval_episodes
            assert float(last["deterministic_plans"]) == sum(float(d["eval_plans"]) for d in diag)
            assert float(last["critic_loss"]) > 0 and float(last["imagined_critic_loss"]) > 0
            if spec.kwargs["dynamics"] == "ensemble":
                # Before the first fit the model has no figures and the policy acts alone: empty cells, not zeros.
                assert diag[0]["model_val_mse"] == diag[0]["override_share"] == "" and diag[0]["eval_plans"] == "0.0"
                assert float(last["model_val_mse"]) > 0
            else:
                assert last["model_val_mse"] == ""  # the exact simulator is not fitted
    summary = _rows(out / "summary.csv")
    assert {r["method"] for r in summary} == set(METHODS)
    for row in summary:
        assert int(row["n_seeds"]) == 2
        stats = ("final_mean", "final_std", "auc_mean", "auc_std", "policy_mean", "policy_std")
        assert all(math.isfinite(float(row[k])) for k in stats)
    table = (out / "table.md").read_text()
    assert table.count("On-board model: **ensemble**") == table.count("On-board model: **simulator**") == 3
    assert "SparseInvertedDoublePendulum-v5" in table and report.NOT_FOUND in table and "not run" not in table
    source = storage.source_label(learn.code_source())
    assert f"{learn.code_fingerprint()} ({len(specs)} runs{'; ' + source if source else ''})" in table
    assert "different code" not in table
    png = out / "curves_SparseInvertedDoublePendulum-v5.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    diagnostics = (out / "diagnostics.md").read_text()
    assert all(f"## {SMOKE.envs[0].env_id}, {m} (seeds: 2)" in diagnostics for m in METHODS if m != "sac")
    assert ", sac (" not in diagnostics
    zoo = sorted(p.relative_to(out / report.ZOO_DIR) for p in (out / report.ZOO_DIR).rglob("evaluations.npz"))
    assert zoo == sorted(Path(s.method, f"{s.env_id}_{s.seed}", "evaluations.npz") for s in specs)

    # A restart finds every run finished and runs nothing.
    stamps = {s.relpath: (out / s.relpath / "eval.csv").stat().st_mtime_ns for s in specs}
    capsys.readouterr()
    assert learn.main(["--preset", "smoke", "--out", str(out), "--workers", "1", "--no-aggregate"]) == 0
    assert f"{len(specs)} already finished, 0 to run" in capsys.readouterr().out
    assert stamps == {s.relpath: (out / s.relpath / "eval.csv").stat().st_mtime_ns for s in specs}
    # sweep.json names the last command and keeps every earlier one that ran into the folder.
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["command"].endswith("--no-aggregate") and sweep["runs"] == len(specs) and sweep["preset"] == "smoke"
    assert [h["command"] for h in sweep["history"]] == [
        f"python -m sb3_vsmbrl.benchmark learn --preset smoke --out {out} --workers 1",
        f"python -m sb3_vsmbrl.benchmark learn --preset smoke --out {out} --workers 1 --no-aggregate",
    ]


def test_sweep_json_from_before_the_history_becomes_its_first_entry(tmp_path):
    path = tmp_path / "sweep.json"
    path.write_text(json.dumps({"command": "python -m sb3_vsmbrl.benchmark learn --preset cpu", "preset": "cpu", "runs": 70}))
    learn._record_command(path, "python -m sb3_vsmbrl.benchmark learn --preset cpu --seeds 2", "cpu", 35)
    sweep = json.loads(path.read_text())
    assert sweep["command"].endswith("--seeds 2") and sweep["runs"] == 35
    assert [(h["command"][-9:], h["runs"]) for h in sweep["history"]] == [("reset cpu", 70), ("--seeds 2", 35)]
    assert "started_at" in sweep["history"][1]


@pytest.mark.skipif(importlib.util.find_spec("fcntl") is None, reason="the lock needs fcntl")
def test_sweep_json_keeps_every_command_of_sweeps_started_at_once(tmp_path):
    # Sweeps started into one --out at the same moment: each read-modify-write holds the lock, so none is lost.
    path = tmp_path / "sweep.json"
    commands = [f"python -m sb3_vsmbrl.benchmark learn --preset cpu --seeds {k}" for k in range(40)]
    ctx = multiprocessing.get_context("fork")
    with ctx.Pool(4) as pool:
        pool.starmap(learn._record_command, [(path, c, "cpu", 7) for c in commands])
    sweep = json.loads(path.read_text())
    assert sorted(h["command"] for h in sweep["history"]) == sorted(commands)
    assert not list(tmp_path.glob("*.tmp"))


def test_a_corrupt_sweep_json_is_kept_aside_not_dropped(tmp_path, capsys):
    path = tmp_path / "sweep.json"
    path.write_text('{"command": "python -m sb3_vsmbrl.benchmark learn --preset cpu", "history": [{"comm')
    learn._record_command(path, "python -m sb3_vsmbrl.benchmark learn --preset cpu --seeds 2", "cpu", 35)
    assert [h["command"][-9:] for h in json.loads(path.read_text())["history"]] == ["--seeds 2"]
    (kept,) = tmp_path.glob("sweep.json.corrupt-*")
    assert kept.read_text().endswith('[{"comm')
    assert f"kept as {kept}" in capsys.readouterr().err


def test_changed_settings_rerun_and_failures_are_recorded(tmp_path, monkeypatch):
    spec = make_spec(SMOKE, SMOKE.envs[0], "sac", 0)
    assert run_sweep([spec], tmp_path, report=lambda _: None)["finished"] == [spec]
    assert run_sweep([spec], tmp_path, report=lambda _: None)["skipped"] == [spec]
    # Another budget is another run: its settings no longer match the finished one's fingerprint.
    longer = make_spec(SMOKE, SMOKE.envs[0], "sac", 0, n_timesteps=300)
    assert longer.relpath == spec.relpath and longer.fingerprint() != spec.fingerprint()
    assert not learn.is_done(tmp_path / longer.relpath, longer)
    # A log cut short beside a finished run's marker does not count as finished.
    log = tmp_path / spec.relpath / "eval.csv"
    log.write_text("\n".join(log.read_text().splitlines()[:-1]) + "\n")
    assert not learn.is_done(tmp_path / spec.relpath, spec)

    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(learn, "run_job", broken)
    status = run_sweep([longer], tmp_path, report=lambda _: None)
    assert status["failed"] == [longer]
    assert "RuntimeError: boom" in (tmp_path / longer.relpath / "error.txt").read_text()


def test_sweep_on_local_ray_instance(tmp_path):
    pytest.importorskip("ray")
    specs = [make_spec(SMOKE, SMOKE.envs[0], m, 0) for m in ("sac", "value_sum-ensemble")]
    # One Ray worker runs both jobs: a second worker would pay a second cold start of torch for no gain here.
    status = run_sweep(specs, tmp_path, workers=1, ray_address="local", report=lambda _: None)
    assert sorted(s.method for s in status["finished"]) == ["sac", "value_sum-ensemble"] and not status["failed"]
    for spec in specs:
        assert learn.is_done(tmp_path / spec.relpath, spec)
        assert len(_rows(tmp_path / spec.relpath / "eval.csv")) == 3


def test_methods_and_specs_follow_the_yaml():
    assert parse_method("sac") == ("sac", None, None)
    assert parse_method("reward_value-simulator") == ("vsmbrl", "reward_value", "simulator")
    with pytest.raises(ValueError, match="unknown method"):
        parse_method("value_sum-oracle")
    cpu = PRESETS["cpu"]
    ensemble = make_spec(cpu, cpu.envs[0], "value_sum-ensemble", 3)
    assert ensemble.n_timesteps == cpu.envs[0].n_timesteps and ensemble.seed == 3
    assert ensemble.kwargs["scoring"] == "value_sum" and ensemble.kwargs["dynamics"] == "ensemble"
    assert ensemble.kwargs["dynamics_kwargs"]["n_members"] == 7 and ensemble.kwargs["tau"] == 0.002
    simulator = make_spec(cpu, cpu.envs[0], "reward_sum-simulator", 0)
    assert "dynamics_kwargs" not in simulator.kwargs  # the ensemble's settings mean nothing to the simulator
    sac = make_spec(cpu, cpu.envs[0], "sac", 0)
    assert sac.algo == "sac" and "n_trajectories" not in sac.kwargs and sac.kwargs["policy_kwargs"] == {"net_arch": [256, 256]}
    # The paper preset keeps the YAML budgets.
    paper = PRESETS["paper"]
    assert make_spec(paper, paper.envs[3], "sac", 0).n_timesteps == 1_000_000


def test_yaml_keys_the_harness_cannot_honour_are_refused(monkeypatch):
    original = specs.load_hyperparams
    monkeypatch.setattr(specs, "load_hyperparams", lambda algo, env_id: {**original(algo, env_id), "normalize": True})
    with pytest.raises(ValueError, match="normalize"):
        make_spec(SMOKE, SMOKE.envs[0], "sac", 0)


def test_cli_filters_and_dispatch(tmp_path, capsys):
    args = learn.build_parser().parse_args(["--dynamics", "simulator", "--scorings", "value_sum,reward_sum"])
    assert learn.select_methods(args) == ["sac", "value_sum-simulator", "reward_sum-simulator"]
    args = learn.build_parser().parse_args(["--dynamics", "ensemble", "--no-sac"])
    assert learn.select_methods(args) == ["value_sum-ensemble", "reward_value-ensemble", "reward_sum-ensemble"]
    assert bench_main.main([]) == 2 and bench_main.main(["fast"]) == 2
    capsys.readouterr()
    for flag in ("--help", "-h"):
        assert bench_main.main([flag]) == 0
        assert "learn" in capsys.readouterr().out
    assert bench_main.main(["learn", "--preset", "smoke", "--list", "--seeds", "5", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == len(METHODS) and all(line.startswith("todo") and "seed 5" in line for line in lines)


def _curve(method, seed, returns, steps=(0, 50, 100)):
    # Any variant a test names is a harmless one.
    variant = learn.split_variant(method)[1]
    spec = make_spec(SMOKE, SMOKE.envs[0], method, seed, n_timesteps=steps[-1], variants={variant: {"tau": 0.01}})
    return report.Curve(spec, np.array(steps, dtype=float), np.array(returns, dtype=float), 1.0)


def test_aggregates_are_the_closed_form_values(tmp_path):
    # A straight line from 0 to 100 has mean value 50; a step to 100 after the first interval has 75.
    assert report.normalized_auc(np.array([0.0, 10.0]), np.array([0.0, 100.0])) == pytest.approx(50.0)
    assert report.normalized_auc(np.array([0.0, 50.0, 100.0]), np.array([0.0, 100.0, 100.0])) == pytest.approx(75.0)
    curves = [
        _curve("sac", 0, [0, 10, 20]),
        _curve("sac", 1, [0, 30, 40]),
        _curve("value_sum-ensemble", 0, [0, 100, 100]),
        _curve("value_sum-ensemble", 1, [0, 100, 300]),
    ]
    by_method = {s.method: s for s in report.summarize(curves)}
    sac, vs = by_method["sac"], by_method["value_sum-ensemble"]
    assert (sac.final_mean, sac.final_std) == pytest.approx((30.0, math.sqrt(200.0)))  # ddof=1 over 2 seeds
    assert (vs.final_mean, vs.final_std) == pytest.approx((200.0, math.sqrt(20000.0)))
    assert vs.auc_mean == pytest.approx((75.0 + 125.0) / 2) and sac.n_seeds == 2 and sac.steps == 100
    # The paper's numbers, when a file gives them, sit beside ours with their own budget.
    paper = tmp_path / "paper.yml"
    paper.write_text(
        "source: test\nentries:\n  SparseInvertedDoublePendulum-v5:\n    value_sum: {mean: 9000, std: 12.5, steps: 1000000}\n"
    )
    table = "\n".join(report.markdown_table(list(by_method.values()), "final", report.load_paper_results(paper)))
    assert f"| {SMOKE.envs[0].env_id} | 100 | 1M | 2 | 30.0 ± 14.1 | n/a (not found) |" in table  # SAC: no paper entry
    assert "| 200.0 ± 141.4 | 9000.0 ± 12.5 |" in table
    assert table.count("not run") == 2  # reward_sum and reward_value were not in this sweep
    # Runs logged without the actor-alone column aggregate to n/a there, not to a number.
    policy_table = "\n".join(report.markdown_table([sac, vs], "policy", None))
    assert math.isnan(vs.policy_mean) and "| n/a |" in policy_table
    png = report.plot_curves(curves, SMOKE.envs[0].env_id, tmp_path / "c.png")
    assert png.stat().st_size > 10_000


def _our_cells(table):
    """The numbers of a table.md's rows, without the paper's columns and the orders (exact ties now read "=")."""
    rows, keep = [], None
    for line in table.splitlines():
        if line.startswith("| Env |"):
            cells = line.strip("|").split("|")
            keep = [i for i, c in enumerate(cells) if "paper" not in c and "order" not in c]
        if line.startswith("| ") and keep is not None:
            cells = line.strip("|").split("|")
            rows.append([cells[i].strip() for i in keep])
    return rows


def test_the_committed_cpu_sweep_rebuilds_its_table(tmp_path):
    # docs/benchmarks.md quotes the d4a2adb sweep from the logs committed beside it. The runs are rebuilt with the
    # settings their own done.json records, so that today's presets, YAML and defaults may change: all 70 runs of the
    # 2-seed table must be there, and aggregating them must give the committed summary byte for byte and the committed
    # tables' numbers (the table has had the paper's columns since, and marks exact ties in the orders).
    committed = Path(__file__).resolve().parents[1] / "docs" / "benchmarks" / "cpu-d4a2adb"
    shutil.copytree(committed / "runs", tmp_path / "runs")
    summary = _rows(committed / "summary.csv")
    envs = list(dict.fromkeys(r["env_id"] for r in summary))
    recorded = learn.recorded_specs(tmp_path, envs)
    two_seeds = [s for s in recorded if s.seed in (0, 1)]
    assert {(s.env_id, s.method, s.seed) for s in two_seeds} == {
        (r["env_id"], r["method"], seed) for r in summary for seed in (0, 1)
    } and len(two_seeds) == 5 * 7 * 2
    assert all(learn.is_done(tmp_path / s.relpath, s) for s in recorded)  # every recorded fingerprint still matches
    report.aggregate(tmp_path, two_seeds, iqm_reps=200)
    assert (tmp_path / "summary.csv").read_text() == (committed / "summary.csv").read_text()
    # Runs of that code wrote neither diagnostics.csv nor evaluations.npz: no table or tree of them, and no error.
    assert not (tmp_path / "diagnostics.md").exists() and not (tmp_path / report.ZOO_DIR).exists()
    rebuilt, before = _our_cells((tmp_path / "table.md").read_text()), _our_cells((committed / "table.md").read_text())
    assert len(rebuilt) == len(before) == 3 * 2 * (1 + 5) and rebuilt == before
    # The third seed's table: the two double pendulums, SAC and the simulator, seeds 0-2.
    three = tmp_path / "three"
    shutil.copytree(committed / "runs", three / "runs")
    pendulums = ("InvertedDoublePendulum-v5", "SparseInvertedDoublePendulum-v5")
    specs = [s for s in recorded if s.env_id in pendulums and (s.method == "sac" or s.method.endswith("-simulator"))]
    assert len(specs) == 2 * 4 * 3
    report.aggregate(three, specs, iqm_reps=200)
    rebuilt = _our_cells((three / "table.md").read_text())
    assert rebuilt == _our_cells((committed / "table_double_pendulums_simulator_3_seeds.md").read_text()) and rebuilt


def test_variants_are_methods_of_their_own():
    variants = dict(
        [
            learn.parse_variant('d1off={"imagined_updates_per_step": 0}'),
            learn.parse_variant('fit500={"dynamics_kwargs": {"updates_per_fit": 500}, "horizon": 3}'),
        ]
    )
    args = learn.build_parser().parse_args(["--methods", "sac,value_sum-ensemble,reward_sum-simulator+d1off"])
    assert learn.select_methods(args, ["d1off", "fit500"]) == [
        "sac",
        "value_sum-ensemble",
        "value_sum-ensemble+d1off",
        "value_sum-ensemble+fit500",
        "reward_sum-simulator+d1off",  # named alone: stays alone
    ]
    assert parse_method("value_sum-ensemble+fit500") == parse_method("value_sum-ensemble")
    specs = plan_runs(SMOKE, methods=["value_sum-ensemble", "value_sum-ensemble+fit500"], seeds=[0], variants=variants)
    plain, fit500 = specs
    assert fit500.relpath == Path("runs", SMOKE.envs[0].env_id, "value_sum-ensemble+fit500", "seed0")
    assert fit500.fingerprint() != plain.fingerprint() and fit500.algo == "vsmbrl"
    # The variant's dynamics_kwargs are merged key by key into the preset's, not put in their place.
    assert fit500.kwargs["dynamics_kwargs"] == {**plain.kwargs["dynamics_kwargs"], "updates_per_fit": 500}
    assert fit500.kwargs["horizon"] == 3 and plain.kwargs["horizon"] == 2
    assert {k: v for k, v in fit500.kwargs.items() if k not in ("dynamics_kwargs", "horizon")} == {
        k: v for k, v in plain.kwargs.items() if k not in ("dynamics_kwargs", "horizon")
    }
    d1off = make_spec(SMOKE, SMOKE.envs[0], "reward_value-simulator+d1off", 1, variants=variants)
    assert d1off.kwargs["imagined_updates_per_step"] == 0 and "dynamics_kwargs" not in d1off.kwargs


@pytest.mark.parametrize(
    "text, message",
    [
        ("d1off={imagined_updates_per_step: 0}", "'d1off': bad JSON"),
        ("d1off=[1, 2]", "'d1off': the JSON must be an object"),
        ('d1off={"dynamics_kwargs": 3}', "'d1off': dynamics_kwargs must be an object"),
        ('no name={"horizon": 3}', "write NAME=JSON"),
        ('{"horizon": 3}', "write NAME=JSON"),
    ],
)
def test_bad_variants_are_errors_naming_them(text, message):
    with pytest.raises(ValueError, match=message):
        learn.parse_variant(text)


def test_variant_settings_are_checked_against_the_constructors(capsys):
    typo = {"typo": {"imagined_update_per_step": 0}}
    with pytest.raises(ValueError, match=r"--variant 'typo': \['imagined_update_per_step'\]"):
        make_spec(SMOKE, SMOKE.envs[0], "value_sum-ensemble+typo", 0, variants=typo)
    with pytest.raises(ValueError, match=r"--variant 'sc': \['scoring'\]"):
        make_spec(SMOKE, SMOKE.envs[0], "value_sum-ensemble+sc", 0, variants={"sc": {"scoring": "reward_sum"}})
    fit = {"fit": {"dynamics_kwargs": {"updates_per_fit": 10}}}
    with pytest.raises(ValueError, match=r"--variant 'fit': dynamics_kwargs \['updates_per_fit'\] .* SimulatorModel"):
        make_spec(SMOKE, SMOKE.envs[0], "value_sum-simulator+fit", 0, variants=fit)
    with pytest.raises(ValueError, match="no variant 'fit'; define it with --variant fit=JSON"):
        make_spec(SMOKE, SMOKE.envs[0], "value_sum-ensemble+fit", 0)
    with pytest.raises(ValueError, match="SAC has no variants"):
        parse_method("sac+fit")
    # On the command line the same errors end the command before any run starts.
    with pytest.raises(SystemExit, match="learn: --variant 'fit': dynamics_kwargs"):
        learn.main(["--preset", "smoke", "--list", "--variant", 'fit={"dynamics_kwargs": {"updates_per_fit": 10}}'])
    with pytest.raises(SystemExit, match="learn: --variant 'd1' is given twice"):
        learn.main(["--preset", "smoke", "--list", "--variant", "d1={}", "--variant", "d1={}"])


def test_variants_on_the_command_line_list_and_aggregate(tmp_path, capsys):
    argv = ["--preset", "smoke", "--list", "--seeds", "0", "--out", str(tmp_path), "--dynamics", "ensemble"]
    assert learn.main([*argv, "--variant", 'd1off={"imagined_updates_per_step": 0}']) == 0
    listed = [line.split()[2] for line in capsys.readouterr().out.strip().splitlines()]
    assert listed == [
        "sac",
        "value_sum-ensemble",
        "value_sum-ensemble+d1off",
        "reward_value-ensemble",
        "reward_value-ensemble+d1off",
        "reward_sum-ensemble",
        "reward_sum-ensemble+d1off",
    ]
    # In the table a variant is a row of its own under its env's; in summary.csv, rows of its own methods.
    curves = [
        _curve("sac", 0, [0, 10, 20]),
        _curve("value_sum-ensemble", 0, [0, 100, 100]),
        _curve("value_sum-ensemble+d1off", 0, [0, 50, 60]),
    ]
    table = "\n".join(report.markdown_table(report.summarize(curves), "final", report.PaperResults(None, None, {})))
    env_id = SMOKE.envs[0].env_id
    assert f"| {env_id} | 100 | n/a | 1 | 20.0 | n/a (not found) | not run |" in table
    assert f"| {env_id} +d1off | 100 | - | 1 | - | - | not run | - | not run | - | 60.0 | - | - | - |" in table
    png = report.plot_curves(curves, env_id, tmp_path / "c.png")
    assert png.stat().st_size > 10_000


def _start_time(pid):
    """When process ``pid`` started (psutil when installed, else /proc), or None when it is gone or a zombie."""
    try:
        import psutil
    except ImportError:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()  # state, ppid, ...
        except OSError:
            return None
        return None if fields[0] in ("Z", "X") else float(fields[19])
    try:
        process = psutil.Process(pid)
        return None if process.status() == psutil.STATUS_ZOMBIE else process.create_time()
    except psutil.NoSuchProcess:
        return None


def _descendants(pid):
    """``{pid: start time}`` of every live process below ``pid``; the start time tells a reused pid apart."""
    parents = {}
    for entry in Path("/proc").iterdir():
        try:
            parents[int(entry.name)] = int((entry / "stat").read_text().rpartition(")")[2].split()[1])
        except (ValueError, OSError):
            continue
    found, frontier = {}, [pid]
    while frontier:
        parent = frontier.pop()
        for child in [c for c, p in parents.items() if p == parent]:
            frontier.append(child)
            found[child] = _start_time(child)
    return {pid: start for pid, start in found.items() if start is not None}


def _alive(processes):
    return [pid for pid, start in processes.items() if _start_time(pid) == start]


@pytest.mark.timeout(120)
def test_a_stop_signal_ends_the_workers_and_leaves_runs_finished_or_redoable(tmp_path, monkeypatch):
    # The smoke sweep on two workers, stopped by SIGTERM once a run has finished while others are running: the
    # parent must exit promptly, with no worker left behind, and every run be finished or redone by a restart.
    out = tmp_path / "sweep"
    command = [sys.executable, "-m", "sb3_vsmbrl.benchmark", "learn", "--preset", "smoke", "--workers", "2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # The log is a file, not a pipe: workers that outlived the parent would hold a pipe open.
    log = open(tmp_path / "log.txt", "w")
    parent = subprocess.Popen([*command, "--out", str(out), "--no-aggregate"], env=env, stdout=log, stderr=log)
    children = {}
    try:
        deadline = time.monotonic() + 180  # generous: a loaded machine starts the workers slowly
        while not any(out.glob("runs/*/*/*/done.json")):
            assert parent.poll() is None and time.monotonic() < deadline, "the sweep ended before a run finished"
            time.sleep(0.1)
        children = _descendants(parent.pid)
        assert len(children) >= 2  # the two workers (and multiprocessing's resource tracker)
        parent.send_signal(signal.SIGTERM)
        start = time.monotonic()
        assert parent.wait(timeout=45) == 128 + signal.SIGTERM and time.monotonic() - start < 30
        assert "stopped by SIGTERM" in (tmp_path / "log.txt").read_text()
        deadline = time.monotonic() + 10  # orphans get reaped by init: give it a moment
        while _alive(children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _alive(children) == []
    finally:
        if parent.poll() is None:
            parent.kill()
        for pid in _alive(children):
            os.kill(pid, signal.SIGKILL)
        log.close()

    specs = plan_runs(SMOKE)
    finished = [s for s in specs if learn.is_done(out / s.relpath, s)]
    assert 1 <= len(finished) < len(specs)
    for spec in specs:
        if spec not in finished:
            assert not (out / spec.relpath / "done.json").exists()  # redoable: no marker of any settings
    # A restart runs exactly the unfinished runs.
    ran = []
    monkeypatch.setattr(learn, "run_job", lambda spec, run_dir, threads, checkpoints: ran.append(spec) or {})
    monkeypatch.setattr(learn, "_finish", lambda *args: None)
    run_sweep(specs, out, workers=1, report=lambda _: None)
    assert ran == [s for s in specs if s not in finished]


def _finished_run(out, spec, rows=None, **files):
    """A run folder as a finished run leaves it, written directly (no training); ``files``: write_run's
    ``diagnostics`` and ``evaluations``."""
    steps = range(0, spec.n_timesteps + 1, spec.eval_freq)
    rows = rows or [dict.fromkeys(learn.EVAL_FIELDS, 1.5) | {"timesteps": t} for t in steps]
    done = {"fingerprint": spec.fingerprint(), "spec": asdict(spec), "wall_time_s": 2.0}
    learn.write_run(out / spec.relpath, rows, done, **files)


def _edit_csv(run_dir, edit):
    path = run_dir / "eval.csv"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(edit(lines)) + "\n")


CORRUPTIONS = {
    "renamed header": lambda d: _edit_csv(d, lambda ls: [ls[0].replace("return_mean,", "return,", 1), *ls[1:]]),
    "done.json holds []": lambda d: (d / "done.json").write_text("[]"),
    "done.json cut short": lambda d: (d / "done.json").write_text('{"fingerprint": "'),
    "done.json wall time a string": lambda d: (d / "done.json").write_text(
        json.dumps({**json.loads((d / "done.json").read_text()), "wall_time_s": "soon"})
    ),
    "non-number in the middle": lambda d: _edit_csv(d, lambda ls: [*ls[:2], ls[2].replace("1.5", "abc", 1), *ls[3:]]),
    "nan in the middle": lambda d: _edit_csv(d, lambda ls: [*ls[:2], ls[2].replace("1.5", "nan", 1), *ls[3:]]),
    "short last row": lambda d: _edit_csv(d, lambda ls: [*ls[:-1], ",".join(ls[-1].split(",")[:3])]),
    "long last row": lambda d: _edit_csv(d, lambda ls: [*ls[:-1], ls[-1] + ",7"]),
    "header only": lambda d: _edit_csv(d, lambda ls: ls[:1]),
    "steps out of order": lambda d: _edit_csv(d, lambda ls: [ls[0], ls[2], ls[1], *ls[3:]]),
    "not text": lambda d: (d / "eval.csv").write_bytes(b"\xff\xfe\x00\x00garbage"),
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_corrupt_run_is_unfinished_listed_as_todo_skipped_and_redone(tmp_path, capsys, monkeypatch, corruption):
    out = tmp_path / "sweep"
    spec, other = (make_spec(SMOKE, SMOKE.envs[0], "sac", seed) for seed in (0, 1))
    for s in (spec, other):
        _finished_run(out, s)
    assert learn.is_done(out / spec.relpath, spec)
    CORRUPTIONS[corruption](out / spec.relpath)
    assert not learn.is_done(out / spec.relpath, spec) and learn.is_done(out / other.relpath, other)
    with pytest.raises(learn.BadRun):
        learn.load_run(out / spec.relpath, spec)

    # --list shows it as not done, and why.
    assert learn.main(["--preset", "smoke", "--list", "--methods", "sac", "--out", str(out)]) == 0
    listed = capsys.readouterr().out.strip().splitlines()
    assert listed[0].startswith("todo") and "(" in listed[0] and listed[1].startswith("done")
    # The aggregate leaves it out with a warning, and says so in the table.
    with pytest.warns(UserWarning, match="left out as not finished"):
        report.aggregate(out, [spec, other])
    summary = _rows(out / "summary.csv")
    assert [(r["method"], r["n_seeds"]) for r in summary] == [("sac", "1")]
    assert f"- {spec.env_id} sac seed 0 (" in (out / "table.md").read_text()
    # A sweep redoes it, and it alone.
    ran = []
    monkeypatch.setattr(learn, "run_job", lambda s, run_dir, threads, checkpoints: ran.append(s) or {})
    monkeypatch.setattr(learn, "_finish", lambda *args: None)
    run_sweep([spec, other], out, report=lambda _: None)
    assert ran == [spec]


def test_records_copied_without_their_runs_folder_stop_the_sweep_before_it_reruns_them(tmp_path, monkeypatch):
    """Finished runs copied into ``OUT/ENV/...`` rather than ``OUT/runs/ENV/...`` would all run again: the sweep (and
    ``--list``, ``--aggregate-only``) says where they belong instead, runs nothing, and once they are moved it skips
    them."""
    out = tmp_path / "sweep"
    specs = [make_spec(SMOKE, SMOKE.envs[0], "sac", seed) for seed in (0, 1)]
    for spec in specs:
        _finished_run(tmp_path / "records", spec)
    shutil.copytree(tmp_path / "records" / "runs", out)  # one level too high
    ran = []
    monkeypatch.setattr(learn, "run_job", lambda s, run_dir, threads, checkpoints: ran.append(s) or {})
    monkeypatch.setattr(learn, "_finish", lambda *args: None)
    argv = ["--preset", "smoke", "--methods", "sac", "--seeds", "0,1", "--envs", SMOKE.envs[0].env_id, "--out", str(out)]
    with pytest.raises(SystemExit, match=r"2 finished runs of this sweep lie in .*mv "):
        learn.main([*argv, "--no-aggregate"])
    for mode in ("--list", "--aggregate-only"):  # neither may call them todo or leave them out of the tables
        with pytest.raises(SystemExit, match=r"2 finished runs of this sweep lie in .*mv "):
            learn.main([*argv, mode])
    assert ran == [] and learn.misplaced_runs(out, specs) == specs
    (out / "runs").mkdir()
    shutil.move(out / SMOKE.envs[0].env_id, out / "runs")
    assert learn.misplaced_runs(out, specs) == []
    assert learn.main([*argv, "--no-aggregate"]) == 0 and ran == []  # both skipped as finished


def test_the_paper_table_ships_with_the_package_and_fills_the_paper_columns(tmp_path, capsys):
    paper = report.load_paper_results(report.PAPER_TABLE)
    assert paper.model == "simulator" and paper.source.startswith("Raisi et al., arXiv 2209.08169, Table I")
    # Nine envs of Table I, each with its three scorings (Sum-Val, Sum-R-Val, Sum-R) and no SAC row.
    assert len(paper.entries) == 9 and all(set(cells) == set(learn.SCORINGS) for cells in paper.entries.values())
    assert paper.entries["Hopper-v5"]["value_sum"] == {"mean": 3427, "std": 59, "steps": 1_000_000}
    shared = Path(__file__).resolve().parents[2] / "shared" / "paper" / "table1.yml"
    if shared.is_file():  # the copy holds the same numbers as the project's record of the paper
        assert report.load_paper_results(shared).entries == paper.entries
    # setup.cfg ships it in the wheel.
    import configparser
    import fnmatch

    config = configparser.ConfigParser()
    config.read(Path(__file__).resolve().parents[1] / "setup.cfg")
    patterns = [g.strip() for g in config["options.package_data"]["sb3_vsmbrl"].split(",")]
    assert any(fnmatch.fnmatch("benchmark/paper_table1.yml", g) for g in patterns), patterns

    # The default of --paper-results: a sweep's table has the paper's numbers beside ours, its budgets beside ours.
    out = tmp_path / "sweep"
    env_id = SMOKE.envs[0].env_id  # SparseInvertedDoublePendulum-v5: in Table I
    specs = [make_spec(SMOKE, SMOKE.envs[0], m, 0) for m in ("sac", "value_sum-simulator", "value_sum-ensemble")]
    for spec in specs:
        _finished_run(out, spec)
    argv = ["--preset", "smoke", "--seeds", "0", "--methods", "sac,value_sum-simulator,value_sum-ensemble", "--out", str(out)]
    assert learn.main([*argv, "--aggregate-only"]) == 0
    table = (out / "table.md").read_text()
    assert "Paper numbers: Raisi et al., arXiv 2209.08169, Table I" in table
    assert "**Our budgets are up to 6250x smaller than the paper's**" in table  # 160 steps against 1M
    # Beside the simulator's columns, the paper's numbers as they are; beside the ensemble's, marked with its model.
    simulator_row = (
        f"| {env_id} | 160 | 1M | 1 | 1.5 | n/a (not found) | not run | 69.0 ± 11.2 | not run | 62.0 ± 10.9 | 1.5 |"
    )
    assert f"{simulator_row} 325.0 ± 39.0 | - | value_sum > reward_sum > reward_value |" in table
    assert "| 1.5 | 325.0 ± 39.0 (simulator) | - | value_sum > reward_sum > reward_value |" in table
    assert learn.main([*argv, "--aggregate-only", "--paper-results", "none"]) == 0
    table = (out / "table.md").read_text()
    assert "(paper)" not in table and "No paper numbers" in table


def test_paper_entries_of_a_full_method_name_and_of_several_budgets(tmp_path):
    paper = tmp_path / "paper.yml"
    paper.write_text(
        "source: test\nmodel: simulator\nentries:\n  SparseInvertedDoublePendulum-v5:\n"
        "    value_sum-ensemble: {mean: 50, steps: 200000}\n    value_sum: {mean: 60, std: 1, steps: 1000000}\n"
        "    reward_sum: {mean: 70, std: 2, steps: 500000}\n"
    )
    summaries = report.summarize([_curve("value_sum-ensemble", 0, [0, 1, 2]), _curve("value_sum-simulator", 0, [0, 1, 3])])
    table = "\n".join(report.markdown_table(summaries, "final", report.load_paper_results(paper)))
    ensemble, simulator = (line for line in table.splitlines() if line.startswith("| Sparse"))
    # The ensemble's own entry wins over the scoring's, unmarked; the scoring's entry is marked with the paper's model.
    assert ensemble.endswith(
        "| 200k/500k | 1 | not run | n/a (not found) | not run | 70.0 ± 2.0 @ 500k (simulator) | "
        "not run | n/a (not found) | 2.0 | 50.0 @ 200k | - | reward_sum > value_sum |"
    )
    assert simulator.endswith(
        "| 500k/1M | 1 | not run | n/a (not found) | not run | 70.0 ± 2.0 @ 500k | "
        "not run | n/a (not found) | 3.0 | 60.0 ± 1.0 @ 1M | - | reward_sum > value_sum |"
    )
    bad = tmp_path / "bad.yml"
    bad.write_text("model: oracle\nentries: {}\n")
    with pytest.raises(ValueError, match="model 'oracle'"):
        report.load_paper_results(bad)


def test_recorded_runs_aggregate_with_their_own_settings(tmp_path, capsys):
    out = tmp_path / "sweep"
    variants = {"d1off": {"imagined_updates_per_step": 0}}
    methods = ("value_sum-ensemble+d1off", "sac", "value_sum-ensemble")
    specs = [make_spec(SMOKE, SMOKE.envs[0], m, seed, variants=variants) for seed in (1, 0) for m in methods]
    # One run of other settings than today's: --recorded takes it as it was run.
    specs.append(make_spec(SMOKE, SMOKE.envs[0], "reward_sum-simulator", 0, n_timesteps=240))
    for spec in specs:
        _finished_run(out, spec)
    (out / "runs" / "Bogus-v0" / "sac" / "seed0").mkdir(parents=True)
    (out / "runs" / "Bogus-v0" / "sac" / "seed0" / "done.json").write_text("[]")
    with pytest.warns(UserWarning, match="Bogus-v0.*no settings"):
        recorded = learn.recorded_specs(out)
    assert [(s.method, s.seed) for s in recorded] == [
        ("sac", 0),
        ("value_sum-ensemble", 0),
        ("value_sum-ensemble+d1off", 0),
        ("reward_sum-simulator", 0),
        ("sac", 1),
        ("value_sum-ensemble", 1),
        ("value_sum-ensemble+d1off", 1),
    ]
    assert learn.main(["--preset", "smoke", "--out", str(out), "--recorded", "--list", "--seeds", "0"]) == 0
    listed = capsys.readouterr().out.strip().splitlines()
    assert len(listed) == 4 and all(line.startswith("done") for line in listed) and "240 steps" in listed[-1]
    assert learn.main(["--preset", "smoke", "--out", str(out), "--recorded", "--aggregate-only", "--no-sac"]) == 0
    assert [(r["method"], r["steps"]) for r in _rows(out / "summary.csv")] == [
        ("value_sum-ensemble", "160"),
        ("value_sum-ensemble+d1off", "160"),
        ("reward_sum-simulator", "240"),
    ]
    with pytest.raises(SystemExit, match="--recorded goes with --aggregate-only or --list"):
        learn.main(["--preset", "smoke", "--out", str(out), "--recorded"])


def _smoke_run(out, method, seed, returns, diagnostics=None):
    """A finished smoke run (steps 0, 80, 160, two episodes each) whose episodes are ``returns[t] - 1`` and
    ``returns[t] + 1``, its actor alone 1 below; with ``diagnostics`` ({column: three values}) for VSMBRL."""
    spec = make_spec(SMOKE, SMOKE.envs[0], method, seed, variants={learn.split_variant(method)[1]: {"tau": 0.01}})
    steps = [0, 80, 160]
    episodes = [[r - 1.0, r + 1.0] for r in returns]
    rows = [
        dict.fromkeys(learn.EVAL_FIELDS, 1.0) | {"timesteps": t, "return_mean": r, "policy_return_mean": r - 1.0}
        for t, r in zip(steps, returns, strict=True)
    ]
    evaluations = {
        "timesteps": steps,
        "results": episodes,
        "ep_lengths": [[10, 20]] * 3,
        "policy_results": [[e - 1.0 for e in pair] for pair in episodes],
    }
    diag = None
    if diagnostics is not None:
        diag = [{"timesteps": t, **{k: v[i] for k, v in diagnostics.items()}} for i, t in enumerate(steps)]
    _finished_run(out, spec, rows, diagnostics=diag, evaluations=evaluations)
    return spec


def test_diagnostics_of_one_evaluation_and_their_table_over_seeds(tmp_path):
    # The share is that evaluation's: the plans and overrides between the two readings, not the run's totals.
    before = {"deterministic_plans": 10.0, "mean_overridden": 4.0, "critic_loss": 0.5, "calls": 50.0}
    after = {"deterministic_plans": 30.0, "mean_overridden": 9.0, "critic_loss": 0.5, "calls": 70.0, "model_val_mse": 0.25}
    row = learn._diagnostics_row(80, before, after)
    assert set(row) == set(learn.DIAGNOSTIC_FIELDS) and row["timesteps"] == 80
    assert row["override_share"] == pytest.approx(5 / 20) and row["eval_plans"] == 20.0 and row["calls"] == 70.0
    assert row["model_val_mse"] == 0.25 and row["imagined_critic_loss"] is None  # absent: an empty cell
    assert learn._diagnostics_row(0, {}, {})["override_share"] is None  # an evaluation without a plan has no share

    out = tmp_path / "sweep"
    specs = [
        _smoke_run(out, "sac", 0, [1.0, 2.0, 3.0]),
        _smoke_run(
            out,
            "value_sum-ensemble",
            0,
            [1.0, 5.0, 9.0],
            {"model_val_mse": [None, 0.2, 0.1], "override_share": [None, 0.5, 0.25], "critic_loss": [None, 2.0, 1.0]},
        ),
        _smoke_run(
            out,
            "value_sum-ensemble",
            1,
            [1.0, 7.0, 9.0],
            {"model_val_mse": [None, 0.4, None], "override_share": [None, 0.1, 0.75], "critic_loss": [None, 4.0, 3.0]},
        ),
    ]
    assert _rows(out / specs[1].relpath / "diagnostics.csv")[0]["model_val_mse"] == ""
    assert not (out / specs[0].relpath / "diagnostics.csv").exists()
    report.aggregate(out, specs)
    table = (out / "diagnostics.md").read_text()
    assert f"## {SMOKE.envs[0].env_id}, value_sum-ensemble (seeds: 2)" in table and ", sac (" not in table
    # Mean over the seeds that have a number; "-" where none has (no fit yet, no plan, no imagined update logged).
    assert "| 0 | - | - | - | - | +1.0 |" in table
    assert "| 80 | 0.3 | 30.0% | 3 | - | +1.0 |" in table
    assert "| 160 | 0.1 | 50.0% | 2 | - | +1.0 |" in table


def test_optional_files_that_do_not_match_are_left_out_and_the_run_still_counts(tmp_path):
    out = tmp_path / "sweep"
    spec = _smoke_run(out, "value_sum-ensemble", 0, [1.0, 2.0, 3.0], {"critic_loss": [1.0, 2.0, 3.0]})
    other = _smoke_run(out, "value_sum-ensemble", 1, [1.0, 2.0, 3.0], {"critic_loss": [1.0, 2.0, 3.0]})
    # Another run's diagnostics (other steps) and an evaluations.npz cut short.
    path = out / spec.relpath / "diagnostics.csv"
    path.write_text(path.read_text().replace("\n160,", "\n240,"))
    npz = out / other.relpath / "evaluations.npz"
    npz.write_bytes(npz.read_bytes()[:100])
    assert learn.is_done(out / spec.relpath, spec) and learn.is_done(out / other.relpath, other)  # not validated
    with pytest.warns(UserWarning) as caught:
        report.aggregate(out, [spec, other])
    messages = " ".join(str(w.message) for w in caught)
    assert "diagnostics.csv: its steps are not those of eval.csv" in messages and "evaluations.npz: cannot be read" in messages
    assert [r["n_seeds"] for r in _rows(out / "summary.csv")] == ["2"]
    assert "(seeds: 1)" in (out / "diagnostics.md").read_text()
    zoo = [p.relative_to(out) for p in (out / report.ZOO_DIR).rglob("evaluations.npz")]
    assert zoo == [Path(report.ZOO_DIR, "value_sum-ensemble", f"{spec.env_id}_0", "evaluations.npz")]
    # The tree is made anew: once no run has the file, none of it is left.
    (out / spec.relpath / "evaluations.npz").unlink()
    with pytest.warns(UserWarning) as caught:
        report.aggregate(out, [spec, other])
    assert "evaluations.npz: cannot be read" in " ".join(str(w.message) for w in caught)
    assert not (out / report.ZOO_DIR).exists()


def test_rl_zoo_plot_script_reads_the_sweep(tmp_path):
    for module in ("rl_zoo3", "seaborn", "scipy", "pytablewriter"):  # what rl_zoo3.plots.all_plots imports
        # Looked up, not imported: importing rl_zoo3 replaces Gymnasium's TimeLimit for the rest of this process.
        if importlib.util.find_spec(module) is None:
            pytest.skip(f"{module} is not installed")
    out = tmp_path / "sweep"
    # Seed s's episodes average returns[t] = 10 t / 80 + s + 1 (its two episodes 1 below and above).
    specs = [_smoke_run(out, m, s, [s + 1.0, s + 11.0, s + 21.0]) for m in ("sac", "value_sum-ensemble+D1") for s in (0, 1)]
    report.write_zoo_tree(out, [report.read_curve(out / s.relpath, s) for s in specs])
    command = [
        sys.executable,
        "-m",
        "rl_zoo3.cli",
        "all_plots",
        "-a",
        "sac",
        "value_sum-ensemble+D1",
        "-e",
        SMOKE.envs[0].env_id,
    ]
    command += ["-f", str(out / report.ZOO_DIR), "-l", "ours", "--no-display", "--no-million", "-o", str(tmp_path / "zoo")]
    done = subprocess.run(command, env={**os.environ, "MPLBACKEND": "Agg"}, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    import pickle

    results = pickle.loads((tmp_path / "zoo.pkl").read_bytes())[SMOKE.envs[0].env_id]
    assert set(results) == {"SAC-ours", "VALUE_SUM-ENSEMBLE+D1-ours"}  # the zoo upper-cases the algo; folders are lower
    for curve in results.values():
        np.testing.assert_array_equal(curve["timesteps"], [0, 80, 160])
        np.testing.assert_allclose(curve["mean"], [1.5, 11.5, 21.5])  # over seeds and episodes
        np.testing.assert_allclose(sorted(curve["last_evals"]), [21.0, 22.0])  # each seed's last evaluation


def test_without_rliable_the_table_says_why_there_is_no_iqm(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    specs = [_smoke_run(out, "sac", s, [0.0, 1.0, 2.0]) for s in (0, 1)]
    monkeypatch.setattr(report, "_rliable", lambda: "ModuleNotFoundError: No module named 'rliable'")
    written = report.aggregate(out, specs)
    assert "rliable does not import (ModuleNotFoundError" in (out / "table.md").read_text()
    assert not (out / "iqm.md").exists() and out / "iqm.md" not in written


def test_iqm_and_stratified_bootstrap_intervals_with_rliable(tmp_path):
    if isinstance(report._rliable(), str):
        pytest.skip(f"rliable does not import: {report._rliable()}")
    # Five seeds: the IQM drops the lowest and the highest and averages the other three.
    finals = [10.0, 20.0, 30.0, 40.0, 1000.0]
    curves = [_curve("sac", seed, [0, 10, r]) for seed, r in enumerate(finals)]
    (row,) = report.interval_estimates(curves, reps=500)
    aucs = [5 + 0.25 * r for r in finals]  # (0.5 * 10 * 50 + 0.5 * (10 + r) * 50) / 100
    assert row["n_seeds"] == 5 and row["final_iqm"] == pytest.approx(30.0) and row["auc_iqm"] == pytest.approx(12.5)
    for name, values in (("final", finals), ("auc", aucs)):
        assert min(values) <= row[f"{name}_ci_low"] <= row[f"{name}_iqm"] <= row[f"{name}_ci_high"] <= max(values)
    assert report.interval_estimates(curves, reps=500) == [row]  # a fixed bootstrap seed: the same interval again
    out = tmp_path / "sweep"
    specs = [_smoke_run(out, "sac", s, [0.0, 1.0, 2.0 + s]) for s in (0, 1)]
    report.aggregate(out, specs, iqm_reps=200)
    assert "| SparseInvertedDoublePendulum-v5 | sac | 2 | 2.5 ± 0.7 | 2.5 [2.0, 3.0] |" in (out / "iqm.md").read_text()
    assert [r["final_iqm"] for r in _rows(out / "iqm.csv")] == ["2.5"]


def test_specs_and_storage_are_split_off_and_learn_still_has_every_name():
    # What learn held before the split is still there, the very same objects.
    for module in (specs, storage):
        for name in module.__all__:
            assert getattr(learn, name) is getattr(module, name), name
            assert name in learn.__all__
    assert learn.make_spec.__module__ == "sb3_vsmbrl.benchmark.specs" and learn.load_run.__module__.endswith(".storage")
    # Imports run one way: specs <- storage <- report <- learn; nothing below learn imports it (no cycle).
    import ast

    def imported(module):
        tree = ast.parse(Path(module.__file__).read_text())
        return {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}

    below = {
        "specs": (specs, ("storage", "report", "learn")),
        "storage": (storage, ("report", "learn")),
        "report": (report, ("learn",)),
    }
    for name, (module, higher) in below.items():
        assert not {f"sb3_vsmbrl.benchmark.{h}" for h in higher} & imported(module), name
    # The fingerprints of runs made before the split still match: test_the_committed_cpu_sweep_rebuilds_its_table.


def test_the_table1_preset_runs_every_env_of_the_papers_table():
    import yaml

    entries = yaml.safe_load(report.PAPER_TABLE.read_text())["entries"]
    preset = PRESETS["table1"]
    runs = plan_runs(preset)
    assert {r.env_id for r in runs} == set(entries)
    assert {r.method for r in runs} == {"sac", "value_sum-ensemble"} | {f"{s}-simulator" for s in specs.SCORINGS}
    assert len(runs) == len(entries) * 5 * 3 and {r.seed for r in runs} == {0, 1, 2}
    # The preset's own list is the default of the CLI; --methods still narrows it.
    parser = learn.build_parser()
    assert learn.select_methods(parser.parse_args(["--preset", "table1"])) == list(preset.methods)
    assert learn.select_methods(parser.parse_args(["--preset", "table1", "--methods", "sac"])) == ["sac"]


def test_checkpoints_then_reevaluate_on_the_same_episodes(tmp_path, capsys):
    from sb3_vsmbrl.benchmark import reevaluate

    spec = next(s for s in plan_runs(SMOKE) if s.method == "value_sum-ensemble")
    sac = next(s for s in plan_runs(SMOKE) if s.method == "sac" and s.env_id == spec.env_id)
    for s in (spec, sac):
        result = learn.run_job(s, str(tmp_path / s.relpath), checkpoints=s is spec)
        storage.write_run(tmp_path / s.relpath, result["rows"], result["done"])
    run = tmp_path / spec.relpath
    steps = [int(r["timesteps"]) for r in _rows(run / "eval.csv")]
    assert [step for step, _ in reevaluate.checkpoints(run)] == steps
    # A variant with no overrides is the saved planner: on the same episodes it must score the same.
    args = [str(run), "--variant", "same={}", "--variant", 'c3={"consensus_draws": 3}', "--last", "2"]
    assert bench_main.main(["reevaluate", *args]) == 0
    rows = _rows(run / "reevaluate.csv")
    assert tuple(rows[0]) == reevaluate.FIELDS
    assert [(int(r["timesteps"]), r["variant"]) for r in rows] == [
        (step, name) for step in steps[-2:] for name in ("planner", "actor", "same", "c3")
    ]
    by = {(int(r["timesteps"]), r["variant"]): r for r in rows}
    for step in steps[-2:]:
        assert by[step, "same"]["return_mean"] == by[step, "planner"]["return_mean"]
        assert by[step, "actor"]["override_share"] == "" and 0 <= float(by[step, "c3"]["override_share"]) <= 1
    # A second call with another variant replaces its own rows and keeps the others.
    reevaluate.reevaluate_run(run, {"n2": {"n_trajectories": 2}}, last=1)
    again = _rows(run / "reevaluate.csv")
    assert [(int(r["timesteps"]), r["variant"]) for r in again] == [
        *[(steps[-2], name) for name in ("planner", "actor", "same", "c3")],
        *[(steps[-1], name) for name in ("planner", "actor", "same", "c3", "n2")],
    ]
    assert {k: by[steps[-1], "planner"][k] for k in ("return_mean", "episodes")} == {
        k: next(r for r in again if r["variant"] == "planner" and int(r["timesteps"]) == steps[-1])[k]
        for k in ("return_mean", "episodes")
    }
    # The saved planner's and the actor's rows are taken as they are when their episodes are the same and the
    # checkpoint is not newer than the file; otherwise (more episodes, a rewritten checkpoint) they are played again.
    marked = [{**r, "return_mean": "12345.0"} if r["variant"] in ("planner", "actor") else r for r in again]
    with open(run / "reevaluate.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=reevaluate.FIELDS)
        writer.writeheader()
        writer.writerows(marked)
    episodes = int(again[0]["episodes"])
    reused = reevaluate.reevaluate_run(run, {"n2": {"n_trajectories": 2}}, last=1)
    assert [r["return_mean"] for r in reused if r["variant"] in ("planner", "actor")] == [12345.0, 12345.0]
    assert reused[-1]["variant"] == "n2" and reused[-1]["return_mean"] != 12345.0
    assert all(isinstance(r["timesteps"], int) and isinstance(r["episodes"], int) for r in reused)
    latest = run / storage.CHECKPOINTS / f"{steps[-1]}.zip"
    newer = (run / "reevaluate.csv").stat().st_mtime + 10  # newer than the file, however long the run above took
    os.utime(latest, (newer, newer))
    replayed = reevaluate.reevaluate_run(run, {}, last=1)
    assert [r["return_mean"] for r in replayed] == [
        float(by[steps[-1], "planner"]["return_mean"]),
        float(by[steps[-1], "actor"]["return_mean"]),
    ]
    more = reevaluate.reevaluate_run(run, {}, last=2, n_episodes=episodes + 1)
    assert 12345.0 not in [r["return_mean"] for r in more] and {r["episodes"] for r in more} == {episodes + 1}
    # Bad input is named before anything is evaluated.
    for variants, kwargs, match in [
        ({"typo": {"consensus_draw": 4}}, {}, "typo.*consensus_draw"),
        ({"lr": {"learning_rate": 1e-3}}, {}, "lr.*learning_rate"),
        ({"actor": {}}, {}, "reserved"),
        ({"neg": {"consensus_draws": -1}}, {}, "neg.*consensus_draws"),
        ({}, {"last": 0}, "last"),
        ({}, {"n_episodes": 0}, "n_episodes"),
    ]:
        with pytest.raises(ValueError, match=match):
            reevaluate.reevaluate_run(run, variants, **kwargs)
    with pytest.raises(ValueError, match="sac run"):
        reevaluate.reevaluate_run(tmp_path / sac.relpath, {})
    # A redone run starts its checkpoints afresh: nothing is left from an earlier attempt.
    (run / storage.CHECKPOINTS / "999999.zip").write_bytes(b"stale")
    learn.run_job(spec, str(run), checkpoints=True)
    assert [step for step, _ in reevaluate.checkpoints(run)] == steps
    shutil.rmtree(run / storage.CHECKPOINTS)
    with pytest.raises(ValueError, match="--checkpoints"):
        reevaluate.reevaluate_run(run, {})


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_git_state_names_the_commit_and_uncommitted_changes(tmp_path):
    from sb3_vsmbrl.benchmark.storage import describe_source, git_state

    outside = tmp_path / "plain"
    outside.mkdir()
    assert git_state(outside) == {"path": str(outside.resolve()), "commit": None, "dirty": None}
    assert describe_source("abc", git_state(outside)).endswith("(not in a git work tree)")

    repo = tmp_path / "repo"
    package = repo / "pkg"
    package.mkdir(parents=True)
    (package / "a.py").write_text("x = 1\n")
    (repo / "other.txt").write_text("not the package\n")

    def git(*args: str) -> str:
        return subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args], cwd=repo, check=True, capture_output=True, text=True
        ).stdout.strip()

    git("init", "-q")
    git("add", "-A")
    git("commit", "-qm", "one")
    head = git("rev-parse", "HEAD")[:12]
    assert git_state(package) == {"path": str(package.resolve()), "commit": head, "dirty": False}
    (repo / "other.txt").write_text("changed outside the package\n")
    assert git_state(package)["dirty"] is False  # only the package's own folder counts
    (package / "new.py").write_text("y = 2\n")  # untracked counts
    state = git_state(package)
    assert state["commit"] == head and state["dirty"] is True
    assert describe_source("abc", state) == f"code abc from {package.resolve()} (commit {head} + uncommitted changes)"
    assert storage.source_label(state) == f"commit {head} + uncommitted changes"
    assert storage.source_label({"commit": None}) == storage.source_label(None) == ""


def test_the_actor_alone_is_evaluated_on_the_planners_episodes(tmp_path):
    """A run's actor-alone evaluation starts from the same states as its planner's: with one candidate the planner's
    deterministic action is the policy's mean action, so the two must score every episode alike. (With separate
    start-state streams, as before, they differ.)"""
    budget = SMOKE.envs[0]
    spec = learn.make_spec(SMOKE, budget, "value_sum-ensemble+n1", 0, variants={"n1": {"n_trajectories": 1}})
    result = learn.run_job(spec, None)
    results, policy = np.array(result["evaluations"]["results"]), np.array(result["evaluations"]["policy_results"])
    assert results.shape == policy.shape == (len(result["rows"]), SMOKE.n_eval_episodes)
    assert len(np.unique(results)) > 1  # episodes that differ, so equal columns are not a coincidence
    np.testing.assert_allclose(policy, results, rtol=1e-6)
    lengths = np.array(result["evaluations"]["ep_lengths"])
    assert (lengths >= 1).all()
