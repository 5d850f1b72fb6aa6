"""``python -m sb3_vsmbrl.benchmark speed``: throughput against SB3 SAC, where a step's time goes and the floor each
part could reach, predict() latency and its profile, the stacked twin critic A/B, and time to a return.

Throughput: one SAC and one VSMBRL per on-board model, with the packaged YAML's settings for the env, all warmed up
past ``learning_starts`` and ``model_learning_starts`` in the same process, then timed in alternating blocks of
``--block`` env steps (A/B/A/B...), so machine noise hits every method alike; the figure is the ratio of the medians
of the per-block env-steps/s. Within each block the parts of a step are timed in place, by timers on the methods
``learn`` calls: SAC's update, the N imagined critic updates, predict (as a training rollout calls it: the plan, its
imagined transitions into D1 and its logging), what acting adds to it, the model refit (one per block of
``model_train_freq`` steps); the rest of the block's time (env step, buffers, callbacks) is the last part.

Floors. Arithmetically every part is a list of matmuls. A linear layer of ``i`` -> ``o`` features on ``b`` rows is,
forward, one (b, i) @ (i, o) product; backward, the weight gradient (i, b) @ (b, o) and, unless its input needs no
gradient (a network's first layer on data), the input gradient (b, o) @ (o, i). Each costs ``2 b i o`` FLOPs, so a
network of layers (i_l, o_l) costs ``F = 2 b sum_l i_l o_l`` forward and up to ``2 F`` backward. Per part:

- SAC update (one gradient step, batch b, C critics): actor forward + backward; actor forward on the next
  observations and C target Q forwards (the target); C Q forwards + backwards (critic loss); C Q forwards + backwards
  with input gradients (actor loss, whose gradient reaches the actor through the action).
- the n imagined critic updates (:meth:`VSMBRL._train_critic_imagined`): actor and C target Q forwards on n * b rows
  (all targets at once), then n times C Q forwards + backwards on b rows.
- predict (B envs, N candidates, H steps, M = B N rows): H + 1 times the actor (its two heads as one matmul) and one
  ensemble member per row, forward, on M rows, and the C critics once on the (H + 1) M pairs (one batched matmul per
  layer); outside a training rollout a value_sum plan steps the model H times, not H + 1. With the exact simulator
  the model's part is M (H + 1) physics steps instead (M H outside a training rollout, with value_sum).
- the ensemble refit (E members, one batched matmul per layer): each gradient step a forward + backward of every
  member on its minibatch, and ``epochs + 3`` forwards on the held-out rows (early stopping, the elite choice, the
  validation loss).
- the env step: one step's physics (``do_simulation`` for one ``frame_skip``).

The floor of a part is the time its matmuls take when each is timed alone at its shape in the same run: its FLOPs
divided by the machine's measured fp32 matmul rate at those shapes. Everything else (elementwise ops, the
optimizer, Python, buffers) counts as free, so a part's measured time over its floor is overhead that could in
principle go. The same matmuls are also timed in bfloat16, as information: it bounds what a lower-precision path
could give (on CPUs with AMX it is several times faster at large shapes, slower at a handful of rows).

Latency: the median wall time of ``predict()`` over repeated calls for each (N, H, n_envs), deterministic and
stochastic, then a cProfile of predict at N = 4, H = 4 on one env and a count of the torch operators it runs.

Critic A/B: SB3's ``ContinuousCritic`` against a stacked twin critic (:class:`StackedTwinCritic`, one batched matmul
per layer for all Q-nets), for one SAC critic update and for VSMBRL's imagined-update loop, in interleaved rounds;
then the loop with its gradient by autograd against by hand (``CriticRegression``, the default), in 10x as many
alternated rounds of one call each.

Time to a return (``--from-sweep DIR``): the training seconds each VSMBRL method of a sweep folder needs to first
reach SAC's final return of the same budget.

Writes JSON and a markdown table.
"""

from __future__ import annotations

import argparse
import cProfile
import csv
import io
import json
import math
import platform
import pstats
import resource
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from datetime import date, datetime, timezone
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ContinuousCritic
from torch import nn
from torch.nn import functional as F
from torch.utils._python_dispatch import TorchDispatchMode

from sb3_vsmbrl import VSMBRL
from sb3_vsmbrl.benchmark.learn import load_hyperparams
from sb3_vsmbrl.optim import fused_adam_supported
from sb3_vsmbrl.scoring import reads_rewards

#: The paper's SAC settings, as the packaged YAML gives them (its ``&paper`` anchor, Hopper-v5's entry).
PAPER: dict[str, Any] = {
    key: value
    for key, value in load_hyperparams("vsmbrl", "Hopper-v5").items()
    if key in ("batch_size", "learning_rate", "gamma", "tau", "policy_kwargs")
}

#: (g, m, k, n): g independent (m, k) @ (k, n) products in one call (g = 1: a plain matmul)
Gemm = tuple[int, int, int, int]
#: (in features, out features, reads the network's input): one linear layer
Layer = tuple[int, int, bool]


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _load_average() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except (OSError, ValueError):
        return []


