"""Smoke test of experiments/bench.py: it runs end to end and writes the JSON it promises.

Speeds are not asserted (they depend on the machine); only that each measured number is there
and positive. `--quick` takes a few steps of everything and skips DMC.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import bench  # noqa: E402

NUMBERS = ("train_step_ms", "train_step_back_to_back_ms", "train_step_launch_ms", "wm_step_ms",
           "ac_step_ms", "compile_s", "agent_steps_per_s", "projected_100k_min", "train_step_flops",
           "train_step_tflops", "train_step_flops_jaxpr")
STRINGS = ("device", "backend", "jax_version", "preset", "command", "date")


# Not in `make test` (about 150 s on 2 cores alone, twice that beside the other tests, nearly all
# of it compiling the debug agent's steps at 8 x 16): `make test-all` runs it, as before a GPU run.
@pytest.mark.extra
@pytest.mark.slow(seconds=140)
def test_bench_quick_writes_its_json(tmp_path):
    out = tmp_path / "b.json"
    env = dict(os.environ, MUJOCO_GL="egl",  # XLA_FLAGS as conftest sets them
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT / "src"),
                                                        os.environ.get("PYTHONPATH")])))
    proc = subprocess.run(
        [sys.executable, "experiments/bench.py", "--preset", "debug", "--quick", "--out",
         str(out)], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    result = json.loads(out.read_text())

    for key in STRINGS:
        assert isinstance(result[key], str) and result[key], key
    assert result["preset"] == "debug" and result["dtype"] == "float32"  # the debug agent's
    assert (result["B"], result["T"]) == (8, 16)
    assert "commit" in result and "dirty" in result
    assert result["xla_flags"] == env.get("XLA_FLAGS", "")
    for key in NUMBERS:
        assert isinstance(result[key], (int, float)) and result[key] > 0, (key, result[key])
    assert set(result["policy_step_ms"]) == {"1", "16"}
    assert all(ms > 0 for ms in result["policy_step_ms"].values())
    assert result["env_steps_per_s"]["atari:pong"] > 0
    assert result["env_steps_per_s"]["dmc:walker_run"] is None  # --quick skips DMC
    assert "skipped" in result["env_errors"]["dmc:walker_run"]
    eval_env = result["eval_env"]  # 16 Pong envs in worker processes, and in one process
    assert eval_env["error"] is None, eval_env["error"]
    assert eval_env["workers"] >= 1
    assert eval_env["agent_steps_per_s"] > 0 and eval_env["loop_agent_steps_per_s"] > 0
    peak = result["peak_memory_gb"]
    assert peak is None if result["backend"] == "cpu" else peak > 0
    assert result["projection_100k"]["assumptions"]["episode_agent_steps"] > 0
    assert result["projection_100k"]["compile_min"] == pytest.approx(result["compile_s"] / 60)
    assert result["projection_100k"]["assumptions"]["env_workers"] == eval_env["workers"]
    assert result["wm_forward_ms"] is None and result["imagine_forward_ms"] is None  # --quick


def test_a_package_missing_for_training_stops_the_bench_before_timing(monkeypatch, tmp_path):
    """The GPU machine's Python lacks tensorboardX, and the end-to-end run failed there after
    the micro-benchmarks' minutes. Now nothing is compiled or timed, and the message names it."""
    monkeypatch.setitem(sys.modules, "tensorboardX", None)  # `import tensorboardX` now fails
    monkeypatch.setattr(bench, "bench_learning",
                        lambda *args: pytest.fail("timed before the check"))
    with pytest.raises(SystemExit, match="cannot start: ModuleNotFoundError.*tensorboardX"):
        bench.main(["--preset", "debug", "--quick", "--out", str(tmp_path / "b.json")])
    assert not (tmp_path / "b.json").exists()


def test_back_to_back_runs_every_step_in_order():
    """back_to_back_ms threads the carry through every call, as the blocking median does; the
    median also gives the time for a call to return, no longer than the call's."""
    import jax
    import jax.numpy as jnp

    step = jax.jit(lambda c, k: (c * 2 + k, c))
    keys = [jnp.float32(k) for k in (1, 2, 3)]
    carry, ms = bench.back_to_back_ms(step, jnp.float32(0), keys)
    assert float(carry) == ((0 * 2 + 1) * 2 + 2) * 2 + 3 and ms > 0
    same, waited_ms, launch_ms = bench.median_step_ms(step, jnp.float32(0), keys, 0)
    assert 0 < launch_ms <= waited_ms
    assert float(same) == float(carry)


