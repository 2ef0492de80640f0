"""Environments stepped in worker processes (`make_env(..., workers=W)`, `ProcessVecEnv`): the
same TimeSteps as the in-process loop, errors that surface in the parent, no process left.

Each worker is a spawned interpreter that imports NumPy, JAX and the env family (about a second
of CPU), so the tests share envs and use few workers.
"""

from __future__ import annotations

import functools
import gc
import json
import os
import signal
import time

import numpy as np
import pytest

from twister_jax import config as configs
from twister_jax.envs import make_env
from twister_jax.envs.base import ActionSpec, LoopVecEnv, StepResult
from twister_jax.envs.catch import CatchEnv
from twister_jax.envs.process import ProcessVecEnv, split


def assert_same_run(a, b, actions):
    """Resets both envs, steps them with the same actions and compares every TimeStep."""
    for step, ts in enumerate([(a.reset(), b.reset())] + [(a.step(x), b.step(x))
                                                         for x in actions]):
        for name, x, y in zip(ts[0]._fields, *ts, strict=True):
            assert x.dtype == y.dtype and x.shape == y.shape, (step, name)
            np.testing.assert_array_equal(x, y, err_msg=f"{name} at step {step}")


def pids(env: ProcessVecEnv) -> list[int]:
    return [p.pid for p in env._pool.procs]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_split():
    assert split(5, 2) == [slice(0, 3), slice(3, 5)]
    assert split(16, 8) == [slice(2 * i, 2 * i + 2) for i in range(8)]
    assert split(3, 8) == [slice(0, 1), slice(1, 2), slice(2, 3)]  # min(workers, n)
    assert split(1, 1) == [slice(0, 1)]


def test_catch_matches_the_loop_and_errors_surface_in_the_parent():
    rng = np.random.default_rng(0)
    loop = make_env("builtin:catch", 5, seed=4)
    env = make_env("builtin:catch", 5, seed=4, workers=2)  # 3 + 2 sub-envs
    assert isinstance(env, ProcessVecEnv) and env.workers == 2
    assert env.num_envs == 5 and env.action_spec == loop.action_spec
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(5, np.int64))
    # 40 steps: episodes of 3 steps, so every sub-env resets automatically many times.
    assert_same_run(env, loop, [rng.integers(0, 3, 5) for _ in range(40)])

    # Bad actions: the loop's ValueError, raised here before anything is sent.
    for bad in (np.zeros(4, np.int64), np.array([0, 1, 2, 3, 0]), np.zeros(5, np.float32)):
        with pytest.raises(ValueError) as want:
            loop.step(bad)
        with pytest.raises(ValueError) as got:
            env.step(bad)
        assert str(got.value) == str(want.value)
    assert_same_run(env, loop, [rng.integers(0, 3, 5) for _ in range(3)])  # still in step

    # A worker that dies: the next step names it, and the env closes all its workers.
    workers = pids(env)
    os.kill(workers[1], signal.SIGKILL)
    with pytest.raises(RuntimeError, match=r"env worker 1 .*sub-envs 3-4.* exit code -9"):
        env.step(np.zeros(5, np.int64))
    assert env.closed and all(gone(pid) for pid in workers)
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(5, np.int64))
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()
    env.close()  # idempotent
    env.close()


def test_atari_matches_the_loop_and_workers_go_with_the_env():
    rng = np.random.default_rng(1)
    loop = make_env("atari:pong", 3, seed=11)
    env = make_env("atari:pong", 3, seed=11, workers=2)
    assert env.action_spec == loop.action_spec == (True, 6)
    assert_same_run(env, loop, [rng.integers(0, 6, 3) for _ in range(30)])
    workers = pids(env)
    del env  # garbage collection closes it
    gc.collect()
    assert all(gone(pid) for pid in workers)


@pytest.mark.extra  # about 6 s on 2 cores: two workers importing dm_control and starting EGL
def test_dmc_matches_the_loop():
    rng = np.random.default_rng(2)
    loop = make_env("dmc:cartpole_swingup", 2, seed=5)
    env = make_env("dmc:cartpole_swingup", 2, seed=5, workers=2)
    try:
        assert env.action_spec == loop.action_spec == (False, 1)
        # Out-of-range actions are clipped the same way.
        assert_same_run(env, loop, [rng.uniform(-1.5, 1.5, (2, 1)) for _ in range(10)])
    finally:
        env.close()


def test_bad_worker_counts():
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="workers must be an int"):
            make_env("builtin:catch", 2, seed=0, workers=bad)
    with pytest.raises(ValueError, match="'pongg'"):  # names are checked before any start
        make_env("atari:pongg", 2, seed=0, workers=2)


# --------------------------------------------------------------------- workers that misbehave


class Exploding(CatchEnv):
    """Catch that raises on its second step."""

    def __init__(self, seed: int):
        super().__init__(seed)
        self.seed = seed
        self.steps = 0

    def step(self, action: int) -> StepResult:
        self.steps += 1
        if self.steps == 2:
            raise ZeroDivisionError(f"boom in the env of seed {self.seed}")
        return super().step(action)


