"""`ProcessVecEnv`: the N sub-environments of a `VecEnv` stepped in W worker processes.

Each worker builds a `VecEnv` (a `LoopVecEnv`) of a contiguous slice of the sub-seeds, with the
factory it was given, and steps it whenever the parent steps; the parent sends every worker its
slice of the actions before it waits for any, so the slices are stepped at the same time, and
concatenates their `TimeStep`s in sub-env order. Each sub-env is the same object with the same
seed as in a single `LoopVecEnv` of all the seeds, and the automatic reset rule is the loop's,
so the TimeSteps are bit-identical to the in-process env's.

Threads would not help: stepping an emulator is many small NumPy and Python calls that hold the
GIL. Workers are started with `spawn` (never `fork`: the parent may already run JAX's threads),
so the factory must be picklable (a module-level function or a `functools.partial` of one), and
a script that makes such an env needs the `if __name__ == "__main__":` guard (a spawned child
imports the parent's main module). Each worker imports NumPy, the env family, JAX (through
`twister_jax.types`) and the parent's main module (under `python -m twister_jax.train`, the
whole agent: about 4 s of CPU and 215 MB here), once at start.

Messages are raw bytes over one pipe per worker, one round trip a step: the parent sends a
command byte and the actions (int64 [k] or float32 [k, dim], already checked and normalised);
the worker answers a status byte, then obs, reward and the three flags of its k sub-envs, or a
traceback. A worker that does not answer a step within `step_timeout` (300 s) is taken as hung:
the env closes and raises, instead of blocking the parent for ever. A worker ignores SIGINT (the
parent decides when it stops) and exits when its pipe closes, so it does not outlive a parent
that was killed.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import pickle
import signal
import time
import traceback
import weakref
from collections.abc import Callable, Sequence

import numpy as np

from twister_jax.envs.base import ActionSpec, VecEnv, check_actions
from twister_jax.types import TimeStep

START_METHOD = "spawn"
CLOSE_TIMEOUT_S = 10.0  # how long close() waits for the workers before it terminates them
START_TIMEOUT_S = 300.0  # how long the start waits for every worker to build its envs
STEP_TIMEOUT_S = 300.0  # default of how long a reset or a step waits for a worker's answer

# Command bytes (parent -> worker) and status bytes (worker -> parent).
_RESET, _STEP, _CLOSE = b"r", b"s", b"c"
_OK, _ERROR = b"\x00", b"\x01"


def split(n: int, workers: int) -> list[slice]:
    """n sub-envs in min(workers, n) contiguous slices whose sizes differ by at most one."""
    w = min(workers, n)
    sizes = [n // w + (i < n % w) for i in range(w)]
    starts = np.cumsum([0, *sizes])
    return [slice(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:], strict=True)]


class ProcessVecEnv(VecEnv):
    """`VecEnv` whose sub-envs are split over worker processes; see the module docstring.

    Args:
      make_loop: picklable; `make_loop(seeds)` builds, in a worker, the `VecEnv` of one
        sub-env per seed (`twister_jax.envs.make_loop_env` with the env name bound).
      seeds: one seed per sub-environment, N in all.
      workers: number of worker processes; min(workers, N) are started.
      close_timeout: seconds `close()` waits for the workers to exit before terminating them.
      step_timeout: seconds `reset` and `step` wait for every worker's answer (None: for ever);
        a worker that does not answer in time is taken as hung, and the env closes and raises
        RuntimeError naming it.

    Raises:
      RuntimeError: a worker failed to build its envs (the message holds its traceback) or did
        not build them within START_TIMEOUT_S.
    """

    def __init__(self, make_loop: Callable[[Sequence[int]], VecEnv], seeds: Sequence[int],
                 workers: int, close_timeout: float = CLOSE_TIMEOUT_S,
                 step_timeout: float | None = STEP_TIMEOUT_S):
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("ProcessVecEnv needs at least one sub-environment")
        if workers < 1:
            raise ValueError(f"ProcessVecEnv needs at least one worker, got {workers}")
        self.num_envs = len(seeds)
        self._slices = split(self.num_envs, workers)
        self._step_timeout = step_timeout
        self._pool = _Pool(close_timeout)
        self._close = weakref.finalize(self, self._pool.shutdown)  # on close, GC or exit
        self._started = False
        self._spec_known = False
        ctx = multiprocessing.get_context(START_METHOD)
        try:
            for i, sl in enumerate(self._slices):
                parent_end, child_end = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child_end, make_loop, seeds[sl]),
                                   name=f"twister-env-worker-{i}", daemon=True)
                self._pool.add(proc, parent_end)
                try:
                    proc.start()
                finally:
                    child_end.close()  # now only the worker holds it: EOF here if it dies
            specs = [pickle.loads(memoryview(m)[1:]) for m in self._gather(START_TIMEOUT_S)]
            self._spec_known = True
        except BaseException:
            self.close()
            raise
        self.action_spec, self.obs_shape = specs[0]
        if any(spec != specs[0] for spec in specs):
            self.close()
            raise RuntimeError(f"env workers disagree on the action spec and obs shape: {specs}")

    @property
    def workers(self) -> int:
        """Number of worker processes."""
        return len(self._slices)

    @property
    def closed(self) -> bool:
        return not self._close.alive

    def reset(self) -> TimeStep:
        self._check_open()
        ts = self._round_trip([_RESET] * self.workers)
        self._started = True
        return ts

    def step(self, actions: np.ndarray) -> TimeStep:
        self._check_open()
        if not self._started:
            raise RuntimeError("call reset() before step()")
        actions = check_actions(actions, self.num_envs, self.action_spec)
        return self._round_trip([_STEP + actions[sl].tobytes() for sl in self._slices])

    def _round_trip(self, messages: list[bytes]) -> TimeStep:
        """Sends each worker its message, then gathers every answer. Anything raised in between
        (an interrupt after some workers got their command) leaves the pipes out of step, so
        the env is closed before it propagates."""
        try:
            for conn, message in zip(self._pool.conns, messages, strict=True):
                self._send(conn, message)
        except BaseException:
            self.close()
            raise
        return self._timestep(self._gather(self._step_timeout))

    def close(self) -> None:
        """Stops and joins every worker (terminating those that do not exit in time);
        idempotent."""
        self._close()

    def _check_open(self) -> None:
        if self.closed:
            raise RuntimeError("this ProcessVecEnv is closed")

    def _send(self, conn: multiprocessing.connection.Connection, message: bytes) -> None:
        try:
            conn.send_bytes(message)
        except OSError:  # the worker is gone; _gather reports it
            pass

    def _gather(self, timeout: float | None) -> list[bytes]:
        """Every worker's answer (status byte first); closes the env and raises RuntimeError
        naming the first worker that failed, after reading all the answers (or at once for a
        worker that does not answer within `timeout` seconds)."""
        messages, errors = [], []
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            for i, (proc, conn) in enumerate(zip(self._pool.procs, self._pool.conns,
                                                 strict=True)):
                try:
                    if deadline is not None and not conn.poll(max(deadline - time.monotonic(),
                                                                  0.0)):
                        raise RuntimeError(
                            f"env worker {i} (pid {proc.pid}, sub-envs {self._range(i)}) did "
                            f"not answer within {timeout:g} s; the env is closed")
                    message = conn.recv_bytes()
                except (EOFError, OSError):
                    proc.join(1.0)
                    errors.append(f"env worker {i} (pid {proc.pid}, sub-envs "
                                  f"{self._range(i)}) exited unexpectedly with exit code "
                                  f"{proc.exitcode}" + ("" if self._spec_known else
                                  " before it built its envs (see its traceback on stderr; a "
                                  "script that makes worker envs needs the "
                                  "`if __name__ == '__main__':` guard)"))
                    continue
                if message[:1] == _OK:
                    messages.append(message)
                else:
                    text = message[1:].decode(errors="replace")
                    errors.append(f"env worker {i} (sub-envs {self._range(i)}) raised:\n{text}")
        except BaseException:  # a hung worker or a KeyboardInterrupt: the pipes are out of step
            self.close()
            raise
        if errors:
            self.close()
            raise RuntimeError(errors[0])
        return messages

    def _range(self, i: int) -> str:
        sl = self._slices[i]
        return f"{sl.start}-{sl.stop - 1}"

    def _timestep(self, messages: list[bytes]) -> TimeStep:
        """The TimeStep of all sub-envs from the workers' answers (status, obs, reward and the
        flags is_first, is_last, is_terminal of each of their k sub-envs)."""
        n = self.num_envs
        obs = np.empty((n, *self.obs_shape), np.uint8)
        reward = np.empty(n, np.float32)
        flags = [np.empty(n, bool) for _ in range(3)]
        for sl, message in zip(self._slices, messages, strict=True):
            k = sl.stop - sl.start
            at = 1 + k * obs[0].nbytes
            obs[sl] = np.frombuffer(message, np.uint8, at - 1, 1).reshape(k, *self.obs_shape)
            reward[sl] = np.frombuffer(message, np.float32, k, at)
            at += 4 * k
            for j, flag in enumerate(flags):
                flag[sl] = np.frombuffer(message, bool, k, at + j * k)
        return TimeStep(obs, reward, *flags)


class _Pool:
    """The worker processes and the parent's pipe ends: what the finalizer needs, without a
    reference to the env (so that the env can be garbage collected)."""

    def __init__(self, close_timeout: float):
        self.close_timeout = close_timeout
        self.procs: list[multiprocessing.process.BaseProcess] = []
        self.conns: list[multiprocessing.connection.Connection] = []

    def add(self, proc, conn) -> None:
        self.procs.append(proc)
        self.conns.append(conn)

    def shutdown(self) -> None:
        """Asks every worker to close its envs and exit, reads what they still send, and
        terminates (then kills) those still alive after `close_timeout` seconds."""
        for proc, conn in zip(self.procs, self.conns, strict=True):
            if proc.pid is not None:
                try:
                    conn.send_bytes(_CLOSE)
                except OSError:
                    pass
        deadline = time.monotonic() + self.close_timeout
        for proc, conn in zip(self.procs, self.conns, strict=True):
            if proc.pid is None:  # never started
                conn.close()
                continue
            while proc.is_alive() and (left := deadline - time.monotonic()) > 0:
                try:
                    if conn.poll(min(left, 0.1)):
                        conn.recv_bytes()  # an answer a worker may be blocked on sending
                except (EOFError, OSError):
                    proc.join(max(deadline - time.monotonic(), 0))
            if proc.is_alive():
                proc.terminate()
                proc.join(1.0)
            if proc.is_alive():
                proc.kill()
            proc.join()
            conn.close()
            proc.close()


def _worker(conn: multiprocessing.connection.Connection,
            make_loop: Callable[[Sequence[int]], VecEnv], seeds: list[int]) -> None:
    """A worker's main loop: builds its envs, then answers reset, step and close commands."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    env = None
    try:
        env = make_loop(seeds)
        k = len(seeds)
        if env.num_envs != k:
            raise RuntimeError(f"make_loop built {env.num_envs} sub-envs for {k} seeds")
        spec = ActionSpec(*env.action_spec)
        obs_shape = tuple(env.obs_shape)
        conn.send_bytes(_OK + pickle.dumps((spec, obs_shape)))
        dtype, shape = (np.int64, (k,)) if spec.discrete else (np.float32, (k, spec.dim))
        obs_bytes = k * int(np.prod(obs_shape))
        out = np.empty(1 + obs_bytes + 4 * k + 3 * k, np.uint8)  # status, obs, reward, flags
        out[0] = _OK[0]
        out_obs = out[1:1 + obs_bytes]
        out_reward = out[1 + obs_bytes:1 + obs_bytes + 4 * k].view(np.float32)
        out_flags = out[1 + obs_bytes + 4 * k:].view(bool).reshape(3, k)
        while True:
            try:
                message = conn.recv_bytes()
            except EOFError:  # the parent is gone
                break
            command = message[:1]
            if command == _STEP:
                ts = env.step(np.frombuffer(message, dtype, offset=1).reshape(shape))
            elif command == _RESET:
                ts = env.reset()
            elif command == _CLOSE:
                break
            else:
                raise RuntimeError(f"unknown command {command!r}")
            out_obs[:] = ts.obs.reshape(-1)
            out_reward[:] = ts.reward
            out_flags[:] = (ts.is_first, ts.is_last, ts.is_terminal)
            conn.send_bytes(out)
    except BaseException:
        try:
            conn.send_bytes(_ERROR + traceback.format_exc().encode())
        except OSError:
            pass
    finally:
        try:
            if env is not None:
                env.close()
        finally:
            conn.close()
