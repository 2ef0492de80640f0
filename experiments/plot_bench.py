"""One grouped bar chart of the step times in `bench.py`, `profile_step.py` or `profile_loop.py`
JSON files.

    python experiments/plot_bench.py experiments/results/a.json experiments/results/b.json \
        --out experiments/results/bench.png

One bar per JSON file, one group of bars per timing. For `bench.py` files: the train step, its
world-model and actor-critic parts, the two forward passes and one env's policy step, each bar
labelled by its dtype. For `profile_step.py` files (as `ab_profile.py` writes them, one per
variant): the untimed and traced step, the device's busy and idle time and the kernel time by
kind, each bar labelled by its file name (the variant). For `profile_loop.py` files: the
host milliseconds per agent step of the untraced window (of median wall time, where a file
has several), in all and by phase, each bar labelled by its file name. All files must be of
one kind. The title names the device(s) of the files. Needs matplotlib (the `plot` extra:
`pip install -e '.[plot]'`; Agg backend), imported in `main` so that nothing else in the
repository depends on it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

# (label, how to read the value in milliseconds from one result)
TIMINGS = (
    ("train_step", lambda r: r.get("train_step_ms")),
    ("wm_step", lambda r: r.get("wm_step_ms")),
    ("ac_step", lambda r: r.get("ac_step_ms")),
    ("wm_forward", lambda r: r.get("wm_forward_ms")),
    ("imagine_forward", lambda r: r.get("imagine_forward_ms")),
    ("policy_step x1", lambda r: (r.get("policy_step_ms") or {}).get("1")),
)
PROFILE_TIMINGS = (
    ("step", lambda r: r.get("step_ms")),
    ("traced step", lambda r: r.get("traced_wall_ms")),
    ("device busy", lambda r: r.get("busy_ms_per_step")),
    ("idle", lambda r: r["traced_wall_ms"] - r["busy_ms_per_step"]),
    *((f"{kind} kernels", lambda r, kind=kind: r["by_kind"].get(kind))
      for kind in ("matmul", "convolution", "copy", "other")),
)

LOOP_OLD_NAMES = {"keys": "fold_in"}  # the phase's name in files of 2026-12-21 19:15 UTC


def loop_phase(result: dict[str, Any], phase: str) -> float | None:
    window = result["host_ms_per_step"]["untraced"]
    return window.get(phase, window.get(LOOP_OLD_NAMES.get(phase, phase)))


LOOP_TIMINGS = tuple(
    (phase.replace("_", " "), lambda r, phase=phase: loop_phase(r, phase))
    for phase in ("wall", "train_dispatch", "train_wait", "policy_dispatch", "policy_wait",
                  "sample", "to_device", "env_step", "keys", "metrics_fetch", "other"))


def kind(result: dict[str, Any]) -> str:
    """"loop" for a `profile_loop.py` result (host phases per agent step), "profile" for a
    `profile_step.py` one (per-kind kernel times), else "bench"."""
    if "host_ms_per_step" in result:
        return "loop"
    return "profile" if "by_kind" in result else "bench"


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+",
                   help="bench.py, profile_step.py or profile_loop.py JSON files")
    p.add_argument("--out", default="bench.png", help="PNG path (default bench.png)")
    return p.parse_args(argv)


def label(result: dict[str, Any], path: pathlib.Path, labels: list[str]) -> str:
    """A profile's file name; a benchmark's dtype, with the file name added when two files share
    one."""
    if kind(result) != "bench":
        return path.stem
    name = str(result.get("dtype") or path.stem)
    return name if name not in labels else f"{name} ({path.stem})"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = [pathlib.Path(p) for p in args.results]
    results = [json.loads(p.read_text()) for p in paths]
    kinds = {kind(r) for r in results}
    if len(kinds) > 1:
        print("give JSON files of one script: bench.py, profile_step.py or profile_loop.py",
              file=sys.stderr)
        return 2
    which = kinds.pop()
    timings = {"bench": TIMINGS, "profile": PROFILE_TIMINGS, "loop": LOOP_TIMINGS}[which]
    labels: list[str] = []
    for result, path in zip(results, paths, strict=True):
        labels.append(label(result, path, labels))
    devices = sorted({str(r.get("device", "unknown device")) for r in results})

    n = len(results)
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(timings)), 4.5))
    for i, (result, name) in enumerate(zip(results, labels, strict=True)):
        values = [get(result) for _, get in timings]
        xs = [j + (i - (n - 1) / 2) * width for j in range(len(timings))]
        heights = [v if v is not None else 0.0 for v in values]
        bars = ax.bar(xs, heights, width, label=name)
        for bar, value in zip(bars, values, strict=True):
            text = "n/a" if value is None else f"{value:.3g}"
            ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                        fontsize=7)
    ax.set_xticks(list(range(len(timings))))
    ax.set_xticklabels([name for name, _ in timings], rotation=15)
    if which == "loop":
        ax.set_ylabel("host ms per agent step (untraced window)")
        ax.set_title("profile_loop.py: the training loop on " + ", ".join(devices))
        ax.legend(title="run")
    elif which == "profile":
        parts = sorted({f"{r.get('part')} step, {r.get('dtype')}" for r in results})
        ax.set_ylabel("ms per step (step: median; the rest: traced)")
        ax.set_title(f"profile_step.py ({'; '.join(parts)}) on " + ", ".join(devices))
        ax.legend(title="variant")
    else:
        ax.set_ylabel("median ms")
        ax.set_title("bench.py step times on " + ", ".join(devices))
        ax.legend(title="compute dtype")
    ax.margins(y=0.12)
    fig.tight_layout()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
