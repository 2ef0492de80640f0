"""Several versions of one jitted step, profiled on the same device in one run: compiled at once,
timed one after the other.

    python experiments/ab_profile.py --out /tmp/ab --variant base=.ab/base/src --variant new=src \\
        -- --dtype bfloat16 --part ac
    python experiments/ab_profile.py --out /tmp/ab --variant u1=src --variant u15=src \\
        --args u15="--unroll 15" -- --dtype bfloat16 --part ac
    python experiments/ab_profile.py --out /tmp/ab --variant default=src --variant cb=src \\
        --xla-flags cb="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,WHILE" -- --part train

Each `--variant NAME=SRC` is a copy of the package's source directory (`src` for the working
tree; an older commit's with `git archive <commit> src | tar -x -C .ab/base`), put first on
PYTHONPATH of that variant's `profile_step.py` processes. `--args NAME=...` adds profile_step
arguments to one variant and `--xla-flags NAME=...` XLA flags; the arguments after `--` go to
every variant. Timings compare only within one run on one card, which is what this gives:

1. every variant is compiled at once, `profile_step.py --compile-only` in one process each,
   into one persistent compilation cache (`JAX_COMPILATION_CACHE_DIR`, a temporary directory
   when it is not set), with `XLA_PYTHON_CLIENT_PREALLOCATE=false` so that they share the GPU,
   after a check that each variant imports `twister_jax` from its own SRC;
2. then each variant is profiled alone, in the order given, from that cache: `OUT/NAME.json`
   is profile_step's JSON;
3. `OUT/summary.json` has each variant's step time, busy time, kernels per step and its ratio to
   the first variant's step time, and the command lines that were run. A variant that fails is
   recorded with the tail of its output, and the others still run; the exit status is then 1.

Impure (processes, files, timers): nothing here is meant to run under jit.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import datetime
import json
import os
import pathlib
import re
import shlex
import subprocess
import sys
import tempfile
import time
from typing import Any

HERE = pathlib.Path(__file__).resolve().parent
PROFILE = HERE / "profile_step.py"
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
TAIL_CHARS = 3000  # of a failed process's output, kept in the summary


def parse_args(argv: list[str]) -> argparse.Namespace:
    if "--" in argv:
        cut = argv.index("--")
        argv, common = argv[:cut], argv[cut + 1:]
    else:
        common = []
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                usage="%(prog)s --out DIR --variant NAME=SRC [...] "
                                      "[-- profile_step arguments]")
    p.add_argument("--out", required=True, help="directory of the JSON files")
    p.add_argument("--variant", action="append", required=True, metavar="NAME=SRC",
                   help="a variant: its name and the source directory put first on PYTHONPATH")
    p.add_argument("--args", action="append", default=[], metavar="NAME=ARGS",
                   help="profile_step arguments of one variant only")
    p.add_argument("--xla-flags", action="append", default=[], metavar="NAME=FLAGS",
                   help="XLA_FLAGS of one variant only (added to the environment's)")
    p.add_argument("--parallel", type=int, default=0,
                   help="compile processes at once (default: all the variants)")
    args = p.parse_args(argv)
    args.common = common

    def pairs(items: list[str], flag: str) -> dict[str, str]:
        out: dict[str, str] = {}
        for item in items:
            name, sep, value = item.partition("=")
            if not sep or not NAME.match(name):
                p.error(f"{flag} takes NAME=VALUE with NAME of letters, digits, '_', '-', '.'; "
                        f"got {item!r}")
            if name in out:
                p.error(f"{flag} {name} is given twice")
            out[name] = value
        return out

    args.variants = pairs(args.variant, "--variant")
    args.extra = pairs(args.args, "--args")
    args.flags = pairs(args.xla_flags, "--xla-flags")
    for flag, named in (("--args", args.extra), ("--xla-flags", args.flags)):
        unknown = sorted(set(named) - set(args.variants))
        if unknown:
            p.error(f"{flag} names no variant: {', '.join(unknown)}")
    for name, src in args.variants.items():
        if not (pathlib.Path(src) / "twister_jax" / "__init__.py").is_file():
            p.error(f"variant {name}: {src!r} is not a source directory holding twister_jax/")
    for forbidden in ("--out", "--compile-only"):
        if any(a == forbidden or a.startswith(forbidden + "=") for a in common):
            p.error(f"{forbidden} is set by this script; leave it out of the common arguments")
    if args.parallel < 0:
        p.error("--parallel must be at least 0")
    return args


def variant_env(src: str, flags: str, cache_dir: str, compile_only: bool) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        filter(None, [str(pathlib.Path(src).resolve()), os.environ.get("PYTHONPATH")]))
    env["XLA_FLAGS"] = " ".join(filter(None, [os.environ.get("XLA_FLAGS"), flags]))
    env["JAX_COMPILATION_CACHE_DIR"] = cache_dir
    if compile_only:
        env["XLA_PYTHON_CLIENT_PREALLOCATE"] = "false"  # several processes share the GPU
    return env


def imported_from(env: dict[str, str]) -> str:
    """The directory `twister_jax` is imported from under `env` (an installed copy could shadow
    the variant's)."""
    code = "import os, twister_jax; print(os.path.dirname(os.path.dirname(twister_jax.__file__)))"
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True)
    return proc.stdout.strip()


