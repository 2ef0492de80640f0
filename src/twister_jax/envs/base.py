"""The vectorised environment interface: N sub-environments stepped together, reset automatically.

Every environment family implements one *single* environment (`SingleEnv`: reset, step, close)
and is wrapped by `LoopVecEnv`, which steps N of them in a plain loop and applies the automatic
reset rule shared by all families (DreamerV3 style; `ProcessVecEnv` of `twister_jax.envs.process`
runs `LoopVecEnv`s of slices of the sub-envs in worker processes, so the rule is the same):

  step k returns is_last[i] = True   ->  step k+1 ignores actions[i], resets sub-env i and returns
                                         its first observation with is_first[i] = True, reward 0.

So the stream of rows of a sub-env never skips a step: every episode starts with an is_first row
and ends with an is_last row, and `TimeStep` rows can be stored in replay as they come (see the
time-alignment conventions in `twister_jax.types`). `is_terminal` is set only for real
terminations, never for time limits.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from twister_jax.types import TimeStep

OBS_SHAPE = (64, 64, 3)


class ActionSpec(NamedTuple):
    """What the agent must output for each sub-environment."""

    discrete: bool  # True: int action indices in [0, dim); False: float32 vectors in [-1, 1]^dim
    dim: int  # number of discrete actions, or number of continuous action dimensions


class StepResult(NamedTuple):
    """One step of a single (non-vectorised) environment."""

    obs: np.ndarray  # (64, 64, 3) uint8
    reward: float
    terminal: bool  # the episode ended in a terminal state
    truncated: bool  # the episode ended because of a time limit


class SingleEnv(Protocol):
    """One environment without automatic reset; `LoopVecEnv` loops over N of these."""

    def reset(self) -> np.ndarray:
        """Starts a new episode and returns its first observation, (64, 64, 3) uint8."""
        ...

    def step(self, action: int | np.ndarray) -> StepResult:
        """Applies one agent action (an int, or a float32 [dim] vector already in [-1, 1])."""
        ...

    def close(self) -> None: ...


class VecEnv(abc.ABC):
    """N sub-environments with automatic reset; every array it returns is [N, ...]."""

    num_envs: int
    obs_shape: tuple[int, int, int] = OBS_SHAPE
    action_spec: ActionSpec

    @abc.abstractmethod
    def reset(self) -> TimeStep:
        """Resets every sub-environment: is_first all True, reward 0, is_last all False."""

    @abc.abstractmethod
    def step(self, actions: np.ndarray) -> TimeStep:
        """Steps every sub-environment once.

        Args:
          actions: int [N] for discrete actions, float32 [N, dim] for continuous ones (clipped to
            [-1, 1]). The action of a sub-env whose previous step returned is_last is ignored.
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Releases the emulators and renderers."""

    def __enter__(self) -> VecEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def sub_seeds(seed: int, n: int) -> list[int]:
    """n independent 32-bit seeds derived from one seed (one per sub-environment)."""
    children = np.random.SeedSequence(seed).spawn(n)
    return [int(c.generate_state(1)[0]) for c in children]


class LoopVecEnv(VecEnv):
    """Steps a list of `SingleEnv`s in a Python loop and resets them automatically."""

    def __init__(self, envs: Sequence[SingleEnv], action_spec: ActionSpec):
        if not envs:
            raise ValueError("LoopVecEnv needs at least one sub-environment")
        self.envs = list(envs)
        self.num_envs = len(self.envs)
        self.action_spec = action_spec
        n = self.num_envs
        self._obs = np.zeros((n, *self.obs_shape), np.uint8)
        self._needs_reset: np.ndarray | None = None  # None until the first reset()

    def reset(self) -> TimeStep:
        for i, env in enumerate(self.envs):
            self._obs[i] = env.reset()
        n = self.num_envs
        self._needs_reset = np.zeros(n, bool)
        return TimeStep(
            obs=self._obs.copy(),
            reward=np.zeros(n, np.float32),
            is_first=np.ones(n, bool),
            is_last=np.zeros(n, bool),
            is_terminal=np.zeros(n, bool),
        )

    def step(self, actions: np.ndarray) -> TimeStep:
        if self._needs_reset is None:
            raise RuntimeError("call reset() before step()")
        actions = check_actions(actions, self.num_envs, self.action_spec)
        n = self.num_envs
        reward = np.zeros(n, np.float32)
        is_first = np.zeros(n, bool)
        is_last = np.zeros(n, bool)
        is_terminal = np.zeros(n, bool)
        for i, env in enumerate(self.envs):
            if self._needs_reset[i]:
                self._obs[i] = env.reset()
                is_first[i] = True
            else:
                result = env.step(actions[i])
                self._obs[i] = result.obs
                reward[i] = result.reward
                is_terminal[i] = result.terminal
                is_last[i] = result.terminal or result.truncated
        self._needs_reset = is_last.copy()
        return TimeStep(self._obs.copy(), reward, is_first, is_last, is_terminal)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def check_actions(actions: np.ndarray, num_envs: int, spec: ActionSpec) -> np.ndarray:
    """`actions` for `VecEnv.step` checked and normalised: int64 [N], or float32 [N, dim]
    clipped to [-1, 1]. Raises ValueError for a wrong shape, dtype or discrete index."""
    actions = np.asarray(actions)
    n, dim = num_envs, spec.dim
    if spec.discrete:
        if actions.shape != (n,) or not np.issubdtype(actions.dtype, np.integer):
            raise ValueError(
                f"expected int actions of shape ({n},), got {actions.dtype} {actions.shape}"
            )
        if actions.min() < 0 or actions.max() >= dim:
            raise ValueError(f"discrete actions must lie in [0, {dim}), got {actions}")
        return actions.astype(np.int64)
    if actions.shape != (n, dim):
        raise ValueError(f"expected float actions of shape ({n}, {dim}), got {actions.shape}")
    return np.clip(actions.astype(np.float32), -1.0, 1.0)
