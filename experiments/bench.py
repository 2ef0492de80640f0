"""Speed of one agent configuration on whatever device JAX finds, written to one JSON file.

    python experiments/bench.py                          # the GPU presets' agent, Pong's 6 actions
    python experiments/bench.py --preset debug --quick   # a CPU smoke run, a few steps of each
    python experiments/bench.py --dtype float32 --out experiments/results/fp32.json

Measured (medians after warm-up; compilation is timed apart, as `compile_s`):
  train_step_ms     the jitted `Agent.train_step` on a synthetic B x T batch already on device,
                    each call waited for; train_step_back_to_back_ms is the mean of the same
                    calls dispatched one after the other, as training dispatches them, and
                    train_step_launch_ms the median time until a waited-for call returned
  wm_step_ms        its world-model part alone: loss, gradient and Adam update
  ac_step_ms        its behaviour part alone: imagination from a fixed posterior, actor-critic
                    loss, gradients and updates
  wm_forward_ms     the world-model loss alone, forward only (for the per-part table; not
                    with --quick)
  imagine_forward_ms  imagination alone, forward only (not with --quick)
  compile_cached_s  the train step's compilation again from the persistent compilation cache
  policy_step_ms    `Agent.policy_step` for 1 env as training acts (sampled actions) and 16
                    as evaluation does (greedy), action fetched to the host
  env_steps_per_s   atari:pong (1 env) and dmc:walker_run (4 envs), random actions
  eval_env          atari:pong as the atari100k preset evaluates: 16 envs in its env_workers
                    worker processes (2 with --quick), and the same 16 in one process
  agent_steps_per_s real training on atari:pong with `train.train`, prefill and compilation
                    excluded; projected_100k_min extrapolates it to an Atari 100k run, with the
                    prefill, the evaluations and one compilation of the train step (compile_s)
  train_step_flops_jaxpr  the matmul and convolution FLOPs of the traced train step, every scan
                    iteration counted; train_step_flops is XLA's cost analysis of the compiled
                    step, which on a GPU counts far less (13 and 30 % of the world-model update's
                    jaxpr FLOPs on the H100 in float32 and bfloat16, a step without a scan), so
                    the achieved TFLOP/s are those of the jaxpr count
Before anything is timed, the end-to-end run's logger and Pong env are built once, so that a
package that training needs and this Python lacks (the TensorBoard writer, ALE) stops the
bench at once (exit status 1), not after the minutes of the micro-benchmarks.
Impure (timers, environments, files): nothing here is meant to run under jit.
"""

from __future__ import annotations

import argparse
import concurrent.futures as concurrent_futures
import dataclasses
import datetime
import importlib.util
import json
import math
import os
import pathlib
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any, NamedTuple

ROOT = pathlib.Path(__file__).resolve().parents[1]
if importlib.util.find_spec("twister_jax") is None:  # run from a checkout without installing
    sys.path.insert(0, str(ROOT / "src"))
os.environ.setdefault("MUJOCO_GL", "egl")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from twister_jax import config as configs  # noqa: E402
from twister_jax.agent import Agent, TrainState, make_agent  # noqa: E402
from twister_jax.config import AgentConfig  # noqa: E402
from twister_jax.envs import make_env  # noqa: E402
from twister_jax.envs.base import ActionSpec  # noqa: E402
from twister_jax.imagine import imagine  # noqa: E402
from twister_jax.logs import Logger, read_jsonl  # noqa: E402
from twister_jax.train import (  # noqa: E402
    ASYNC_DISPATCH_ENV,
    random_actions,
    to_env_actions,
    train,
    use_async_dispatch,
)
from twister_jax.types import Batch  # noqa: E402
from twister_jax.world_model import Posterior, world_model_loss  # noqa: E402

PONG_ACTIONS = 6
ENVS = {"atari:pong": 1, "dmc:walker_run": 4}  # benchmarked envs -> parallel sub-envs
EVAL_ENV = "atari:pong"  # benchmarked in the evaluation configuration of the atari100k preset
QUICK_EVAL_WORKERS = 2  # --quick: fewer worker processes to start
POLICY_ENVS = {1: False, 16: True}  # env count -> greedy: training acts with 1, evaluation 16
EVAL_VECTOR_STEPS = {False: 100, True: 4}  # timed vector steps of the eval envs, by --quick
PONG_EPISODE_STEPS = 4000  # assumed agent steps of one evaluation episode of Pong
TARGET_STEPS = 100_000