def run(command: list[str], env: dict[str, str], echo: bool) -> tuple[int, str, float]:
    """Runs one profile_step process; returns its exit status, output and wall seconds."""
    start = time.monotonic()
    proc = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if echo:
            print("  " + line, end="", flush=True)
    proc.wait()
    return proc.returncode, "".join(lines), time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache_dir = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if cache_dir:
        return profile_variants(args, argv, out, cache_dir)
    with tempfile.TemporaryDirectory(prefix="ab-profile-cache-") as cache_dir:
        return profile_variants(args, argv, out, cache_dir)


def profile_variants(args: argparse.Namespace, argv: list[str], out: pathlib.Path,
                     cache_dir: str) -> int:
    """The two phases and the summary, with every variant's processes on `cache_dir`."""

    def command(name: str, compile_only: bool) -> list[str]:
        tail = ["--compile-only"] if compile_only else ["--out", str(out / f"{name}.json")]
        return [sys.executable, str(PROFILE), *args.common,
                *shlex.split(args.extra.get(name, "")), *tail]

    def env(name: str, compile_only: bool) -> dict[str, str]:
        return variant_env(args.variants[name], args.flags.get(name, ""), cache_dir,
                           compile_only)

    names = list(args.variants)
    for name in names:
        src = str(pathlib.Path(args.variants[name]).resolve())
        found = imported_from(env(name, True))
        if found != src:
            print(f"variant {name}: twister_jax is imported from {found}, not {src}",
                  file=sys.stderr)
            return 2
    rows: dict[str, dict[str, Any]] = {
        name: {"src": args.variants[name], "xla_flags": args.flags.get(name, ""),
               "command": shlex.join(command(name, False)), "error": None}
        for name in names}
    print(f"compiling {len(names)} variants at once into {cache_dir}", flush=True)
    workers = args.parallel or len(names)
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        futures = {name: pool.submit(run, command(name, True), env(name, True), False)
                   for name in names}
        for name in names:
            code, text, wall = futures[name].result()
            rows[name]["compile_wall_s"] = wall
            if code != 0:
                rows[name]["error"] = f"compile exited with {code}:\n{text[-TAIL_CHARS:]}"
            print(f"  {name}: compiled in {wall:.1f} s" + ("" if code == 0 else " FAILED"),
                  flush=True)

    for name in names:
        if rows[name]["error"]:
            continue
        print(f"profiling {name}", flush=True)
        code, text, wall = run(command(name, False), env(name, False), True)
        rows[name]["profile_wall_s"] = wall
        path = out / f"{name}.json"
        if code != 0 or not path.is_file():
            rows[name]["error"] = f"profile exited with {code}:\n{text[-TAIL_CHARS:]}"
            continue
        result = json.loads(path.read_text())
        for key in ("device", "step_ms", "traced_wall_ms", "busy_ms_per_step",
                    "kernels_per_step", "idle_fraction", "compile_s", "by_part"):
            rows[name][key] = result.get(key)

    first = rows[names[0]].get("step_ms")
    for row in rows.values():
        ms = row.get("step_ms")
        row["step_ratio_to_first"] = ms / first if ms and first else None
    summary = {
        "command": shlex.join(["experiments/ab_profile.py", *argv]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "common_args": args.common,
        "baseline": names[0],
        "variants": rows,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")

    print(f"\n{'variant':<16} {'step ms':>9} {'ratio':>7} {'busy ms':>9} {'kernels':>8}")
    for name, row in rows.items():
        if row["error"]:
            print(f"{name:<16} failed: {row['error'].splitlines()[0]}")
            continue
        print(f"{name:<16} {row['step_ms']:9.3f} {row['step_ratio_to_first'] or 0:7.3f} "
              f"{row['busy_ms_per_step']:9.3f} {row['kernels_per_step']:8.0f}")
    print(f"wrote {out / 'summary.json'}")
    return 1 if any(row["error"] for row in rows.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
