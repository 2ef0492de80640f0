"""The bookkeeping of experiments/profile_loop.py: its windows and per-step phases, driven by
hand (no training run, no device)."""

from __future__ import annotations

import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import profile_loop  # noqa: E402


@pytest.mark.parametrize("untraced", [1, 3])
def test_windows_hold_whole_iterations_and_the_traced_one_is_traced(tmp_path, monkeypatch,
                                                                    untraced):
    traces = []
    monkeypatch.setattr(profile_loop.jax.profiler, "start_trace", lambda d: traces.append(d))
    monkeypatch.setattr(profile_loop.jax.profiler, "stop_trace", lambda: traces.append("stop"))
    timers = profile_loop.Timers(skip=2, window=3, trace_dir=str(tmp_path), untraced=untraced)
    sample = timers.wrap("sample", lambda: None)
    tracing = []
    for update in range(2 + (untraced + 1) * 3 + 3):  # past the last window
        timers.before_update()
        tracing.append(len(traces) == 1)
        sample()  # one timed call per iteration, in a window from the 3rd update on
        timers.agent_steps += 2  # two envs
        if update == 1:
            assert timers.windows == {} and timers.current is None
    assert traces == [str(tmp_path), "stop"]
    first_traced = 2 + untraced * 3
    assert tracing == [first_traced <= u < first_traced + 3 for u in range(len(tracing))]
    assert list(timers.windows) == [f"untraced_{i + 1}" for i in range(untraced)] + ["traced"]
    assert list(timers.windows) == timers.names()
    for window in timers.windows.values():
        assert window["iterations"] == 3 and window["agent_steps"] == 6
        assert set(window["phases_s"]) == {"sample"}
        assert window["phases_off_main_thread"] == []


def test_host_summary_reports_the_median_untraced_window(tmp_path):
    timers = profile_loop.Timers(skip=1, window=2, trace_dir=str(tmp_path), untraced=4)
    for name, wall in zip(timers.names(), (0.05, 0.02, 0.09, 0.03, 0.01), strict=True):
        timers.windows[name] = {"agent_steps": 10, "wall_s": wall, "phases_s": {}}
    out = profile_loop.host_summary(timers)
    assert out["untraced_wall_ms"] == pytest.approx([5.0, 2.0, 9.0, 3.0])
    assert out["untraced"] is out["untraced_4"]  # 3 ms: the lower middle of 2, 3, 5, 9
    assert out["traced"]["wall"] == pytest.approx(1.0)


def test_per_step_ms_leaves_phases_of_another_thread_out_of_other():
    window = {"agent_steps": 4, "wall_s": 0.1,
              "phases_s": {"train_dispatch": 0.08, "train_wait": 0.05, "sample": 0.02},
              "phases_off_main_thread": ["train_dispatch"]}
    ms = profile_loop.per_step_ms(window)
    assert ms["wall"] == pytest.approx(25.0) and ms["train_dispatch"] == pytest.approx(20.0)
    assert ms["other"] == pytest.approx(25.0 - 12.5 - 5.0)  # train_wait and sample only
    assert ms["keys"] == 0.0  # a phase not timed
    serial = dict(window, phases_off_main_thread=[])
    assert profile_loop.per_step_ms(serial)["other"] == pytest.approx(25.0 - 37.5)


@pytest.mark.parametrize("untraced", [1, 3])
def test_the_run_is_long_enough_for_every_window_to_close(untraced):
    # A window closes on the train-step call that opens the next span; the last one needs an
    # update after it, so the run must hold skip + (untraced + 1) * window + 1 updates.
    args = profile_loop.parse_args(["--preset", "debug", "--skip", "4", "--window", "8",
                                    "--untraced", str(untraced)])
    cfg = profile_loop.run_config(args)
    updates = (cfg.steps - cfg.prefill) * cfg.updates_per_step
    assert updates >= args.skip + (untraced + 1) * args.window + 1