# Defaults of the full run, and of --quick (a smoke run: a few steps of everything).
DEFAULTS = {"steps": 100, "warmup": 3, "policy_steps": 200, "env_steps": 400}
QUICK = {"steps": 3, "warmup": 1, "policy_steps": 5, "env_steps": 20, "e2e_steps": 16}
E2E_STEPS = {"paper": 2000, "debug": 200}


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("paper", "debug"), default="paper",
                   help="paper: the GPU presets' agent (config.gpu_agent) with Pong's 6 actions, "
                        "in --dtype; debug: debug_agent()")
    p.add_argument("--out", default=None,
                   help="JSON path (default experiments/results/bench-<device>-<date>.json, "
                        "with -debug before .json for the debug preset)")
    p.add_argument("--steps", type=int, default=None,
                   help="timed train, world-model and actor-critic steps (default 100)")
    p.add_argument("--warmup", type=int, default=None,
                   help="untimed steps before each timed series (default 3, at least 1)")
    p.add_argument("--policy-steps", type=int, default=None,
                   help="timed policy steps per env count (default 200)")
    p.add_argument("--env-steps", type=int, default=None,
                   help="agent steps of each environment benchmark (default 400)")
    p.add_argument("--e2e-steps", type=int, default=None,
                   help="agent steps of real training after prefill (paper 2000, debug 200)")
    p.add_argument("--e2e-prefill", type=int, default=None,
                   help="prefill of the training run (default: the training preset's)")
    p.add_argument("--skip-env", nargs="*", default=[], metavar="ENV",
                   help="env families or names to skip, e.g. dmc or atari:pong")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                   help="ModelConfig.compute_dtype of the networks (default: the preset's, "
                        "paper: bfloat16 as the GPU presets train)")
    p.add_argument("--unroll", type=int, default=None,
                   help="ActorCriticConfig.unroll: imagination steps per scan iteration "
                        "(default: the preset's; paper: the whole horizon, as in training)")
    p.add_argument("--quick", action="store_true",
                   help="a few steps of everything and no DMC: a smoke run, not a measurement")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    fill = {**DEFAULTS, "e2e_steps": E2E_STEPS[args.preset]}
    if args.quick:
        fill.update(QUICK)
    for name, value in fill.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    if args.quick and not any(s in ("dmc", "dmc:walker_run") for s in args.skip_env):
        args.skip_env = [*args.skip_env, "dmc"]
    for name in ("steps", "policy_steps", "env_steps", "e2e_steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    args.warmup = max(1, args.warmup)
    return args


def agent_config(preset: str, dtype: str | None = None,
                 unroll: int | None = None) -> AgentConfig:
    """The agent that the GPU training presets use (`paper`) or the debug agent, with, unless
    None, `dtype` compute and `unroll` imagination steps per scan iteration."""
    cfg = configs.gpu_agent() if preset == "paper" else configs.debug_agent()
    model = cfg.model if dtype is None else dataclasses.replace(cfg.model, compute_dtype=dtype)
    ac = cfg.ac if unroll is None else dataclasses.replace(cfg.ac, unroll=unroll)
    return dataclasses.replace(cfg, model=model, ac=ac)


def synthetic_batch(rng: np.random.Generator, B: int, T: int, num_actions: int) -> Batch:
    """Uniform noise frames [B, T, 64, 64, 3] uint8, random one-hot actions, a few episode ends."""
    return Batch(
        obs=rng.integers(0, 256, (B, T, 64, 64, 3), dtype=np.uint8),
        action=np.eye(num_actions, dtype=np.float32)[rng.integers(0, num_actions, (B, T))],
        reward=rng.normal(size=(B, T)).astype(np.float32),
        is_first=rng.random((B, T)) < 0.01,
        is_terminal=rng.random((B, T)) < 0.01,
    )


# ---------------------------------------------------------------------------------------------
# The two parts of `Agent.update`, each one jit boundary, built from the same functions.


def make_wm_step(agent: Agent) -> Callable:
    """(state, batch, key) -> (state, (metrics, posterior)): the world-model update alone."""

    def wm_step(state: TrainState, batch: Batch, key: jax.Array):
        key_wm, _ = jax.random.split(key)  # as in `Agent.update`
        state, metrics, posterior = agent.world_model_update(state, batch, key_wm)
        return state, (metrics, posterior)

    return jax.jit(wm_step, donate_argnums=0)


def make_ac_step(agent: Agent) -> Callable:
    """(state, posterior, key) -> (state, metrics): imagination and the actor-critic update."""

    def ac_step(state: TrainState, posterior: Posterior, key: jax.Array):
        _, key_imag = jax.random.split(key)  # as in `Agent.update`
        return agent.behaviour_update(state, posterior, key_imag)

    return jax.jit(ac_step, donate_argnums=0)


def checksum(tree) -> jax.Array:
    """The float32 sum of every entry of `tree`: one scalar that depends on all of it."""
    return sum(jnp.sum(jnp.asarray(x, jnp.float32)) for x in jax.tree_util.tree_leaves(tree))


def make_forward_parts(agent: Agent) -> dict[str, Callable]:
    """Forward passes alone, for the per-part table: (state, batch or posterior, key) -> a
    scalar. Each program computes all of its outputs (the loss with its metrics and posterior,
    or the whole imagined trajectory) and returns only their `checksum`, so that the time is
    the computation's, not that of allocating and writing outputs that the steps consume
    inside their programs."""
    cfg, nets = agent.config, agent.networks

    def wm_forward(state: TrainState, batch: Batch, key: jax.Array):
        return checksum(world_model_loss(state.wm_params, batch, key, nets, cfg,
                                         agent.discrete))

    def imagine_forward(state: TrainState, posterior: Posterior, key: jax.Array):
        return checksum(imagine(state.wm_params, state.actor_params, posterior, key, nets,
                                cfg.ac.horizon, agent.discrete, cfg.ac.unroll))

    return {"wm_forward": jax.jit(wm_forward), "imagine_forward": jax.jit(imagine_forward)}


# ---------------------------------------------------------------------------------------------
# Timing and FLOPs.


class Program(NamedTuple):
    """What compiling one jitted step tells: its compile time and two FLOP counts."""

    compile_s: float  # trace, lower and compile
    flops: float | None  # XLA's cost analysis
    flops_jaxpr: float  # `jaxpr_flops` of the traced step


def compile_timed(jitted, args) -> Program:
    """Traces, lowers and compiles `jitted` for `args` (arrays or jax.ShapeDtypeStruct); later
    calls with such arguments reuse the executable."""
    start = time.perf_counter()
    traced = jitted.trace(*args)
    compiled = traced.lower().compile()
    seconds = time.perf_counter() - start
    return Program(seconds, xla_flops(compiled), jaxpr_flops(traced.jaxpr))


def compile_all(programs: dict[str, tuple[Callable, tuple]], concurrent: bool
                ) -> dict[str, Program]:
    """`compile_timed` of each (jitted, args), one after the other or in threads at once (XLA
    compiles without the GIL: faster in all, but then each time includes contention)."""
    if not concurrent:
        return {name: compile_timed(*program) for name, program in programs.items()}
    with concurrent_futures.ThreadPoolExecutor(max(1, os.cpu_count() or 1)) as pool:
        futures = {name: pool.submit(compile_timed, *program)
                   for name, program in programs.items()}
        return {name: future.result() for name, future in futures.items()}


def xla_flops(compiled) -> float | None:
    """`flops` of `Compiled.cost_analysis()`: a dict, or a list of dicts (one per device)."""
    try:
        cost = compiled.cost_analysis()
    except Exception:  # some backends have no cost model
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    flops = (cost or {}).get("flops")
    return float(flops) if flops is not None and flops > 0 else None


def median_step_ms(step: Callable, carry, keys: list, warmup: int):
    """Runs carry, out = step(carry, key) for every key, blocking on each; returns the final
    carry, the median milliseconds of the calls after the first `warmup`, and the median
    milliseconds until such a call returned: the host's cost of launching a step onto an idle
    device (where it is above the device's time, a loop that launches ahead waits on the
    host)."""
    times, launches = [], []
    for i, key in enumerate(keys):
        start = time.perf_counter()
        carry, out = step(carry, key)
        returned = time.perf_counter()
        jax.block_until_ready((carry, out))
        if i >= warmup:
            times.append(1e3 * (time.perf_counter() - start))
            launches.append(1e3 * (returned - start))
    return carry, statistics.median(times), statistics.median(launches)


def back_to_back_ms(step: Callable, carry, keys: list):
    """Runs carry, out = step(carry, key) for every key without waiting in between, as the
    training loop dispatches its updates, then blocks once. Returns the final carry and the
    mean milliseconds per call: the step's throughput, with the host's launch of one step
    overlapping the device's run of the one before where the runtime allows it. (Once the
    runtime's queue of launched steps is full, a call returns only as the device finishes an
    earlier one, so the time until a call returns here is not the host's cost; see
    `median_step_ms`.)"""
    start = time.perf_counter()
    out = None
    for key in keys:
        carry, out = step(carry, key)
    jax.block_until_ready((carry, out))
    return carry, 1e3 * (time.perf_counter() - start) / len(keys)


def step_keys(seed: int, n: int) -> list:
    root = jax.random.PRNGKey(seed)
    return jax.block_until_ready([jax.random.fold_in(root, i) for i in range(n)])


def jaxpr_flops(jaxpr) -> float:
    """2 x multiply-adds of every dot_general and convolution of a (closed) jaxpr, counting each
    iteration of a scan; a cond counts its costliest branch, a while loop its body once. The taps
    of a convolution that fall on the inserted zeros of an lhs dilation are not counted."""
    jaxpr = getattr(jaxpr, "jaxpr", jaxpr)
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (contract, _), _ = eqn.params["dimension_numbers"]
            lhs = eqn.invars[0].aval.shape
            k = math.prod(lhs[d] for d in contract)
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k
        elif name == "conv_general_dilated":
            rhs = eqn.invars[1].aval.shape
            spec = eqn.params["dimension_numbers"].rhs_spec  # (out, in, *spatial)
            k = rhs[spec[1]] * math.prod(rhs[d] for d in spec[2:])
            holes = math.prod(eqn.params["lhs_dilation"])  # zeros of a transposed convolution
            total += 2.0 * math.prod(eqn.outvars[0].aval.shape) * k / holes
        inner = 0.0
        for value in eqn.params.values():
            subs = value if isinstance(value, (tuple, list)) else (value,)
            costs = [jaxpr_flops(s) for s in subs if hasattr(getattr(s, "jaxpr", s), "eqns")]
            if costs:
                inner += max(costs) if name == "cond" else sum(costs)
        total += inner * (eqn.params.get("length", 1) if name == "scan" else 1)
    return total


def peak_memory_gb() -> float | None:
    stats = jax.devices()[0].memory_stats()
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 2**30


# ---------------------------------------------------------------------------------------------
# The benchmarks.


def bench_learning(agent: Agent, args, rng: np.random.Generator) -> dict[str, Any]:
    """train_step, its world-model and actor-critic parts, and the policy step."""
    cfg = agent.config
    state = agent.init(jax.random.PRNGKey(args.seed))
    batch = jax.device_put(synthetic_batch(rng, cfg.batch_size, cfg.seq_len,
                                           agent.action_spec.dim))
    keys = step_keys(args.seed + 1, args.warmup + args.steps)
    policy_keys = step_keys(args.seed + 2, args.warmup + args.policy_steps)
    wm_step, ac_step = make_wm_step(agent), make_ac_step(agent)
    forward = make_forward_parts(agent)
    posterior = jax.eval_shape(wm_step, state, batch, keys[0])[1][1]  # shapes only, for lower
    policy_obs = {n: rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8) for n in POLICY_ENVS}
    programs = {
        "train_step": (agent.train_step, (state, batch, keys[0])),
        "wm_step": (wm_step, (state, batch, keys[0])),
        "ac_step": (ac_step, (state, posterior, keys[0])),
        **{f"policy_step_{n}": (agent.policy_step, (
            state.wm_params, state.actor_params, agent.initial_policy_state(n), obs,
            np.ones(n, bool), policy_keys[0], POLICY_ENVS[n])) for n, obs in policy_obs.items()},
    }
    if not args.quick:  # the forward-only parts of the per-part table
        programs["wm_forward"] = (forward["wm_forward"], (state, batch, keys[0]))
        programs["imagine_forward"] = (forward["imagine_forward"], (state, posterior, keys[0]))
    compiled = compile_all(programs, concurrent=True)
    # The same train step again after the in-memory caches are dropped: what a second run pays
    # with the persistent compilation cache (the cache is always on here, see `main`).
    jax.clear_caches()
    compile_cached_s = compile_timed(*programs["train_step"]).compile_s
    parts = ("train_step", "wm_step", "ac_step")
    out: dict[str, Any] = {
        "compile_s": compiled["train_step"].compile_s,
        "compile_cached_s": compile_cached_s,
        "compile_s_all": {name: program.compile_s for name, program in compiled.items()},
        "compile_concurrent": True,
        **{f"{name}_flops": compiled[name].flops for name in parts},
        **{f"{name}_flops_jaxpr": compiled[name].flops_jaxpr for name in parts},
    }

    state, out["train_step_ms"], out["train_step_launch_ms"] = median_step_ms(
        lambda s, k: agent.train_step(s, batch, k), state, keys, args.warmup)
    state, out["train_step_back_to_back_ms"] = back_to_back_ms(
        lambda s, k: agent.train_step(s, batch, k), state, keys[args.warmup:])
    state, (_, posterior) = wm_step(state, batch, keys[0])  # the fixed posterior of ac_step
    state, out["wm_step_ms"], _ = median_step_ms(
        lambda s, k: wm_step(s, batch, k), state, keys, args.warmup)
    state, out["ac_step_ms"], _ = median_step_ms(
        lambda s, k: ac_step(s, posterior, k), state, keys, args.warmup)
    # Forward passes alone (the state is not donated: the carry passes through unchanged).
    out["wm_forward_ms"] = out["imagine_forward_ms"] = None
    if not args.quick:
        _, out["wm_forward_ms"], _ = median_step_ms(
            lambda s, k: (s, forward["wm_forward"](s, batch, k)), state, keys, args.warmup)
        _, out["imagine_forward_ms"], _ = median_step_ms(
            lambda s, k: (s, forward["imagine_forward"](s, posterior, k)), state, keys,
            args.warmup)
    out["policy_step_ms"] = {str(n): bench_policy(agent, state, obs, policy_keys, args.warmup)
                             for n, obs in policy_obs.items()}
    for name in parts:  # FLOPs / ms / 1e9 = TFLOP/s
        ms = out[f"{name}_ms"]
        flops = out[f"{name}_flops"]
        out[f"{name}_tflops"] = flops / ms / 1e9 if flops else None
        out[f"{name}_tflops_jaxpr"] = out[f"{name}_flops_jaxpr"] / ms / 1e9
    return out


