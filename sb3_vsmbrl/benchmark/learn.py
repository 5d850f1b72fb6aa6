"""The paper's learning comparison: ``python -m sb3_vsmbrl.benchmark learn --preset cpu``.

A sweep is the product env ids x methods x seeds. A method is plain SB3 SAC (``sac``, from ``sb3_vsmbrl/hyperparams/sac.yml``)
or VSMBRL with one scoring and one on-board model (``value_sum-ensemble`` ... ``reward_sum-simulator``, from
``sb3_vsmbrl/hyperparams/vsmbrl.yml``). Every run is an independent job: it trains with the YAML's settings (a preset may
override the budget and, for ``smoke`` only, shrink the networks), evaluates the deterministic policy every
``eval_freq`` steps on the dense reward (sparse ids are scored on the dense reward, as in the paper), and writes

    OUT/runs/ENV/METHOD/seedS/eval.csv     one row per evaluation, written as the run goes
    OUT/runs/ENV/METHOD/seedS/done.json    the run's settings, fingerprint, wall time; its presence marks it finished
    OUT/runs/ENV/METHOD/seedS/diagnostics.csv, evaluations.npz    VSMBRL's training diagnostics at each evaluation;
                                           every episode, as SB3's EvalCallback stores them (optional, not validated)

A finished run whose files validate (:func:`load_run`: the fingerprint of its settings, every column, finite numbers,
the whole budget) is skipped, so an interrupted sweep resumes where it stopped; SIGTERM and SIGINT end the workers and
leave every run finished or redoable. ``--variant NAME=JSON`` adds ``METHOD+NAME`` beside every VSMBRL method, its
constructor arguments updated, for ablations. Jobs run in a local process pool (``--workers``) or on a Ray cluster
(``--ray-address``). When every job is through, :mod:`sb3_vsmbrl.benchmark.report` aggregates the finished runs into
``summary.csv``, ``table.md`` (the paper's Table I beside ours) and one learning-curve PNG per env, with
``diagnostics.md``, ``iqm.md`` and the RL Zoo's layout ``rl_zoo/`` from the optional files.

This module holds the jobs, the pool and Ray schedulers and the command line. What a run is (methods, variants,
presets, :class:`RunSpec`) lives in :mod:`~sb3_vsmbrl.benchmark.specs`, what it leaves on disk and when that counts as
finished in :mod:`~sb3_vsmbrl.benchmark.storage`; the report imports those two, not this module, and every name of
theirs is importable from here too.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import shutil
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import asdict
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from sb3_vsmbrl.benchmark.report import PAPER_TABLE, aggregate

# Re-exported: every name of specs and storage is importable from here, as it was before they were split off.
from sb3_vsmbrl.benchmark.specs import (
    DYNAMICS,
    METHODS,
    PRESETS,
    SCORINGS,
    VARIANT_SEP,
    EnvBudget,
    Preset,
    RunSpec,
    load_hyperparams,
    make_spec,
    parse_method,
    parse_variant,
    plan_runs,
    split_variant,
)
from sb3_vsmbrl.benchmark.storage import (
    CHECKPOINTS,
    DIAGNOSTIC_FIELDS,
    EVAL_FIELDS,
    BadRun,
    code_fingerprint,
    code_source,
    describe_source,
    is_done,
    load_run,
    machine_description,
    recorded_specs,
    source_label,
    write_json,
    write_run,
)

__all__ = [
    "CHECKPOINTS",
    "DIAGNOSTIC_FIELDS",
    "DYNAMICS",
    "EVAL_FIELDS",
    "METHODS",
    "PRESETS",
    "SCORINGS",
    "STOP_SIGNALS",
    "VARIANT_SEP",
    "BadRun",
    "EnvBudget",
    "Interrupted",
    "Preset",
    "Report",
    "RunSpec",
    "build_parser",
    "code_fingerprint",
    "code_source",
    "describe_source",
    "is_done",
    "load_hyperparams",
    "load_run",
    "main",
    "make_spec",
    "parse_method",
    "parse_variant",
    "plan_runs",
    "recorded_specs",
    "run_job",
    "run_sweep",
    "select_methods",
    "source_label",
    "split_variant",
    "write_json",
    "write_run",
]


# ---------------------------------------------------------------------------------------------------- one run
def run_job(spec: RunSpec, run_dir: str | None = None, threads: int = 1, checkpoints: bool = False) -> dict[str, Any]:
    """Train and evaluate one run; the unit of work of the pool and of Ray.

    Evaluation rows go to ``run_dir/eval.csv`` as they come when that folder can be written (live progress on a
    local or shared disk); the caller writes the returned rows and ``done.json`` itself, so a Ray worker on
    another machine needs no shared disk.

    :param spec: the run
    :param run_dir: where to write progress; None writes nothing
    :param threads: torch intra-op threads (1 per job: jobs, not threads, fill the cores)
    :param checkpoints: also save the model at each evaluation point, ``run_dir/checkpoints/STEPS.zip`` (SB3's
        ``save``: no replay buffer), for evaluating it again later under other settings (``reevaluate``)
    :return: ``{"rows": [...], "done": {...}, "diagnostics": [...], "evaluations": {...}}``: the ``eval.csv`` rows,
        the ``diagnostics.csv`` rows (:data:`DIAGNOSTIC_FIELDS`; empty for SAC), and every episode's return and
        length (``evaluations.npz``: ``timesteps`` (T,), ``results``, ``ep_lengths`` and ``policy_results`` (T, episodes))
    """
    import torch as th
    from stable_baselines3 import SAC

    import sb3_vsmbrl
    from sb3_vsmbrl import VSMBRL
    from sb3_vsmbrl.evaluation import PeriodicEvaluation, episodes, make_eval_env

    th.set_num_threads(threads)
    code = code_fingerprint()  # the code as it is when the run starts (and as this process imported it)
    source = code_source()  # where that code came from: folder, commit, uncommitted changes
    out = Path(run_dir) if run_dir is not None else None
    rows: list[dict[str, float]] = []
    diagnostics: list[dict[str, float | None]] = []
    evaluations: dict[str, list[Any]] = {"timesteps": [], "results": [], "ep_lengths": [], "policy_results": []}

    # Evaluation episodes draw their start states from their own stream, the same for every method of a seed. The
    # actor alone runs on a twin env seeded alike: the same start states as the planner's episodes (a paired
    # comparison; each evaluation resets both envs the same number of times), and the planner's stream untouched.
    eval_env, policy_env = make_eval_env(spec.env_id, spec.seed + 10_000), make_eval_env(spec.env_id, spec.seed + 10_000)
    clock = {"start": time.perf_counter(), "eval": 0.0}

    def evaluate(model: Any) -> None:
        start = time.perf_counter()
        before = model.training_diagnostics() if spec.algo == "vsmbrl" else {}
        returns, lengths = episodes(model, eval_env, spec.n_eval_episodes)
        after = model.training_diagnostics() if spec.algo == "vsmbrl" else {}
        policy_returns = episodes(model.policy, policy_env, spec.n_eval_episodes)[0] if spec.algo == "vsmbrl" else returns
        clock["eval"] += time.perf_counter() - start
        row = {
            "timesteps": int(model.num_timesteps),
            "return_mean": float(sum(returns) / len(returns)),
            "return_std": float(th.tensor(returns, dtype=th.float64).std(unbiased=False)),
            "length_mean": float(sum(lengths) / len(lengths)),
            "policy_return_mean": float(sum(policy_returns) / len(policy_returns)),
            "train_time_s": round(time.perf_counter() - clock["start"] - clock["eval"], 3),
            "eval_time_s": round(clock["eval"], 3),
        }
        rows.append(row)
        for key, value in (("timesteps", row["timesteps"]), ("results", returns), ("ep_lengths", lengths)):
            evaluations[key].append(value)
        evaluations["policy_results"].append(policy_returns)
        if spec.algo == "vsmbrl":
            diagnostics.append(_diagnostics_row(row["timesteps"], before, after))
        if out is not None and checkpoints:
            try:
                (out / CHECKPOINTS).mkdir(parents=True, exist_ok=True)
                model.save(out / CHECKPOINTS / f"{row['timesteps']}.zip")
            except OSError as error:  # the run goes on; its checkpoints are incomplete and the log says why
                warnings.warn(f"{spec.relpath}: checkpoint at {row['timesteps']} steps not saved: {error}", stacklevel=1)
        if out is not None:
            try:
                write_run(out, rows, diagnostics=diagnostics, evaluations=evaluations)
            except OSError:  # a Ray worker that cannot reach the driver's disk: the rows still come back
                pass

    if out is not None and checkpoints:
        # A redone run's checkpoints are its own: none left from an earlier, unfinished attempt.
        shutil.rmtree(out / CHECKPOINTS, ignore_errors=True)
    kwargs = copy.deepcopy(spec.kwargs)
    if spec.algo == "sac":
        model: Any = SAC(spec.policy, spec.env_id, seed=spec.seed, **kwargs)
    else:
        model = VSMBRL(spec.policy, spec.env_id, seed=spec.seed, env_id=spec.env_id, **kwargs)
    model.learn(spec.n_timesteps, callback=PeriodicEvaluation(evaluate, spec.eval_freq))
    done: dict[str, Any] = {
        "fingerprint": spec.fingerprint(),
        "spec": asdict(spec),
        "wall_time_s": round(time.perf_counter() - clock["start"], 1),
        "eval_time_s": round(clock["eval"], 1),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "host": platform.node(),
        "versions": {"sb3_vsmbrl": sb3_vsmbrl.__version__, "torch": th.__version__, "python": platform.python_version()},
        "code": code,
        "source": source,
        "machine": machine_description(),
    }
    if spec.algo == "vsmbrl":
        done["plan_stats"] = dict(model.plan_stats)
    for env in (eval_env, policy_env, model.env):
        env.close()
    return {"rows": rows, "done": done, "diagnostics": diagnostics, "evaluations": evaluations}


def _diagnostics_row(timesteps: float, before: Mapping[str, float], after: Mapping[str, float]) -> dict[str, float | None]:
    """One ``diagnostics.csv`` row from :meth:`VSMBRL.training_diagnostics` before and after the planner's evaluation
    episodes: the figures as they stand after it, and that evaluation's own share of plans that overrode the mean."""
    plans = after.get("deterministic_plans", 0.0) - before.get("deterministic_plans", 0.0)
    overridden = after.get("mean_overridden", 0.0) - before.get("mean_overridden", 0.0)
    row: dict[str, float | None] = {name: after.get(name) for name in DIAGNOSTIC_FIELDS}
    # No plan in this evaluation (the model not ready yet: the policy acted alone) leaves the share empty, not 0.
    row.update(timesteps=timesteps, eval_plans=plans, override_share=overridden / plans if plans > 0 else None)
    return row


