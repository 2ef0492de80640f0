"""Print the parameter count of every component: `python -m twister_jax.info [--preset debug]`.

The reference figures are those of the original implementation built for Pong (6 actions).
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from twister_jax.agent import make_agent
from twister_jax.config import AgentConfig, debug_agent
from twister_jax.envs.base import ActionSpec

ORIGINAL = {"world_model": 41_299_075, "actor": 1_053_702, "critic": 1_181_439}


def count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


def component_counts(wm_params) -> dict[str, int]:
    """World-model parameters grouped by component (top-level submodule)."""
    return {name: count(sub) for name, sub in wm_params.items()}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", choices=["paper", "debug"], default="paper",
                        help="model size (default: the paper's)")
    parser.add_argument("--actions", type=int, default=6,
                        help="number of discrete actions (default: 6, as Pong)")
    args = parser.parse_args(argv)
    config = AgentConfig() if args.preset == "paper" else debug_agent()
    agent = make_agent(config, ActionSpec(True, args.actions))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    reference = ORIGINAL if args.preset == "paper" and args.actions == 6 else {}

    def row(name: str, n: int) -> None:
        ref = reference.get(name.strip())
        extra = f"{ref:>14,}{100 * (n - ref) / ref:>+9.3f}%" if ref else ""
        print(f"{name:<24}{n:>14,}{extra}")

    print(f"{'component':<24}{'parameters':>14}" + (f"{'original':>14}{'diff':>10}"
                                                      if reference else ""))
    row("world_model", count(state.wm_params))
    for name, n in sorted(component_counts(state.wm_params).items()):
        row(f"  {name}", n)
    row("actor", count(state.actor_params))
    row("critic", count(state.critic_params))

if __name__ == "__main__":
    main()