def bench_policy(agent: Agent, state: TrainState, obs: np.ndarray, keys: list,
                 warmup: int) -> float:
    """Median ms of one policy step for N envs (obs [N, 64, 64, 3] from the host), the action
    fetched to the host; greedy as POLICY_ENVS says for N."""
    num_envs = obs.shape[0]
    not_first = np.zeros(num_envs, bool)

    def step(carry, key):  # carry: (policy state, is_first [N])
        pstate, is_first = carry
        action, pstate = agent.policy_step(state.wm_params, state.actor_params, pstate, obs,
                                           is_first, key, POLICY_ENVS[num_envs])
        return (pstate, not_first), np.asarray(action)

    start = (agent.initial_policy_state(num_envs), np.ones(num_envs, bool))
    return median_step_ms(step, start, keys, warmup)[1]


def bench_env(name: str, num_envs: int, agent_steps: int, seed: int, workers: int = 0) -> float:
    """Agent steps per second of `name` with `num_envs` sub-envs and uniform random actions,
    stepped in `workers` worker processes (0: in this one); the workers' start and one warm-up
    step are not timed."""
    env = make_env(name, num_envs, seed, workers)
    try:
        rng, spec = np.random.default_rng(seed), env.action_spec
        env.reset()
        env.step(to_env_actions(random_actions(rng, num_envs, spec), spec.discrete))
        vector_steps = max(1, agent_steps // num_envs)
        start = time.perf_counter()
        for _ in range(vector_steps):
            env.step(to_env_actions(random_actions(rng, num_envs, spec), spec.discrete))
        return vector_steps * num_envs / (time.perf_counter() - start)
    finally:
        env.close()


def bench_envs(args) -> tuple[dict[str, float | None], dict[str, str]]:
    rates: dict[str, float | None] = {}
    errors: dict[str, str] = {}
    for name, num_envs in ENVS.items():
        if name in args.skip_env or name.split(":")[0] in args.skip_env:
            rates[name], errors[name] = None, "skipped" + (" (--quick)" if args.quick else "")
            continue
        try:
            rates[name] = bench_env(name, num_envs, args.env_steps, args.seed)
        except Exception as e:  # a missing ROM, renderer or package: recorded, not fatal
            rates[name], errors[name] = None, f"{type(e).__name__}: {e}"
    return rates, errors


def bench_eval_env(args) -> dict[str, Any]:
    """Agent steps per second of EVAL_ENV with the atari100k preset's eval_envs and
    env_workers (at most QUICK_EVAL_WORKERS with --quick), and of the same envs in one process
    (what evaluation cost before env workers)."""
    run = configs.atari100k()
    workers = min(run.env_workers, QUICK_EVAL_WORKERS) if args.quick else run.env_workers
    info: dict[str, Any] = {"env": EVAL_ENV, "num_envs": run.eval_envs, "workers": workers,
                            "agent_steps_per_s": None, "loop_agent_steps_per_s": None,
                            "error": None}
    if EVAL_ENV in args.skip_env or EVAL_ENV.split(":")[0] in args.skip_env:
        info["error"] = "skipped"
        return info
    steps = max(args.env_steps, EVAL_VECTOR_STEPS[args.quick] * run.eval_envs)
    try:
        info["agent_steps_per_s"] = bench_env(EVAL_ENV, run.eval_envs, steps, args.seed,
                                              workers)
        info["loop_agent_steps_per_s"] = bench_env(EVAL_ENV, run.eval_envs, steps, args.seed)
    except Exception as e:  # a missing ROM, or a worker that could not start: recorded
        info["error"] = f"{type(e).__name__}: {e}"
    return info


def check_training_can_start() -> None:
    """Builds what `bench_training` needs from outside JAX, the logger and a Pong env, and
    raises SystemExit naming what failed (a package missing here fails nowhere earlier)."""
    try:
        with tempfile.TemporaryDirectory(prefix="bench-check-") as logdir:
            Logger(logdir).close()
        make_env("atari:pong", 1, seed=0).close()
    except Exception as e:
        raise SystemExit(f"bench.py: the end-to-end training run cannot start: "
                         f"{type(e).__name__}: {e}") from e


def pong_preset(preset: str) -> configs.TrainConfig:
    """The training schedule of `--preset` on atari:pong: atari100k's (paper) or debug's."""
    return configs.atari100k() if preset == "paper" else configs.debug("atari:pong")


def pong_training_config(agent_cfg: AgentConfig, preset: str, prefill: int, steps: int,
                         seed: int, log_every: int | None = None) -> configs.TrainConfig:
    """A timed training run on atari:pong: the atari100k schedule (`--preset paper`) or the
    debug one, with this agent, `steps` agent steps of which `prefill` random, in a fresh
    temporary logdir, and nothing but one final episode besides training (no periodic
    evaluation, video, checkpoint before the end or saved replay). log_every: the preset's
    unless given."""
    base = pong_preset(preset)
    return dataclasses.replace(
        base, env="atari:pong", agent=agent_cfg, steps=steps, prefill=prefill, seed=seed,
        logdir=tempfile.mkdtemp(prefix="bench-train-"), replay_capacity=steps + agent_cfg.seq_len,
        eval_every=0, video=False, checkpoint_every=10**12, save_replay=False,
        final_eval_episodes=1, eval_envs=1,
        log_every=base.log_every if log_every is None else log_every)


def bench_training(agent_cfg: AgentConfig, args) -> dict[str, Any]:
    """Agent steps per second of `train.train` on atari:pong between its first and last metric
    rows (each row is written right after a device sync), so prefill and compilation are out:
    the difference of their steps over that of their `elapsed_s`."""
    base = pong_preset(args.preset)
    prefill = base.prefill if args.e2e_prefill is None else args.e2e_prefill
    if args.quick and args.e2e_prefill is None:
        prefill = agent_cfg.seq_len
    prefill = max(prefill, agent_cfg.seq_len)
    updates = args.e2e_steps * base.updates_per_step
    cfg = pong_training_config(agent_cfg, args.preset, prefill, prefill + args.e2e_steps,
                               args.seed, log_every=max(1, min(base.log_every, int(updates) // 8)))
    logdir = cfg.logdir
    info: dict[str, Any] = {
        "env": cfg.env, "train_preset": cfg.preset, "prefill": prefill,
        "steps_after_prefill": args.e2e_steps, "updates_per_step": cfg.updates_per_step,
        "log_every": cfg.log_every, "agent_steps_per_s": None, "error": None}
    try:
        start = time.perf_counter()
        train(cfg)
        info["wall_s"] = time.perf_counter() - start
        rows = [r for r in read_jsonl(os.path.join(logdir, "metrics.jsonl"))
                if r.get("agent_steps_per_s")]
        if len(rows) < 2:
            raise RuntimeError(f"{len(rows)} metric rows: too few updates to time; raise "
                               f"--e2e-steps")
        info["timed_agent_steps"] = rows[-1]["step"] - rows[0]["step"]
        info["timed_s"] = rows[-1]["elapsed_s"] - rows[0]["elapsed_s"]
        info["agent_steps_per_s"] = info["timed_agent_steps"] / info["timed_s"]
    except Exception as e:
        info["error"] = f"{type(e).__name__}: {e}"
        print(f"warning: end-to-end training failed: {info['error']}", file=sys.stderr)
    finally:
        shutil.rmtree(logdir, ignore_errors=True)
    return info


def project_100k(agent_steps_per_s: float | None, policy_ms: dict[str, float],
                 pong_steps_per_s: float | None,
                 eval_steps_per_s: float | None = None,
                 eval_workers: int | None = None,
                 compile_s: float | None = None) -> dict[str, Any]:
    """Minutes of an Atari 100k run of the atari100k schedule: prefill at the acting rate, the
    rest at the measured training rate, the periodic and final greedy evaluations and, given
    `compile_s`, one compilation of the train step (a run's first, with an empty cache).

    eval_steps_per_s: the Pong rate of the evaluation envs as the preset runs them (eval_envs
    in env_workers processes); without it, an evaluation vector step costs eval_envs steps of
    the single-env rate (the envs stepped one after the other). eval_workers: the worker
    processes that rate was measured with (default: the preset's env_workers)."""
    run = configs.atari100k()
    env_s = 1.0 / pong_steps_per_s if pong_steps_per_s else 0.0  # per agent step, one env
    if eval_steps_per_s:
        eval_env_s = run.eval_envs / eval_steps_per_s  # one vector step of the eval envs
        eval_source = ("eval_envs Pong env steps at eval_env_steps_per_s (measured in "
                       "eval_env.workers worker processes)")
    else:
        eval_env_s = run.eval_envs * env_s
        eval_source = "eval_envs Pong env steps at the one-env rate, one after the other"
    eval_step_s = policy_ms[str(run.eval_envs)] * 1e-3 + eval_env_s
    # Periodic evaluations before the last step (at the last one only the final one runs).
    periodic = ((TARGET_STEPS - 1) // run.eval_every) * math.ceil(run.eval_episodes / run.eval_envs)
    final = math.ceil(run.final_eval_episodes / run.eval_envs)
    # Minutes of each: the target counts the final evaluation, not the periodic ones.
    periodic_min, final_min = (n * PONG_EPISODE_STEPS * eval_step_s / 60 for n in (periodic, final))
    out = {
        "assumptions": {
            "agent_steps": TARGET_STEPS, "prefill": run.prefill,
            "eval_envs": run.eval_envs, "eval_every": run.eval_every,
            "eval_episodes": run.eval_episodes, "final_eval_episodes": run.final_eval_episodes,
            "episode_agent_steps": PONG_EPISODE_STEPS,
            "env_workers": run.env_workers if eval_workers is None else eval_workers,
            "eval_env_steps_per_s": eval_steps_per_s,
            "notes": "prefill steps cost policy_step_ms[1] + one Pong env step; every other "
                     "step costs 1 / agent_steps_per_s; an evaluation runs ceil(episodes / "
                     "eval_envs) episodes per sub-env, each of episode_agent_steps vector "
                     "steps of policy_step_ms[eval_envs] + " + eval_source + "; "
                     "compile_min is compile_s, the train step's compilation, with an empty "
                     "compilation cache only if the cache was empty when bench.py started (the "
                     "policy and evaluation programs' are left out, and "
                     "a rerun loads the train step in compile_cached_s); "
                     "checkpoints, replay saving and video writing are left out"
                     + ("" if pong_steps_per_s or eval_steps_per_s
                        else "; no Pong env rate: env time left out"),
        },
        "prefill_min": run.prefill * (policy_ms["1"] * 1e-3 + env_s) / 60,
        "eval_min": periodic_min + final_min,
        "periodic_eval_min": periodic_min, "final_eval_min": final_min,
        "compile_min": (compile_s or 0.0) / 60,
        "train_min": None, "total_min": None,
    }
    if agent_steps_per_s:
        out["train_min"] = (TARGET_STEPS - run.prefill) / agent_steps_per_s / 60
        out["total_min"] = (out["prefill_min"] + out["train_min"] + out["eval_min"]
                            + out["compile_min"])
    return out


# ---------------------------------------------------------------------------------------------
# Provenance, output.


def runtime_settings() -> dict[str, Any]:
    """The environment's switches that a timing depends on beyond the code: the GPU client's
    asynchronous launch and XLA_FLAGS (bench.py's, profile_step.py's and profile_loop.py's)."""
    return {"async_dispatch": os.environ.get(ASYNC_DISPATCH_ENV),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


def write_json(result: dict[str, Any], path: str | pathlib.Path) -> None:
    """One result as an indented JSON file (its folder made if missing), and a line saying so
    (bench.py's, profile_step.py's and profile_loop.py's)."""
    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


def git_commit() -> dict[str, Any]:
    """The checkout's short commit and whether it has uncommitted changes; $BENCH_COMMIT when
    set, as given by whoever copied the tree to another machine (`dirty` is then None): such a
    copy may have no `.git`, or one of an older commit (the GPU machine's copy of 2026-12-21
    evening reported the session's first commit, and "dirty", for every later tree)."""
    if os.environ.get("BENCH_COMMIT"):
        return {"commit": os.environ["BENCH_COMMIT"], "dirty": None}
    git = ["git", "--no-optional-locks", "-C", str(ROOT)]
    try:
        commit = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True,
                                text=True, check=True, timeout=30).stdout.strip()
        status = subprocess.run([*git, "status", "--porcelain"], capture_output=True,
                                text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit, "dirty": bool(status.strip())}


def slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "device"


def projection_parts(p: dict[str, Any]) -> str:
    """' (train 26.76, periodic evals 2.99, final eval 2.33, compile 3.49, prefill 0.33)', in
    minutes, for a projection that has them (files written from dc1f5ba on); '' otherwise."""
    names = (("train_min", "train"), ("periodic_eval_min", "periodic evals"),
             ("final_eval_min", "final eval"), ("compile_min", "compile"),
             ("prefill_min", "prefill"))
    if any(p.get(key) is None for key, _ in names):
        return ""
    return " (" + ", ".join(f"{label} {p[key]:.2f}" for key, label in names) + ")"


def print_table(result: dict[str, Any]) -> None:
    def fmt(value, unit=""):
        if value is None:
            return "-"
        return (f"{value:.4g}" if isinstance(value, float) else str(value)) + unit

    pm, env, ev = result["policy_step_ms"], result["env_steps_per_s"], result["eval_env"]
    rows = [
        ("device", f"{result['device']} ({result['backend']}, jax {result['jax_version']})"),
        ("preset", f"{result['preset']} {result['dtype']}, B={result['B']} T={result['T']}"),
        ("train_step", fmt(result["train_step_ms"], " ms")
         + f" ({fmt(result['train_step_back_to_back_ms'], ' ms')} back to back, "
         + f"{fmt(result.get('train_step_launch_ms'), ' ms')} to launch)"),
        ("  world model", fmt(result["wm_step_ms"], " ms")),
        ("  actor-critic", fmt(result["ac_step_ms"], " ms")),
        ("  wm forward only", fmt(result["wm_forward_ms"], " ms")),
        ("  imagination fwd", fmt(result["imagine_forward_ms"], " ms")),
        ("compile", fmt(result["compile_s"], " s")
         + f" (cached {fmt(result['compile_cached_s'], ' s')})"),
        ("flops (XLA)", fmt(result["train_step_flops"])
         + f"  = {fmt(result['train_step_tflops'], ' TFLOP/s')}"),
        ("flops (jaxpr)", fmt(result["train_step_flops_jaxpr"])
         + f"  = {fmt(result['train_step_tflops_jaxpr'], ' TFLOP/s')}"),
        *[(f"policy_step x{n}", fmt(ms, " ms")) for n, ms in pm.items()],
        *[(f"env {name}", fmt(rate, " steps/s")) for name, rate in env.items()],
        (f"env {ev['env']} x{ev['num_envs']}", f"{fmt(ev['agent_steps_per_s'], ' steps/s')} "
         f"in {ev['workers']} workers, {fmt(ev['loop_agent_steps_per_s'], ' steps/s')} in one "
         f"process"),
        ("agent steps/s", fmt(result["agent_steps_per_s"])),
        ("100k projection", fmt(result["projected_100k_min"], " min") + projection_parts(
            result.get("projection_100k") or {})),
        ("peak memory", fmt(result["peak_memory_gb"], " GiB")),
    ]
    width = max(len(name) for name, _ in rows)
    for name, value in rows:
        print(f"{name:<{width}}  {value}")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    use_async_dispatch()  # as training runs: before JAX starts its backends
    check_training_can_start()
    cache_dir = None
    if not jax.config.jax_compilation_cache_dir:
        # train() builds its own agent: a process-local cache spares it a second compilation.
        cache_dir = tempfile.mkdtemp(prefix="bench-jax-cache-")
        jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    devices = jax.devices()
    print(f"devices: {devices}", flush=True)
    device = devices[0]
    agent_cfg = agent_config(args.preset, args.dtype, args.unroll)
    agent = make_agent(agent_cfg, ActionSpec(discrete=True, dim=PONG_ACTIONS))
    rng = np.random.default_rng(args.seed)
    started = datetime.datetime.now(datetime.UTC)

    section_s: dict[str, float] = {}

    def timed(name, fn, *a):
        start = time.perf_counter()
        value = fn(*a)
        section_s[name] = time.perf_counter() - start
        print(f"{name}: {section_s[name]:.1f} s", flush=True)
        return value

    try:
        learning = timed("learning", bench_learning, agent, args, rng)
        peak = peak_memory_gb()  # the micro-benchmarks only: train_step dominates
        # Already in the log, should a later section not finish (the JSON is written at the end).
        print(f"  train_step {learning['train_step_ms']:.4g} ms, wm {learning['wm_step_ms']:.4g} "
              f"ms, ac {learning['ac_step_ms']:.4g} ms, policy x1 "
              f"{learning['policy_step_ms']['1']:.4g} ms, compile {learning['compile_s']:.4g} s"
              + ("" if peak is None else f", peak memory {peak:.3g} GiB"), flush=True)
        rates, env_errors = timed("envs", bench_envs, args)
        eval_env = timed("eval env", bench_eval_env, args)
        training = timed("training", bench_training, agent_cfg, args)
    finally:
        if cache_dir:
            shutil.rmtree(cache_dir, ignore_errors=True)
    projection = project_100k(training["agent_steps_per_s"], learning["policy_step_ms"],
                              rates.get("atari:pong"), eval_env["agent_steps_per_s"],
                              eval_env["workers"], learning["compile_s"])
    result = {
        "device": device.device_kind,
        "backend": jax.default_backend(),
        "num_devices": len(devices),
        "jax_version": jax.__version__,
        **runtime_settings(),
        "python": platform.python_version(),
        "preset": args.preset,
        "dtype": agent_cfg.model.compute_dtype,
        "unroll": agent_cfg.ac.unroll,
        "quick": args.quick,
        "command": " ".join(sys.argv),
        "date": started.isoformat(timespec="seconds"),
        **git_commit(),
        "B": agent_cfg.batch_size,
        "T": agent_cfg.seq_len,
        "steps": args.steps,
        "warmup": args.warmup,
        "policy_steps": args.policy_steps,
        **learning,
        "env_steps_per_s": rates,
        "env_errors": env_errors,
        "env_num_envs": dict(ENVS),
        "eval_env_steps_per_s": eval_env["agent_steps_per_s"],
        "eval_env": eval_env,
        "agent_steps_per_s": training["agent_steps_per_s"],
        "training": training,
        "projected_100k_min": projection["total_min"],
        "projection_100k": projection,
        "peak_memory_gb": peak,
        "peak_memory_gb_end": peak_memory_gb(),
        "section_s": section_s,
        "compilation_cache": "process-local, removed at exit" if cache_dir
                             else jax.config.jax_compilation_cache_dir,
        "flops_note": "train_step_flops_jaxpr counts the dot_general and convolution FLOPs of "
                      "the traced step, every scan iteration; train_step_flops is XLA's cost "
                      "analysis of the compiled step, which on a GPU leaves much of that out",
    }
    out = pathlib.Path(args.out or ROOT / "experiments" / "results" /
                       f"bench-{slug(device.device_kind)}-{started:%Y-%m-%d}"
                       f"{'' if args.preset == 'paper' else '-' + args.preset}.json")
    print_table(result)
    write_json(result, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
