"""Scores of finished runs against the paper's: `python -m twister_jax.scores logs` (see `--help`).

Finds every run directory (one with a `config.json`) under the paths given, symbolic links
followed, and reads the final evaluation of each that finished: a `final.json` at the config's
`--steps` (a run trained on since its `final.json` counts as unfinished). The runs are grouped
by env (Atari games by their canonical names), preset and agent steps. Each group's score is the
mean over its seeds of the final evaluations' mean returns, with their standard deviation over
seeds (ddof 0) and, for the benchmarks' tasks, the paper's TWISTER score (its tables
`results_atari100k` and `results_dmc_1M`, means over 5 seeds). On Atari the human-normalised
score is `(score - random) / (human - random)` with the paper's random and human scores.

The benchmark summaries take the groups of the benchmark's preset (`atari100k`, `dmc`), one per
game or task, and give the mean and the median over them (on Atari of the human-normalised
scores, and the number of games above the human score), next to the paper's over the same games
or tasks: a subset of the 26 games or 20 tasks compares like with like. They name the games or
tasks run for fewer agent steps than the preset's. Where a game or task has several groups of
its preset (other step counts), the summary is left out and says why.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
from collections.abc import Iterable, Sequence
from typing import Any, NamedTuple

import numpy as np

from twister_jax.checkpoint import CONFIG_FILE, config_differences, flag_name
from twister_jax.config import PRESETS
from twister_jax.envs.atari import canonical_game, has_reference_scores, human_normalized_score
from twister_jax.train import FINAL_FILE, KEYS_THAT_MAY_DIFFER_ON_RESUME, UsageError, read_final

# TWISTER's column of the paper's Atari 100k table: mean scores over 5 seeds at 100k agent steps.
PAPER_ATARI100K: dict[str, float] = {
    "alien": 970, "amidar": 184, "assault": 721, "asterix": 1306, "bank_heist": 942,
    "battle_zone": 9920, "boxing": 88, "breakout": 35, "chopper_command": 910,
    "crazy_climber": 81880, "demon_attack": 289, "freeway": 32, "frostbite": 305,
    "gopher": 22234, "hero": 8773, "james_bond": 573, "kangaroo": 6016, "krull": 8839,
    "kung_fu_master": 23442, "ms_pacman": 2206, "pong": 20, "private_eye": 1608, "qbert": 3197,
    "road_runner": 17832, "seaquest": 532, "up_n_down": 7068,
}
# TWISTER's column of the paper's DMC table: mean scores over 5 seeds at 1M environment steps.
PAPER_DMC: dict[str, float] = {
    "acrobot_swingup": 239.4, "ball_in_cup_catch": 966.8, "cartpole_balance": 997.9,
    "cartpole_balance_sparse": 1000.0, "cartpole_swingup": 819.2,
    "cartpole_swingup_sparse": 735.0, "cheetah_run": 694.0, "finger_spin": 976.3,
    "finger_turn_easy": 923.7, "finger_turn_hard": 910.3, "hopper_hop": 313.9,
    "hopper_stand": 932.0, "pendulum_swingup": 832.1, "quadruped_run": 652.1,
    "quadruped_walk": 904.9, "reacher_easy": 933.1, "reacher_hard": 565.8, "walker_run": 711.2,
    "walker_stand": 976.9, "walker_walk": 951.3,
}
BENCHMARKS = {"atari": ("atari100k", PAPER_ATARI100K), "dmc": ("dmc", PAPER_DMC)}
"""Per env family: the preset of its benchmark and the paper's scores."""

# Config keys that may differ between the seeds of one group (besides the env, the preset and
# the agent steps, which define the group).
KEYS_THAT_MAY_DIFFER_BETWEEN_SEEDS = ("seed",) + KEYS_THAT_MAY_DIFFER_ON_RESUME


class Run(NamedTuple):
    logdir: str
    config: dict[str, Any]
    final: dict[str, Any]


class Skipped(NamedTuple):
    """A run directory left out of the scores, and why: unfinished, or unreadable."""

    logdir: str
    why: str
    unfinished: bool = False


class Group(NamedTuple):
    env: str
    preset: str
    agent_steps: int
    runs: tuple[Run, ...]

    @property
    def seeds(self) -> list[int]:
        return [r.final["seed"] for r in self.runs]

    @property
    def returns(self) -> np.ndarray:
        return np.array([r.final["return_mean"] for r in self.runs], np.float64)


def find_runs(paths: Iterable[str]) -> tuple[list[Run], list[Skipped], list[Skipped]]:
    """The finished runs under `paths` (directories with a config.json, searched recursively,
    symbolic links followed, each directory once), the unfinished ones (no final.json, or one
    below the config's --steps: a run trained on), and the unreadable ones, each sorted."""
    dirs, seen, unreadable = set(), set(), []
    onerror = lambda e: unreadable.append(Skipped(e.filename, f"cannot be read ({e.strerror})"))
    for path in paths:
        if not os.path.isdir(path):
            raise UsageError(f"{path!r} is not a directory")
        for root, subdirs, files in os.walk(path, onerror=onerror, followlinks=True):
            real = os.path.realpath(root)
            if real in seen:  # a link to a directory seen already (or a cycle)
                subdirs.clear()
                continue
            seen.add(real)
            if CONFIG_FILE in files:
                dirs.add(real)
    runs, unfinished = [], []
    for logdir in sorted(dirs):
        run = read_run(logdir)
        if isinstance(run, Run):
            runs.append(run)
        else:
            (unfinished if run.unfinished else unreadable).append(run)
    return runs, unfinished, sorted(unreadable)


