"""Metrics, videos and images of a run (impure: writes files), and the open-loop image grid.

    with Logger(logdir) as log:
        log.scalars(step, {"loss/wm": 1.2, "fps": 300.0})       # metrics.jsonl + tb/
        log.scalars(step, {"return": 21.0}, stream="episode")   # episode.jsonl
        log.video("policy", frames, step)                       # videos/policy_<step>.gif
        log.image("open_loop", open_loop_grid(truth, model, 5), step)

Files under `logdir`: `<stream>.jsonl` (one JSON object per line, `{"step": s, name: value}`,
non-finite values as null, opened for appending so a resumed run goes on in the same files),
`tb/` (TensorBoard events, tensorboardX), `videos/<name>_<step>.gif` and
`images/<name>_<step>.png`. A resumed run's Logger gets `purge_step` one past the checkpoint's
step, so that the rows and TensorBoard events that the stopped run wrote after its checkpoint are
dropped instead of appearing twice (train passes 0 when the logdir holds the same run's
config.json but no checkpoint: a run stopped before its first checkpoint, which starts over).
"""

from __future__ import annotations

import json
import math
import os
import uuid
import warnings
from typing import Any

import imageio.v3 as iio
import numpy as np

SEPARATOR_RGB = (255, 0, 0)  # marks where the context frames end in `open_loop_grid`


class Logger:
    """Appends scalars to jsonl files and TensorBoard; writes GIF videos and PNG images."""

    def __init__(self, logdir: str | os.PathLike, tensorboard: bool = True,
                 purge_step: int | None = None, stream_purge_steps: dict[str, int] | None = None):
        """purge_step: on resume, the rows of every `<stream>.jsonl` from this step on are
        deleted (and unreadable lines, such as one cut short by a crash), and TensorBoard hides
        the earlier runs' events from this step on. stream_purge_steps: another step for some
        streams' jsonl files (TensorBoard keeps purge_step)."""
        self.logdir = os.fspath(logdir)
        os.makedirs(self.logdir, exist_ok=True)
        self._files: dict[str, Any] = {}
        stream_purge_steps = stream_purge_steps or {}
        for name in sorted(os.listdir(self.logdir)):
            step = stream_purge_steps.get(name.removesuffix(".jsonl"), purge_step)
            if name.endswith(".jsonl") and step is not None:
                _purge_jsonl(os.path.join(self.logdir, name), step)
        self._tb = None
        if tensorboard:
            from tensorboardX import SummaryWriter

            # The file is named by the second and the host: the suffix keeps a second writer
            # in the same second (a quick rerun) from truncating the first one's file.
            self._tb = SummaryWriter(os.path.join(self.logdir, "tb"), purge_step=purge_step,
                                     flush_secs=10, filename_suffix=f".{uuid.uuid4().hex[:8]}")

    def scalars(self, step: int, values: dict[str, Any], stream: str = "metrics") -> None:
        """Appends `{"step": step, **values}` to `<stream>.jsonl` and to TensorBoard.

        Values are anything `float` takes (Python, NumPy or JAX scalars); NaN and inf are
        written as null. TensorBoard tags are `<stream>/<name>`, or `name` when it has a '/'.
        """
        step = int(step)
        row: dict[str, float | None] = {}
        for name, value in values.items():
            array = np.asarray(value)
            if array.size != 1:
                raise ValueError(f"scalar '{name}' has shape {array.shape}")
            row[name] = float(array.reshape(()))
        line = json.dumps({"step": step, **{k: _finite_or_none(v) for k, v in row.items()}})
        f = self._file(stream)
        f.write(line + "\n")
        f.flush()
        if self._tb is not None:
            for name, value in row.items():
                self._tb.add_scalar(name if "/" in name else f"{stream}/{name}", value, step)

    def video(self, name: str, frames: np.ndarray, step: int, fps: int = 15,
              scale: int | None = None) -> str:
        """Writes frames [T, H, W, 3] as `videos/<name>_<step>.gif`; returns its path.

        scale: nearest-neighbour upscaling, by default 2 for frames of at most 64x64 pixels.
        Pillow merges consecutive identical frames of a GIF into one longer frame.
        """
        frames = _to_uint8(frames)
        if frames.ndim != 4 or frames.shape[-1] != 3:
            raise ValueError(f"expected frames [T, H, W, 3], got {frames.shape}")
        if scale is None:
            scale = 2 if max(frames.shape[1:3]) <= 64 else 1
        frames = frames.repeat(scale, axis=1).repeat(scale, axis=2)  # (T, sH, sW, 3)
        path = self._path("videos", f"{name}_{int(step)}.gif")
        iio.imwrite(path, frames, extension=".gif", duration=round(1000 / fps), loop=0)
        return path

    def image(self, name: str, array: np.ndarray, step: int) -> str:
        """Writes an image [H, W, 3] as `images/<name>_<step>.png` and to TensorBoard."""
        array = _to_uint8(array)
        if array.ndim != 3 or array.shape[-1] != 3:
            raise ValueError(f"expected an image [H, W, 3], got {array.shape}")
        path = self._path("images", f"{name}_{int(step)}.png")
        iio.imwrite(path, array, extension=".png")
        if self._tb is not None:
            tag = name if "/" in name else f"images/{name}"
            self._tb.add_image(tag, array, int(step), dataformats="HWC")
        return path

    def flush(self) -> None:
        for f in self._files.values():
            f.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        self._files.clear()
        if self._tb is not None:
            self._tb.close()
            self._tb = None

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _file(self, stream: str):
        """The open `<stream>.jsonl`, appended to; ends a line cut short by a crash first."""
        if stream not in self._files:
            path = os.path.join(self.logdir, f"{stream}.jsonl")
            cut = False
            if os.path.exists(path) and os.path.getsize(path) > 0:
                with open(path, "rb") as f:
                    f.seek(-1, os.SEEK_END)
                    cut = f.read(1) != b"\n"
            f = open(path, "a", encoding="utf-8")  # kept open until close()
            if cut:
                f.write("\n")
            self._files[stream] = f
        return self._files[stream]

    def _path(self, folder: str, filename: str) -> str:
        folder = os.path.join(self.logdir, folder)
        os.makedirs(folder, exist_ok=True)
        return os.path.join(folder, filename)


