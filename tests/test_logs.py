"""Logger files (jsonl, GIF, PNG, TensorBoard) and the open-loop grid."""

from __future__ import annotations

import glob
import os
import struct

import imageio.v3 as iio
import jax.numpy as jnp
import numpy as np
import pytest
from tensorboardX import event_file_writer
from tensorboardX.proto import event_pb2

from twister_jax.logs import SEPARATOR_RGB, Logger, open_loop_grid, read_jsonl


def test_scalars_write_json_lines(tmp_path):
    with Logger(tmp_path, tensorboard=False) as log:
        log.scalars(1, {"a": 1, "b": np.float32(2.5), "c": jnp.array(3.0), "n": float("nan")})
        log.scalars(2, {"a": 2})
        log.scalars(2, {"return": 10.0}, stream="episode")
        # Written through at once, before close.
        assert len(read_jsonl(tmp_path / "metrics.jsonl")) == 2
    assert read_jsonl(tmp_path / "metrics.jsonl") == [
        {"step": 1, "a": 1.0, "b": 2.5, "c": 3.0, "n": None}, {"step": 2, "a": 2.0}]
    assert read_jsonl(tmp_path / "episode.jsonl") == [{"step": 2, "return": 10.0}]
    with Logger(tmp_path, tensorboard=False) as log, pytest.raises(ValueError, match="'v'"):
        log.scalars(3, {"v": np.zeros(2)})


def test_resumed_logger_appends(tmp_path):
    with Logger(tmp_path, tensorboard=False) as log:
        log.scalars(1, {"a": 1.0})
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 2, "a"')  # a line cut short by a crash
    with Logger(tmp_path, tensorboard=False) as log:
        log.scalars(3, {"a": 3.0})
    with pytest.warns(UserWarning, match="not JSON"):
        rows = read_jsonl(tmp_path / "metrics.jsonl")
    assert rows == [{"step": 1, "a": 1.0}, {"step": 3, "a": 3.0}]


def test_purge_step_drops_the_rows_from_it_on(tmp_path):
    """A resumed run's Logger: every stream loses its rows from purge_step on and a line cut short
    by the crash; what came before stays, and appends go on after it."""
    with Logger(tmp_path, tensorboard=False) as log:
        for step in (1, 2, 3):
            log.scalars(step, {"a": float(step)})
        log.scalars(2, {"r": 5.0}, stream="episodes")
        log.scalars(3, {"s": 0.5}, stream="scores")
    with open(tmp_path / "metrics.jsonl", "a") as f:
        f.write('{"step": 1, "a"')
    with Logger(tmp_path, tensorboard=False, purge_step=3) as log:
        log.scalars(3, {"a": 30.0})
    assert read_jsonl(tmp_path / "metrics.jsonl") == [
        {"step": 1, "a": 1.0}, {"step": 2, "a": 2.0}, {"step": 3, "a": 30.0}]
    assert read_jsonl(tmp_path / "episodes.jsonl") == [{"step": 2, "r": 5.0}]
    assert read_jsonl(tmp_path / "scores.jsonl") == []


def test_a_stream_purge_step_overrides_purge_step_for_that_stream(tmp_path):
    with Logger(tmp_path, tensorboard=False) as log:
        for step in (1, 2):
            log.scalars(step, {"a": float(step)})
            log.scalars(step, {"s": float(step)}, stream="scores")
    with Logger(tmp_path, tensorboard=False, purge_step=3, stream_purge_steps={"scores": 2}):
        pass
    assert [row["step"] for row in read_jsonl(tmp_path / "metrics.jsonl")] == [1, 2]
    assert read_jsonl(tmp_path / "scores.jsonl") == [{"step": 1, "s": 1.0}]


def test_video_is_a_readable_gif(tmp_path):
    frames = np.random.default_rng(0).integers(0, 256, (6, 64, 64, 3), dtype=np.uint8)
    with Logger(tmp_path, tensorboard=False) as log:
        path = log.video("policy", frames, step=40, fps=10)
    assert path == os.path.join(tmp_path, "videos", "policy_40.gif")
    read = iio.imread(path, index=None)
    assert read.shape[:3] == (6, 128, 128)  # upscaled twice, nearest


