"""Checkpoints of the training state, the host counters and the replay (impure: files only).

    ckpt = Checkpointer(f"{logdir}/checkpoints", keep=2)
    ckpt.save(step, state, meta={"env_steps": n, "rng": numpy_rng_state(gen)}, replay=replay)
    if ckpt.latest_step() is not None:
        state, meta = ckpt.restore(agent.init(key))   # or jax.eval_shape(agent.init, key)
        ckpt.restore_replay(replay)

Layout of `directory`: one orbax step folder per kept checkpoint, `<step>/state` (the state
pytree, `StandardSave`) and `<step>/meta` (a JSON record, `JsonSave`, which names the replay
file saved with it), plus `replay-<step>.npz`, the replay of the newest checkpoint only.

Atomicity. Orbax writes a step into `<step>.orbax-checkpoint-tmp` and renames it to `<step>` once
every file is written; `latest_step()` lists only finished step folders, so a process killed in
the middle of `save` leaves the previous checkpoint as the latest. Saves are synchronous
(`enable_async_checkpointing=False`, then `wait_until_finished`): when `save` returns, the rename
has happened. A writing `Checkpointer` deletes leftover temporary folders (in the background from
its creation, done before its first save); a `read_only` one, for a second process such as an
evaluator, leaves them to the writer. The replay of step s is written to `replay-<s>.npz` (tmp +
os.replace) before the orbax save, and the replay files of older checkpoints are deleted only
once that save has finished, so the newest checkpoint's replay is always on disk, as of its own
step: a save cut short leaves the previous checkpoint with its replay (about 2 replays of disk
while a save runs). A writing `Checkpointer` also deletes the temporary files of replay writes
that a killed process left. Files are not fsynced: a kill of the process is covered, a power cut
may not be.

`check_run_config` guards a log directory against being resumed with a different configuration.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import tempfile
import warnings
import zipfile
from collections.abc import Iterable
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

REPLAY_PREFIX = "replay-"  # replay-<step>.npz, and replay-<step>.npz.<random>.tmp while written
# (tmp<random>.tmp before the replay files were named by step)
LEGACY_REPLAY_FILE = "replay.npz"  # the one replay file of checkpoints whose record names none
CONFIG_FILE = "config.json"
_STATE, _RECORD = "state", "meta"  # orbax item names inside each step folder


class CheckpointMismatch(ValueError):
    """A checkpoint whose state tree differs in structure or shapes from the target state."""


class RunMismatch(ValueError):
    """A log directory whose recorded configuration differs from the current one."""


class Checkpointer:
    """Saves and restores (state, meta, replay) under one directory, keeping the last `keep`."""

    def __init__(self, directory: str | os.PathLike, keep: int = 2, read_only: bool = False):
        """read_only: for a second process (an evaluator) reading the checkpoints of a running
        one; it never saves, and leaves temporary folders alone (the writer may be using them).
        """
        if keep < 1:
            raise ValueError(f"keep must be at least 1, got {keep}")
        self.directory = os.path.abspath(os.fspath(directory))
        self.read_only = read_only
        with _quiet_absl() if read_only else contextlib.nullcontext():
            options = ocp.CheckpointManagerOptions(
                max_to_keep=None if read_only else keep,
                enable_async_checkpointing=False,
                create=not read_only,
                cleanup_tmp_directories=not read_only,
                read_only=read_only,
            )
            self._manager = ocp.CheckpointManager(
                self.directory,
                options=options,
                item_handlers={
                    _STATE: ocp.StandardCheckpointHandler(),
                    _RECORD: ocp.JsonCheckpointHandler(),
                },
            )
        self._last: tuple[int, dict] | None = None  # (step, record) of the last save/restore
        if not read_only:
            self._remove_replay_files(keep=None, temporary_only=True)

    def replay_path(self, step: int) -> str:
        """Where `save(step, ..., replay=...)` writes the replay."""
        return os.path.join(self.directory, f"{REPLAY_PREFIX}{int(step)}.npz")

    def all_steps(self) -> list[int]:
        """Steps of the finished checkpoints on disk, oldest first."""
        self._manager.reload()
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        """The newest finished checkpoint's step, None when there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def save(self, step: int, state: Any, meta: dict, replay=None) -> bool:
        """Writes checkpoint `step`; returns False (writing nothing) if `step` already exists.

        state: a pytree of arrays (uint32 or typed PRNG keys included). meta: a JSON-able dict;
        it comes back from `restore` through JSON, so tuples return as lists. replay: a
        `Replay`, written to `replay_path(step)` first. Blocks until the checkpoint is
        complete on disk, then deletes all but the newest `keep` checkpoints.
        """
        if self.read_only:
            raise RuntimeError(f"checkpointer of {self.directory} is read-only")
        step = int(step)
        try:
            json.dumps(meta, allow_nan=True)
        except TypeError as e:
            raise TypeError(f"checkpoint meta must be JSON-able: {e}") from None
        steps = self.all_steps()
        if step in steps:
            return False
        if steps and step < steps[-1]:
            raise ValueError(f"step {step} is older than the latest checkpoint {steps[-1]} in "
                             f"{self.directory}")
        record = {"meta": meta, "replay": None}
        if replay is not None:
            path = self.replay_path(step)
            replay.save(path)
            record["replay"] = {"file": os.path.basename(path), **_replay_info(path)}
        args = ocp.args.Composite(
            **{_STATE: ocp.args.StandardSave(state), _RECORD: ocp.args.JsonSave(record)})
        saved = self._manager.save(step, args=args)
        self._manager.wait_until_finished()
        if not saved:
            raise RuntimeError(f"orbax declined to save step {step} in {self.directory}")
        self._last = (step, _canonical(record))
        self._remove_replay_files(keep=record["replay"] and record["replay"]["file"])
        return True

    def restore(self, target_state: Any, step: int | None = None) -> tuple[Any, dict]:
        """Loads checkpoint `step` (default: the latest) into the structure of `target_state`.

        target_state: a concrete or abstract (`jax.eval_shape`) state whose shardings and dtypes
        the restored arrays take; abstract leaves without a sharding go to the first local
        device. Raises FileNotFoundError when there is no checkpoint and CheckpointMismatch when
        the saved tree differs in structure or shapes. Returns (state, meta).
        """
        if step is None:
            step = self.latest_step()
            if step is None:
                raise FileNotFoundError(f"no checkpoint in {self.directory}")
        self._check_matches(step, target_state)
        args = ocp.args.Composite(**{
            _STATE: ocp.args.StandardRestore(_restore_target(target_state)),
            _RECORD: ocp.args.JsonRestore(),
        })
        restored = self._manager.restore(step, args=args)
        record = restored[_RECORD]
        self._last = (step, record)
        return restored[_STATE], record["meta"]

    def restore_replay(self, replay, strict: bool = False) -> bool:
        """Loads the replay saved with the checkpoint last restored or saved here (else the
        latest on disk) into `replay`; False when that checkpoint saved none or its file is gone
        or unreadable (a truncated write; the buffer is then left empty).

        Compares the file with the row count and head the checkpoint recorded; on a mismatch it
        warns, or raises CheckpointMismatch when `strict`, naming both row counts. An
        unreadable file warns, or raises CheckpointMismatch when `strict`.
        """
        if self._last is not None:
            step, record = self._last
        else:
            step = self.latest_step()
            record = self._read_record(step) if step is not None else None
        expected = None if record is None else record.get("replay")
        if expected is None:
            return False
        expected = dict(expected)
        path = os.path.join(self.directory, expected.pop("file", LEGACY_REPLAY_FILE))
        if not os.path.exists(path):
            return False
        try:
            found = _replay_info(path)
        except _READ_ERRORS as e:
            return _unreadable(path, e, strict)
        if expected != found:
            msg = (f"{path} holds {found['rows']} rows (head {found['head']}) but checkpoint "
                   f"{step} recorded {expected['rows']} rows (head {expected['head']}); the "
                   f"file comes from another save")
            if strict:
                raise CheckpointMismatch(msg)
            warnings.warn(msg, stacklevel=2)
        try:
            replay.load(path)  # sets the row count last: a load cut short leaves it empty
        except _READ_ERRORS as e:
            return _unreadable(path, e, strict)
        return True

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _remove_replay_files(self, keep: str | None, temporary_only: bool = False) -> None:
        """Deletes the replay files here but `keep` (a file name), or only the temporary ones."""
        for name in os.listdir(self.directory):
            temporary = name.startswith((REPLAY_PREFIX, "tmp")) and name.endswith(".tmp")
            saved = (name.startswith(REPLAY_PREFIX) and name.endswith(".npz")
                     or name == LEGACY_REPLAY_FILE)
            if name != keep and (temporary or (saved and not temporary_only)):
                os.remove(os.path.join(self.directory, name))

    def _read_record(self, step: int) -> dict:
        args = ocp.args.Composite(**{_RECORD: ocp.args.JsonRestore()})
        return self._manager.restore(step, args=args)[_RECORD]

    def _check_matches(self, step: int, target_state: Any) -> None:
        """Raises CheckpointMismatch at the first leaf whose path or shape differs."""
        metadata = self._manager.item_metadata(step)[_STATE]
        if metadata is None:
            raise CheckpointMismatch(f"checkpoint {step} in {self.directory} has no state")
        saved = _leaf_shapes(getattr(metadata, "tree", metadata))
        wanted = _leaf_shapes(target_state)
        where = f"checkpoint {step} in {self.directory} does not match the target state"
        for path, shape in wanted.items():
            if path not in saved:
                raise CheckpointMismatch(
                    f"{where}: leaf '{path}' (shape {shape} in the target) is not in the "
                    f"checkpoint")
            if saved[path] != shape:
                raise CheckpointMismatch(
                    f"{where}: leaf '{path}' has shape {saved[path]} in the checkpoint, {shape} "
                    f"in the target")
        for path, shape in saved.items():
            if path not in wanted:
                raise CheckpointMismatch(
                    f"{where}: leaf '{path}' (shape {shape} in the checkpoint) is not in the "
                    f"target")


