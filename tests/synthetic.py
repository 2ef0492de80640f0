"""Synthetic pixel sequences whose future depends on the actions, and the world-model update that
the tests fit them with."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import numpy as np

from twister_jax.agent import Agent, make_agent
from twister_jax.config import AgentConfig, debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.types import Batch

GRID, CELL = 8, 8
# stay, up, down, left, right
MOVES = np.array([[0, 0], [-1, 0], [1, 0], [0, -1], [0, 1]])
NUM_ACTIONS = len(MOVES)


def moving_dot_batch(rng: np.random.Generator, B: int, T: int) -> Batch:
    """A white 8x8 dot on an 8x8 torus grid, moved by uniformly random actions, over a
    per-sequence background colour. The position at t + k is known only given a_t..a_{t+k-1}."""
    actions = rng.integers(0, NUM_ACTIONS, (B, T))
    start = rng.integers(0, GRID, (B, 1, 2))
    steps = np.concatenate([np.zeros((B, 1, 2), int), MOVES[actions[:, :-1]]], axis=1)
    pos = (start + np.cumsum(steps, axis=1)) % GRID  # (B, T, 2): position at t
    background = rng.integers(0, 160, (B, 1, 1, 1, 3))
    obs = np.broadcast_to(background, (B, T, 64, 64, 3)).astype(np.uint8).copy()
    rows = pos[..., 0, None] * CELL + np.arange(CELL)  # (B, T, CELL)
    cols = pos[..., 1, None] * CELL + np.arange(CELL)
    b, t = np.meshgrid(np.arange(B), np.arange(T), indexing="ij")
    obs[b[..., None, None], t[..., None, None], rows[..., :, None], cols[..., None, :]] = 255
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    return Batch(obs=obs, action=np.eye(NUM_ACTIONS, dtype=np.float32)[actions],
                 reward=(pos[..., 0] == 0).astype(np.float32), is_first=first,
                 is_terminal=np.zeros((B, T), bool))


def moving_dot_latents(rng: np.random.Generator, B: int, T: int, num_latents: int,
                       num_classes: int, grid: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The same dynamics as `moving_dot_batch` in latent space: one-hot latents [B, T, L*C]
    coding the dot's row (latent 0), column (latent 1) and a per-sequence id (latent 2), with
    uniformly random actions [B, T, 5]."""
    actions = rng.integers(0, NUM_ACTIONS, (B, T))
    start = rng.integers(0, grid, (B, 1, 2))
    steps = np.concatenate([np.zeros((B, 1, 2), int), MOVES[actions[:, :-1]]], axis=1)
    pos = (start + np.cumsum(steps, axis=1)) % grid
    index = np.zeros((B, T, num_latents), int)
    index[..., 0], index[..., 1] = pos[..., 0], pos[..., 1]
    index[..., 2] = rng.integers(0, num_classes, (B, 1))
    z = np.eye(num_classes, dtype=np.float32)[index].reshape(B, T, num_latents * num_classes)
    return z, np.eye(NUM_ACTIONS, dtype=np.float32)[actions]


def world_model_trainer(dtype: str = "float32") -> tuple[AgentConfig, Agent, Callable]:
    """(config, agent, step): the debug agent on batches of 4 x 8 (the debug preset's) with
    `dtype` compute, and its world-model update `Agent.world_model_update` jitted as
    `step(state, batch, key) -> (state, metrics)`. The same program for every caller of a dtype,
    so that test_learning.py and test_precision.py compile the float32 one once (the second loads
    it from the session's compilation cache)."""
    config = debug_agent()
    config = dataclasses.replace(config, batch_size=4, seq_len=8, model=dataclasses.replace(
        config.model, compute_dtype=dtype))
    agent = make_agent(config, ActionSpec(True, NUM_ACTIONS))
    step = jax.jit(lambda state, batch, key: agent.world_model_update(state, batch, key)[:2])
    return config, agent, step