def _median_ms(fn: Callable[[], Any], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        begin = time.perf_counter()
        fn()
        times.append(time.perf_counter() - begin)
    return 1e3 * float(np.median(times))


# ---------------------------------------------------------------------------------------------------- FLOP model
def mlp_gemms(rows: int, layers: Sequence[Layer], g: int = 1, backward: bool = False, input_grad: bool = False) -> list[Gemm]:
    """The matmuls of an MLP on ``rows`` rows: forward, and with ``backward`` the weight gradients and the input
    gradients of every layer but those reading the network's input (unless ``input_grad``)."""
    out = [(g, rows, i, o) for i, o, _ in layers]
    if backward:
        for i, o, reads_input in layers:
            out.append((g, i, rows, o))  # dW = x^T dy
            if input_grad or not reads_input:
                out.append((g, rows, o, i))  # dx = dy W^T
    return out


def gemm_flops(gemms: Iterable[Gemm]) -> int:
    return sum(2 * g * m * k * n for g, m, k, n in gemms)


def _chain(linears: Sequence[nn.Linear]) -> list[Layer]:
    return [(lin.in_features, lin.out_features, depth == 0) for depth, lin in enumerate(linears)]


def actor_layers(model: SAC, fused_heads: bool = False) -> list[Layer]:
    """SB3's MLP actor: the latent layers, then the ``mu`` and ``log_std`` heads on the same latent (one matmul of
    2 A outputs when ``fused_heads``, as the planner runs it)."""
    latent = _chain([m for m in model.actor.latent_pi.children() if isinstance(m, nn.Linear)])
    mu, log_std = model.actor.mu, model.actor.log_std
    assert isinstance(mu, nn.Linear) and isinstance(log_std, nn.Linear)
    if fused_heads:
        return [*latent, (mu.in_features, mu.out_features + log_std.out_features, False)]
    return [*latent, (mu.in_features, mu.out_features, False), (log_std.in_features, log_std.out_features, False)]


def critic_layers(model: SAC) -> tuple[list[Layer], int]:
    """One Q-net's layers and the number of Q-nets C."""
    q_net = model.critic.q_networks[0]
    return _chain([m for m in q_net.children() if isinstance(m, nn.Linear)]), model.critic.n_critics


def sac_update_gemms(model: SAC, batch: int) -> list[Gemm]:
    """One SAC gradient step (SB3's ``SAC.train`` with one gradient step)."""
    actor, (q, C) = actor_layers(model), critic_layers(model)
    out = mlp_gemms(batch, actor, backward=True)  # actions_pi, log_prob, and the actor's backward
    out += mlp_gemms(batch, actor)  # next actions (target)
    for _ in range(C):
        out += mlp_gemms(batch, q)  # target Q
        out += mlp_gemms(batch, q, backward=True)  # critic loss
        out += mlp_gemms(batch, q, backward=True, input_grad=True)  # actor loss, through the action
    return out


def imagined_gemms(model: SAC, n_updates: int, batch: int) -> list[Gemm]:
    """``n_updates`` imagined critic updates as :meth:`VSMBRL._train_critic_imagined` makes them."""
    if n_updates == 0:
        return []
    actor, (q, C) = actor_layers(model), critic_layers(model)
    out = mlp_gemms(n_updates * batch, actor) + [gemm for _ in range(C) for gemm in mlp_gemms(n_updates * batch, q)]
    for _ in range(n_updates):
        out += [gemm for _ in range(C) for gemm in mlp_gemms(batch, q, backward=True)]
    return out


def ensemble_layers(model: VSMBRL) -> tuple[list[Layer], int] | None:
    """The learned ensemble's layers and its number of members E; None for another on-board model."""
    ensemble = getattr(model.dynamics_model, "ensemble", None)
    if ensemble is None:
        return None
    weights = [layer.weight for layer in (*ensemble.hidden, ensemble.head)]
    return [(w.shape[1], w.shape[2], depth == 0) for depth, w in enumerate(weights)], int(weights[0].shape[0])


def predict_gemms(model: SAC, rows: int, horizon: int, with_ensemble: bool, rollout: bool = True) -> list[Gemm]:
    """One plan of ``rows`` = B N rows: the actor at each of the H + 1 steps, the stacked critics once on all
    (H + 1) rows, one ensemble member per row at each model step.

    :param rollout: a training rollout's plan, which steps the model H + 1 times for D1; False: a plan outside one
        (evaluation, deployment), which with value_sum steps it H times (:func:`sb3_vsmbrl.planning.shoot`'s
        ``last_step``)
    """
    actor, (q, C) = actor_layers(model, fused_heads=True), critic_layers(model)
    out = mlp_gemms(rows, actor) * (horizon + 1) + mlp_gemms(rows * (horizon + 1), q, g=C)
    if with_ensemble:
        assert isinstance(model, VSMBRL)
        layers = ensemble_layers(model)
        assert layers is not None
        model_steps = horizon + 1 if rollout or reads_rewards(model.scorer) else horizon
        out += mlp_gemms(rows, layers[0]) * model_steps
    return out


def fit_gemms(model: VSMBRL, fit: dict[str, float]) -> list[Gemm]:
    """One refit of the ensemble from its ``last_losses`` (samples, gradient steps, epochs): the minibatches are
    laid out as :meth:`EnsembleDynamics.fit_arrays` lays them out."""
    found = ensemble_layers(model)
    dyn: Any = model.dynamics_model
    if found is None or not fit:
        return []
    layers, E = found
    n = int(fit["n_samples"])
    n_hold = min(max(1, int(n * dyn.holdout_ratio)), dyn.max_holdout, n - 1)
    n_train, updates, epochs = n - n_hold, int(fit["updates"]), int(fit["epochs"])
    sizes: list[int] = []
    for _ in range(epochs):
        for start in range(0, n_train, dyn.batch_size):
            if len(sizes) < updates:
                sizes.append(min(dyn.batch_size, n_train - start))
    out = [gemm for b in sizes for gemm in mlp_gemms(b, layers, g=E, backward=True)]
    return out + mlp_gemms(n_hold, layers, g=E) * (epochs + 3)


def _key(gemm: Gemm) -> str:
    return "x".join(str(d) for d in gemm)


def gemm_ms(gemms: Iterable[Gemm], dtype: th.dtype = th.float32, round_s: float = 2e-3, rounds: int = 7) -> dict[Gemm, float]:
    """ms of one ``th.matmul`` per distinct shape, contiguous operands, in ``dtype``: the fastest of ``rounds`` rounds
    (other processes on the machine only ever add time, and a floor is the best the machine does)."""
    times = {}
    for gemm in sorted(set(gemms)):
        g, m, k, n = gemm
        a = th.randn(*((g,) if g > 1 else ()), m, k).to(dtype)
        b = th.randn(*((g,) if g > 1 else ()), k, n).to(dtype)
        for _ in range(3):
            th.matmul(a, b)
        begin = time.perf_counter()
        th.matmul(a, b)
        reps = max(1, int(round_s / max(time.perf_counter() - begin, 1e-7)))
        per_round = []
        for _ in range(rounds):
            begin = time.perf_counter()
            for _ in range(reps):
                th.matmul(a, b)
            per_round.append((time.perf_counter() - begin) / reps)
        times[gemm] = 1e3 * min(per_round)
    return times


def physics_ms(env_id: str, repeats: int = 200) -> float:
    """Median ms of one env step's physics (``do_simulation`` for one ``frame_skip``); NaN for a non-MuJoCo env."""
    env = gym.make(env_id)
    try:
        env.reset(seed=0)
        sim = env.unwrapped
        if not hasattr(sim, "do_simulation"):
            return math.nan
        action = env.action_space.sample()
        return _median_ms(lambda: sim.do_simulation(action, sim.frame_skip), repeats)  # type: ignore[attr-defined]
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------------- throughput
def _yaml_settings(env_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """SAC's and VSMBRL's constructor arguments from the packaged YAML, less the budget, the policy, the on-board
    model and ``model_learning_starts`` (the benchmark's own), with ``imagined_warmup=0``: the benchmark times the
    steady state, all N imagined updates per SAC update from the first fit on, which a run reaches once the ramp of
    the imagined updates (the YAML's or the constructor's ``imagined_warmup`` steps) is over."""
    drop = ("n_timesteps", "policy", "dynamics", "model_learning_starts", "learning_starts")
    sac = {k: v for k, v in load_hyperparams("sac", env_id).items() if k not in drop}
    vsmbrl = {k: v for k, v in load_hyperparams("vsmbrl", env_id).items() if k not in drop}
    return sac, {**vsmbrl, "imagined_warmup": 0}


class _Timer:
    """Adds the wall time of every call of ``owner.name`` to ``totals[name]``, as an instance attribute over the
    method (so the algorithm's own ``self.name(...)`` calls go through it) until :meth:`remove`."""

    def __init__(self, owner: Any, name: str, totals: dict[str, float]) -> None:
        self.owner, self.name, self.totals = owner, name, totals
        self.fn = getattr(owner, name)
        setattr(owner, name, self)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        begin = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.totals[self.name] += time.perf_counter() - begin

    def remove(self) -> None:
        delattr(self.owner, self.name)


def _timers(model: SAC, totals: dict[str, float]) -> list[_Timer]:
    """Timers on what a step of ``learn`` calls: ``train`` (SAC's update, and VSMBRL's imagined updates within it),
    ``_sample_action`` (acting) and the ``predict`` within it, the on-board model's ``fit``."""
    timers = [_Timer(model, name, totals) for name in ("train", "_sample_action", "predict")]
    if isinstance(model, VSMBRL):
        timers.append(_Timer(model, "_train_critic_imagined", totals))
        if model.dynamics_model is not None:
            timers.append(_Timer(model.dynamics_model, "fit", totals))
    return timers


def _parts(totals: dict[str, float], seconds: float, steps: int) -> dict[str, float]:
    """One block's totals -> ms per env step of each part; the rest is the block's time less the parts."""
    per_step = {name: 1e3 * t / steps for name, t in totals.items()}
    parts = {"sac_update": per_step["train"] - per_step.get("_train_critic_imagined", 0.0)}
    if "_train_critic_imagined" in per_step:
        parts["imagined_critic_updates"] = per_step["_train_critic_imagined"]
    parts["predict"] = per_step["predict"]
    parts["acting_bookkeeping"] = per_step["_sample_action"] - per_step["predict"]
    if "fit" in per_step:
        parts["model_fit_per_step"] = per_step["fit"]
    parts["env_step_and_rest"] = 1e3 * seconds / steps - sum(parts.values())
    return parts


#: The torch operators that are matmuls (``linear`` and ``matmul`` reach one of these).
MATMUL_OPS = ("mm", "addmm", "bmm", "baddbmm")


class _MatmulTime(TorchDispatchMode):
    """Adds up the wall time of the matmul kernels that run under it, backward passes included."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds = 0.0

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        if func.overloadpacket.__name__ not in MATMUL_OPS:
            return func(*args, **(kwargs or {}))
        begin = time.perf_counter()
        out = func(*args, **(kwargs or {}))
        self.seconds += time.perf_counter() - begin
        return out


def matmul_in_situ_ms(fn: Callable[[], Any], repeats: int) -> float:
    """ms per call that ``fn``'s matmul kernels take where they run: against the floor, how much slower the same
    matmuls are inside the real computation; the rest of the part's time is everything else (elementwise ops, the
    optimizer, autograd, Python)."""
    fn()
    with _MatmulTime() as timer:
        for _ in range(repeats):
            fn()
    return 1e3 * timer.seconds / repeats


def rollout_predict(model: SAC, obs: np.ndarray) -> Any:
    """``predict`` as a training rollout calls it: for VSMBRL the plan of H + 1 model steps whose transitions go to
    D1 and whose figures go to the logger (a plain ``predict`` outside ``learn`` leaves out the last model step with
    value_sum)."""
    if not isinstance(model, VSMBRL):
        return model.predict(obs, deterministic=False)
    model._collecting = True
    try:
        return model.predict(obs, deterministic=False)
    finally:
        model._collecting = False


def in_situ(model: SAC, repeats: int = 5) -> dict[str, float]:
    """:func:`matmul_in_situ_ms` of each part of :func:`breakdown` that has matmuls, per env step."""
    obs = np.asarray(model._last_obs)
    out = {
        "sac_update": matmul_in_situ_ms(lambda: SAC.train(model, 1, model.batch_size), repeats),
        "predict": matmul_in_situ_ms(lambda: rollout_predict(model, obs), repeats),
    }
    if isinstance(model, VSMBRL):
        per_step, batch = model.n_imagined_updates(1), model.imagined_batch_size or model.batch_size
        out["imagined_critic_updates"] = matmul_in_situ_ms(lambda: model._train_critic_imagined(per_step, batch), repeats)
        if ensemble_layers(model) is not None:
            fit = matmul_in_situ_ms(lambda: model.dynamics_model.fit(model.replay_buffer), 1)  # type: ignore[union-attr]
            out["model_fit_per_step"] = fit / model.model_train_freq
    return out


def part_gemms(model: SAC) -> dict[str, list[Gemm]]:
    """The matmuls of each timed part of a step (:func:`breakdown`), per env step."""
    out = {"sac_update": sac_update_gemms(model, model.batch_size)}
    if isinstance(model, VSMBRL):
        out["imagined_critic_updates"] = imagined_gemms(
            model, model.n_imagined_updates(1), model.imagined_batch_size or model.batch_size
        )
        rows = model.n_envs * model.n_trajectories
        out["predict"] = predict_gemms(model, rows, model.rollout_horizon, with_ensemble=ensemble_layers(model) is not None)
        out["model_fit"] = fit_gemms(model, getattr(model.dynamics_model, "last_losses", {}))
    else:
        out["predict"] = mlp_gemms(model.n_envs, actor_layers(model))
    return out


def floors(models: dict[str, SAC], env_id: str, dtypes: Sequence[th.dtype] = (th.float32, th.bfloat16)) -> dict[str, Any]:
    """Per model and part: FLOPs per env step, and the floor in ms (the part's matmuls, each timed alone) in each dtype;
    the env step's floor is its physics, a simulator plan's adds M (H + 1) physics steps."""
    gemms = {name: part_gemms(model) for name, model in models.items()}
    shapes = [gemm for parts in gemms.values() for part in parts.values() for gemm in part]
    times = {dtype: gemm_ms(shapes, dtype) for dtype in dtypes}
    physics = physics_ms(env_id)
    out: dict[str, Any] = {"physics_step_ms": physics, "flops": {}, "floor_ms": {}, "floor_bf16_ms": {}, "step_floor_ms": {}}
    for name, model in models.items():
        flops, floor, floor_bf16 = {}, {}, {}
        for part, part_list in gemms[name].items():
            per_step = 1.0 / model.model_train_freq if part == "model_fit" else 1.0  # type: ignore[attr-defined]
            label = "model_fit_per_step" if part == "model_fit" else part
            flops[label] = gemm_flops(part_list) * per_step
            floor[label] = sum(times[th.float32][g] for g in part_list) * per_step
            if th.bfloat16 in times:
                floor_bf16[label] = sum(times[th.bfloat16][g] for g in part_list) * per_step
        if isinstance(model, VSMBRL) and ensemble_layers(model) is None:
            simulated = model.n_envs * model.n_trajectories * (model.rollout_horizon + 1) * physics
            floor["predict"] += simulated
            if floor_bf16:
                floor_bf16["predict"] += simulated
        floor["acting_bookkeeping"] = 0.0
        floor["env_step_and_rest"] = physics
        out["flops"][name], out["floor_ms"][name] = flops, floor
        if floor_bf16:
            floor_bf16["acting_bookkeeping"], floor_bf16["env_step_and_rest"] = 0.0, physics
            out["floor_bf16_ms"][name] = floor_bf16
        out["step_floor_ms"][name] = sum(floor.values())
    out["matmul_gflops"] = {
        str(dtype).removeprefix("torch."): {_key(g): 2e-6 * g[0] * g[1] * g[2] * g[3] / ms for g, ms in t.items()}
        for dtype, t in times.items()
    }
    return out


def matmul_peak(dtypes: Sequence[th.dtype] = (th.float32, th.bfloat16), size: int = 1024) -> dict[str, float]:
    """GFLOP/s of one (size, size) @ (size, size) matmul in each dtype: the machine's large-shape rate."""
    gemm = (1, size, size, size)
    return {
        str(dtype).removeprefix("torch."): 2e-6 * size**3 / gemm_ms([gemm], dtype, round_s=0.05, rounds=3)[gemm]
        for dtype in dtypes
    }


def throughput(
    env_id: str, dynamics: list[str], warmup: int, block: int, n_blocks: int, device: str, seed: int, repeats: int = 5
) -> dict[str, Any]:
    """Per-block env-steps/s of SAC and of VSMBRL with each on-board model (the YAML's settings), alternating blocks,
    and where each block's time went (:func:`_parts`, timed in place, median over the blocks); then the matmuls' time
    where they run and the floors of the parts."""
    sac_params, vsmbrl_params = _yaml_settings(env_id)
    start: dict[str, Any] = dict(learning_starts=warmup // 2)
    models: dict[str, Any] = {
        "sac": SAC("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed, device=device, **start, **sac_params)
    }
    if fused_adam_supported(device):
        # SAC with the same fused Adam VSMBRL uses: the ratio against it isolates what planning and imagined
        # training cost, apart from the optimizer kernel.
        policy_kwargs = {**sac_params.get("policy_kwargs", {}), "optimizer_kwargs": dict(fused=True)}
        fused = {**start, **sac_params, "policy_kwargs": policy_kwargs}
        models["sac_fused_adam"] = SAC("MlpPolicy", make_vec_env(env_id, seed=seed), seed=seed, device=device, **fused)
    for name in dynamics:
        params = dict(vsmbrl_params)
        if name == "simulator":
            params.pop("dynamics_kwargs", None)  # the YAML's describe the learned ensemble
        models[f"vsmbrl_{name}"] = VSMBRL(
            "MlpPolicy",
            make_vec_env(env_id, seed=seed),
            env_id=env_id,
            dynamics=name,
            model_learning_starts=warmup // 2,
            seed=seed,
            device=device,
            **start,
            **params,
        )
    for model in models.values():
        model.learn(warmup)
    rates: dict[str, list[float]] = {name: [] for name in models}
    blocks: dict[str, list[dict[str, float]]] = {name: [] for name in models}
    for _ in range(n_blocks):
        for name, model in models.items():
            totals: dict[str, float] = dict.fromkeys(
                ("train", "_sample_action", "predict", "_train_critic_imagined", "fit"), 0.0
            )
            timers = _timers(model, totals)
            begin = time.perf_counter()
            try:
                model.learn(block, reset_num_timesteps=False)
            finally:
                seconds = time.perf_counter() - begin
                for timer in timers:
                    timer.remove()
            rates[name].append(block / seconds)
            timed = {timer.name for timer in timers}
            blocks[name].append(_parts({k: v for k, v in totals.items() if k in timed}, seconds, block))
    medians = {name: float(np.median(r)) for name, r in rates.items()}
    steps_ms = {name: 1e3 / rate for name, rate in medians.items()}
    parts = {
        name: {part: float(np.median([b[part] for b in per_block])) for part in per_block[0]}
        for name, per_block in blocks.items()
        if name != "sac_fused_adam"
    }
    matmuls = {name: in_situ(models[name], repeats) for name in parts}
    measured = {name: models[name] for name in parts}
    settings = {
        name: {
            key: getattr(model, key)
            for key in ("n_trajectories", "horizon", "model_train_freq", "batch_size", "tau", "gamma")
            if hasattr(model, key)
        }
        | {"imagined_updates_per_step": model.n_imagined_updates(1), "imagined_buffer_size": model.imagined_buffer_size}
        for name, model in measured.items()
        if isinstance(model, VSMBRL)
    }
    return {
        "breakdown_ms": parts,
        "env_id": env_id,
        "block": block,
        "n_blocks": n_blocks,
        "settings": settings,
        "steps_per_s": rates,
        "median_steps_per_s": medians,
        "step_ms": steps_ms,
        "matmul_in_situ_ms": matmuls,
        "ratio_to_sac": {name: medians[name] / medians["sac"] for name in medians if name != "sac"},
        "ratio_to_sac_fused_adam": (
            {name: medians[name] / medians["sac_fused_adam"] for name in medians if name.startswith("vsmbrl")}
            if "sac_fused_adam" in medians
            else {}
        ),
        **floors(measured, env_id),
    }


# ---------------------------------------------------------------------------------------------------- latency
def _predict_ms(model: VSMBRL, obs: np.ndarray, deterministic: bool, repeats: int) -> tuple[float, float]:
    """Median wall and CPU (this thread's) ms of one predict call."""
    for _ in range(5):
        model.predict(obs, deterministic=deterministic)
    wall, cpu = [], []
    for _ in range(repeats):
        begin, begin_cpu = time.perf_counter(), time.thread_time()
        model.predict(obs, deterministic=deterministic)
        wall.append(time.perf_counter() - begin)
        cpu.append(time.thread_time() - begin_cpu)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def latency_model(env_id: str, device: str, seed: int) -> VSMBRL:
    """A VSMBRL with the paper's networks and a default ensemble fitted on 300 real steps, so predict plans."""
    model = VSMBRL("MlpPolicy", env_id, model_learning_starts=0, seed=seed, device=device, **PAPER)
    model.learn(300)
    assert model.dynamics_model is not None and model.dynamics_model.ready()
    return model


def latency(
    env_id: str,
    ns: list[int],
    hs: list[int],
    n_envs_list: list[int],
    repeats: int,
    device: str,
    seed: int,
    modes: Sequence[bool] = (True,),
    model: VSMBRL | None = None,
) -> dict[bool, list[dict]]:
    """Median predict() time per (N, H, n_envs), with a fitted ensemble of the default size, per ``deterministic``
    mode in ``modes``."""
    model = model or latency_model(env_id, device, seed)
    rows: dict[bool, list[dict]] = {mode: [] for mode in modes}
    for n_envs in n_envs_list:
        obs = np.stack([model.observation_space.sample() * 0.1 for _ in range(n_envs)]).astype(np.float32)
        for h in hs:
            for n in ns:
                model.n_trajectories, model.horizon = n, h
                for mode in modes:
                    ms, cpu_ms = _predict_ms(model, obs, mode, repeats)
                    rows[mode].append({"n_envs": n_envs, "N": n, "H": h, "ms": ms, "cpu_ms": cpu_ms})
    model.n_trajectories, model.horizon = 4, 4
    return rows


class _CountOps(TorchDispatchMode):
    """Counts the torch operators that reach the kernels."""

    def __init__(self) -> None:
        super().__init__()
        self.ops: Counter[str] = Counter()

    def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        self.ops[str(func.overloadpacket.__name__)] += 1
        return func(*args, **(kwargs or {}))


def op_cost_us(repeats: int = 20000) -> float:
    """Median µs of one small elementwise torch op (an add of two (4, 12) tensors): the per-operator floor."""
    a, b = th.randn(4, 12), th.randn(4, 12)
    th.add(a, b)
    rounds = []
    for _ in range(5):
        begin = time.perf_counter()
        for _ in range(repeats // 5):
            th.add(a, b)
        rounds.append((time.perf_counter() - begin) / (repeats // 5))
    return 1e6 * float(np.median(rounds))


def latency_floor(model: VSMBRL, ns: Sequence[int], horizon: int) -> list[dict[str, float]]:
    """The floor of one plan on one env per N (its matmuls timed alone, fp32 and bf16) and its FLOPs."""
    rows = []
    for n in ns:
        gemms = predict_gemms(model, n, horizon, with_ensemble=ensemble_layers(model) is not None, rollout=False)
        row = {"N": n, "H": horizon, "flops": float(gemm_flops(gemms))}
        for dtype in (th.float32, th.bfloat16):
            times = gemm_ms(gemms, dtype)
            row[str(dtype).removeprefix("torch.")] = sum(times[g] for g in gemms)
        rows.append(row)
    return rows


def profile_predict(model: VSMBRL, calls: int = 200, top: int = 15) -> dict[str, Any]:
    """cProfile of ``calls`` predict calls at the model's N and H on one env, per mode, and the torch operators one
    call runs."""
    obs = (model.observation_space.sample() * 0.1).astype(np.float32)[None]
    out: dict[str, Any] = {"N": model.n_trajectories, "H": model.horizon, "calls": calls, "op_cost_us": op_cost_us()}
    for deterministic in (True, False):
        mode = "deterministic" if deterministic else "stochastic"
        for _ in range(10):
            model.predict(obs, deterministic=deterministic)
        with _CountOps() as counter:
            model.predict(obs, deterministic=deterministic)
        profiler = cProfile.Profile()
        profiler.enable()
        for _ in range(calls):
            model.predict(obs, deterministic=deterministic)
        profiler.disable()
        stats = pstats.Stats(profiler)
        total = sum(t for _, _, t, _, _ in stats.stats.values())  # type: ignore[attr-defined]
        rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:top]  # type: ignore[attr-defined]
        text = io.StringIO()
        pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(40)
        out[mode] = {
            "ops_per_call": sum(counter.ops.values()),
            "ops": dict(counter.ops.most_common()),
            "profiled_ms_per_call": 1e3 * total / calls,
            "top_tottime": [
                {
                    "function": f"{Path(file).name}:{line}({fn})" if file != "~" else fn,
                    "calls_per_predict": n_calls / calls,
                    "tottime_ms_per_predict": 1e3 * tottime / calls,
                    "cumtime_ms_per_predict": 1e3 * cumtime / calls,
                }
                for (file, line, fn), (_, n_calls, tottime, cumtime, _) in rows
            ],
            "text": text.getvalue(),
        }
    return out


# ---------------------------------------------------------------------------------------------------- critic A/B
class StackedTwinCritic(nn.Module):
    """SB3's MLP ``ContinuousCritic`` as one module (a prototype the benchmark measures; VSMBRL does not use it):
    layer l of the C Q-nets is one (C, in, out) weight and one (C, 1, out) bias, and one ``baddbmm`` per layer runs
    every Q-net. ``critic(obs, actions)`` returns a tuple of C (b, 1) tensors like SB3's, ``q_all`` the (C, b, 1)
    stack; ``optimizer`` is Adam over the stacked weights, fused where the device has it.

    :param critic: the critic whose weights (and activation) are copied
    :param learning_rate: the optimizer's learning rate
    """

    def __init__(self, critic: ContinuousCritic, learning_rate: float = 3e-4) -> None:
        super().__init__()
        nets = [[m for m in q_net.children() if isinstance(m, nn.Linear)] for q_net in critic.q_networks]
        acts = {type(m) for q_net in critic.q_networks for m in q_net.children() if not isinstance(m, nn.Linear)}
        if acts != {nn.ReLU}:
            raise TypeError(f"StackedTwinCritic: ReLU MLPs only, got {acts}")
        self.n_critics = len(nets)
        self.weights = nn.ParameterList(
            nn.Parameter(th.stack([net[d].weight.detach().t() for net in nets]).contiguous()) for d in range(len(nets[0]))
        )
        self.biases = nn.ParameterList(
            nn.Parameter(th.stack([net[d].bias.detach() for net in nets]).unsqueeze(1).contiguous())
            for d in range(len(nets[0]))
        )
        device = self.weights[0].device
        self.optimizer = th.optim.Adam(self.parameters(), lr=learning_rate, fused=fused_adam_supported(device) or None)

    def q_all(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        x = th.cat([obs, actions], dim=1)  # (b, S + A)
        h = x.expand(self.n_critics, *x.shape)  # (C, b, S + A)
        last = len(self.weights) - 1
        for depth, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = th.baddbmm(bias, h, weight)
            h = F.relu(h) if depth < last else h
        return h  # (C, b, 1)

    def forward(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        return tuple(self.q_all(obs, actions).unbind(0))

    def q1_forward(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.q_all(obs, actions)[0]


def _interleaved(fns: dict[str, Callable[[], Any]], rounds: int, reps: int) -> dict[str, list[float]]:
    """Per-call ms of each function, ``reps`` calls per round, the order reversed every other round."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(rounds):
        for name in list(fns) if r % 2 == 0 else list(reversed(fns)):
            begin = time.perf_counter()
            for _ in range(reps):
                fns[name]()
            times[name].append(1e3 * (time.perf_counter() - begin) / reps)
    return times


def _ab_summary(times: dict[str, list[float]], a: str, b: str) -> dict[str, float]:
    ratios = np.asarray(times[a]) / np.asarray(times[b])
    medians = {f"{name}_ms": float(np.median(times[name])) for name in (a, b)}
    return {**medians, "median_ratio": float(np.median(ratios))}


def critic_ab(env_id: str, device: str, seed: int, rounds: int = 15) -> dict[str, Any]:
    """SB3's twin critic against :class:`StackedTwinCritic`, interleaved: (1) one SAC critic update (forward, MSE
    loss, backward, fused Adam step) on a batch; (2) VSMBRL's imagined-update loop, ``_train_critic_imagined`` itself,
    with the stacked critic and its target put in place of SB3's. ``median_ratio`` is SB3's time over the stacked one's
    (above 1: the stacked one is faster)."""
    th.manual_seed(seed)
    _, params = _yaml_settings(env_id)
    params.pop("dynamics_kwargs", None)
    model = VSMBRL("MlpPolicy", env_id, env_id=env_id, seed=seed, device=device, **params)  # builds the nets only
    model.set_logger(Logger(None, []))
    b, S, A = model.batch_size, model.observation_space.shape[0], model.action_space.shape[0]  # type: ignore[index]
    sb3, sb3_target = model.critic, model.critic_target
    stacked = StackedTwinCritic(sb3, model.lr_schedule(1.0)).to(device)
    stacked_target = StackedTwinCritic(sb3_target).to(device)
    obs, actions, target = (th.randn(b, d, device=device) for d in (S, A, 1))

    def sb3_update() -> None:
        loss = 0.5 * sum(F.mse_loss(q, target) for q in sb3(obs, actions))
        sb3.optimizer.zero_grad()
        loss.backward()  # type: ignore[union-attr]
        sb3.optimizer.step()

    def stacked_update() -> None:
        loss = 0.5 * ((stacked.q_all(obs, actions) - target) ** 2).mean(dim=(1, 2)).sum()
        stacked.optimizer.zero_grad()
        loss.backward()
        stacked.optimizer.step()

    # The same numbers: the stacked module computes SB3's Q-values (before any update; both then train alike).
    with th.no_grad():
        q_gap = float((th.cat(sb3(obs, actions), dim=1) - stacked.q_all(obs, actions).squeeze(-1).t()).abs().max())
    single = _interleaved({"sb3": sb3_update, "stacked": stacked_update}, rounds, 20)

    # D1 filled with random transitions, so the loop draws real minibatches.
    n, per_step = 20 * b, model.n_imagined_updates(1)
    model.imagined_buffer.add(
        th.randn(n, S, device=device), th.rand(n, A, device=device) * 2 - 1, th.randn(n, S, device=device),
        th.randn(n, device=device), th.zeros(n, device=device),
    )  # fmt: skip

    def loop(critic: nn.Module, critic_target: nn.Module, hand: bool = False) -> Callable[[], None]:
        def run() -> None:
            model.critic, model.critic_target = critic, critic_target  # type: ignore[assignment]
            if hand:
                model.__dict__.pop("_critic_regression", None)  # the agent's own choice: by hand, for SB3's MLP
            else:
                model._critic_regression = lambda: None  # type: ignore[method-assign]  # autograd
            model._train_critic_imagined(per_step, b)

        return run

    looped = _interleaved({"sb3": loop(sb3, sb3_target), "stacked": loop(stacked, stacked_target)}, rounds, 3)
    # By hand against autograd: a gap of about a tenth, so many short rounds, one loop each, alternated.
    by_hand = _interleaved({"sb3": loop(sb3, sb3_target), "sb3_hand": loop(sb3, sb3_target, True)}, 10 * rounds, 1)
    model.critic, model.critic_target = sb3, sb3_target
    model.__dict__.pop("_critic_regression", None)
    return {
        "env_id": env_id,
        "batch": b,
        "n_critics": stacked.n_critics,
        "imagined_updates": per_step,
        "q_max_abs_diff": q_gap,
        "critic_update": _ab_summary(single, "sb3", "stacked"),
        "imagined_loop": _ab_summary(looped, "sb3", "stacked"),
        "imagined_loop_hand": _ab_summary(by_hand, "sb3", "sb3_hand"),
        "rounds": rounds,
    }


# ---------------------------------------------------------------------------------------------------- time to a return
def _eval_rows(path: Path) -> list[tuple[float, float, float]]:
    """(timesteps, return_mean, train_time_s) per row of an ``eval.csv``."""
    with open(path, newline="") as file:
        return [(float(r["timesteps"]), float(r["return_mean"]), float(r["train_time_s"])) for r in csv.DictReader(file)]


def _median(values: Sequence[float]) -> float:
    """Median, ``inf`` (not reached) counting as the largest value."""
    return float(np.median(np.asarray(values, dtype=float))) if values else math.nan


def time_to_return(sweep: str | Path) -> list[dict[str, Any]]:
    """For each env of a sweep folder (``runs/ENV/METHOD/seedS/eval.csv``) and each method other than ``sac``: the
    training seconds (``train_time_s``) at the first evaluation whose ``return_mean`` reaches SAC's final return, the
    mean over SAC's seeds of their last evaluation's, within SAC's budget; ``inf`` where a seed never reaches it.

    :return: one row per (env, method): the target, SAC's training seconds to its budget (median over seeds), the
        per-seed seconds and steps, their median (``inf`` when at least half the seeds never get there) and SAC's
        median seconds over it (above 1: the method reaches SAC's final return sooner than SAC does its budget)
    """
    rows = []
    for env_dir in sorted(p for p in (Path(sweep) / "runs").iterdir() if p.is_dir()):
        sac = {p.parent.name: _eval_rows(p) for p in sorted(env_dir.glob("sac/seed*/eval.csv"))}
        sac = {seed: r for seed, r in sac.items() if r}
        if not sac:
            continue
        budget = min(r[-1][0] for r in sac.values())
        finals = [next(ret for step, ret, _ in reversed(r) if step <= budget) for r in sac.values()]
        target = float(np.mean(finals))
        sac_seconds = _median([next(t for step, _, t in reversed(r) if step <= budget) for r in sac.values()])
        for method_dir in sorted(p for p in env_dir.iterdir() if p.is_dir() and p.name != "sac"):
            seeds: dict[str, dict[str, float]] = {}
            for path in sorted(method_dir.glob("seed*/eval.csv")):
                reached = [(step, t) for step, ret, t in _eval_rows(path) if step <= budget and ret >= target]
                step, seconds = reached[0] if reached else (math.inf, math.inf)
                seeds[path.parent.name] = {"train_time_s": seconds, "timesteps": step}
            if not seeds:
                continue
            median = _median([s["train_time_s"] for s in seeds.values()])
            rows.append(
                {
                    "env_id": env_dir.name,
                    "method": method_dir.name,
                    "budget": budget,
                    "sac_final_return": target,
                    "sac_seeds": len(sac),
                    "sac_train_time_s": sac_seconds,
                    "seeds": seeds,
                    "median_train_time_s": median,
                    "sac_time_over_method_time": sac_seconds / median if median > 0 else math.nan,
                }
            )
    return rows


def time_to_return_markdown(rows: list[dict[str, Any]], sweep: str | Path) -> str:
    def cell(seconds: float, step: float | None = None) -> str:
        if math.isinf(seconds):
            return "not reached"
        return f"{seconds:.0f} s" + (f" ({step:.0f} steps)" if step is not None else "")

    lines = [
        f"**Time to SAC's final return** (`{sweep}`): training seconds at the first evaluation reaching the mean of "
        "SAC's seeds' final returns, within SAC's budget",
        "",
        "| env | budget | SAC final return | SAC s to budget | method | per seed | median | SAC s / method s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        seeds = ", ".join(f"{name}: {cell(s['train_time_s'], s['timesteps'])}" for name, s in r["seeds"].items())
        ratio = r["sac_time_over_method_time"]
        ratio_cell = f"{ratio:.2f}" if math.isfinite(ratio) and ratio > 0 else ""
        lines.append(
            f"| {r['env_id']} | {r['budget']:.0f} | {r['sac_final_return']:.1f} | {r['sac_train_time_s']:.0f} | "
            f"{r['method']} | {seeds} | {cell(r['median_train_time_s'])} | {ratio_cell} |"
        )
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------- report
PARTS = ("sac_update", "imagined_critic_updates", "predict", "acting_bookkeeping", "model_fit_per_step", "env_step_and_rest")


def _latency_table(rows: list[dict], title: str) -> list[str]:
    ns = sorted({r["N"] for r in rows})
    lines = [f"**{title}**", "", "| n_envs | H | " + " | ".join(f"N={n}" for n in ns) + " |"]
    lines.append("|---|---|" + "---|" * len(ns))
    for n_envs in sorted({r["n_envs"] for r in rows}):
        for h in sorted({r["H"] for r in rows}):
            cells = [f"{r['ms']:.2f}" for n in ns for r in rows if (r["n_envs"], r["H"], r["N"]) == (n_envs, h, n)]
            lines.append(f"| {n_envs} | {h} | " + " | ".join(cells) + " |")
    by_key = {(r["n_envs"], r["H"], r["N"]): r for r in rows}
    if (1, 4, 4) in by_key and (1, 4, 256) in by_key:
        small, large = by_key[(1, 4, 4)], by_key[(1, 4, 256)]
        lines += [
            "",
            f"latency(N=256) / latency(N=4) at H=4, one env: {large['ms'] / small['ms']:.2f} "
            f"(CPU time: {small['cpu_ms']:.2f} and {large['cpu_ms']:.2f} ms, ratio {large['cpu_ms'] / small['cpu_ms']:.2f})",
        ]
    return [*lines, ""]


def _throughput_markdown(tp: dict[str, Any]) -> list[str]:
    lines = [
        f"**Throughput on {tp['env_id']}** (median of {tp['n_blocks']} alternating blocks of {tp['block']} env steps)",
        "",
        "| method | env-steps/s | ratio to SAC | ratio to SAC with fused Adam |",
        "|---|---|---|---|",
    ]
    fused = tp.get("ratio_to_sac_fused_adam", {})
    for name, rate in tp["median_steps_per_s"].items():
        ratio = "1.00" if name == "sac" else f"{tp['ratio_to_sac'][name]:.2f}"
        ratio_fused = "1.00" if name == "sac_fused_adam" else (f"{fused[name]:.2f}" if name in fused else "")
        lines.append(f"| {name} | {rate:.1f} | {ratio} | {ratio_fused} |")
    lines.append("")
    for name, parts in tp.get("breakdown_ms", {}).items():
        summary = ", ".join(f"{part} {ms:.2f}" for part, ms in parts.items())
        lines.append(f"Per env step, ms (median over the blocks, timed in place), {name}: {summary}")
    lines.append("")
    if "floor_ms" not in tp:
        return lines
    names = list(tp["breakdown_ms"])
    lines += [
        "**Per env step: measured ms / its matmuls where they run, ms / floor ms (the same matmuls timed alone, fp32) / "
        "bf16 floor ms / MFLOPs**",
        "",
        "| part | " + " | ".join(names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for part in PARTS:
        cells = []
        for name in names:
            if part not in tp["breakdown_ms"][name]:
                cells.append("")
                continue
            ms, floor = tp["breakdown_ms"][name][part], tp["floor_ms"][name].get(part, math.nan)
            bf16 = tp.get("floor_bf16_ms", {}).get(name, {}).get(part, math.nan)
            flops = tp["flops"][name].get(part)
            situ = tp.get("matmul_in_situ_ms", {}).get(name, {}).get(part)
            cell = f"{ms:.2f} / " + (f"{situ:.2f}" if situ is not None else "-") + f" / {floor:.2f} / {bf16:.2f}"
            cells.append(cell + (f" / {flops / 1e6:.0f}" if flops is not None else ""))
        lines.append(f"| {part} | " + " | ".join(cells) + " |")
    totals = [f"{tp['step_ms'][n]:.1f} / {tp['step_floor_ms'][n]:.1f}" for n in names]
    lines.append("| whole step | " + " | ".join(totals) + " |")
    lines.append("")
    sac_ms = tp["step_ms"]["sac"]
    for name in names:
        if name.startswith("vsmbrl"):
            lines.append(
                f"{name} at its floor: {tp['step_floor_ms'][name]:.1f} ms a step, {sac_ms / tp['step_floor_ms'][name]:.2f}x "
                f"SB3 SAC as measured, {tp['step_floor_ms']['sac'] / tp['step_floor_ms'][name]:.2f}x SAC at its floor"
            )
    lines += ["", f"Env step physics alone: {tp['physics_step_ms']:.3f} ms", ""]
    return lines


def markdown(result: dict[str, Any]) -> str:
    load = result.get("load_average")
    lines = [
        f"Date {result['date']}, commit `{result['commit']}`, device `{result['device']}`, `{result['command']}`"
        + (f", load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start" if load else ""),
        "",
    ]
    if "matmul_peak_gflops" in result:
        peak = result["matmul_peak_gflops"]
        lines += [
            "Matmul rate, 1024^3, GFLOP/s: " + ", ".join(f"{dtype} {rate:.0f}" for dtype, rate in peak.items()),
            "",
        ]
    if "throughput" in result:
        lines += _throughput_markdown(result["throughput"])
        rates = result["throughput"].get("matmul_gflops", {})
        if rates:
            shapes = [s for s in ("1x256x256x256", "1x4x256x256", "2x4x256x256", "7x256x200x200") if s in rates["float32"]]
            lines += [
                "Matmul rate at the parts' shapes (g x m x k x n), GFLOP/s: "
                + "; ".join(f"{s}: " + ", ".join(f"{d} {rates[d][s]:.0f}" for d in rates) for s in shapes),
                "",
            ]
    if "latency" in result:
        lines += _latency_table(result["latency"], "predict() latency, ms (median), deterministic")
    if "latency_floor_ms" in result:
        floor = {r["N"]: r for r in result["latency_floor_ms"]}
        cells = ", ".join(
            f"N={n}: {r['float32']:.2f} fp32, {r['bfloat16']:.2f} bf16 ({r['flops'] / 1e6:.0f} MFLOPs)"
            for n, r in floor.items()
        )
        lines += [f"Floor of one plan, one env, H={result['latency_floor_ms'][0]['H']} (its matmuls timed alone), ms: {cells}"]
        if 4 in floor and 256 in floor:
            lines.append(f"floor(N=256) / floor(N=4), fp32: {floor[256]['float32'] / floor[4]['float32']:.1f}")
        lines.append("")
    if "latency_stochastic" in result:
        lines += _latency_table(result["latency_stochastic"], "predict() latency, ms (median), stochastic")
    if "profile" in result:
        prof = result["profile"]
        lines.append(
            f"**Where predict's time goes** (N={prof['N']}, H={prof['H']}, one env, cProfile of {prof['calls']} calls; "
            f"one small torch op costs {prof['op_cost_us']:.1f} µs here)"
        )
        lines.append("")
        for mode in ("deterministic", "stochastic"):
            p = prof[mode]
            top = "; ".join(
                f"{row['function']} {row['tottime_ms_per_predict']:.3f} ms ({row['calls_per_predict']:.0f} calls)"
                for row in p["top_tottime"][:8]
            )
            lines.append(
                f"- {mode}: {p['ops_per_call']} torch operators per call; profiled {p['profiled_ms_per_call']:.2f} ms "
                f"per call; own time, largest first: {top}"
            )
        lines.append("")
    if "critic_ab" in result:
        ab = result["critic_ab"]
        one, loop, hand = ab["critic_update"], ab["imagined_loop"], ab["imagined_loop_hand"]
        lines += [
            f"**Stacked twin critic against SB3's** ({ab['env_id']} dims, batch {ab['batch']}, {ab['rounds']} interleaved "
            f"rounds; Q-values equal to {ab['q_max_abs_diff']:.1e})",
            "",
            "| | SB3 ContinuousCritic, ms | stacked, ms | median ratio SB3 / stacked |",
            "|---|---|---|---|",
            f"| one critic update (forward, MSE, backward, fused Adam) | {one['sb3_ms']:.2f} | {one['stacked_ms']:.2f} | "
            f"{one['median_ratio']:.2f} |",
            f"| `_train_critic_imagined`, {ab['imagined_updates']} updates | {loop['sb3_ms']:.2f} | {loop['stacked_ms']:.2f} "
            "| "
            f"{loop['median_ratio']:.2f} |",
            "",
            f"**The imagined updates' gradient by hand against autograd** (`_train_critic_imagined`, "
            f"{ab['imagined_updates']} updates, SB3's critic, {10 * ab['rounds']} alternated rounds of one call; "
            f"`CriticRegression`, the same bits): autograd {hand['sb3_ms']:.2f} ms, by hand {hand['sb3_hand_ms']:.2f} ms, "
            f"median ratio {hand['median_ratio']:.2f}.",
            "",
        ]
    if "time_to_return" in result:
        lines.append(time_to_return_markdown(result["time_to_return"], result["from_sweep"]))
    if "peak_rss_mib" in result:
        lines.append(f"Peak RSS: {result['peak_rss_mib']:.0f} MiB")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sb3_vsmbrl.benchmark speed", description=__doc__)
    parser.add_argument("--env", default="Hopper-v5")
    parser.add_argument("--dynamics", nargs="+", default=["ensemble", "simulator"], choices=["ensemble", "simulator"])
    parser.add_argument("--warmup", type=int, default=1500, help="env steps before timing (half of them random)")
    parser.add_argument("--block", type=int, default=250, help="env steps per timed block (a multiple of model_train_freq)")
    parser.add_argument("--blocks", type=int, default=5, help="timed blocks per method")
    parser.add_argument("--n", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    parser.add_argument("--h", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--n-envs", type=int, nargs="+", default=[1, 8])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (1 avoids oversubscription)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--skip", nargs="*", default=[], choices=["throughput", "latency", "stochastic", "profile", "critic"])
    parser.add_argument("--ab-rounds", type=int, default=15, help="interleaved rounds of the critic A/B")
    parser.add_argument(
        "--from-sweep",
        default=None,
        help="a sweep folder: report only the training time each VSMBRL method needs for SAC's final return",
    )
    parser.add_argument("--out", default="bench_out/speed")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "date": date.today().isoformat(),
        "time_utc": datetime.now(timezone.utc).strftime("%H:%M"),
        "commit": _commit(),
        "device": args.device if args.device != "cpu" else f"cpu ({platform.processor() or platform.machine()})",
        "threads": args.threads,
        "load_average": _load_average(),
        "command": "python -m sb3_vsmbrl.benchmark speed " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    if args.from_sweep is not None:
        result["from_sweep"] = args.from_sweep
        result["time_to_return"] = time_to_return(args.from_sweep)
        (out / "time_to_return.json").write_text(json.dumps(result, indent=2))
        table = markdown(result)
        (out / "time_to_return.md").write_text(table)
        print(table)
        return
    if args.device == "cpu":
        result["matmul_peak_gflops"] = matmul_peak()
    if "latency" not in args.skip:
        model = latency_model(args.env, args.device, args.seed)
        modes = (True,) if "stochastic" in args.skip else (True, False)
        rows = latency(args.env, args.n, args.h, args.n_envs, args.repeats, args.device, args.seed, modes, model)
        result["latency"] = rows[True]
        if False in rows:
            result["latency_stochastic"] = rows[False]
        if 4 in args.h:
            result["latency_floor_ms"] = latency_floor(model, args.n, 4)
        if "profile" not in args.skip:
            result["profile"] = profile_predict(model)
            (out / "predict_profile.txt").write_text(
                "\n".join(f"== {mode}\n{result['profile'][mode].pop('text')}" for mode in ("deterministic", "stochastic"))
            )
    if "throughput" not in args.skip:
        result["throughput"] = throughput(
            args.env, args.dynamics, args.warmup, args.block, args.blocks, args.device, args.seed
        )
    if "critic" not in args.skip:
        result["critic_ab"] = critic_ab(args.env, args.device, args.seed, args.ab_rounds)
    result["load_average_end"] = _load_average()
    result["peak_rss_mib"] = _peak_rss_mib()
    (out / "speed.json").write_text(json.dumps(result, indent=2))
    table = markdown(result)
    (out / "speed.md").write_text(table)
    print(table)


if __name__ == "__main__":
    main()