@contextlib.contextmanager
def _quiet_absl():
    """Hides orbax's informational warnings about read-only managers."""
    log = logging.getLogger("absl")
    level = log.level
    log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        log.setLevel(level)


def latest_step(directory: str | os.PathLike) -> int | None:
    """The newest finished checkpoint's step in `directory` (read-only); None when there is none
    or no such directory."""
    if not os.path.isdir(directory):
        return None
    with Checkpointer(directory, read_only=True) as ckpt:
        return ckpt.latest_step()


def _path_str(path: Iterable[Any]) -> str:
    """'wm_params.encoder.kernel' from a pytree key path, whatever the kind of each key."""
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):  # DictKey, GetAttrKey, SequenceKey/FlattenedIndexKey
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
        else:
            parts.append(str(k))
    return ".".join(parts)


def _is_prng_key(x: Any) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _leaf_shapes(tree: Any) -> dict[str, tuple[int, ...]]:
    """Dotted leaf path -> stored shape (a typed PRNG key is stored as its uint32 key data)."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        if _is_prng_key(leaf):
            leaf = jax.eval_shape(jax.random.key_data, leaf)
        out[_path_str(path)] = tuple(np.shape(leaf) if not hasattr(leaf, "shape") else leaf.shape)
    return out


def _restore_target(target_state: Any) -> Any:
    """Abstract arrays with the target's shapes, dtypes and shardings (default: one device)."""
    default = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])

    def abstract(x):
        if isinstance(x, jax.Array | jax.ShapeDtypeStruct):
            sharding = getattr(x, "sharding", None) or default
            return jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding)
        return x

    return jax.tree_util.tree_map(abstract, target_state)