def read_run(logdir: str) -> Run | Skipped:
    """The finished run of `logdir` (the Atari game's name made canonical: `jamesbond` ->
    `james_bond`), or why it is left out."""
    try:
        with open(os.path.join(logdir, CONFIG_FILE)) as f:
            config = json.load(f)
    except (OSError, ValueError) as e:
        return Skipped(logdir, f"{CONFIG_FILE} cannot be read ({e})")
    if not isinstance(config, dict) or not isinstance(config.get("preset", ""), str):
        return Skipped(logdir, f"{CONFIG_FILE} is not a run's config")
    if not os.path.exists(os.path.join(logdir, FINAL_FILE)):
        return Skipped(logdir, f"no {FINAL_FILE}", unfinished=True)
    final = read_final(logdir)
    if not isinstance(final, dict):
        return Skipped(logdir, f"{FINAL_FILE} cannot be read, or is not a JSON object")
    env, ret = final.get("env"), final.get("return_mean")
    if not (isinstance(env, str) and ":" in env and all(
            isinstance(final.get(k), int) and not isinstance(final[k], bool)
            for k in ("seed", "agent_steps"))
            and isinstance(ret, int | float) and not isinstance(ret, bool) and math.isfinite(ret)):
        return Skipped(logdir, f"{FINAL_FILE} lacks a valid env, seed, agent_steps or "
                               f"return_mean (a finite number)")
    steps = config.get("steps")
    if isinstance(steps, int) and final["agent_steps"] < steps:
        return Skipped(logdir, f"{FINAL_FILE} is at agent step {final['agent_steps']:,} of "
                               f"--steps {steps:,} (trained on since)", unfinished=True)
    family, task = env.split(":", 1)
    if family == "atari":
        with contextlib.suppress(ValueError):  # a game unknown to this ALE keeps its name
            env = f"atari:{canonical_game(task)}"
            final, config = {**final, "env": env}, {**config, "env": env}
    return Run(logdir, config, final)


def group_runs(runs: Sequence[Run]) -> list[Group]:
    """The runs grouped by (env, preset, agent steps), sorted by those."""
    groups: dict[tuple[str, str, int], list[Run]] = {}
    for run in runs:
        key = (run.final["env"], run.config.get("preset", ""), run.final["agent_steps"])
        groups.setdefault(key, []).append(run)
    return [Group(*key, tuple(sorted(g, key=lambda r: r.final["seed"])))
            for key, g in sorted(groups.items())]


def check_group(group: Group) -> list[str]:
    """Warnings on a group: a seed run twice, and config flags that differ between its runs."""
    warnings = []
    seeds = group.seeds
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        warnings.append(f"seed {', '.join(map(str, repeated))} run more than once")
    first = group.runs[0].config
    differ = sorted({k for run in group.runs[1:] for k in config_differences(
        first, run.config, KEYS_THAT_MAY_DIFFER_BETWEEN_SEEDS)})
    if differ:
        warnings.append(f"its runs differ in {', '.join(map(flag_name, differ))}")
    return warnings


def group_entry(group: Group) -> dict[str, Any]:
    """One group's scores: mean and std over seeds, and the paper's (with the human-normalised
    scores on Atari), where the task is one of the benchmark's."""
    family, task = group.env.split(":", 1)
    returns = group.returns
    entry = {"env": group.env, "preset": group.preset, "agent_steps": group.agent_steps,
             "seeds": group.seeds, "returns": returns.tolist(),
             "return_mean": float(returns.mean()), "return_std": float(returns.std()),
             "logdirs": [r.logdir for r in group.runs]}
    paper = BENCHMARKS.get(family, ("", {}))[1].get(task)
    if paper is not None:
        entry["paper"] = paper
    if family == "atari" and has_reference_scores(task):
        entry["human_normalized"] = human_normalized_score(task, entry["return_mean"])
        entry["paper_human_normalized"] = human_normalized_score(task, paper)
    return entry


