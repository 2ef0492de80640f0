"""Replay: uniform windows, ring wrap-around, field alignment, streams, save/load, memory."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from twister_jax.replay import Replay
from twister_jax.types import TimeStep

OBS_SHAPE = (4, 4, 3)


def make_step(t: int, num_envs: int) -> tuple[TimeStep, np.ndarray]:
    """Row t of every stream, with the step index and stream id written into every field.

    obs channel 0 = t % 256, channel 1 = t // 256, channel 2 = stream; action[0] = t,
    action[1] = stream; reward = t + 1000 * stream; is_first every 5 steps; is_terminal every 7.
    """
    streams = np.arange(num_envs)
    obs = np.zeros((num_envs, *OBS_SHAPE), np.uint8)
    obs[..., 0] = t % 256
    obs[..., 1] = t // 256
    obs[..., 2] = streams[:, None, None]
    action = np.stack([np.full(num_envs, t), streams], axis=-1).astype(np.float32)
    step = TimeStep(
        obs=obs,
        reward=(t + 1000 * streams).astype(np.float32),
        is_first=np.full(num_envs, t % 5 == 0),
        is_last=np.zeros(num_envs, bool),
        is_terminal=np.full(num_envs, t % 7 == 6),
    )
    return step, action


def filled(capacity: int, num_envs: int, seq_len: int, steps: int, seed: int = 0) -> Replay:
    replay = Replay(capacity, num_envs, OBS_SHAPE, 2, seq_len, seed)
    for t in range(steps):
        replay.add(*make_step(t, num_envs))
    return replay


def decode(batch) -> tuple[np.ndarray, np.ndarray]:
    """Step index and stream of every row of a batch, from the pixels: (B, T) each."""
    px = batch.obs[:, :, 0, 0].astype(np.int64)  # (B, T, 3)
    return px[..., 0] + 256 * px[..., 1], px[..., 2]


@pytest.mark.parametrize("steps", [7, 10, 14, 23, 40])
def test_windows_exact_and_uniform(steps):
    # 2 streams of 10 rows, T = 3: before the ring is full (7), exactly full (10), and after one
    # or more wraps. The stored steps are the last min(steps, 10); a window starts at any of them
    # but the last 2, in either stream.
    cap, n, seq = 20, 2, 3
    replay = filled(cap, n, seq, steps)
    stored = min(steps, cap // n)
    starts = range(steps - stored, steps - seq + 1)
    expected = {(s, t0) for s in range(n) for t0 in starts}
    assert replay.num_windows == len(expected) == n * (stored - seq + 1)
    assert len(replay) == n * stored

    draws_per_window = 400
    batch = replay.sample(len(expected) * draws_per_window)
    t, stream = decode(batch)
    np.testing.assert_array_equal(np.diff(t, axis=1), 1)  # consecutive: never across the head
    assert (stream == stream[:, :1]).all()  # one stream per window
    counts = collections.Counter(zip(stream[:, 0].tolist(), t[:, 0].tolist(), strict=True))
    assert set(counts) == expected
    # Pearson chi-square against the uniform distribution over the valid windows; 5.0 standard
    # deviations above its mean (dof) is a false-alarm rate far below 1e-4.
    obs = np.array(list(counts.values()), float)
    chi2 = ((obs - draws_per_window) ** 2 / draws_per_window).sum()
    dof = len(expected) - 1
    assert chi2 < dof + 5.0 * np.sqrt(2 * dof), chi2


def test_fields_aligned_and_streams_separate():
    replay = filled(capacity=3 * 50, num_envs=3, seq_len=8, steps=137)
    batch = replay.sample(256)
    t, stream = decode(batch)
    assert batch.obs.shape == (256, 8, *OBS_SHAPE) and batch.obs.dtype == np.uint8
    assert batch.action.shape == (256, 8, 2) and batch.action.dtype == np.float32
    assert batch.reward.shape == batch.is_first.shape == batch.is_terminal.shape == (256, 8)
    np.testing.assert_array_equal(batch.action[..., 0], t)
    np.testing.assert_array_equal(batch.action[..., 1], stream)
    np.testing.assert_array_equal(batch.reward, t + 1000 * stream)
    np.testing.assert_array_equal(batch.is_first, t % 5 == 0)
    np.testing.assert_array_equal(batch.is_terminal, t % 7 == 6)
    assert set(np.unique(stream)) == {0, 1, 2}
    assert t.min() >= 137 - 50 and t.max() <= 136


def test_too_few_rows_and_bad_shapes():
    replay = filled(capacity=40, num_envs=2, seq_len=5, steps=4)
    assert replay.num_windows == 0
    with pytest.raises(ValueError, match="seq_len"):
        replay.sample(1)
    replay.add(*make_step(4, 2))
    assert replay.num_windows == 2
    step, action = make_step(5, 2)
    with pytest.raises(ValueError, match="action"):
        replay.add(step, action[:, :1])
    with pytest.raises(ValueError, match="seq_len"):
        Replay(8, 2, OBS_SHAPE, 2, seq_len=5, seed=0)


def test_sampling_reproducible_from_seed():
    a = filled(40, 2, 5, 30, seed=3).sample(64)
    b = filled(40, 2, 5, 30, seed=3).sample(64)
    c = filled(40, 2, 5, 30, seed=4).sample(64)
    np.testing.assert_array_equal(a.obs, b.obs)
    assert not np.array_equal(a.obs, c.obs)


def test_sampling_with_another_generator_leaves_the_buffers_draws():
    a, b = filled(40, 2, 5, 30, seed=3), filled(40, 2, 5, 30, seed=3)
    side = b.sample(4, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a.sample(64).obs, b.sample(64).obs)
    again = filled(40, 2, 5, 30, seed=3).sample(4, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(side.obs, again.obs)


@pytest.mark.parametrize("steps", [12, 35])  # not yet full, and wrapped
def test_save_load_round_trip(tmp_path, steps):
    original = filled(capacity=40, num_envs=2, seq_len=5, steps=steps, seed=1)
    original.sample(8)  # advance the RNG: its state must be saved too
    path = tmp_path / "replay.npz"
    original.save(path)
    assert path.exists() and not list(tmp_path.glob("*.tmp"))

    restored = Replay(40, 2, OBS_SHAPE, 2, 5, seed=999)
    restored.load(path)
    assert len(restored) == len(original) and restored.num_windows == original.num_windows
    for t in range(steps, steps + 30):  # identical samples and identical behaviour on adding
        for replay in (original, restored):
            replay.add(*make_step(t, 2))
        a, b = original.sample(16), restored.sample(16)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)

    other = Replay(40, 4, OBS_SHAPE, 2, 5, seed=0)
    with pytest.raises(ValueError, match="layout"):
        other.load(path)


def test_memory_figures():
    assert Replay.bytes_per_step((64, 64, 3), 6) == 64 * 64 * 3 + 4 * 6 + 4 + 2
    # The docstring's figure: 100k Atari steps of 64x64x3 take about 1.2 GB.
    assert 1.2e9 < 100_000 * Replay.bytes_per_step((64, 64, 3), 18) < 1.25e9
    replay = filled(capacity=40, num_envs=2, seq_len=5, steps=7)
    assert replay.nbytes == 14 * Replay.bytes_per_step(OBS_SHAPE, 2)
    replay = filled(capacity=40, num_envs=2, seq_len=5, steps=100)  # full: stays at capacity
    assert len(replay) == 40 and replay.nbytes == 40 * Replay.bytes_per_step(OBS_SHAPE, 2)