# What reading a damaged .npz raises: cut short, a bad CRC, a member or its JSON missing.
_READ_ERRORS = (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile)


def _unreadable(path: str, error: Exception, strict: bool) -> bool:
    """Reports a replay file that cannot be read: raises CheckpointMismatch when `strict`, else
    warns and returns False (the replay is refilled)."""
    msg = f"{path} cannot be read ({type(error).__name__}: {error})"
    if strict:
        raise CheckpointMismatch(msg) from error
    warnings.warn(msg, stacklevel=3)
    return False


def _replay_info(path: str) -> dict:
    """Rows, row count per stream and write head recorded inside a replay file."""
    with np.load(path) as data:
        meta = json.loads(str(data["meta"]))
    return {"rows": meta["count"] * meta["num_envs"], "count": meta["count"],
            "head": meta["head"]}


def numpy_rng_state(gen: np.random.Generator) -> dict:
    """The bit-generator state of `gen` as plain JSON types (arrays become lists)."""
    def plain(o):
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
        raise TypeError(f"cannot make {type(o).__name__} JSON-able")

    return json.loads(json.dumps(gen.bit_generator.state, default=plain))


def set_numpy_rng_state(gen: np.random.Generator, state: dict) -> None:
    """Puts back a state from `numpy_rng_state` (mutates `gen`)."""
    name = type(gen.bit_generator).__name__
    if state.get("bit_generator") != name:
        raise ValueError(f"state is for {state.get('bit_generator')}, the generator uses {name}")
    gen.bit_generator.state = state


