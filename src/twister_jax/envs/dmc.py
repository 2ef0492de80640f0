"""DeepMind Control Suite from pixels, with the protocol of the paper.

  observation      64x64 RGB uint8 rendered from camera 0 (quadruped: camera 2)
  action repeat    2 control steps per agent step, rewards summed
  actions          continuous in [-1, 1]^dim, clipped, rescaled to the task's action bounds
  episode limit    1,000 control steps (500 agent steps): a truncation, never terminal

Rendering is headless through EGL unless the user sets MUJOCO_GL (egl, osmesa or glfw) first. On
a machine without a GPU, EGL runs on Mesa's llvmpipe software renderer; the system packages it
needs on Debian/Ubuntu are installed by
`apt-get install -y --no-install-recommends libegl1 libopengl0 libgl1-mesa-dri`.
Task names are `<domain>_<task>` (`walker_run`, `cartpole_swingup`, `ball_in_cup_catch`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

os.environ.setdefault("MUJOCO_GL", "egl")  # must precede the first import of dm_control/mujoco

import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

from twister_jax.envs.base import OBS_SHAPE, ActionSpec, LoopVecEnv, StepResult  # noqa: E402

ACTION_REPEAT = 2
MAX_FRAMES = 1000
CAMERAS = {"quadruped": 2}  # every other domain renders camera 0

DMC_TASKS: dict[str, tuple[str, str]] = {f"{d}_{t}": (d, t) for d, t in suite.ALL_TASKS}


def parse_task(name: str) -> tuple[str, str]:
    """`ball_in_cup_catch` -> (`ball_in_cup`, `catch`); ValueError naming the choices if unknown."""
    if name not in DMC_TASKS:
        raise ValueError(f"unknown DMC task {name!r}; choose one of: {', '.join(DMC_TASKS)}")
    return DMC_TASKS[name]


class DMCEnv:
    """One DMC task from pixels; see the module docstring."""

    def __init__(
        self, name: str, seed: int, max_frames: int = MAX_FRAMES, action_repeat: int = ACTION_REPEAT
    ):
        domain, task = parse_task(name)
        self.name = name
        self.max_frames = max_frames
        self.action_repeat = action_repeat
        self.camera = CAMERAS.get(domain, 0)
        # The suite's own time limit is lifted: the limit is counted here, in control steps.
        self.env = suite.load(
            domain, task, task_kwargs={"random": seed, "time_limit": float("inf")}
        )
        spec = self.env.action_spec()
        self._low = spec.minimum.astype(np.float32)
        self._high = spec.maximum.astype(np.float32)
        self.action_dim = int(spec.shape[0])
        self.frames = 0  # control steps since the start of the episode

    def reset(self) -> np.ndarray:
        self.env.reset()
        self.frames = 0
        return self._render()

    def step(self, action: np.ndarray) -> StepResult:
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        action = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward = 0.0
        ended = False
        for _ in range(self.action_repeat):
            ts = self.env.step(action)
            self.frames += 1
            reward += ts.reward or 0.0
            ended = ts.last()
            if ended or self.frames >= self.max_frames:
                break
        # The suite's tasks have no terminal states; a discount of 0 would mark one.
        terminal = bool(ended and ts.discount == 0.0)
        truncated = not terminal and (ended or self.frames >= self.max_frames)
        return StepResult(self._render(), reward, terminal, truncated)

    def close(self) -> None:
        self.env.close()

    def _render(self) -> np.ndarray:
        h, w = OBS_SHAPE[:2]
        return self.env.physics.render(height=h, width=w, camera_id=self.camera)


def dmc_from_seeds(name: str, seeds: Sequence[int], max_frames: int = MAX_FRAMES) -> LoopVecEnv:
    """One copy of the task per seed; continuous actions in [-1, 1]."""
    envs = [DMCEnv(name, s, max_frames) for s in seeds]
    return LoopVecEnv(envs, ActionSpec(discrete=False, dim=envs[0].action_dim))
