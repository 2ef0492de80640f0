"""Checkpointer: round trips, pruning, mismatches, interrupted saves, replay, RNG, run config."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import struct

from twister_jax.checkpoint import (
    Checkpointer,
    CheckpointMismatch,
    RunMismatch,
    check_run_config,
    config_differences,
    numpy_rng_state,
    set_numpy_rng_state,
)
from twister_jax.replay import Replay
from twister_jax.types import TimeStep

TMP_SUFFIX = ".orbax-checkpoint-tmp"  # what orbax appends to a step folder while writing it


@struct.dataclass
class Small:
    """A TrainState in miniature: nested params, an optax state, an int step, a key, a scalar."""

    params: dict
    opt_state: optax.OptState
    step: jnp.ndarray
    key: jnp.ndarray
    scale: jnp.ndarray


def make_state(width: int = 4, seed: int = 0) -> Small:
    """A state after one Adam update, so the moments are not zero."""
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    params = {"enc": {"w": jax.random.normal(k1, (3, width)), "b": jnp.zeros(width)},
              "head": {"w": jax.random.normal(k2, (width, 2))}}
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    grads = jax.tree_util.tree_map(jnp.ones_like, params)
    updates, opt_state = opt.update(grads, opt.init(params), params)
    return Small(params=optax.apply_updates(params, updates), opt_state=opt_state,
                 step=jnp.int32(7 + seed), key=jax.random.PRNGKey(100 + seed),
                 scale=jnp.float32(0.25 + seed))


def assert_trees_equal(a, b):
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("abstract", [False, True])
def test_round_trip(tmp_path, abstract):
    saved = make_state(seed=0)
    meta = {"env_steps": 1234, "updates": 7, "episodes": {"done": 3}, "tag": "x"}
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        assert ckpt.latest_step() is None
        assert ckpt.save(10, saved, meta)
        assert ckpt.latest_step() == 10
    target = make_state(seed=1)  # same structure, other values
    if abstract:
        target = jax.eval_shape(lambda: target)
    with Checkpointer(tmp_path / "ckpt") as ckpt:
        state, restored_meta = ckpt.restore(target)
    assert isinstance(state, Small)
    assert isinstance(state.opt_state[1][0], optax.ScaleByAdamState)
    assert state.key.dtype == jnp.uint32
    assert_trees_equal(state, saved)
    assert restored_meta == meta
    # The restored key draws what the saved one did.
    np.testing.assert_array_equal(jax.random.normal(state.key, (3,)),
                                  jax.random.normal(saved.key, (3,)))


def test_typed_key_round_trip(tmp_path):
    saved = {"key": jax.random.key(3), "x": jnp.arange(3.0)}
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, saved, {})
        state, _ = ckpt.restore(jax.eval_shape(lambda: saved))
    assert jax.dtypes.issubdtype(state["key"].dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(state["key"]),
                                  jax.random.key_data(saved["key"]))


def test_keep_prunes_and_steps_only_grow(tmp_path):
    state = make_state()
    with Checkpointer(tmp_path, keep=2) as ckpt:
        for step in (1, 2, 3):
            assert ckpt.save(step, state, {"step": step})
        assert ckpt.all_steps() == [2, 3]
        assert sorted(p for p in os.listdir(tmp_path) if p.isdigit()) == ["2", "3"]
        assert not ckpt.save(3, state, {"step": 3})  # already there: nothing written
        with pytest.raises(ValueError, match="older than the latest"):
            ckpt.save(1, state, {})
        assert ckpt.restore(state, step=2)[1] == {"step": 2}


def test_shape_mismatch_names_the_leaf(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, make_state(width=4), {})
        with pytest.raises(CheckpointMismatch) as info:
            ckpt.restore(make_state(width=5))
    message = str(info.value)
    assert "\n" not in message
    assert "'params.enc.b'" in message and "(4,)" in message and "(5,)" in message
    assert isinstance(info.value, ValueError)


def test_structure_mismatch_names_the_leaf(tmp_path):
    state = make_state()
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, state, {})
        extra = state.replace(params={**state.params, "extra": {"w": jnp.zeros(2)}})
        with pytest.raises(CheckpointMismatch, match=r"'params\.extra\.w'.*not in the checkpoint"):
            ckpt.restore(extra)
        fewer = state.replace(params={"enc": state.params["enc"]})
        with pytest.raises(CheckpointMismatch, match=r"'params\.head\.w'.*not in the target"):
            ckpt.restore(fewer)


def test_unfinished_temporary_checkpoint_is_ignored(tmp_path):
    state = make_state()
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, state, {"n": 1})
        ckpt.save(2, state, {"n": 2})
    # What a save killed half way leaves: a temporary step folder holding some files.
    for name in (f"3{TMP_SUFFIX}", f"4{TMP_SUFFIX}-1700000000"):
        partial = tmp_path / name / "state"
        partial.mkdir(parents=True)
        (partial / "_METADATA").write_text("{\"tree_meta")
    with Checkpointer(tmp_path, read_only=True) as reader:  # another process's view
        assert reader.latest_step() == 2
        assert reader.restore(state)[1] == {"n": 2}
        assert (tmp_path / f"3{TMP_SUFFIX}").exists()  # a writer may still be at work
        with pytest.raises(RuntimeError, match="read-only"):
            reader.save(5, state, {})
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.latest_step() == 2
        restored, meta = ckpt.restore(state)
        assert meta == {"n": 2}
        assert_trees_equal(restored, state)
        assert ckpt.save(3, state, {"n": 3})  # the step can be written again
        assert ckpt.latest_step() == 3
    # The writer deletes leftover temporary folders (in the background, before its first save).
    assert not any(TMP_SUFFIX in name for name in os.listdir(tmp_path))


SAVER = textwrap.dedent("""
    import sys
    import jax.numpy as jnp
    from twister_jax.checkpoint import Checkpointer

    ckpt = Checkpointer(sys.argv[1])
    ckpt.save(1, {"x": jnp.arange(4.0)}, {"n": 1})
    print("saved 1", flush=True)
    ckpt.save(2, {"x": jnp.ones((32, 1024, 1024))}, {"n": 2})  # 128 MB: long enough to kill
    print("saved 2", flush=True)
