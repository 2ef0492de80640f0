"""Does the actor-critic step of update k-1 run beside the world-model step of update k?

    python experiments/pipeline_probe.py --out /tmp/res/pipeline.json        # on the GPU
    python experiments/pipeline_probe.py --preset debug --steps 6            # a CPU smoke run

The two are independent: the world model's step k needs its params after step k-1 and batch
k; the actor-critic step k-1 needs those same params and step k-1's posterior states. One
program holding both, the second one call behind, gives the sequential updates' results
(`Agent.update`, one after the other) up to float rounding, with the actor one update older
while acting. This times, on one synthetic batch already on the device, each call waited for
(`alone_ms`, median; `launch_ms`, the median time until such a call returned) and calls back
to back (`b2b_ms`, mean), with bench.py's timers:

- `seq`: `Agent.train_step`, the sequential update;
- `pipe`: both steps in one program on one stream;
- `stream`: the same with the actor-critic step on a second GPU stream (jax's `compute_on`,
  `gpu_stream:1`), so that its small kernels may run beside the world model's; a CPU ignores
  the annotation. On jax 0.11.2 (an H100, 2026-12-24) XLA rejects the annotated step at its
  first call ("No ExecutionStreamId found" for an instruction inside the imagination); the
  version's entry in the JSON is then that error.

The JSON is rewritten after each version, so a run cut short keeps what it measured.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bench  # noqa: E402  (puts src/ on the path when twister_jax is not installed)
import jax  # noqa: E402
import numpy as np  # noqa: E402

from twister_jax.agent import make_agent  # noqa: E402
from twister_jax.envs.base import ActionSpec  # noqa: E402

try:  # jax 0.10: the function form is compute_on2
    from jax.experimental.compute_on import compute_on2 as compute_on
except ImportError:  # jax 0.11: compute_on is the function form
    from jax.experimental.compute_on import compute_on

AC_FIELDS = ("actor_params", "critic_params", "slow_critic_params", "actor_opt_state",
             "critic_opt_state", "return_scale", "step")
VERSIONS = ("seq", "pipe", "stream")


def make_pipelined(agent, batch, stream: bool):
    """(state, posterior, key_imag, key) -> (state, posterior, key_imag): world-model step k on
    `batch` and the actor-critic step k-1 from (posterior, key_imag) in one jitted program."""

    def ac_part(state, posterior, key):
        new, metrics = agent.behaviour_update(state, posterior, key)
        return {name: getattr(new, name) for name in AC_FIELDS}, metrics

    ac_jit = jax.jit(ac_part)

    def pipelined(state, posterior, key_imag, key):
        key_wm, next_key_imag = jax.random.split(key)  # as in `Agent.update`
        if stream:
            ac, _ = compute_on(ac_jit, compute_type="gpu_stream:1",
                               out_memory_spaces=jax.memory.Space.Device)(
                state, posterior, key_imag)
        else:
            ac, _ = ac_part(state, posterior, key_imag)
        state, _, posterior = agent.world_model_update(state, batch, key_wm)
        return state.replace(**ac), posterior, next_key_imag

    # The posterior is donated with the state, so that, as it would in the training state, it
    # can keep its buffer from call to call.
    return jax.jit(pipelined, donate_argnums=(0, 1))


def time_calls(call, carry, keys: list, warmup: int) -> dict:
    """call(carry, key) -> (carry, out), timed by bench's helpers: the first call's seconds
    (compilation), then after `warmup` calls the median ms of half the rest each waited for,
    with the median ms until such a call returned, and the mean ms of the other half back to
    back."""
    start = time.perf_counter()
    carry = jax.block_until_ready(call(carry, keys[0]))[0]
    first_s = time.perf_counter() - start
    half = warmup + (len(keys) - warmup) // 2
    carry, alone, launch = bench.median_step_ms(call, carry, keys[1:half], warmup - 1)
    _, b2b = bench.back_to_back_ms(call, carry, keys[half:])
    return {"first_call_s": first_s, "alone_ms": alone, "b2b_ms": b2b, "launch_ms": launch}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", choices=("paper", "debug"), default="paper")
    parser.add_argument("--dtype", default="bfloat16")
    parser.add_argument("--steps", type=int, default=50, help="timed calls of each version")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--versions", nargs="+", choices=VERSIONS, default=list(VERSIONS))
    parser.add_argument("--out", type=pathlib.Path)
    args = parser.parse_args(argv)
    if args.steps < 2 or args.warmup < 1:
        parser.error("--steps must be at least 2 and --warmup at least 1")

    cfg = bench.agent_config(args.preset, args.dtype)
    agent = make_agent(cfg, ActionSpec(True, 6))
    batch = jax.device_put(bench.synthetic_batch(np.random.default_rng(0), cfg.batch_size,
                                                 cfg.seq_len, 6))
    keys = bench.step_keys(1, args.warmup + args.steps)
    result = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
              "jax_version": jax.__version__, "preset": args.preset, "dtype": args.dtype,
              "command": " ".join(["experiments/pipeline_probe.py", *sys.argv[1:]]),
              "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
              **bench.git_commit(), "xla_flags": os.environ.get("XLA_FLAGS", ""), "versions": {}}

    def record(name, value):
        result["versions"][name] = value
        print(name, json.dumps(value), flush=True)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(result, indent=1) + "\n")

    for name in args.versions:
        state = agent.init(jax.random.PRNGKey(0))
        try:
            if name == "seq":
                timed = time_calls(lambda s, k: agent.train_step(s, batch, k), state, keys,
                                   args.warmup)
            else:
                step = make_pipelined(agent, batch, stream=name == "stream")
                key_wm, key_imag = jax.random.split(jax.random.PRNGKey(2))
                # The first posterior, from the fresh state (not donated here).
                _, _, posterior = jax.jit(agent.world_model_update)(state, batch, key_wm)
                timed = time_calls(lambda c, k, step=step: (step(*c, k), None),
                                   (state, posterior, key_imag), keys, args.warmup)
        except Exception as e:  # noqa: BLE001  (a version that fails is recorded, not fatal)
            timed = {"error": f"{type(e).__name__}: {e}"[:2000]}
        record(name, timed)
    return result


if __name__ == "__main__":
    main()