# ---------------------------------------------------------------------------------------------------- sweeps
Report = Callable[[str], None]
#: The signals that stop a sweep: ``kill`` and Ctrl-C.
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Interrupted(BaseException):
    """A stop signal reached the sweep. A BaseException, like KeyboardInterrupt, so that no ``except Exception``
    around a job records it as that job's failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(f"stopped by {signal.Signals(signum).name}")
        self.signum = signum


def _raise_interrupted(signum: int, frame: object) -> None:
    raise Interrupted(signum)


def _catch_stop_signals(handler: Callable[[int, Any], None] = _raise_interrupted) -> None:
    # Only the main thread may set handlers; a sweep driven from another thread keeps the default behaviour.
    if threading.current_thread() is threading.main_thread():
        for signum in STOP_SIGNALS:
            signal.signal(signum, handler)


@contextmanager
def _stop_on_signals() -> Iterator[None]:
    """SIGTERM and SIGINT raise :class:`Interrupted` in the sweep, whose clean-up then stops the workers."""
    previous = {signum: signal.getsignal(signum) for signum in STOP_SIGNALS}
    _catch_stop_signals()
    try:
        yield
    finally:
        if threading.current_thread() is threading.main_thread():
            for signum, handler in previous.items():
                if handler is not None:
                    signal.signal(signum, handler)


def _stop_pool(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """Cancel the queued jobs and end the worker processes (what ``terminate_workers`` does in Python 3.14).

    A job stopped half way has written part of its ``eval.csv`` and no ``done.json``, which only this process
    writes, so the run counts as unfinished and is redone by the next sweep.
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())  # shutdown() forgets them
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    deadline = time.monotonic() + grace_s
    for process in processes:
        process.join(max(deadline - time.monotonic(), 0.0))
        if process.is_alive():
            process.kill()
            process.join(1.0)