""")


def test_sigkill_during_save_keeps_previous_checkpoint(tmp_path):
    # The saver inherits conftest's environment (the CPU platform among it).
    proc = subprocess.Popen([sys.executable, "-c", SAVER, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "saved 1"
        deadline = time.monotonic() + 60
        while not any(n.startswith("2" + TMP_SUFFIX) for n in os.listdir(tmp_path)):
            assert proc.poll() is None and time.monotonic() < deadline, "no save of step 2 seen"
            time.sleep(0.001)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if (tmp_path / "2").exists():
        pytest.skip("step 2 finished before the kill landed")
    with Checkpointer(tmp_path) as ckpt:
        assert ckpt.latest_step() == 1
        state, meta = ckpt.restore({"x": jnp.zeros(4)})
    assert meta == {"n": 1}
    np.testing.assert_array_equal(state["x"], np.arange(4.0))


def make_replay(rows: int, seed: int = 0) -> Replay:
    replay = Replay(capacity=40, num_envs=2, obs_shape=(4, 4, 3), action_dim=3, seq_len=5,
                    seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(rows):
        step = TimeStep(obs=rng.integers(0, 256, (2, 4, 4, 3), dtype=np.uint8),
                        reward=rng.normal(size=2).astype(np.float32),
                        is_first=rng.random(2) < 0.2, is_last=np.zeros(2, bool),
                        is_terminal=rng.random(2) < 0.1)
        replay.add(step, np.eye(3, dtype=np.float32)[rng.integers(0, 3, 2)])
    return replay


def test_replay_round_trip(tmp_path):
    replay = make_replay(rows=9)
    state = make_state()
    with Checkpointer(tmp_path) as ckpt:
        assert not ckpt.restore_replay(make_replay(0))  # no replay file yet
        ckpt.save(5, state, {"env_steps": 18}, replay=replay)
        assert (tmp_path / "replay-5.npz").exists()
    fresh = make_replay(rows=0, seed=1)
    with Checkpointer(tmp_path) as ckpt:
        ckpt.restore(state)
        assert ckpt.restore_replay(fresh)
    assert len(fresh) == len(replay) == 18
    a, b = replay.sample(4), fresh.sample(4)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_replay_of_a_save_cut_short_is_not_loaded(tmp_path):
    """A later save wrote its replay, then died before its checkpoint was finished: the resume
    loads the replay of the checkpoint it restores, and the next save deletes the other one."""
    replay = make_replay(rows=6)
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, make_state(), {}, replay=replay)
    make_replay(rows=8).save(tmp_path / "replay-2.npz")
    fresh = make_replay(0)
    with Checkpointer(tmp_path) as ckpt:
        ckpt.restore(make_state())
        assert ckpt.restore_replay(fresh, strict=True)
        assert len(fresh) == 12
        ckpt.save(3, make_state(), {}, replay=fresh)
    assert sorted(p.name for p in tmp_path.glob("replay*")) == ["replay-3.npz"]


def test_replay_that_does_not_match_its_record_is_reported(tmp_path):
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, make_state(), {}, replay=make_replay(rows=6))
    make_replay(rows=8).save(tmp_path / "replay-1.npz")  # rewritten behind the checkpoint's back
    with Checkpointer(tmp_path) as ckpt:
        with pytest.warns(UserWarning, match="16 rows.*recorded 12 rows"):
            assert ckpt.restore_replay(make_replay(0))
        with pytest.raises(CheckpointMismatch, match="16 rows"):
            ckpt.restore_replay(make_replay(0), strict=True)


def flip_a_byte_of_obs(data: bytes) -> bytes:
    """The file with one byte of its `obs` member's data changed (its CRC then fails)."""
    at = data.index(b"obs.npy") + 200
    return data[:at] + bytes([data[at] ^ 0xFF]) + data[at + 1:]


