"""Uniform replay over every length-T window of every environment stream (NumPy, host only).

Each of the N environment streams has its own ring buffer of capacity // N rows, one row per env
step, laid out as in `twister_jax.types` (obs_t, action_t chosen at obs_t, reward_t, is_first_t,
is_terminal_t). `add` appends one row to every stream at once, so all streams hold the same number
of rows and share one write head. A window is T consecutive rows of one stream in the order they
were written; windows may cross episode boundaries (is_first marks them) but never the write head,
where the newest row meets the oldest. Every valid window of every stream is equally likely.

Memory: one row costs `bytes_per_step(obs_shape, action_dim)` = 12,288 bytes of 64x64x3 pixels
plus 4 * action_dim + 6, so 100k Atari steps take about 1.2 GB. The arrays are allocated with
np.zeros, whose pages the OS commits only when first written, so memory grows with the rows
stored (`nbytes`) rather than with the capacity.
"""

from __future__ import annotations

import json
import os
import tempfile

import numpy as np

from twister_jax.types import Batch, TimeStep


class Replay:
    """Ring buffers of N env streams, sampled as uniform length-T windows."""

    def __init__(
        self,
        capacity: int,
        num_envs: int,
        obs_shape: tuple[int, ...],
        action_dim: int,
        seq_len: int,
        seed: int | np.random.SeedSequence,
    ):
        self.num_envs = num_envs
        self.stream_capacity = capacity // num_envs
        if self.stream_capacity < seq_len:
            raise ValueError(
                f"capacity {capacity} over {num_envs} streams leaves "
                f"{self.stream_capacity} rows per stream, fewer than seq_len "
                f"{seq_len}"
            )
        self.obs_shape = tuple(obs_shape)
        self.action_dim = action_dim
        self.seq_len = seq_len
        n, c = num_envs, self.stream_capacity
        self.obs = np.zeros((n, c, *self.obs_shape), np.uint8)
        self.action = np.zeros((n, c, action_dim), np.float32)
        self.reward = np.zeros((n, c), np.float32)
        self.is_first = np.zeros((n, c), bool)
        self.is_terminal = np.zeros((n, c), bool)
        self._head = 0  # the next row to write, in every stream
        self._count = 0  # rows stored in every stream
        self._rng = np.random.default_rng(seed)

    @staticmethod
    def bytes_per_step(obs_shape: tuple[int, ...], action_dim: int) -> int:
        """Bytes of one stored row: uint8 obs, float32 action and reward, two bools."""
        return int(np.prod(obs_shape)) + 4 * action_dim + 4 + 1 + 1

    def __len__(self) -> int:
        """Rows stored, over all streams."""
        return self._count * self.num_envs

    @property
    def num_windows(self) -> int:
        """Valid length-T windows, over all streams."""
        return self.num_envs * max(0, self._count - self.seq_len + 1)

    @property
    def nbytes(self) -> int:
        """Memory holding the stored rows (the pages written so far)."""
        return len(self) * self.bytes_per_step(self.obs_shape, self.action_dim)

    def add(self, step: TimeStep, action: np.ndarray) -> None:
        """Appends row t to every stream: step.obs [N, ...] and the action [N, A] chosen at it."""
        n, h = self.num_envs, self._head
        if step.obs.shape != (n, *self.obs_shape):
            raise ValueError(f"expected obs of shape {(n, *self.obs_shape)}, got {step.obs.shape}")
        if action.shape != (n, self.action_dim):
            raise ValueError(f"expected action of shape {(n, self.action_dim)}, got {action.shape}")
        self.obs[:, h] = step.obs
        self.action[:, h] = action
        self.reward[:, h] = step.reward
        self.is_first[:, h] = step.is_first
        self.is_terminal[:, h] = step.is_terminal
        self._head = (h + 1) % self.stream_capacity
        self._count = min(self._count + 1, self.stream_capacity)

    def sample(self, batch_size: int, rng: np.random.Generator | None = None) -> Batch:
        """B windows drawn uniformly, with replacement, from the valid windows: [B, T, ...].

        Drawn with the buffer's own generator (seeded, saved with the buffer), or with `rng`,
        which leaves the buffer's draws as they were: a sample for a figure does not change the
        training batches that follow.
        """
        per_stream = self._count - self.seq_len + 1
        if per_stream <= 0:
            raise ValueError(f"{self._count} rows per stream, fewer than seq_len {self.seq_len}")
        rng = self._rng if rng is None else rng
        idx = rng.integers(0, self.num_envs * per_stream, size=batch_size)
        stream, start = np.divmod(idx, per_stream)  # start: offset from the oldest row
        oldest = self._head if self._count == self.stream_capacity else 0
        rows = (oldest + start[:, None] + np.arange(self.seq_len)) % self.stream_capacity  # (B, T)
        stream = stream[:, None]  # (B, 1), broadcast against rows
        return Batch(
            obs=self.obs[stream, rows],
            action=self.action[stream, rows],
            reward=self.reward[stream, rows],
            is_first=self.is_first[stream, rows],
            is_terminal=self.is_terminal[stream, rows],
        )

    def save(self, path: str | os.PathLike) -> None:
        """Writes the stored rows, ring positions and RNG state to `path` (npz), atomically."""
        path = os.fspath(path)
        k = self._count
        meta = dict(
            head=self._head,
            count=k,
            num_envs=self.num_envs,
            stream_capacity=self.stream_capacity,
            obs_shape=list(self.obs_shape),
            action_dim=self.action_dim,
            seq_len=self.seq_len,
            rng=self._rng.bit_generator.state,
        )
        fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)),
                                   prefix=os.path.basename(path) + ".", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez(
                    f,
                    obs=self.obs[:, :k],
                    action=self.action[:, :k],
                    reward=self.reward[:, :k],
                    is_first=self.is_first[:, :k],
                    is_terminal=self.is_terminal[:, :k],
                    meta=np.array(json.dumps(meta)),
                )
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise

    def load(self, path: str | os.PathLike) -> None:
        """Restores what `save` wrote into this buffer, which must have the same layout."""
        with np.load(os.fspath(path)) as data:
            meta = json.loads(str(data["meta"]))
            mine = dict(
                num_envs=self.num_envs,
                stream_capacity=self.stream_capacity,
                obs_shape=list(self.obs_shape),
                action_dim=self.action_dim,
            )
            theirs = {key: meta[key] for key in mine}
            if theirs != mine:
                raise ValueError(f"replay file {path} has layout {theirs}, this buffer {mine}")
            k = meta["count"]
            for name in ("obs", "action", "reward", "is_first", "is_terminal"):
                getattr(self, name)[:, :k] = data[name]
        self._head, self._count = meta["head"], k
        self._rng.bit_generator.state = meta["rng"]