def _finish(out_dir: Path, spec: RunSpec, result: dict[str, Any], report: Report, index: str) -> None:
    write_run(out_dir / spec.relpath, result["rows"], result["done"], result.get("diagnostics"), result.get("evaluations"))
    last = result["rows"][-1]
    report(
        f"{index} done {spec.env_id} {spec.method} seed {spec.seed}: return {last['return_mean']:.1f} "
        f"at {last['timesteps']} steps, {result['done']['wall_time_s']:.0f} s"
    )


def _fail(out_dir: Path, spec: RunSpec, error: str, report: Report, index: str) -> None:
    run_dir = out_dir / spec.relpath
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "error.txt").write_text(error)
    report(f"{index} FAILED {spec.env_id} {spec.method} seed {spec.seed}: see {run_dir / 'error.txt'}")


def run_sweep(
    specs: Sequence[RunSpec],
    out_dir: str | Path,
    workers: int = 1,
    threads: int = 1,
    ray_address: str | None = None,
    report: Report = print,
    checkpoints: bool = False,
) -> dict[str, list[RunSpec]]:
    """Run every spec that has no finished run under ``out_dir`` yet.

    :param specs: the runs
    :param out_dir: the sweep's folder
    :param workers: concurrent runs of the local pool; 1 runs them one after another in this process
    :param threads: torch threads per run
    :param ray_address: run on Ray instead: an address for ``ray.init`` ("auto", "ray://host:10001"), or "local"
        to start a local instance with ``workers`` CPUs
    :param report: where progress lines go
    :param checkpoints: save each run's model at its evaluation points (see :func:`run_job`)
    :return: ``{"skipped": [...], "finished": [...], "failed": [...]}``
    :raises Interrupted: on SIGTERM or SIGINT, once the queued jobs are cancelled and the running ones ended; every
        run is then finished (``done.json``, full ``eval.csv``) or has no ``done.json`` and is redone by a restart
    """
    out = Path(out_dir)
    todo = [s for s in specs if not is_done(out / s.relpath, s)]
    status: dict[str, list[RunSpec]] = {"skipped": [s for s in specs if s not in todo], "finished": [], "failed": []}
    report(f"{len(specs)} runs: {len(status['skipped'])} already finished, {len(todo)} to run -> {out}")
    report(describe_source(code_fingerprint(), code_source()))
    machine = machine_description()
    report(f"machine: {machine['cpu'] or 'CPU model unknown'} ({machine['torch_cpu_capability']} kernels)")
    if checkpoints and status["skipped"]:
        report(f"--checkpoints: the {len(status['skipped'])} finished runs are not run again, so they get no checkpoints")
    if not todo:
        return status
    total = len(todo)
    for spec in todo:
        # A marker left by other settings describes a log this run is about to overwrite: until this run finishes,
        # its folder holds no done.json at all.
        (out / spec.relpath / "done.json").unlink(missing_ok=True)

    def collect(spec: RunSpec, result: dict[str, Any] | None, error: str | None) -> None:
        index = f"[{len(status['finished']) + len(status['failed']) + 1}/{total}]"
        if result is not None:
            _finish(out, spec, result, report, index)
            status["finished"].append(spec)
        else:
            _fail(out, spec, error or "unknown error", report, index)
            status["failed"].append(spec)

    with _stop_on_signals():
        if ray_address is not None:
            _run_ray(todo, out, workers, threads, ray_address, collect, checkpoints)
        elif workers <= 1:
            for spec in todo:
                try:
                    result = run_job(spec, str(out / spec.relpath), threads, checkpoints)
                except Exception:
                    collect(spec, None, traceback.format_exc())
                else:
                    collect(spec, result, None)
        else:
            _run_pool(todo, out, workers, threads, collect, checkpoints)
    return status


