"""Where the wall time of an end-to-end training step goes: the host loop's phases and the
device's busy time per agent step, as one JSON file.

    python experiments/profile_loop.py --dtype bfloat16 --out /tmp/profile-loop.json
    python experiments/profile_loop.py --preset debug --skip 4 --window 8   # a CPU smoke run

`train.train` runs on atari:pong as `bench.py`'s end-to-end measure runs it (a prefill of one
window, then one update per agent step), with the loop's calls wrapped in timers (`PHASES`).
From the `--skip`-th update on, past compilation, `--untraced` + 1 consecutive windows of
`--window` loop iterations are timed: the first ones with the timers alone (`untraced_1`,
`untraced_2`, ...), the last also under `jax.profiler.trace` (`traced`). `untraced` in
`host_ms_per_step` is the untraced window of median wall time (the lower one of an even
count), and `untraced_wall_ms` lists every untraced window's ms per agent step, so one slow
window shows as such. A window runs from one `train_step` call to the one `--window`
iterations later, so it holds whole iterations. Each window gives the host's
milliseconds per agent step in each phase (what is left is `other`: the loop's own Python,
the logger, the progress bar); the traced one also the device's busy time per agent step (the
union of its kernels' intervals), its kernel time by XLA module and its longest idle gaps
with the modules on either side. The host waits for the device in `train_dispatch` (the call
of the train step returns once most of its program is launched), `train_wait` (where the loop
dispatches it from a worker thread: the wait for that call; `train_dispatch` is then timed on
the worker, beside the loop's phases) and `policy_wait` (the wait for the policy step's action
and its copy to the host, where the loop reads it with `np.asarray`).
Impure (timers, profiler files, an environment): nothing here is meant to run under jit.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import contextlib
import datetime
import glob
import pathlib
import shutil
import sys
import tempfile
import threading
import time
from typing import Any

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import bench  # noqa: E402  (also puts src/ on the path when not installed)
import jax  # noqa: E402
import numpy as np  # noqa: E402
import profile_step  # noqa: E402

from twister_jax import config as configs  # noqa: E402
from twister_jax import train as train_module  # noqa: E402

# The timed calls of the loop, by the name of their phase. `keys` is the steps' PRNG keys
# (`train.KeyStream`, or `jax.random.fold_in` where the loop calls it each step); `train_wait`
# the loop's wait for a train step dispatched from a worker thread (a Future's result).
PHASES = ("policy_dispatch", "policy_wait", "train_dispatch", "train_wait", "sample",
          "to_device", "replay_add", "env_step", "keys", "metrics_fetch")
GAP_MIN_US = 50.0  # device idle gaps at least this long are listed


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("paper", "debug"), default="paper",
                   help="paper: the GPU presets' agent (atari100k's loop); debug: the CPU one")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                   help="ModelConfig.compute_dtype (default: the preset's)")
    p.add_argument("--unroll", type=int, default=None,
                   help="ActorCriticConfig.unroll (default: the preset's)")
    p.add_argument("--skip", type=int, default=30,
                   help="updates before the first window (compilation and warm-up)")
    p.add_argument("--window", type=int, default=250,
                   help="loop iterations per window (the paper preset fetches metrics every 250)")
    p.add_argument("--untraced", type=int, default=3,
                   help="untraced windows before the traced one (their median is reported)")
    p.add_argument("--gaps", type=int, default=20, help="longest device idle gaps listed")
    p.add_argument("--out", default=None, help="JSON path (default: print only)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    if args.skip < 1 or args.window < 2 or args.untraced < 1 or args.gaps < 0:
        p.error("--skip and --untraced must be at least 1, --window at least 2 and --gaps at "
                "least 0")
    return args


class Timers:
    """Host seconds per phase, and the windows' boundaries, driven by the train-step calls."""

    def __init__(self, skip: int, window: int, trace_dir: str, untraced: int):
        self.skip, self.window, self.trace_dir, self.untraced = skip, window, trace_dir, untraced
        self.updates = 0
        self.agent_steps = 0
        self.current: collections.Counter | None = None
        self.windows: dict[str, dict[str, Any]] = {}
        self.off_main: set[str] = set()  # phases timed on another thread than the loop's
        self.env_timed = False  # whether the training env (the first one made) is wrapped
        self._start = (0.0, 0)
        self._lock = threading.Lock()

    def wrap(self, phase: str, fn):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                with self._lock:
                    if self.current is not None:
                        self.current[phase] += time.perf_counter() - start
                        if threading.current_thread() is not threading.main_thread():
                            self.off_main.add(phase)
        return timed

    def _close(self, name: str) -> None:
        wall = time.perf_counter() - self._start[0]
        steps = self.agent_steps - self._start[1]
        self.windows[name] = {"iterations": self.window, "agent_steps": steps, "wall_s": wall,
                              "phases_s": dict(self.current),
                              "phases_off_main_thread": sorted(self.off_main)}

    def names(self) -> list[str]:
        """The windows in the order they run."""
        return [f"untraced_{i + 1}" for i in range(self.untraced)] + ["traced"]

    def before_update(self) -> None:
        """Called as each `train_step` call starts: opens and closes the windows."""
        n, s, w, k = self.updates, self.skip, self.window, self.untraced
        self.updates += 1
        if n < s or (n - s) % w or n > s + (k + 1) * w:
            return
        i = (n - s) // w  # window i - 1 closes here, and window i opens
        if i >= 1:
            self._close(self.names()[i - 1])
        if i == k + 1:
            jax.profiler.stop_trace()
            self.current = None
            return
        if i == k:
            jax.profiler.start_trace(self.trace_dir)
        with self._lock:
            self.current, self.off_main = collections.Counter(), set()
        self._start = (time.perf_counter(), self.agent_steps)