def read_events(logdir) -> list[event_pb2.Event]:
    """The events of `<logdir>/tb`'s event files, parsed from their TFRecord framing: length
    (uint64), its CRC, the serialised Event, its CRC."""
    events = []
    for path in sorted(glob.glob(str(logdir / "tb" / "events.out.tfevents.*"))):
        data, i = open(path, "rb").read(), 0
        while i < len(data):
            (length,) = struct.unpack("<Q", data[i:i + 8])
            events.append(event_pb2.Event.FromString(data[i + 12:i + 12 + length]))
            i += 12 + length + 4
    return events


def test_tensorboard_and_image(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    with Logger(tmp_path) as log:
        log.scalars(1, {"loss": 0.5, "grad_norm/wm": 1.0})
        log.scalars(2, {"return": -1.0}, stream="scores")
        path = log.image("open_loop", image, step=1)
    np.testing.assert_array_equal(iio.imread(path), image)
    values = [(e.step, v) for e in read_events(tmp_path) for v in e.summary.value]
    assert [(step, v.tag, v.simple_value) for step, v in values if not v.HasField("image")] == [
        (1, "metrics/loss", 0.5), (1, "grad_norm/wm", 1.0), (2, "scores/return", -1.0)]
    images = [(step, v.tag, v.image) for step, v in values if v.HasField("image")]
    assert [(step, tag, im.height, im.width) for step, tag, im in images] == [
        (1, "images/open_loop", 20, 30)]
    np.testing.assert_array_equal(iio.imread(images[0][2].encoded_image_string), image)


def test_tensorboard_restart_is_marked_at_the_purge_step(tmp_path):
    """A resumed run's writer marks its restart at `purge_step`, from which TensorBoard drops
    the stopped run's events, as the jsonl files lose those rows."""
    with Logger(tmp_path, purge_step=3) as log:
        log.scalars(3, {"a": 1.0})
    (restart,) = [e for e in read_events(tmp_path) if e.HasField("session_log")]
    assert restart.session_log.status == event_pb2.SessionLog.START and restart.step == 3


def test_two_writers_in_the_same_second_keep_both_files(tmp_path, monkeypatch):
    """An event file is named by the second it opened in: a rerun in the same second (one that
    fails fast, then resumes) writes a file of its own instead of truncating the first one."""
    monkeypatch.setattr(event_file_writer.time, "time", lambda: 1_700_000_000.0)
    for step in (1, 2):
        with Logger(tmp_path) as log:
            log.scalars(step, {"a": float(step)})
    assert len(os.listdir(tmp_path / "tb")) == 2
    assert sorted(e.step for e in read_events(tmp_path) if e.summary.value) == [1, 2]


def test_open_loop_grid_layout():
    n, t, context, sep = 2, 5, 2, 2
    rng = np.random.default_rng(0)
    truth = rng.integers(0, 256, (n, t, 64, 64, 3), dtype=np.uint8)
    model = truth.copy()
    model[:, context:] = 0  # predictions that are all black
    grid = open_loop_grid(truth, model.astype(np.float32), context)
    assert grid.dtype == np.uint8
    assert grid.shape == (n * 3 * 64 + (n - 1) * sep, t * 64 + sep, 3)
    x = context * 64
    np.testing.assert_array_equal(grid[:, x:x + sep], np.broadcast_to(SEPARATOR_RGB, (
        grid.shape[0], sep, 3)))
    # Sample 0: truth row, model row, difference row; frame 3 sits right of the separator.
    np.testing.assert_array_equal(grid[0:64, 0:64], truth[0, 0])
    np.testing.assert_array_equal(grid[0:64, x + sep + 64:x + sep + 128], truth[0, 3])
    np.testing.assert_array_equal(grid[64:128, x + sep:], 0)
    np.testing.assert_array_equal(grid[128:192, :x], 0)  # context frames match exactly
    np.testing.assert_array_equal(grid[128:192, x + sep:x + sep + 64], truth[0, 2])
    # White rows part the samples; sample 1 starts below them.
    np.testing.assert_array_equal(grid[192:192 + sep, :x], 255)
    np.testing.assert_array_equal(grid[192 + sep:256 + sep, 0:64], truth[1, 0])
    with pytest.raises(ValueError, match="context"):
        open_loop_grid(truth, model, t + 1)