def _run_pool(
    todo: Sequence[RunSpec],
    out: Path,
    workers: int,
    threads: int,
    collect: Callable[[RunSpec, dict[str, Any] | None, str | None], None],
    checkpoints: bool = False,
) -> None:
    """The jobs in a local process pool; on any way out but the normal one (a stop signal), the workers are ended."""
    # spawn, not fork: a forked copy of a process that already ran torch can deadlock in its thread pools.
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"))
    try:
        futures: dict[Future, RunSpec] = {pool.submit(run_job, s, str(out / s.relpath), threads, checkpoints): s for s in todo}
        while futures:
            finished, _ = wait(futures, return_when=FIRST_COMPLETED)
            for future in finished:
                spec = futures.pop(future)
                error = future.exception()
                if error is None:
                    collect(spec, future.result(), None)
                else:
                    collect(spec, None, "".join(traceback.format_exception(error)))
    except BaseException:
        _stop_pool(pool)
        raise
    pool.shutdown(wait=True)


def _run_ray(
    todo: Sequence[RunSpec],
    out: Path,
    workers: int,
    threads: int,
    address: str,
    collect: Callable[[RunSpec, dict[str, Any] | None, str | None], None],
    checkpoints: bool = False,
) -> None:
    """The same jobs as Ray tasks, one CPU per torch thread; results come back to this process, which writes them."""
    try:
        import ray
    except ImportError as error:
        raise SystemExit("--ray-address needs Ray: pip install 'sb3-vsmbrl[bench]' (or pip install ray)") from error
    if address == "local":
        ray.init(num_cpus=max(workers, threads), include_dashboard=False, log_to_driver=False)
    else:
        ray.init(address=address, log_to_driver=False)
    # ray.init put its own SIGTERM handler (sys.exit) in place of the sweep's. And an exception raised by a handler
    # while Ray's compiled wait runs comes out as a SystemError: this handler only records the signal, and the loop
    # below, which waits in short slices, raises it.
    stops: list[int] = []
    _catch_stop_signals(lambda signum, frame: stops.append(signum))
    pending: dict[Any, RunSpec] = {}
    try:
        remote = ray.remote(num_cpus=threads, max_retries=0)(run_job)
        pending = {remote.remote(s, str(out / s.relpath), threads, checkpoints): s for s in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
            if stops:
                raise Interrupted(stops[0])
            for ref in ready:
                spec = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception:
                    collect(spec, None, traceback.format_exc())
                else:
                    collect(spec, result, None)
    except BaseException:
        # A stop signal: end the tasks still queued or running (on a cluster too), then leave.
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # already finished or gone
                pass
        raise
    finally:
        ray.shutdown()


# ---------------------------------------------------------------------------------------------------- CLI
def _split(values: str | None) -> list[str] | None:
    return None if values is None else [v.strip() for v in values.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    presets = "; ".join(f"{p.name}: {p.description}" for p in PRESETS.values())
    parser = argparse.ArgumentParser(
        prog="python -m sb3_vsmbrl.benchmark learn",
        description="The paper's learning comparison: SAC and VSMBRL (3 scorings x 2 on-board models) over env ids "
        f"and seeds, then the aggregate table and curves. Presets: {presets}.",
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="cpu", help="the sweep (default: cpu)")
    parser.add_argument("--envs", help="comma-separated subset of env ids (default: the preset's)")
    parser.add_argument(
        "--methods", help=f"comma-separated subset of {','.join(METHODS)} and of their +VARIANT names (default: all)"
    )
    parser.add_argument("--dynamics", help="keep only these on-board models (comma-separated); SAC always stays")
    parser.add_argument("--scorings", help="keep only these scorings (comma-separated); SAC always stays")
    parser.add_argument("--no-sac", action="store_true", help="leave out the SAC baseline")
    parser.add_argument("--seeds", help="comma-separated seeds (default: the preset's)")
    parser.add_argument("--n-timesteps", type=int, help="budget of every env, replacing the preset's")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="NAME=JSON",
        help="add METHOD+NAME beside every selected VSMBRL method, its constructor arguments updated by the JSON object "
        "(dynamics_kwargs merged key by key), e.g. 'd1off={\"imagined_updates_per_step\": 0}'; repeatable",
    )
    parser.add_argument("--out", help="output folder (default: bench_out/PRESET)")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="concurrent runs (default: CPU count)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (default: 1)")
    parser.add_argument("--ray-address", help='run the jobs on Ray: "auto", "ray://HOST:10001", or "local"')
    parser.add_argument(
        "--paper-results",
        help="YAML of the paper's numbers for the table (see docs/benchmarks.md); default: the paper's Table I shipped "
        "with the package (sb3_vsmbrl/benchmark/paper_table1.yml); 'none' leaves the paper columns out",
    )
    parser.add_argument("--aggregate-only", action="store_true", help="only aggregate the finished runs under --out")
    parser.add_argument("--no-aggregate", action="store_true", help="run, but do not aggregate")
    parser.add_argument("--list", action="store_true", help="print the runs (finished or not) and exit")
    parser.add_argument(
        "--checkpoints",
        action="store_true",
        help="save the model of each run this command runs (SAC's too) at every evaluation point "
        "(RUN/checkpoints/STEPS.zip, no replay buffer); VSMBRL's are for python -m sb3_vsmbrl.benchmark reevaluate. "
        "Runs already finished are not run again, so they get none",
    )
    parser.add_argument(
        "--recorded",
        action="store_true",
        help="with --aggregate-only or --list: the runs found under --out, with the settings their done.json records "
        "(--envs, --methods, --seeds filter them), instead of today's preset, YAML and defaults",
    )
    return parser