class TimedAction:
    """A policy step's action whose fetch is timed where the loop reads it (`np.asarray`), so
    that what the loop does between the policy step's call and that read stays where it is."""

    def __init__(self, value, fetch):
        self.value, self.fetch = value, fetch

    def __array__(self, dtype=None, copy=None):
        out = self.fetch(self.value)
        return out if dtype is None else out.astype(dtype, copy=False)


@contextlib.contextmanager
def instrumented(timers: Timers):
    """Patches `twister_jax.train`'s agent, env, replay and key derivation with the timers, for
    the duration of the block."""
    patched = []

    def patch(owner, name, value):
        patched.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    make_agent, make_env = train_module.make_agent, train_module.make_env

    def timed_agent(*args, **kwargs):
        agent = make_agent(*args, **kwargs)
        train_step, policy_step = agent.train_step, agent.policy_step
        dispatch_train = timers.wrap("train_dispatch", train_step)
        dispatch_policy = timers.wrap("policy_dispatch", policy_step)
        fetch = timers.wrap("policy_wait", np.asarray)

        def train_step_(*a, **k):
            timers.before_update()
            return dispatch_train(*a, **k)

        def policy_step_(*a, **k):
            action, pstate = dispatch_policy(*a, **k)
            return TimedAction(action, fetch), pstate

        # The jitted steps are cached properties: the instance's dict holds them.
        agent.__dict__["train_step"], agent.__dict__["policy_step"] = train_step_, policy_step_
        return agent

    def timed_env(*args, **kwargs):
        env = make_env(*args, **kwargs)
        if not timers.env_timed:  # the training env, made before the evaluation one
            timers.env_timed = True
            step = timers.wrap("env_step", env.step)

            def env_step(actions):
                timers.agent_steps += len(actions)
                return step(actions)

            env.step = env_step
        return env

    class TimedReplay(train_module.Replay):
        sample = timers.wrap("sample", train_module.Replay.sample)
        add = timers.wrap("replay_add", train_module.Replay.add)

    patch(train_module, "make_agent", timed_agent)
    patch(train_module, "make_env", timed_env)
    patch(train_module, "Replay", TimedReplay)
    patch(train_module, "to_device", timers.wrap("to_device", train_module.to_device))
    patch(train_module.MetricBuffer, "fetch",
          timers.wrap("metrics_fetch", train_module.MetricBuffer.fetch))
    patch(jax.random, "fold_in", timers.wrap("keys", jax.random.fold_in))
    if hasattr(train_module, "KeyStream"):
        patch(train_module.KeyStream, "__call__",
              timers.wrap("keys", train_module.KeyStream.__call__))
    patch(concurrent.futures.Future, "result",
          timers.wrap("train_wait", concurrent.futures.Future.result))
    try:
        yield
    finally:
        for owner, name, value in reversed(patched):
            setattr(owner, name, value)


def per_step_ms(window: dict[str, Any]) -> dict[str, float]:
    """A window's host milliseconds per agent step, by phase, with `other` (the loop thread's
    time outside its timed phases: those timed on another thread overlap it) and `wall`."""
    steps = window["agent_steps"]
    out = {p: 1e3 * window["phases_s"].get(p, 0.0) / steps for p in PHASES}
    off = set(window.get("phases_off_main_thread", ()))
    out["other"] = (1e3 * window["wall_s"] / steps
                    - sum(v for p, v in out.items() if p not in off))
    out["wall"] = 1e3 * window["wall_s"] / steps
    return {k: round(v, 4) for k, v in out.items()}