def benchmark_summary(family: str, entries: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """Mean and median over the games or tasks of the benchmark of `family` that have a group of
    its preset, next to the paper's over the same ones; None if none has. A game or task with
    more than one such group gives {"skipped": reason}."""
    preset, paper = BENCHMARKS[family]
    chosen: dict[str, list[dict]] = {}
    for e in entries:
        task = e["env"].split(":", 1)[1]
        if e["env"].startswith(family + ":") and e["preset"] == preset and task in paper:
            chosen.setdefault(task, []).append(e)
    if not chosen:
        return None
    several = sorted(t for t, es in chosen.items() if len(es) > 1)
    if several:
        return {"skipped": f"{', '.join(several)} ha{'s' if len(several) == 1 else 've'} "
                           f"runs of the {preset} preset at several step counts"}
    tasks = sorted(chosen)
    key, paper_key = (("human_normalized", "paper_human_normalized") if family == "atari"
                      else ("return_mean", "paper"))
    ours = np.array([chosen[t][0][key] for t in tasks])
    theirs = np.array([chosen[t][0][paper_key] for t in tasks])
    steps = PRESETS[preset]().steps
    summary = {"preset": preset, "tasks": tasks, "of": len(paper),
               "mean": float(ours.mean()), "median": float(np.median(ours)),
               "paper_mean": float(theirs.mean()), "paper_median": float(np.median(theirs)),
               "paper_agent_steps": steps,
               "fewer_steps": [t for t in tasks if chosen[t][0]["agent_steps"] < steps]}
    if family == "atari":
        summary["superhuman"] = int((ours > 1).sum())
        summary["paper_superhuman"] = int((theirs > 1).sum())
    return summary


def summarise(paths: Iterable[str]) -> dict[str, Any]:
    """Everything `python -m twister_jax.scores` prints, as a JSON-able dict."""
    runs, unfinished, unreadable = find_runs(paths)
    groups = group_runs(runs)
    entries = [group_entry(g) for g in groups]
    for entry, group in zip(entries, groups, strict=True):
        warnings = check_group(group)
        if warnings:
            entry["warnings"] = warnings
    out: dict[str, Any] = {"groups": entries,
                           "unfinished": [s._asdict() for s in unfinished],
                           "unreadable": [s._asdict() for s in unreadable]}
    for family in BENCHMARKS:
        summary = benchmark_summary(family, entries)
        if summary is not None:
            out[family] = summary
    return out


def format_summary(result: dict[str, Any]) -> str:
    """The printed form of `summarise`'s result: a table of the groups, then the benchmarks."""
    header = ("env", "preset", "agent steps", "seeds", "return", "paper", "human-norm.",
              "paper h-n.")
    rows = []
    for e in result["groups"]:
        hns = e.get("human_normalized")
        rows.append((e["env"], e["preset"], f"{e['agent_steps']:,}", str(len(e["seeds"])),
                     f"{e['return_mean']:.1f} +- {e['return_std']:.1f}",
                     "" if "paper" not in e else f"{e['paper']:g}",
                     "" if hns is None else f"{hns:.3f}",
                     "" if hns is None else f"{e['paper_human_normalized']:.3f}"))
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
    lines = [line(header), line(tuple("-" * w for w in widths)), *map(line, rows)]
    for e in result["groups"]:
        lines += [f"warning: {e['env']} ({e['preset']}, {e['agent_steps']:,} steps): {w}"
                  for w in e.get("warnings", [])]
    for family, name, unit in (("atari", "Atari 100k", "human-normalised"),
                               ("dmc", "DMC", "return")):
        s = result.get(family)
        if s is None:
            continue
        if "skipped" in s:
            lines.append(f"{name}: no summary: {s['skipped']}")
            continue
        fmt = (lambda x: f"{100 * x:.1f}%") if family == "atari" else (lambda x: f"{x:.1f}")
        text = (f"{name} ({s['preset']} preset, {len(s['tasks'])} of {s['of']}), {unit}: mean "
                f"{fmt(s['mean'])}, median {fmt(s['median'])}")
        if family == "atari":
            text += f", {s['superhuman']} above human"
        text += f"; the paper on the same: {fmt(s['paper_mean'])}, {fmt(s['paper_median'])}"
        if family == "atari":
            text += f", {s['paper_superhuman']}"
        if s["fewer_steps"]:
            text += (f" ({', '.join(s['fewer_steps'])} at fewer agent steps than the paper's "
                     f"{s['paper_agent_steps']:,})")
        lines.append(text)
    for key in ("unfinished", "unreadable"):
        lines += [f"{key}, left out: {s['logdir']}: {s['why']}" for s in result[key]]
    return "\n".join(lines)


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m twister_jax.scores",
        description="Final scores of the runs under PATH (run directories, searched "
                    "recursively), by env, preset and agent steps, against the paper's.")
    parser.add_argument("paths", nargs="*", default=["logs"], metavar="PATH",
                        help="directories to search (default: logs)")
    parser.add_argument("--out", default="", help="also write the result as JSON to this file")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        result = summarise(args.paths)
        if not (result["groups"] or result["unfinished"] or result["unreadable"]):
            raise UsageError(f"no run directory (one with a {CONFIG_FILE}) under "
                             f"{', '.join(args.paths)}")
        if args.out:
            try:
                with open(args.out, "w") as f:
                    json.dump(result, f, indent=2)
                    f.write("\n")
            except OSError as e:
                raise UsageError(f"--out {args.out}: {e.strerror}") from None
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(result))
    if args.out:
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
