"""Vectorised environments behind one interface (`VecEnv`), built from a `family:task` name.

  atari:<game>          ALE with the Atari 100k protocol, e.g. `atari:pong`, `atari:ms_pacman`
  dmc:<domain>_<task>   DeepMind Control from pixels, e.g. `dmc:walker_run`
  builtin:<task>        small NumPy tasks for CPU runs and tests: `builtin:catch`

`make_env(name, num_envs, seed, workers)` steps the sub-environments in this process
(`workers=0`, a `LoopVecEnv`) or splits them over worker processes (`workers > 0`, a
`ProcessVecEnv`, see `twister_jax.envs.process`), with the same results bit for bit.

The Atari and DMC modules are imported only when one of their environments is made. MuJoCo's
OpenGL backend is chosen when dm_control is first imported: it defaults here to headless EGL
unless MUJOCO_GL is set (see `twister_jax.envs.dmc`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import functools
import numbers
from collections.abc import Sequence

from twister_jax.envs.base import ActionSpec, LoopVecEnv, VecEnv, sub_seeds
from twister_jax.envs.catch import catch_from_seeds
from twister_jax.envs.process import ProcessVecEnv

ENV_FAMILIES: tuple[str, ...] = ("atari", "dmc", "builtin")
BUILTIN_TASKS: tuple[str, ...] = ("catch",)

__all__ = ["ENV_FAMILIES", "BUILTIN_TASKS", "ActionSpec", "VecEnv", "make_env", "make_loop_env"]


def make_env(name: str, num_envs: int, seed: int, workers: int = 0) -> VecEnv:
    """Builds `num_envs` sub-environments of `name` (`family:task`), seeded from `seed`.

    workers: 0 steps the sub-envs one after the other in this process (a `LoopVecEnv`); W > 0
      splits them over min(W, num_envs) worker processes (a `ProcessVecEnv`). Either way the
      sub-envs get the same seeds, and the TimeSteps are the same bit for bit.

    Raises:
      ValueError: the family, game or task is unknown (the message lists the valid choices), or
        num_envs or workers is out of range.
    """
    check_name(name)
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    if isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 0:
        raise ValueError(f"workers must be an int of at least 0 (0: step the envs in this "
                         f"process), got {workers!r}")
    seeds = sub_seeds(seed, num_envs)
    if workers == 0:
        return make_loop_env(name, seeds)
    return ProcessVecEnv(functools.partial(make_loop_env, name), seeds, workers)


def make_loop_env(name: str, seeds: Sequence[int]) -> LoopVecEnv:
    """One sub-environment of `name` per seed, stepped in this process (what each worker of a
    `ProcessVecEnv` runs); `make_env(name, n, seed)` is `make_loop_env(name, sub_seeds(seed, n))`.
    """
    family, task = check_name(name)
    if family == "atari":
        from twister_jax.envs.atari import atari_from_seeds

        return atari_from_seeds(task, seeds)
    if family == "dmc":
        from twister_jax.envs.dmc import dmc_from_seeds

        return dmc_from_seeds(task, seeds)
    return catch_from_seeds(seeds)


def check_name(name: str) -> tuple[str, str]:
    """(family, task) of a `family:task` name; ValueError listing the choices if unknown."""
    family, sep, task = name.partition(":")
    if not sep or family not in ENV_FAMILIES:
        raise ValueError(
            f"unknown environment {name!r}: expected 'family:task' with family one "
            f"of {', '.join(ENV_FAMILIES)} (e.g. atari:pong, dmc:walker_run, "
            f"builtin:catch)"
        )
    if family == "atari":
        from twister_jax.envs.atari import canonical_game

        canonical_game(task)
    elif family == "dmc":
        from twister_jax.envs.dmc import parse_task

        parse_task(task)
    elif task not in BUILTIN_TASKS:
        raise ValueError(
            f"unknown builtin task {task!r}; choose one of: {', '.join(BUILTIN_TASKS)}"
        )
    return family, task