def device_summary(xspace_path: str, agent_steps: int, gaps: int) -> dict[str, Any]:
    """The device's busy time, kernel time by XLA module and longest idle gaps in the trace,
    per agent step. Events without a module (transfers, on their own lines) count apart."""
    from jax.profiler import ProfileData

    events = []
    for _, line, ev, stats in profile_step.trace_events(ProfileData.from_file(xspace_path),
                                                        "/device:"):
        module = str(stats.get("hlo_module", "") or f"({line.name}: {ev.name[:40]})")
        events.append({"module": module, "start_ns": ev.start_ns,
                       "duration_ns": ev.duration_ns, "kernel": ev.name})
    if not events:
        return {"error": "no device events in the trace"}
    kernel_ms = collections.Counter()
    for ev in events:
        kernel_ms[ev["module"]] += ev["duration_ns"] / 1e6 / agent_steps
    busy = profile_step.intervals(events)
    found = [((start - end) / 1e3, prev["module"], nxt["module"])
             for (_, end, _, prev), (start, _, nxt, _) in zip(busy, busy[1:], strict=False)]
    long = [g for g in found if g[0] >= GAP_MIN_US]
    between = collections.Counter()
    for us, prev, nxt in long:
        between[f"{prev} -> {nxt}"] += us / 1e3 / agent_steps
    span_ms = (busy[-1][1] - busy[0][0]) / 1e6
    return {
        "span_ms_per_step": round(span_ms / agent_steps, 4),
        "busy_ms_per_step": round(profile_step.busy_ns(events) / 1e6 / agent_steps, 4),
        "kernel_ms_per_step_by_module": {k: round(v, 4) for k, v in kernel_ms.most_common()},
        "idle_ms_per_step": round(sum(g[0] for g in found) / 1e3 / agent_steps, 4),
        f"idle_ms_per_step_in_gaps_over_{GAP_MIN_US:g}us": {
            k: round(v, 4) for k, v in between.most_common()},
        "gaps_over_min_per_step": len(long) / agent_steps,
        "longest_gaps": [{"us": round(us, 1), "after": prev, "before": nxt}
                         for us, prev, nxt in sorted(found, key=lambda g: -g[0])[:gaps]],
    }


def host_summary(timers: Timers) -> dict[str, Any]:
    """`host_ms_per_step` of every window, `untraced` (the untraced window of median wall time)
    and `untraced_wall_ms` (the untraced windows' ms per agent step, in order)."""
    out = {name: per_step_ms(timers.windows[name]) for name in timers.names()}
    walls = [out[name]["wall"] for name in timers.names()[:-1]]
    median = sorted(range(len(walls)), key=walls.__getitem__)[(len(walls) - 1) // 2]
    out["untraced"] = out[f"untraced_{median + 1}"]
    out["untraced_wall_ms"] = walls
    return out


def run_config(args) -> configs.TrainConfig:
    agent_cfg = bench.agent_config(args.preset, args.dtype, args.unroll)
    prefill = agent_cfg.seq_len
    # The last window closes on an update.
    total = prefill + args.skip + (args.untraced + 1) * args.window + 2
    return bench.pong_training_config(agent_cfg, args.preset, prefill, total, args.seed)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    train_module.use_async_dispatch()  # as training runs: before JAX starts its backends
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({jax.default_backend()})", flush=True)
    cfg = run_config(args)
    trace_dir = tempfile.mkdtemp(prefix="profile-loop-trace-")
    timers = Timers(args.skip, args.window, trace_dir, args.untraced)
    start = time.perf_counter()
    try:
        with instrumented(timers):
            train_module.train(cfg)
    finally:
        shutil.rmtree(cfg.logdir, ignore_errors=True)
    wall_s = time.perf_counter() - start
    if list(timers.windows) != timers.names():
        raise SystemExit(f"the run closed windows {sorted(timers.windows)} only")
    result: dict[str, Any] = {
        "device": device.device_kind,
        "backend": jax.default_backend(),
        "jax_version": jax.__version__,
        **bench.runtime_settings(),
        "preset": args.preset,
        "dtype": cfg.agent.model.compute_dtype,
        "unroll": cfg.agent.ac.unroll,
        "B": cfg.agent.batch_size,
        "T": cfg.agent.seq_len,
        "command": " ".join(sys.argv),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        **bench.git_commit(),
        "run_wall_s": wall_s,
        "skip": args.skip,
        "windows": timers.windows,
        "host_ms_per_step": host_summary(timers),
    }
    paths = glob.glob(f"{trace_dir}/**/*.xplane.pb", recursive=True)
    result["device_trace"] = (
        device_summary(paths[0], timers.windows["traced"]["agent_steps"], args.gaps) if paths
        else {"error": f"no .xplane.pb under {trace_dir}"})
    shutil.rmtree(trace_dir, ignore_errors=True)

    host = result["host_ms_per_step"]
    for name in timers.names():
        ms = host[name]
        print(f"{name}: {ms['wall']:.2f} ms per agent step; "
              + ", ".join(f"{p} {ms[p]:.3f}" for p in (*PHASES, "other")))
    print(f"untraced median: {host['untraced']['wall']:.2f} ms per agent step, of "
          + ", ".join(f"{w:.2f}" for w in host["untraced_wall_ms"]))
    dev = result["device_trace"]
    if "error" not in dev:
        print(f"device: busy {dev['busy_ms_per_step']:.2f} ms of {dev['span_ms_per_step']:.2f} "
              f"ms per agent step; idle {dev['idle_ms_per_step']:.2f} ms")
        for module, ms in list(dev["kernel_ms_per_step_by_module"].items())[:10]:
            print(f"  {ms:9.3f} ms  {module}")
        for pair, ms in list(dev[f"idle_ms_per_step_in_gaps_over_{GAP_MIN_US:g}us"].items())[:8]:
            print(f"  idle {ms:7.3f} ms  {pair}")
    else:
        print(f"warning: {dev['error']}", file=sys.stderr)
    if args.out:
        bench.write_json(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
