"""experiments/plot_bench.py: which script a JSON file is from, and the loop profile's phases
(nothing is drawn: matplotlib is an optional extra)."""

from __future__ import annotations

import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import plot_bench  # noqa: E402


def test_kind_tells_the_three_scripts_apart():
    assert plot_bench.kind({"train_step_ms": 1.0}) == "bench"
    assert plot_bench.kind({"by_kind": {}, "step_ms": 1.0}) == "profile"
    assert plot_bench.kind({"host_ms_per_step": {"untraced": {}}}) == "loop"


def test_loop_phases_read_the_untraced_window_and_the_old_name_of_keys():
    new = {"host_ms_per_step": {"untraced": {"wall": 30.0, "keys": 0.1},
                                "traced": {"wall": 50.0, "keys": 0.2}}}
    old = {"host_ms_per_step": {"untraced": {"wall": 40.0, "fold_in": 2.0}}}
    timings = dict(plot_bench.LOOP_TIMINGS)
    assert timings["wall"](new) == 30.0 and timings["keys"](new) == 0.1
    assert timings["keys"](old) == 2.0
    assert timings["train wait"](old) is None  # not timed by that version: drawn as n/a
