"""Vectorised environments behind one interface (`VecEnv`), built from a `family:task` name.

  atari:<game>          ALE with the Atari 100k protocol, e.g. `atari:pong`, `atari:ms_pacman`
  dmc:<domain>_<task>   DeepMind Control from pixels, e.g. `dmc:walker_run`
  builtin:<task>        small NumPy tasks for CPU runs and tests: `builtin:catch`

The Atari and DMC modules are imported only when one of their environments is made. MuJoCo's
OpenGL backend is chosen when dm_control is first imported: it defaults here to headless EGL
unless MUJOCO_GL is set (see `twister_jax.envs.dmc`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from twister_jax.envs.base import ActionSpec, VecEnv
from twister_jax.envs.catch import make_catch

ENV_FAMILIES: tuple[str, ...] = ("atari", "dmc", "builtin")
BUILTIN_TASKS: tuple[str, ...] = ("catch",)

__all__ = ["ENV_FAMILIES", "BUILTIN_TASKS", "ActionSpec", "VecEnv", "make_env"]


def make_env(name: str, num_envs: int, seed: int) -> VecEnv:
    """Builds `num_envs` sub-environments of `name` (`family:task`), seeded from `seed`.

    Raises:
      ValueError: the family, game or task is unknown (the message lists the valid choices).
    """
    family, sep, task = name.partition(":")
    if not sep or family not in ENV_FAMILIES:
        raise ValueError(
            f"unknown environment {name!r}: expected 'family:task' with family one "
            f"of {', '.join(ENV_FAMILIES)} (e.g. atari:pong, dmc:walker_run, "
            f"builtin:catch)"
        )
    if num_envs < 1:
        raise ValueError(f"num_envs must be at least 1, got {num_envs}")
    if family == "atari":
        from twister_jax.envs.atari import make_atari

        return make_atari(task, num_envs, seed)
    if family == "dmc":
        from twister_jax.envs.dmc import make_dmc

        return make_dmc(task, num_envs, seed)
    if task not in BUILTIN_TASKS:
        raise ValueError(
            f"unknown builtin task {task!r}; choose one of: {', '.join(BUILTIN_TASKS)}"
        )
    return make_catch(num_envs, seed)
