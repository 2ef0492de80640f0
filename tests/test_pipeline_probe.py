"""experiments/pipeline_probe.py: its pipelined program gives the sequential updates' results."""

from __future__ import annotations

import pathlib
import sys

import jax
import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import bench  # noqa: E402
import pipeline_probe  # noqa: E402

from twister_jax.agent import make_agent  # noqa: E402
from twister_jax.envs.base import ActionSpec  # noqa: E402


def test_pipelined_updates_equal_the_sequential_ones():
    cfg = bench.agent_config("debug", "float32")
    agent = make_agent(cfg, ActionSpec(True, 4))
    rng = np.random.default_rng(0)
    batches = [jax.device_put(bench.synthetic_batch(rng, cfg.batch_size, cfg.seq_len, 4))
               for _ in range(3)]
    keys = [jax.random.PRNGKey(i + 1) for i in range(3)]

    # The reference: each update's two halves one after the other, as `Agent.update` runs them.
    sequential = agent.init(jax.random.PRNGKey(0))
    for batch, key in zip(batches, keys, strict=True):
        key_wm, key_imag = jax.random.split(key)
        sequential, _, posterior = agent.world_model_update(sequential, batch, key_wm)
        sequential, _ = agent.behaviour_update(sequential, posterior, key_imag)

    # World-model step 1 alone; then steps 2 and 3 beside actor-critic steps 1 and 2 (on the
    # second stream, which a CPU ignores); then actor-critic step 3 alone.
    key_wm, key_imag = jax.random.split(keys[0])
    state, _, posterior = agent.world_model_update(agent.init(jax.random.PRNGKey(0)),
                                                   batches[0], key_wm)
    for batch, key in zip(batches[1:], keys[1:], strict=True):
        step = pipeline_probe.make_pipelined(agent, batch, stream=True)
        state, posterior, key_imag = step(state, posterior, key_imag, key)
    pipelined, _ = agent.behaviour_update(state, posterior, key_imag)

    assert int(pipelined.step) == int(sequential.step) == 3
    worst = {}
    for (path, a), b in zip(jax.tree_util.tree_flatten_with_path(sequential)[0],
                            jax.tree_util.tree_leaves(pipelined), strict=True):
        name = jax.tree_util.keystr(path)
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        if "qkv" in name and "bias" in name and "params" in name:
            # The key part of a qkv bias has no gradient in exact arithmetic (a softmax ignores
            # a shift of all its scores), so Adam's normalised steps turn rounding into steps
            # of the learning rate's size: compare the query and value parts only.
            a, b = (np.delete(x, np.s_[x.shape[-1] // 3: 2 * x.shape[-1] // 3], -1)
                    for x in (a, b))
        worst[name] = np.max(np.abs(a - b)) / max(np.max(np.abs(a)), 1e-12)
    # Float rounding of other fusions gives at most about 1e-4 of a leaf's largest entry.
    assert max(worst.values()) < 1e-3, sorted(worst.items(), key=lambda kv: -kv[1])[:3]
