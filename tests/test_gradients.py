"""Gradient routing: which losses move which parameters."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import optax
import pytest
from conftest import random_batch

from twister_jax.actor_critic import actor_critic_loss
from twister_jax.agent import make_agent
from twister_jax.config import debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.imagine import imagine
from twister_jax.world_model import world_model_loss

A = 4


def norm(tree) -> float:
    return float(optax.global_norm(tree))


def setup(loss_overrides=None, discrete=True):
    config = debug_agent()
    if loss_overrides:
        config = dataclasses.replace(config, loss=dataclasses.replace(config.loss,
                                                                      **loss_overrides))
    agent = make_agent(config, ActionSpec(discrete, A))
    state = agent.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = random_batch(rng, 2, config.seq_len, A)
    if not discrete:
        batch = batch._replace(action=rng.uniform(-1, 1, batch.action.shape).astype(np.float32))
    return agent, state, batch


def wm_grads(agent, state, batch):
    fn = lambda p: world_model_loss(p, batch, jax.random.PRNGKey(1), agent.networks,
                                    agent.config, agent.discrete)[0]
    return jax.jit(jax.grad(fn))(state.wm_params)  # one compilation beats op-by-op dispatch


@pytest.mark.parametrize("discrete", [True, False])
def test_actor_loss_moves_only_the_actor(discrete):
    agent, state, batch = setup(discrete=discrete)
    # A critic whose zero-initialised output layer is made random, so that values and
    # advantages are not all zero.
    leaves, treedef = jax.tree_util.tree_flatten(state.critic_params)
    noise = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    critic = jax.tree_util.tree_unflatten(treedef, [
        0.1 * jax.random.normal(k, x.shape) if not np.any(x) else x
        for k, x in zip(noise, leaves, strict=True)])
    _, (_, posterior) = world_model_loss(state.wm_params, batch, jax.random.PRNGKey(1),
                                         agent.networks, agent.config, agent.discrete)

    def losses(wm_params, actor_params, critic_params):
        traj = imagine(wm_params, actor_params, posterior, jax.random.PRNGKey(2), agent.networks,
                       agent.config.ac.horizon, discrete)
        _, (metrics, _) = actor_critic_loss(actor_params, critic_params, critic,
                                            state.return_scale, traj, agent.networks,
                                            agent.config.ac, discrete)
        return metrics["ac/actor_loss"], metrics["ac/critic_loss"]

    params = (state.wm_params, state.actor_params, critic)
    g_wm, g_actor, g_critic = jax.jit(jax.grad(lambda *p: losses(*p)[0], argnums=(0, 1, 2)))(
        *params)
    assert norm(g_actor) > 0
    assert norm(g_wm) == 0 and norm(g_critic) == 0
    g_wm, g_actor, g_critic = jax.jit(jax.grad(lambda *p: losses(*p)[1], argnums=(0, 1, 2)))(
        *params)
    assert norm(g_critic) > 0
    assert norm(g_wm) == 0 and norm(g_actor) == 0


def test_representation_kl_does_not_train_the_prior():
    only_rep = dict(reward_scale=0, continue_scale=0, reconstruction_scale=0, dyn_scale=0,
                    cpc_scale=0, free_nats=0.0)
    agent, state, batch = setup(only_rep)
    g = wm_grads(agent, state, batch)
    assert norm(g["encoder"]) > 0
    assert norm(g["dynamics"]) == 0 and norm(g["tssm"]) == 0


def test_dynamics_kl_trains_the_prior_not_the_posterior_targets():
    only_dyn = dict(reward_scale=0, continue_scale=0, reconstruction_scale=0, rep_scale=0,
                    cpc_scale=0, free_nats=0.0)
    agent, state, batch = setup(only_dyn)
    g = wm_grads(agent, state, batch)
    assert norm(g["dynamics"]) > 0 and norm(g["tssm"]) > 0
    # The encoder is reached only through the tokens z_{t-1}, not through the KL target q(z_t):
    # with a single step per window there is no previous token, hence no gradient at all.
    batch1 = jax.tree_util.tree_map(lambda x: x[:, :1], batch)
    assert norm(wm_grads(agent, state, batch1)["encoder"]) == 0


def test_free_nats_stop_gradients_below_the_threshold():
    agent, state, batch = setup(dict(reward_scale=0, continue_scale=0, reconstruction_scale=0,
                                     cpc_scale=0, free_nats=1e6))
    assert norm(wm_grads(agent, state, batch)) == 0


def test_cpc_targets_are_not_stop_gradient():
    agent, state, batch = setup(dict(reward_scale=0, continue_scale=0, reconstruction_scale=0,
                                     dyn_scale=0, rep_scale=0))
    g = wm_grads(agent, state, batch)
    for k in range(agent.config.model.cpc_steps):
        assert norm(g[f"cpc_representations_{k}"]) > 0
        assert norm(g[f"cpc_predictors_{k}"]) > 0
    assert norm(g["encoder"]) > 0 and norm(g["decoder"]) == 0
