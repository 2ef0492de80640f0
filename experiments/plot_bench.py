"""One grouped bar chart of the step times in one or more `bench.py` JSON files.

    python experiments/plot_bench.py experiments/results/a.json experiments/results/b.json \
        --out experiments/results/bench.png

One group of bars per timing (train step, its world-model and actor-critic parts, the two forward
passes, one env's policy step), one bar per JSON file, labelled by its dtype. The title names the
device(s) of the files. Needs matplotlib (any recent version, Agg backend), imported in `main` so
that nothing else in the repository depends on it.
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


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="+", help="bench.py JSON files")
    p.add_argument("--out", default="bench.png", help="PNG path (default bench.png)")
    return p.parse_args(argv)


def label(result: dict[str, Any], path: pathlib.Path, labels: list[str]) -> str:
    """The result's dtype, with the file name added when two files share one."""
    name = str(result.get("dtype") or path.stem)
    return name if name not in labels else f"{name} ({path.stem})"


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = [pathlib.Path(p) for p in args.results]
    results = [json.loads(p.read_text()) for p in paths]
    labels: list[str] = []
    for result, path in zip(results, paths, strict=True):
        labels.append(label(result, path, labels))
    devices = sorted({str(r.get("device", "unknown device")) for r in results})

    n = len(results)
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(6.0, 1.6 * len(TIMINGS)), 4.5))
    for i, (result, name) in enumerate(zip(results, labels, strict=True)):
        values = [get(result) for _, get in TIMINGS]
        xs = [j + (i - (n - 1) / 2) * width for j in range(len(TIMINGS))]
        heights = [v if v is not None else 0.0 for v in values]
        bars = ax.bar(xs, heights, width, label=name)
        for bar, value in zip(bars, values, strict=True):
            text = "n/a" if value is None else f"{value:.3g}"
            ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        xytext=(0, 2), textcoords="offset points", ha="center", va="bottom",
                        fontsize=7)
    ax.set_xticks(list(range(len(TIMINGS))))
    ax.set_xticklabels([name for name, _ in TIMINGS], rotation=15)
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