def select_methods(args: argparse.Namespace, variants: Iterable[str] = ()) -> list[str]:
    """The methods that ``--methods``, ``--dynamics``, ``--scorings`` and ``--no-sac`` leave, each plain VSMBRL
    method followed by its ``+VARIANT`` for every name of ``variants``; a variant named in ``--methods`` stays alone."""
    preset_methods = PRESETS[args.preset].methods if getattr(args, "preset", None) in PRESETS else None
    methods = _split(args.methods) or list(preset_methods or METHODS)
    dynamics, scorings = _split(args.dynamics), _split(args.scorings)
    for value, allowed, flag in ((dynamics, DYNAMICS, "--dynamics"), (scorings, SCORINGS, "--scorings")):
        if value and not set(value) <= set(allowed):
            raise SystemExit(f"{flag}: unknown {sorted(set(value) - set(allowed))}, use {list(allowed)}")
    kept: list[str] = []
    for method in methods:
        algo, scoring, dyn = parse_method(method)
        if algo == "sac":
            if not args.no_sac:
                kept.append(method)
        elif (not dynamics or dyn in dynamics) and (not scorings or scoring in scorings):
            kept.append(method)
            if split_variant(method)[1] is None:
                kept += [f"{method}{VARIANT_SEP}{name}" for name in variants]
    return list(dict.fromkeys(kept))