@pytest.mark.parametrize("damage", [lambda d: b"", lambda d: d[:100], flip_a_byte_of_obs],
                         ids=["empty", "truncated", "bad CRC"])
def test_unreadable_replay_is_reported_and_not_loaded(tmp_path, damage):
    """A replay file that a power cut left empty, cut short or corrupt (files are not fsynced):
    the resume warns and refills (False, the buffer left empty), or raises when strict."""
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, make_state(), {}, replay=make_replay(rows=6))
    path = tmp_path / "replay-1.npz"
    path.write_bytes(damage(path.read_bytes()))
    fresh = make_replay(0)
    with Checkpointer(tmp_path) as ckpt:
        with pytest.warns(UserWarning, match="replay-1.npz cannot be read"):
            assert not ckpt.restore_replay(fresh)
        with pytest.raises(CheckpointMismatch, match="cannot be read"):
            ckpt.restore_replay(fresh, strict=True)
    assert len(fresh) == 0


def test_replay_files_kept_and_deleted(tmp_path):
    """Only the newest checkpoint's replay stays; a save without one leaves none; a killed write's
    temporary file is deleted by the next writer, not by a reader; no checkpoint, no replay."""
    with Checkpointer(tmp_path) as ckpt:
        assert not ckpt.restore_replay(make_replay(0))
        ckpt.save(1, make_state(), {}, replay=make_replay(rows=6))
        ckpt.save(2, make_state(), {}, replay=make_replay(rows=7))
        assert sorted(p.name for p in tmp_path.glob("replay*")) == ["replay-2.npz"]
        ckpt.save(3, make_state(), {})
        assert not list(tmp_path.glob("replay*"))
        assert not ckpt.restore_replay(make_replay(0))
    orphans = [tmp_path / "replay-4.npz.abc123.tmp", tmp_path / "tmpk2x9f1q0.tmp"]  # new, old
    for orphan in orphans:
        orphan.write_bytes(b"partial")
    Checkpointer(tmp_path, read_only=True).close()
    assert all(orphan.exists() for orphan in orphans)
    Checkpointer(tmp_path).close()
    assert not any(orphan.exists() for orphan in orphans)