def _canonical(obj: Any) -> Any:
    """`obj` as it reads back from JSON (tuples become lists, keys strings)."""
    return json.loads(json.dumps(obj))


def _flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1}; empty dicts stay leaves."""
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _may_differ(key: str, allowed: Iterable[str]) -> bool:
    """True when `key` equals an allowed key, lies below one, or ends with one's name."""
    return any(key == a or key.startswith(a + ".") or key.rsplit(".", 1)[-1] == a
               for a in allowed)


def config_differences(a: dict, b: dict, keys_that_may_differ: Iterable[str] = ()) -> list[str]:
    """The dotted keys ('agent.optim.wm_lr') whose values differ between the nested configs `a`
    and `b`, or that only one has, in `b`'s order and then `a`'s, leaving out those that may
    differ (an entry of `keys_that_may_differ` matches the full path, everything below it, or
    the last name of a path)."""
    a, b = _flatten(a), _flatten(b)
    keys = list(b) + [k for k in a if k not in b]
    return [k for k in keys if not _may_differ(k, keys_that_may_differ)
            and (k not in a or k not in b or a[k] != b[k])]


def flag_name(key: str) -> str:
    """A config key's command-line flag: 'agent.optim.wm_lr' -> '--agent.optim.wm-lr'."""
    return "--" + key.replace("_", "-")


def check_run_config(logdir: str | os.PathLike, config_dict: dict,
                     keys_that_may_differ: Iterable[str] = ("steps",), write: bool = True
                     ) -> bool:
    """Compares `config_dict` with `<logdir>/config.json`, then (unless `write` is False: see
    `write_run_config`) writes it there.

    Keys compare as in `config_differences`. Returns True when a config.json was there (a
    resumed run). Raises RunMismatch naming every other key that
    differs, as its command-line flag with both values (a key that only one of the two has, as
    an option that is new or gone), or a config.json that is not a JSON object, and then leaves
    the file as it was.
    """
    logdir = os.fspath(logdir)
    keys_that_may_differ = tuple(keys_that_may_differ)
    path = os.path.join(logdir, CONFIG_FILE)
    new = _canonical(config_dict)
    existed = os.path.exists(path)
    if existed:
        remove = "remove it to resume from the checkpoints with this run's flags"
        try:
            with open(path) as f:
                old = json.load(f)
        except ValueError as e:  # not JSON, or not UTF-8
            raise RunMismatch(f"{path} is not valid JSON ({e}); {remove}") from None
        if not isinstance(old, dict):
            raise RunMismatch(f"{path} holds a JSON {type(old).__name__}, not an object; "
                              f"{remove}")
        a, b = _flatten(old), _flatten(new)
        differ, unknown = [], False
        for key in config_differences(old, new, keys_that_may_differ):
            if key not in a:  # an option that the version which wrote the file did not have
                unknown = True
                differ.append(f"{flag_name(key)} is not recorded there and is {b[key]!r} now")
            elif key not in b:
                unknown = True
                differ.append(f"{flag_name(key)} is {a[key]!r} there and no longer an option")
            else:
                differ.append(f"{flag_name(key)} is {a[key]!r} there and {b[key]!r} now")
        if differ:
            allowed = ", ".join(flag_name(k) for k in keys_that_may_differ)
            fix = ("; where an option is new or gone (another version of twister_jax wrote "
                   "the file), edit config.json by hand if that run did the same"
                   if unknown else "")
            raise RunMismatch(f"{path} records a different run: {'; '.join(differ)} (only "
                              f"{allowed} may change on resume); pass that run's flags, or "
                              f"another --logdir{fix}")
    if write:
        write_run_config(logdir, config_dict)
    return existed


def write_run_config(logdir: str | os.PathLike, config_dict: dict) -> None:
    """Writes `config_dict` to `<logdir>/config.json`, atomically."""
    os.makedirs(logdir, exist_ok=True)
    _write_json_atomic(os.path.join(os.fspath(logdir), CONFIG_FILE), _canonical(config_dict))


def _write_json_atomic(path: str, obj: Any) -> None:
    """Writes JSON to a temporary file beside `path`, then renames it over `path`."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(os.path.abspath(path)), suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise
