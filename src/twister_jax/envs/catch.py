"""Catch: a small pixel task, pure NumPy, that a tiny agent learns in minutes on a CPU.

A ball starts in a uniformly random column of the top row of a 4x4 grid and falls one row per
step; a one-cell paddle starts in a uniformly random column of the bottom row and moves left,
stays or moves right (actions 0, 1, 2; moves into a wall leave it in place). When the ball
reaches the bottom row, after 3 steps, the episode ends in a terminal state with reward +1 if the
paddle is under the ball and -1 otherwise; every other reward is 0. The paddle can always reach
the ball in time (it is at most 3 columns away), so the optimal return is +1.

Each grid cell is drawn as a 16x16-pixel block of a 64x64x3 uint8 image: black background, a red
ball and a blue paddle. (Cells this large are what the debug world model learns to reconstruct
within a few hundred updates; the ball of an 8x8 grid, an 8x8-pixel block, it does not.)

The uniform random policy's expected return is exactly -0.5: the paddle's clipped random walk
keeps its column uniform, so it ends under the ball with probability 1/4. So does staying put.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from twister_jax.envs.base import OBS_SHAPE, ActionSpec, LoopVecEnv, StepResult

ROWS = 4
COLS = 4
CELL = OBS_SHAPE[0] // ROWS  # pixels per grid cell
BALL_COLOUR = (255, 64, 64)
PADDLE_COLOUR = (64, 128, 255)
MOVES = (-1, 0, 1)  # action -> paddle displacement
RANDOM_POLICY_RETURN = -0.5  # exact; see the module docstring


def render(ball_row: int, ball_col: int, paddle_col: int) -> np.ndarray:
    """The 64x64x3 uint8 picture of one state."""
    grid = np.zeros((ROWS, COLS, 3), np.uint8)
    grid[ROWS - 1, paddle_col] = PADDLE_COLOUR
    grid[ball_row, ball_col] = BALL_COLOUR  # drawn last: on the bottom row the ball is visible
    return np.repeat(np.repeat(grid, CELL, axis=0), CELL, axis=1)  # (64, 64, 3)


class CatchEnv:
    """One game of catch; see the module docstring."""

    num_actions = len(MOVES)

    def __init__(self, seed: int):
        self._rng = np.random.default_rng(seed)
        self.ball_row = self.ball_col = self.paddle_col = 0

    def reset(self) -> np.ndarray:
        self.ball_row = 0
        self.ball_col = int(self._rng.integers(COLS))
        self.paddle_col = int(self._rng.integers(COLS))
        return render(self.ball_row, self.ball_col, self.paddle_col)

    def step(self, action: int) -> StepResult:
        self.paddle_col = int(np.clip(self.paddle_col + MOVES[int(action)], 0, COLS - 1))
        self.ball_row += 1
        terminal = self.ball_row == ROWS - 1
        reward = (1.0 if self.paddle_col == self.ball_col else -1.0) if terminal else 0.0
        return StepResult(
            render(self.ball_row, self.ball_col, self.paddle_col), reward, terminal, False
        )

    def close(self) -> None:
        pass


def catch_from_seeds(seeds: Sequence[int]) -> LoopVecEnv:
    """One game of catch per seed; 3 discrete actions."""
    envs = [CatchEnv(s) for s in seeds]
    return LoopVecEnv(envs, ActionSpec(discrete=True, dim=CatchEnv.num_actions))