def test_projection_parts_in_the_table():
    """The table's projection row names its parts; a result without the two evaluation parts
    (written before they existed) shows the total alone."""
    p = bench.project_100k(100.0, {"1": 2.0, "16": 4.0}, 1000.0, 1600.0, 8, 120.0)
    assert bench.projection_parts(p) == (" (train 15.60, periodic evals 8.40, final eval 6.53,"
                                         " compile 2.00, prefill 0.32)")
    assert bench.projection_parts({**p, "periodic_eval_min": None}) == ""
    assert bench.projection_parts({}) == ""


def test_projection_of_a_100k_run_by_hand():
    """The atari100k schedule (100k steps, 6,400 of prefill, 9 evaluations of 8 episodes, at
    10k to 90k, and a final one of 100, over 16 envs, 4,000-step episodes) at made-up rates,
    minute by minute."""
    p = bench.project_100k(agent_steps_per_s=100.0, policy_ms={"1": 2.0, "16": 4.0},
                           pong_steps_per_s=1000.0, eval_steps_per_s=1600.0, eval_workers=8,
                           compile_s=120.0)
    assert p["prefill_min"] == pytest.approx(6400 * (0.002 + 0.001) / 60)  # 0.32
    assert p["train_min"] == pytest.approx(93_600 / 100 / 60)  # 15.6
    # 9 periodic evaluations of ceil(8 / 16) = 1 episode a sub-env and a final one of
    # ceil(100 / 16) = 7: 16 episodes of 4,000 vector steps of 4 ms + 16 env steps at 1,600/s.
    assert p["eval_min"] == pytest.approx(16 * 4000 * (0.004 + 0.01) / 60)  # 14.933
    assert p["periodic_eval_min"] == pytest.approx(9 * 4000 * (0.004 + 0.01) / 60)  # 8.4
    assert p["final_eval_min"] == pytest.approx(7 * 4000 * (0.004 + 0.01) / 60)  # 6.533
    assert p["compile_min"] == 2.0
    assert p["total_min"] == pytest.approx(0.32 + 15.6 + 16 * 4000 * 0.014 / 60 + 2.0)
    assert p["assumptions"]["env_workers"] == 8
    # Without the env workers' rate, an evaluation step costs 16 steps of the one-env rate.
    single = bench.project_100k(100.0, {"1": 2.0, "16": 4.0}, 1000.0)
    assert single["eval_min"] == pytest.approx(16 * 4000 * (0.004 + 16 * 0.001) / 60)
    assert single["compile_min"] == 0.0 and bench.project_100k(None, {"1": 2.0, "16": 4.0},
                                                               1000.0)["total_min"] is None


@pytest.mark.parametrize("flag", ["--steps", "--policy-steps", "--env-steps", "--e2e-steps"])
def test_counts_below_one_are_refused_before_any_compile(flag, capsys):
    with pytest.raises(SystemExit) as info:
        bench.parse_args([flag, "0"])
    assert info.value.code == 2 and f"{flag} must be at least 1, got 0" in capsys.readouterr().err


def test_bench_commit_names_the_commit_of_a_copied_tree(monkeypatch):
    """$BENCH_COMMIT wins over the copy's own `.git`, which may be of an older commit."""
    monkeypatch.setenv("BENCH_COMMIT", "abc1234")
    assert bench.git_commit() == {"commit": "abc1234", "dirty": None}
    monkeypatch.delenv("BENCH_COMMIT")
    found = bench.git_commit()
    assert found["commit"] != "abc1234" and set(found) == {"commit", "dirty"}


def test_checksum_sums_every_entry_of_a_tree():
    import jax.numpy as jnp

    tree = {"a": jnp.arange(4, dtype=jnp.bfloat16).reshape(2, 2), "b": (jnp.ones(3), 2.5)}
    got = bench.checksum(tree)
    assert got.dtype == jnp.float32 and float(got) == 0 + 1 + 2 + 3 + 3 + 2.5


def test_forward_parts_return_one_scalar():
    # The per-part forward programs return only the checksum of what they compute (traced,
    # not compiled: the debug agent's shapes).
    import jax
    import numpy as np

    from twister_jax.agent import make_agent
    from twister_jax.config import debug_agent
    from twister_jax.envs.base import ActionSpec

    cfg = debug_agent()
    agent = make_agent(cfg, ActionSpec(True, 3))
    key = jax.random.PRNGKey(0)
    state = jax.eval_shape(agent.init, key)
    batch = bench.synthetic_batch(np.random.default_rng(0), cfg.batch_size, cfg.seq_len, 3)
    parts = bench.make_forward_parts(agent)
    out = jax.eval_shape(parts["wm_forward"], state, batch, key)
    assert out.shape == () and out.dtype == np.float32
    posterior = jax.eval_shape(
        lambda s, b, k: agent.world_model_update(s, b, k)[2], state, batch, key)
    out = jax.eval_shape(parts["imagine_forward"], state, posterior, key)
    assert out.shape == () and out.dtype == np.float32
