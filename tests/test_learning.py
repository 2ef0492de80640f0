"""Learning, not just running: the world model fits data and AC-CPC uses the actions."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from conftest import OPTIMISED
from synthetic import NUM_ACTIONS, moving_dot_batch, moving_dot_latents, world_model_trainer

from twister_jax import losses
from twister_jax.agent import adam, make_agent
from twister_jax.config import debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.networks import WorldModel
from twister_jax.world_model import shift_right


@pytest.mark.xdist_group("wm-steps")  # with test_precision.py: one float32 step between them
@pytest.mark.slow(seconds=60)
def test_world_model_loss_halves_on_a_fixed_batch():
    """60 debug-size updates on one batch of 4 x 8 moving-dot frames (the debug preset's): the
    loss falls to about a fifth by then."""
    config, agent, step = world_model_trainer()
    state = agent.init(jax.random.PRNGKey(0))
    batch = moving_dot_batch(np.random.default_rng(0), config.batch_size, config.seq_len)

    history = []
    for i in range(60):
        state, metrics = step(state, batch, jax.random.PRNGKey(i))
        history.append(float(metrics["wm/loss"]))
    first, last = np.mean(history[:5]), np.mean(history[-5:])
    assert np.isfinite(history).all()
    assert last < 0.5 * first, (first, last)


def cpc_accuracy_after_training(cpc_actions: bool, steps: int = 1200) -> np.ndarray:
    """Train the TSSM and the AC-CPC heads on latent moving-dot sequences (the encoder is left
    out, so the targets are exact); returns the mean accuracy per k over the last 100 updates."""
    config = debug_agent()
    config = dataclasses.replace(config, loss=dataclasses.replace(config.loss,
                                                                  cpc_actions=cpc_actions))
    c = config.model
    agent = make_agent(config, ActionSpec(True, NUM_ACTIONS))
    wm = agent.networks.world_model
    params = agent.init(jax.random.PRNGKey(0)).wm_params
    opt = adam(3e-3, 1e-8, 1000.0)
    opt_state = opt.init(params)
    weights = losses.cpc_weights(c.cpc_steps, config.loss.cpc_decay)

    def loss_fn(params, z, a):
        apply = lambda m, *x: wm.apply({"params": params}, *x, method=m)
        first = jnp.zeros(z.shape[:2], bool)
        h, _, _ = apply(WorldModel.observe, shift_right(z), shift_right(a), first)
        preds, targets = apply(WorldModel.cpc, jnp.concatenate([z, h], -1), a, z)
        return losses.ac_cpc_loss(preds, targets, weights)

    @functools.partial(jax.jit, compiler_options=OPTIMISED)  # 2 x 1,200 steps: -O0 doubles them
    def step(params, opt_state, z, a):
        (_, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, z, a)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics["cpc_accuracy"]

    rng = np.random.default_rng(0)
    accuracy = []
    for _ in range(steps):
        z, a = moving_dot_latents(rng, config.batch_size, config.seq_len, c.num_latents,
                                  c.num_classes)
        params, opt_state, acc = step(params, opt_state, z, a)
        accuracy.append(np.asarray(acc))
    result = np.mean(accuracy[-100:], axis=0)
    print(f"cpc_actions={cpc_actions}: accuracy per k {np.round(result, 3)}")
    return result


@pytest.mark.slow(seconds=100)
def test_ac_cpc_uses_the_future_actions():
    """After 5 random moves the dot can be anywhere in reach; given the actions it is known."""
    with_actions = cpc_accuracy_after_training(True)
    without = cpc_accuracy_after_training(False)
    k = 5
    assert with_actions[k] > 0.25, with_actions
    assert with_actions[k] > 2 * without[k] + 0.1, (with_actions, without)
