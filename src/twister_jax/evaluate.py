"""Evaluate a run: `python -m twister_jax.evaluate --logdir DIR --episodes 100` (see `--help`).

Rebuilds the run's config from `<DIR>/config.json`, restores its latest checkpoint read-only
(a training process may still be writing to the same directory), runs greedy episodes with
`train.evaluate` and writes `<DIR>/evaluate.json` (and `<DIR>/videos/evaluate_<step>.gif`).
Impure: environments and files.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing
from typing import Any

import jax

from twister_jax import config as configs
from twister_jax.agent import make_agent
from twister_jax.checkpoint import CONFIG_FILE, Checkpointer, CheckpointMismatch
from twister_jax.config import TrainConfig
from twister_jax.envs import make_env
from twister_jax.logs import Logger
from twister_jax.train import UsageError, evaluate, score_entry, use_compile_cache

RESULT_FILE = "evaluate.json"
SEED_OFFSET = 2_000_003
"""Evaluation envs are seeded with seed + SEED_OFFSET, apart from the training envs (seed) and
the periodic evaluations' envs (seed + 1,000,003)."""


# ---------------------------------------------------------------------------------------------
# The config back from JSON.


def config_from_dict(cls: type, data: Any, where: str = "") -> Any:
    """A (nested) config dataclass from its `dataclasses.asdict` form as read back from JSON.

    Lists become tuples where the field is a tuple. Every field must be there and nothing else,
    so a config of another version is refused rather than half-filled with defaults. Raises
    ValueError naming the first missing, unknown or malformed key by its dotted path.
    """
    if not isinstance(data, dict):
        raise ValueError(f"'{where.rstrip('.') or cls.__name__}' should be an object, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key not in names:
            raise ValueError(f"unknown key '{where}{key}'")
    kwargs = {}
    for name in names:
        path = f"{where}{name}"
        if name not in data:
            raise ValueError(f"missing key '{path}'")
        kind, value = hints[name], data[name]
        if dataclasses.is_dataclass(kind):
            kwargs[name] = config_from_dict(kind, value, path + ".")
        else:
            kwargs[name] = _field_value(kind, value, path)
    return cls(**kwargs)


def _field_value(kind: Any, value: Any, path: str) -> Any:
    """`value` checked against the field type `kind` (a scalar, a Literal or a tuple of them)."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ValueError(f"'{path}' should be a list, got {value!r}")
        items = args[:1] * len(value) if args[-1:] == (Ellipsis,) else args
        if len(items) != len(value):
            raise ValueError(f"'{path}' should have {len(items)} items, got {value!r}")
        return tuple(_field_value(k, v, path) for k, v in zip(items, value, strict=True))
    if origin is typing.Literal:
        if value not in args:
            raise ValueError(f"'{path}' is {value!r}, not one of {', '.join(map(repr, args))}")
        return value
    allowed = {float: (int, float), int: (int,), bool: (bool,), str: (str,)}.get(kind)
    if allowed is not None and (not isinstance(value, allowed)
                                or (kind is not bool and isinstance(value, bool))):
        raise ValueError(f"'{path}' should be {kind.__name__}, got {value!r}")
    return float(value) if kind is float else value


def load_config(logdir: str) -> TrainConfig:
    """The TrainConfig of `<logdir>/config.json`; UsageError when missing or unreadable."""
    path = os.path.join(logdir, CONFIG_FILE)
    try:
        with open(path) as f:
            data = json.load(f)
    except OSError as e:
        raise UsageError(f"cannot read {path}: {e.strerror}") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{path} is not JSON: {e}") from None
    if isinstance(data, dict) and "env_workers" not in data:
        data["env_workers"] = _preset_env_workers(data)  # written before the field existed
    try:
        return config_from_dict(TrainConfig, data)
    except ValueError as e:
        raise UsageError(f"{path} is not a config of this version: {e}") from None


def _preset_env_workers(data: dict) -> int:
    """The env_workers of the preset named in a config dict (TrainConfig's default if none):
    the worker count does not change results, so a config.json without it is still this run's."""
    name, env = data.get("preset"), data.get("env")
    preset = configs.PRESETS.get(name) if isinstance(name, str) else None
    return preset(env).env_workers if preset and isinstance(env, str) else TrainConfig.env_workers


# ---------------------------------------------------------------------------------------------
# Evaluation.


def evaluate_logdir(logdir: str, episodes: int | None = None, envs: int | None = None,
                    seed: int | None = None, video: bool = True,
                    workers: int | None = None) -> dict[str, Any]:
    """Greedy episodes of the latest checkpoint of `logdir`; writes and returns the result.

    episodes, envs, seed, workers: default to the run's final_eval_episodes, eval_envs (at most
    `episodes`), seed and env_workers (processes that step the envs; 0: this one; the returns do
    not depend on it). Raises UsageError for a logdir, config or checkpoint that cannot be used.
    """
    if not os.path.isdir(logdir):
        raise UsageError(f"no run directory {logdir}")
    cfg = load_config(logdir)
    episodes = cfg.final_eval_episodes if episodes is None else episodes
    envs = min(cfg.eval_envs, episodes) if envs is None else envs
    seed = cfg.seed if seed is None else seed
    workers = cfg.env_workers if workers is None else workers
    if episodes < 1 or envs < 1:
        raise UsageError(f"--episodes and --envs must be at least 1, got {episodes} and {envs}")
    if workers < 0:
        raise UsageError(f"--workers must be at least 0, got {workers}")
    ckpt_dir = os.path.join(logdir, "checkpoints")
    step = None
    if os.path.isdir(ckpt_dir):
        ckpt = Checkpointer(ckpt_dir, read_only=True)
        step = ckpt.latest_step()
    if step is None:
        raise UsageError(f"no checkpoint in {ckpt_dir}")
    use_compile_cache(cfg.compile_cache)
    try:
        env = make_env(cfg.env, envs, seed + SEED_OFFSET, workers)
    except ValueError as e:
        raise UsageError(str(e)) from None
    try:
        agent = make_agent(cfg.agent, env.action_spec)
        key = jax.random.PRNGKey(seed)
        try:
            state, _ = ckpt.restore(jax.eval_shape(agent.init, key), step)
        except CheckpointMismatch as e:
            raise UsageError(f"the checkpoint does not match {logdir}/{CONFIG_FILE}: {e}") from None
        returns, frames = evaluate(agent, state, env, episodes, jax.random.fold_in(key, step),
                                   record=video)
    finally:
        env.close()
    result = {"env": cfg.env, "agent_steps": step, "seed": seed,
              **score_entry(cfg.env, returns), "returns": returns}
    if video and frames is not None:
        with Logger(logdir, tensorboard=False) as logger:
            result["video"] = os.path.relpath(logger.video("evaluate", frames, step), logdir)
    with open(os.path.join(logdir, RESULT_FILE), "w") as f:
        json.dump(result, f, indent=2)
    return result


# ---------------------------------------------------------------------------------------------
# Command line.


class _Parser(argparse.ArgumentParser):
    """argparse whose errors become one UsageError line instead of usage text and exit."""

    def error(self, message: str) -> typing.NoReturn:
        raise UsageError(f"{message} (see --help)")


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = _Parser(prog="python -m twister_jax.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--logdir", required=True,
                        help="run directory written by twister_jax.train (holds config.json and "
                             "checkpoints/); the latest checkpoint is evaluated")
    parser.add_argument("--episodes", type=int, default=None,
                        help="greedy episodes to run (default: the run's final_eval_episodes, "
                             "Atari 100, DMC 10)")
    parser.add_argument("--envs", type=int, default=None,
                        help="environments run in parallel (default: the run's eval_envs, at "
                             "most --episodes)")
    parser.add_argument("--workers", type=int, default=None,
                        help="worker processes that step the envs, at most one per env; 0 steps "
                             "them in this process; the returns are the same either way "
                             "(default: the run's env_workers: atari100k and dmc 8, debug 0)")
    parser.add_argument("--seed", type=int, default=None,
                        help=f"seed of the policy and of the envs (seeded with seed + "
                             f"{SEED_OFFSET}) (default: the run's seed)")
    parser.add_argument("--video", action=argparse.BooleanOptionalAction, default=True,
                        help="write a GIF of the first episode to videos/evaluate_<step>.gif "
                             "(default: on)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = parse_args(argv)
        result = evaluate_logdir(args.logdir, args.episodes, args.envs, args.seed, args.video,
                                 args.workers)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    line = (f"{result['env']} at agent step {result['agent_steps']}: return "
            f"{result['return_mean']:.2f} +- {result['return_std']:.2f} over "
            f"{result['episodes']} episodes")
    if "human_normalized" in result:
        line += f", human-normalised score {result['human_normalized']:.3f}"
    print(line)
    print(f"wrote {os.path.join(args.logdir, RESULT_FILE)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