def _purge_jsonl(path: str, purge_step: int) -> None:
    """Rewrites a jsonl file (tmp + os.replace) without its rows at `purge_step` or later."""
    kept = [line if line.endswith("\n") else line + "\n" for _, line, row in _parsed_lines(path)
            if isinstance(row, dict) and row.get("step", purge_step) < purge_step]
    tmp = f"{path}.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.writelines(kept)
    os.replace(tmp, path)


def _finite_or_none(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _to_uint8(x: Any) -> np.ndarray:
    """uint8 as is; other dtypes (values in [0, 255]) rounded and clipped."""
    x = np.asarray(x)
    if x.dtype == np.uint8:
        return x
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    """The rows of a jsonl file; blank lines are skipped, unreadable ones skipped with a warning."""
    rows = []
    for number, _, row in _parsed_lines(path):
        if row is None:
            warnings.warn(f"{path}:{number}: not JSON, skipped", stacklevel=2)
        else:
            rows.append(row)
    return rows


def _parsed_lines(path: str | os.PathLike):
    """(line number, line, its JSON value or None when unreadable) of each non-blank line."""
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                yield number, line, json.loads(line)
            except json.JSONDecodeError:
                yield number, line, None


def open_loop_grid(truth: np.ndarray, model: np.ndarray, context: int,
                   separator: int = 2) -> np.ndarray:
    """Truth, model and |truth - model| rows for each sample, as one uint8 image.

    truth, model: [N, T, H, W, 3] (or [T, H, W, 3]), uint8 or floats in [0, 255]; the model's
    first `context` frames are reconstructions, the rest open-loop predictions. Frames run left
    to right. A `separator`-pixel column of SEPARATOR_RGB between frame context - 1 and frame
    context marks where prediction begins, from top to bottom, and white rows of the same width
    part the samples.
    Returns [3 N H + (N - 1) separator, T W + separator, 3] uint8.
    """
    truth, model = _to_uint8(truth), _to_uint8(model)
    if truth.ndim == 4:
        truth, model = truth[None], model[None]
    if truth.shape != model.shape or truth.ndim != 5 or truth.shape[-1] != 3:
        raise ValueError(f"expected truth and model [N, T, H, W, 3] alike, got {truth.shape} "
                         f"and {model.shape}")
    n, t, h, w, _ = truth.shape
    if not 0 <= context <= t:
        raise ValueError(f"context {context} outside [0, {t}]")
    diff = np.abs(truth.astype(np.int16) - model.astype(np.int16)).astype(np.uint8)
    rows = np.stack([truth, model, diff], axis=1)  # (N, 3, T, H, W, 3)
    rows = rows.transpose(0, 1, 3, 2, 4, 5).reshape(n, 3 * h, t * w, 3)  # (N, 3H, TW, 3)
    gap = np.full((separator, t * w, 3), 255, np.uint8)
    blocks = [rows[0]]
    for block in rows[1:]:
        blocks += [gap, block]
    grid = np.concatenate(blocks, axis=0)  # (3NH + (N-1)s, TW, 3)
    line = np.empty((grid.shape[0], separator, 3), np.uint8)
    line[...] = SEPARATOR_RGB
    x = context * w
    return np.concatenate([grid[:, :x], line, grid[:, x:]], axis=1)  # (.., TW + s, 3)