def exploding_envs(seeds, fail_at_build=False):
    if fail_at_build:
        raise OSError("no emulator here")
    return LoopVecEnv([Exploding(s) for s in seeds], ActionSpec(True, 3))


class SlowToClose(CatchEnv):
    def close(self) -> None:
        time.sleep(60)


def slow_to_close(seeds):
    return LoopVecEnv([SlowToClose(s) for s in seeds], ActionSpec(True, 3))


class Hanging(CatchEnv):
    def step(self, action: int) -> StepResult:
        time.sleep(60)
        return super().step(action)


def hanging(seeds):
    return LoopVecEnv([Hanging(s) for s in seeds], ActionSpec(True, 3))


def test_a_worker_that_hangs_is_named_and_the_env_closed():
    env = ProcessVecEnv(hanging, [1, 2], workers=2, close_timeout=0.5, step_timeout=1.0)
    workers = pids(env)
    env.reset()
    start = time.monotonic()
    with pytest.raises(RuntimeError, match=r"env worker 0 .*sub-envs 0-0.* within 1 s"):
        env.step(np.zeros(2, np.int64))
    assert time.monotonic() - start < 10
    assert env.closed and all(gone(pid) for pid in workers)


def test_a_worker_exception_comes_back_with_its_traceback():
    env = ProcessVecEnv(exploding_envs, [7, 8], workers=1)
    workers = pids(env)
    env.reset()
    env.step(np.zeros(2, np.int64))
    with pytest.raises(RuntimeError) as info:
        env.step(np.zeros(2, np.int64))
    message = str(info.value)
    assert "env worker 0 (sub-envs 0-1) raised" in message
    assert "Traceback" in message and "ZeroDivisionError: boom in the env of seed 7" in message
    assert env.closed and all(gone(pid) for pid in workers)


def test_a_worker_that_cannot_build_its_envs():
    with pytest.raises(RuntimeError, match="(?s)Traceback.*OSError: no emulator here"):
        ProcessVecEnv(functools.partial(exploding_envs, fail_at_build=True), [1], workers=1)


def test_an_interrupt_between_the_sends_closes_the_env(monkeypatch):
    """After worker 0 got its step and before worker 1 did, the pipes are out of step: the env
    must not stay open to return worker 0's stale answers later."""
    env = make_env("builtin:catch", 2, seed=0, workers=2)
    workers = pids(env)
    env.reset()
    send, calls = env._send, []

    def interrupted(conn, message):
        calls.append(message)
        if len(calls) == 2:
            raise KeyboardInterrupt
        send(conn, message)

    monkeypatch.setattr(env, "_send", interrupted)
    with pytest.raises(KeyboardInterrupt):
        env.step(np.zeros(2, np.int64))
    assert env.closed and all(gone(pid) for pid in workers)
    with pytest.raises(RuntimeError, match="closed"):
        env.step(np.zeros(2, np.int64))


def test_close_terminates_a_worker_that_does_not_exit():
    env = ProcessVecEnv(slow_to_close, [1], workers=1, close_timeout=0.5)
    env.reset()
    (pid,) = pids(env)
    start = time.monotonic()
    env.close()  # the worker sleeps in its envs' close(): terminated after 0.5 s
    assert time.monotonic() - start < 5 and gone(pid)


# ------------------------------------------------------------------------------------- config


def test_worker_count_is_a_config_field_that_may_differ_on_resume(tmp_path):
    # Imported here: the workers of the tests above import this module, and need no agent.
    from twister_jax.checkpoint import check_run_config
    from twister_jax.evaluate import load_config
    from twister_jax.train import KEYS_THAT_MAY_DIFFER_ON_RESUME, UsageError, config_to_dict

    assert configs.debug().env_workers == configs.TrainConfig().env_workers == 0
    assert configs.atari100k().env_workers == configs.dmc().env_workers == 8
    run = config_to_dict(configs.atari100k())
    check_run_config(tmp_path, run)
    faster = dict(run, env_workers=16)
    assert check_run_config(tmp_path, faster, KEYS_THAT_MAY_DIFFER_ON_RESUME, write=False)

    # A config.json written before the field existed: resumable, and evaluate reads it with
    # the preset's worker count.
    old = {k: v for k, v in run.items() if k != "env_workers"}
    (tmp_path / "config.json").write_text(json.dumps(old))
    assert check_run_config(tmp_path, run, KEYS_THAT_MAY_DIFFER_ON_RESUME, write=False)
    assert load_config(str(tmp_path)) == configs.atari100k()
    # ... and one with a malformed preset is refused as a bad input, not with a traceback.
    (tmp_path / "config.json").write_text(json.dumps(dict(old, preset=["atari100k"])))
    with pytest.raises(UsageError, match="not a config of this version"):
        load_config(str(tmp_path))
