"""Shapes of every network output, and the parameter counts of the paper configuration."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_batch

from twister_jax.agent import make_agent
from twister_jax.config import AgentConfig, debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.info import component_counts, count
from twister_jax.networks import WorldModel
from twister_jax.world_model import flat


@pytest.mark.parametrize("discrete", [True, False])
def test_output_shapes(discrete):
    config = debug_agent()
    c = config.model
    A, B, T = 4, 2, 7
    agent = make_agent(config, ActionSpec(discrete, A))
    state = agent.init(jax.random.PRNGKey(0))
    wm = agent.networks.world_model
    apply = lambda m, *a, **kw: wm.apply({"params": state.wm_params}, *a, method=m, **kw)
    obs = jnp.zeros((B, T, 64, 64, 3), jnp.uint8)
    post = apply(WorldModel.encode, obs)
    chex.assert_shape(post, (B, T, c.num_latents, c.num_classes))
    # Unimix: every class keeps at least 1% / C of the mass.
    assert float(jnp.exp(post).min()) >= 0.01 / c.num_classes - 1e-7
    z = flat(jax.nn.one_hot(jnp.argmax(post, -1), c.num_classes))
    chex.assert_shape(apply(WorldModel.decode, z), (B, T, 64, 64, 3))
    a = jnp.zeros((B, T, A))
    h, keys, values = apply(WorldModel.observe, z, a, jnp.zeros((B, T), bool))
    chex.assert_shape(h, (B, T, c.width))
    chex.assert_shape([keys, values], (c.num_blocks, B, T, c.num_heads, c.width // c.num_heads))
    chex.assert_shape(apply(WorldModel.prior, h), (B, T, c.num_latents, c.num_classes))
    feat = jnp.concatenate([z, h], -1)
    chex.assert_shape(feat, (B, T, c.feat_dim))
    reward = apply(WorldModel.reward, feat)
    chex.assert_shape(reward, (B, T, c.num_bins))
    np.testing.assert_array_equal(reward, 0.0)  # zero-initialised output layer
    chex.assert_shape(apply(WorldModel.cont, feat), (B, T))
    preds, targets = apply(WorldModel.cpc, feat, a, z)
    assert len(preds) == len(targets) == c.cpc_steps
    for k, (p, q) in enumerate(zip(preds, targets, strict=True)):
        chex.assert_shape([p, q], (B, T - k, c.cpc_units))
    out = agent.networks.actor.apply({"params": state.actor_params}, feat)
    chex.assert_shape(out, (B, T, A if discrete else 2 * A))
    value = agent.networks.critic.apply({"params": state.critic_params}, feat)
    chex.assert_shape(value, (B, T, c.num_bins))
    np.testing.assert_array_equal(value, 0.0)
    pstate = agent.initial_policy_state(3)
    action, pstate = agent.policy_step(state.wm_params, state.actor_params, pstate,
                                       obs[0, :3], jnp.ones(3, bool), jax.random.PRNGKey(1))
    chex.assert_shape(action, (3, A))
    chex.assert_shape(pstate.cache.k, (c.num_blocks, 3, c.context, c.num_heads,
                                       c.width // c.num_heads))
    if discrete:
        np.testing.assert_array_equal(action.sum(-1), 1.0)
    else:
        assert bool(jnp.isfinite(action).all())


def test_paper_parameter_counts():
    """The original built for Pong: world model 41,299,075 (about 19M in the CPC heads), actor
    1,053,702, critic 1,181,439."""
    agent = make_agent(AgentConfig(), ActionSpec(True, 6))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    wm = count(state.wm_params)
    assert abs(wm - 41_299_075) / 41_299_075 < 0.05, wm
    parts = component_counts(state.wm_params)
    cpc = parts["cpc_predictors"] + parts["cpc_representations"]
    assert 18e6 < cpc < 20e6, cpc
    assert count(state.actor_params) == 1_053_702
    assert count(state.critic_params) == 1_181_439


@pytest.mark.slow(seconds=70)
def test_paper_train_step_runs_on_cpu():
    """The paper's agent, whole, on a 2 x 16 batch: it compiles, runs and moves every network
    (world model, actor, critic and the slow critic)."""
    config = dataclasses.replace(AgentConfig(), batch_size=2, seq_len=16)
    agent = make_agent(config, ActionSpec(True, 6))
    state = agent.init(jax.random.PRNGKey(0))
    names = ("wm_params", "actor_params", "critic_params", "slow_critic_params")
    before = [jax.tree_util.tree_map(np.asarray, getattr(state, name)) for name in names]
    batch = random_batch(np.random.default_rng(0), 2, 16, 6)
    state, metrics = agent.train_step(state, batch, jax.random.PRNGKey(1))
    assert int(state.step) == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())
    for name, old in zip(names, before, strict=True):
        moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(np.asarray(b) - a).max()),
                                       old, getattr(state, name))
        assert max(jax.tree_util.tree_leaves(moved)) > 0, name