@contextmanager
def _warnings_to_stderr() -> Iterator[None]:
    """Warnings (a run left out) as one line each, without the source line Python prints with a warning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            yield
        finally:
            for warning in caught:
                print(f"warning: {warning.message}", file=sys.stderr)


def misplaced_runs(out: Path, specs: list[RunSpec]) -> list[RunSpec]:
    """The specs with no finished run where a sweep looks (``out/runs/ENV/METHOD/seedK``) but one a level up, in
    ``out/ENV/METHOD/seedK``: records copied into a new ``--out`` without its ``runs`` folder."""
    return [s for s in specs if not is_done(out / s.relpath, s) and is_done(out / s.relpath.relative_to("runs"), s)]


def _recorded(
    out: Path, preset: Preset, args: argparse.Namespace, methods: list[str], seeds: list[int] | None
) -> list[RunSpec]:
    """``--recorded``: the runs under ``out`` as recorded, filtered like a planned sweep."""
    if not (args.aggregate_only or args.list):
        raise ValueError("--recorded goes with --aggregate-only or --list (a recorded run is finished already)")
    envs = _split(args.envs)
    return [
        spec
        for spec in recorded_specs(out, [b.env_id for b in preset.envs])
        if (not envs or spec.env_id in envs)
        and (spec.method in methods or (args.variant == [] and split_variant(spec.method)[0] in methods))
        and (seeds is None or spec.seed in seeds)
    ]


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) for the ``with`` block, where the platform has
    ``fcntl``; two sweeps that start into one ``--out`` at once then update its ``sweep.json`` one after the other."""
    try:
        import fcntl
    except ImportError:  # Windows: no advisory locks; the atomic rename below still keeps the file whole
        yield
        return
    with open(path, "a") as file:
        fcntl.flock(file.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(file.fileno(), fcntl.LOCK_UN)


def _record_command(path: Path, command: str, preset: str, n_runs: int) -> None:
    """Write ``sweep.json``: this command (``command``, ``preset``, ``runs``) and, in ``history``, every command
    that ran into the folder, oldest first, so a later subset (``--envs``, ``--seeds``) does not hide the sweep it
    adds to. A ``sweep.json`` written before the history existed becomes its first entry.

    The read-modify-write holds a lock (``sweep.json.lock``) and the file is replaced whole, so two sweeps started
    into one folder at once both land in the history. A ``sweep.json`` that is not JSON is not overwritten: it is
    kept as ``sweep.json.corrupt-TIME`` (with a warning on stderr) and the history starts again from this command."""
    entry = {"command": command, "preset": preset, "runs": n_runs, "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    history: list[dict[str, Any]] = []
    with _locked(path.with_name(path.name + ".lock")):
        if path.exists():
            try:
                old = json.loads(path.read_text())
            except ValueError as error:
                kept = path.with_name(f"{path.name}.corrupt-{time.strftime('%Y%m%dT%H%M%S')}")
                os.replace(path, kept)
                print(f"warning: {path} is not JSON ({error}); kept as {kept}, its history is not carried", file=sys.stderr)
                old = {}
            if isinstance(old, dict):
                earlier = old.get("history")
                if isinstance(earlier, list):
                    history = [h for h in earlier if isinstance(h, dict)]
                elif "command" in old:
                    history = [{k: old[k] for k in ("command", "preset", "runs") if k in old}]
        record = {**{k: entry[k] for k in ("command", "preset", "runs")}, "history": [*history, entry]}
        write_json(path, record)


def main(argv: list[str] | None = None) -> int:
    """``python -m sb3_vsmbrl.benchmark learn ...``; returns 1 when a run failed, 128 + N when signal N stopped it.

    :param argv: arguments without the program name; defaults to ``sys.argv[1:]``
    """
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    preset = PRESETS[args.preset]
    out = Path(args.out or Path("bench_out") / preset.name)
    seeds = [int(s) for s in _split(args.seeds) or []] or None
    try:
        variants: dict[str, dict[str, Any]] = {}
        for text in args.variant:
            name, overrides = parse_variant(text)
            if name in variants:
                raise ValueError(f"--variant {name!r} is given twice")
            variants[name] = overrides
        methods = select_methods(args, variants)
        if args.recorded:
            with _warnings_to_stderr():
                specs = _recorded(out, preset, args, methods, seeds)
        else:
            specs = plan_runs(preset, _split(args.envs), methods, seeds, args.n_timesteps, variants)
    except (KeyError, ValueError) as error:
        raise SystemExit(f"learn: {error}") from error
    misplaced = misplaced_runs(out, specs)
    if misplaced:  # a sweep would run them again, --list would call them todo, --aggregate-only leave them out
        raise SystemExit(
            f"learn: --out {out}: {len(misplaced)} finished runs of this sweep lie in {out}/ENV/METHOD/seedK, but a "
            f"sweep keeps its runs in {out / 'runs'}/ENV/METHOD/seedK and reads none of them there: move them "
            f"(e.g. mkdir {out / 'runs'} && mv {out / misplaced[0].env_id} {out / 'runs'}/), then start it again"
        )
    if args.list:
        for spec in specs:
            state, why = "done", ""
            try:
                load_run(out / spec.relpath, spec)
            except BadRun as error:
                # A marker whose run does not validate is redone; say why, so that nobody wonders.
                state, why = "todo", f"  ({error})" if (out / spec.relpath / "done.json").exists() else ""
            print(f"{state}  {spec.env_id:34s} {spec.method:28s} seed {spec.seed}  {spec.n_timesteps} steps{why}")
        return 0
    status: dict[str, list[RunSpec]] = {"failed": []}
    if not args.aggregate_only:
        command = " ".join(["python -m sb3_vsmbrl.benchmark learn", *(sys.argv[1:] if argv is None else argv)])
        out.mkdir(parents=True, exist_ok=True)
        _record_command(out / "sweep.json", command, preset.name, len(specs))
        start = time.perf_counter()
        try:
            status = run_sweep(specs, out, args.workers, args.threads, args.ray_address, checkpoints=args.checkpoints)
        except Interrupted as stop:
            print(
                f"sweep: {stop} after {time.perf_counter() - start:.0f} s; the runs not finished have no done.json and "
                "run again when the sweep is started again",
                file=sys.stderr,
            )
            return 128 + stop.signum  # the shell's status for a process ended by that signal
        elapsed = time.perf_counter() - start
        print(f"sweep: {len(status['finished'])} finished, {len(status['failed'])} failed in {elapsed:.0f} s")
    if not args.no_aggregate:
        paper = None if args.paper_results == "none" else args.paper_results or PAPER_TABLE
        with _warnings_to_stderr():
            written = aggregate(out, specs, paper_results=paper)
        for path in written:
            print(f"wrote {path}")
    return 1 if status["failed"] else 0
