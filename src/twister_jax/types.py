"""Containers shared across the package: batches, environment steps and scan carries.

Conventions for time-aligned arrays (one row per environment step, as stored in replay):
  obs[t]         the observation o_t, uint8 [64, 64, 3]
  action[t]      the action a_t taken *after* observing o_t (one-hot for discrete actions)
  reward[t]      the reward r_t that arrived together with o_t (0 on the first step)
  is_first[t]    o_t is the first observation of an episode
  is_terminal[t] o_t is terminal (the episode ended for a reason other than a time limit)
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np


class Batch(NamedTuple):
    """A batch of replay windows, batch-major: every field is [B, T, ...]."""

    obs: np.ndarray  # (B, T, 64, 64, 3) uint8
    action: np.ndarray  # (B, T, A) float32
    reward: np.ndarray  # (B, T) float32
    is_first: np.ndarray  # (B, T) bool
    is_terminal: np.ndarray  # (B, T) bool


class TimeStep(NamedTuple):
    """What a vectorised environment returns for its N sub-environments: every field is [N, ...]."""

    obs: np.ndarray  # (N, 64, 64, 3) uint8
    reward: np.ndarray  # (N,) float32
    is_first: np.ndarray  # (N,) bool
    is_last: np.ndarray  # (N,) bool: the episode ended (terminal or truncated)
    is_terminal: np.ndarray  # (N,) bool: the episode ended in a terminal state


class KVCache(NamedTuple):
    """Keys and values of the last `context` tokens of N sequences, per Transformer layer.

    A ring buffer over the `context` slots, shared by the N sequences: slot `next` holds the
    oldest token and is the one the next token overwrites, slot `next - 1` (mod context) the
    newest. k, v: [layers, N, context, heads, d_head]; valid: [N, context] bool (False for
    padding and for tokens of an earlier episode); next: () int32. A cache with `next = 0` is
    ordered oldest first.
    """

    k: jnp.ndarray
    v: jnp.ndarray
    valid: jnp.ndarray
    next: jnp.ndarray


class PolicyState(NamedTuple):
    """What acting carries from one environment step to the next, for N environments."""

    cache: KVCache
    z: jnp.ndarray  # (N, L*C) posterior sample of the previous observation
    action: jnp.ndarray  # (N, A) the previous action (as fed to the model)