def test_numpy_rng_state_round_trip(tmp_path):
    gen = np.random.default_rng(42)
    gen.random(10)
    with Checkpointer(tmp_path) as ckpt:
        ckpt.save(1, {"x": jnp.zeros(2)}, {"rng": numpy_rng_state(gen)})
        _, meta = ckpt.restore({"x": jnp.zeros(2)})
    expected = gen.random(5), gen.integers(0, 1 << 62, 5)
    other = np.random.default_rng(0)
    set_numpy_rng_state(other, meta["rng"])
    np.testing.assert_array_equal(other.random(5), expected[0])
    np.testing.assert_array_equal(other.integers(0, 1 << 62, 5), expected[1])
    mt = np.random.Generator(np.random.MT19937(1))
    state = numpy_rng_state(mt)  # arrays inside become lists
    json.dumps(state)
    with pytest.raises(ValueError, match="MT19937"):
        set_numpy_rng_state(other, state)


def test_check_run_config(tmp_path):
    config = {"steps": 100, "seed": 0, "agent": {"width": 64, "channels": (8, 16)},
              "train": {"steps": 5}}
    assert not check_run_config(tmp_path, config)  # fresh: written
    assert json.loads((tmp_path / "config.json").read_text())["agent"]["channels"] == [8, 16]
    assert check_run_config(tmp_path, config)  # the same again
    longer = {**config, "steps": 200, "train": {"steps": 9}}
    assert check_run_config(tmp_path, longer)  # 'steps' may differ, at any depth
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == 200
    wider = {**longer, "agent": {"width": 128, "channels": (8, 16)}}
    with pytest.raises(RunMismatch, match=r"--agent\.width is 64 there and 128 now") as info:
        check_run_config(tmp_path, wider)
    assert isinstance(info.value, ValueError) and "by hand" not in str(info.value)
    assert json.loads((tmp_path / "config.json").read_text())["agent"]["width"] == 64
    edit = r"new or gone \(another version of twister_jax wrote the file\), edit config.json"
    with pytest.raises(RunMismatch, match=r"--extra is not recorded there and is 1 now \(only "
                                          r"--steps .*another --logdir; where an option is "
                                          + edit):
        check_run_config(tmp_path, {**longer, "extra": 1})
    with pytest.raises(RunMismatch, match=r"--seed is 0 there and no longer an option .*" + edit):
        check_run_config(tmp_path, {k: v for k, v in longer.items() if k != "seed"})
    with pytest.raises(RunMismatch, match=r"--seed is 0 there and 1 now; --agent\.width is 64 "
                                          r"there and 128 now \(only --steps may change"):
        check_run_config(tmp_path, {**wider, "seed": 1})
    assert check_run_config(tmp_path, wider, keys_that_may_differ=("steps", "agent"))


def test_config_differences():
    a = {"steps": 1, "seed": 0, "agent": {"steps": 5, "steps_x": 1, "width": 64, "opt": {}},
         "gone": 1}
    b = {"steps": 2, "seed": 1, "agent": {"steps": 6, "steps_x": 2, "width": 64, "opt": {"lr": 1}},
         "new": 1}
    # b's keys in order, then those of a that b has not; an empty dict is a leaf.
    assert config_differences(a, b) == ["steps", "seed", "agent.steps", "agent.steps_x",
                                        "agent.opt.lr", "new", "agent.opt", "gone"]
    # 'steps' matches the full path and a last name, not a longer name that starts with it;
    # 'agent' matches everything below it.
    assert config_differences(a, b, ("steps", "gone")) == ["seed", "agent.steps_x",
                                                           "agent.opt.lr", "new", "agent.opt"]
    assert config_differences(a, b, ("agent", "seed", "steps")) == ["new", "gone"]
    assert config_differences(a, a) == []


@pytest.mark.parametrize("content, expected", [
    (b'{"steps": 1', "is not valid JSON"), (b"\xff\xfe{}", "is not valid JSON"),
    (b"[1]", "holds a JSON list, not an object"), (b"null", "holds a JSON NoneType")],
    ids=["cut short", "not UTF-8", "a list", "null"])
def test_run_config_that_is_not_a_json_object_is_a_mismatch(tmp_path, content, expected):
    (tmp_path / "config.json").write_bytes(content)
    with pytest.raises(RunMismatch, match=f"config.json {expected}.*remove it to resume"):
        check_run_config(tmp_path, {"steps": 1})
    assert (tmp_path / "config.json").read_bytes() == content
