"""Gradient routing: which losses move which parameters."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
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
# One worker runs them all, so that the world-model tests share their compiled gradients.
pytestmark = pytest.mark.xdist_group("gradients")


def setup(discrete=True):
    agent = make_agent(debug_agent(), ActionSpec(discrete, A))
    state = agent.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = random_batch(rng, 2, agent.config.seq_len, A)
    if not discrete:
        batch = batch._replace(action=rng.uniform(-1, 1, batch.action.shape).astype(np.float32))
    return agent, state, batch


@functools.cache
def discrete_setup():
    """The agent, state and batch of the world-model routing tests, built once per process."""
    return setup(discrete=True)


# The loss scales are traced inputs of one compiled gradient, not static config, so that the
# routing tests below share one compilation (the loss is linear in each scale, and a scale of 0
# multiplies its term's finite gradient to exactly 0). Only `cpc_scale > 0` changes the traced
# program (it turns AC-CPC and its augmented views on), so it stays static.
TRACED = ("reward_scale", "continue_scale", "reconstruction_scale", "dyn_scale", "rep_scale",
          "free_nats")


@functools.cache
def wm_grad_fn(cpc: bool):
    agent = discrete_setup()[0]

    def fn(params, batch, scales):
        loss = dataclasses.replace(agent.config.loss, cpc_scale=1.0 if cpc else 0.0, **scales)
        config = dataclasses.replace(agent.config, loss=loss)
        return world_model_loss(params, batch, jax.random.PRNGKey(1), agent.networks, config,
                                agent.discrete)[0]

    def module_norms(*args):  # the gradient's norm per top-level module, per CPC head, in all
        g = jax.grad(fn)(*args)
        norms = {"all": optax.tree.norm(g), **{k: optax.tree.norm(v) for k, v in g.items()}}
        for kind in ("cpc_predictors", "cpc_representations"):
            for k in range(agent.config.model.cpc_steps):  # head k's parameters end in _k
                head = [v for name, v in g[kind].items() if name.rsplit("_", 1)[1] == str(k)]
                norms[f"{kind}_{k}"] = optax.tree.norm(head)
        return norms

    return jax.jit(module_norms)  # one compilation beats op-by-op dispatch


def wm_grad_norms(loss_overrides, batch=None) -> dict[str, float]:
    """The norms of the world-model gradient (per top-level module, and "all") of the debug
    agent's loss with `loss_overrides` (the loss
    config's fields) replacing the defaults."""
    agent, state, default_batch = discrete_setup()
    overrides = dict(loss_overrides)
    cpc = overrides.pop("cpc_scale", agent.config.loss.cpc_scale)
    assert cpc in (0, agent.config.loss.cpc_scale) and set(overrides) <= set(TRACED), overrides
    scales = {name: np.float32(overrides.get(name, getattr(agent.config.loss, name)))
              for name in TRACED}
    out = wm_grad_fn(cpc > 0)(state.wm_params, default_batch if batch is None else batch, scales)
    return {k: float(v) for k, v in out.items()}


@pytest.mark.slow(seconds=40)
@pytest.mark.parametrize("discrete", [True, False])
def test_actor_loss_moves_only_the_actor(discrete):
    agent, state, batch = discrete_setup() if discrete else setup(discrete=False)
    # A critic whose zero-initialised output layer is made random, so that values and
    # advantages are not all zero.
    leaves, treedef = jax.tree_util.tree_flatten(state.critic_params)
    noise = jax.random.split(jax.random.PRNGKey(5), len(leaves))
    critic = jax.tree_util.tree_unflatten(treedef, [
        0.1 * jax.random.normal(k, x.shape) if not np.any(x) else x
        for k, x in zip(noise, leaves, strict=True)])
    _, (_, posterior) = jax.jit(
        lambda p, b: world_model_loss(p, b, jax.random.PRNGKey(1), agent.networks,
                                      agent.config, agent.discrete))(state.wm_params, batch)

    def losses(wm_params, actor_params, critic_params):
        traj = imagine(wm_params, actor_params, posterior, jax.random.PRNGKey(2), agent.networks,
                       agent.config.ac.horizon, discrete)
        _, (metrics, _) = actor_critic_loss(actor_params, critic_params, critic,
                                            state.return_scale, traj, agent.networks,
                                            agent.config.ac, discrete)
        return jnp.stack([metrics["ac/actor_loss"], metrics["ac/critic_loss"]])

    def norms(*params):  # (actor, critic loss) x (wm, actor, critic params)
        jac = jax.jacrev(losses, argnums=(0, 1, 2))(*params)  # one compilation for both
        return [[optax.tree.norm(jax.tree_util.tree_map(lambda x, i=i: x[i], g)) for g in jac]
                for i in range(2)]

    actor_loss, critic_loss = np.asarray(jax.jit(norms)(state.wm_params, state.actor_params,
                                                        critic))
    g_wm, g_actor, g_critic = actor_loss
    assert g_actor > 0
    assert g_wm == 0 and g_critic == 0
    g_wm, g_actor, g_critic = critic_loss
    assert g_critic > 0
    assert g_wm == 0 and g_actor == 0


def test_representation_kl_does_not_train_the_prior():
    only_rep = dict(reward_scale=0, continue_scale=0, reconstruction_scale=0, dyn_scale=0,
                    cpc_scale=0, free_nats=0.0)
    g = wm_grad_norms(only_rep)
    assert g["encoder"] > 0
    assert g["dynamics"] == 0 and g["tssm"] == 0


def test_dynamics_kl_trains_the_prior_not_the_posterior_targets():
    only_dyn = dict(reward_scale=0, continue_scale=0, reconstruction_scale=0, rep_scale=0,
                    cpc_scale=0, free_nats=0.0)
    g = wm_grad_norms(only_dyn)
    assert g["dynamics"] > 0 and g["tssm"] > 0
    # The encoder is reached only through the tokens z_{t-1}, not through the KL target q(z_t):
    # with a single step per window there is no previous token, hence no gradient at all.
    batch1 = jax.tree_util.tree_map(lambda x: x[:, :1], discrete_setup()[2])
    assert wm_grad_norms(only_dyn, batch1)["encoder"] == 0


def test_free_nats_stop_gradients_below_the_threshold():
    assert wm_grad_norms(dict(reward_scale=0, continue_scale=0, reconstruction_scale=0,
                              cpc_scale=0, free_nats=1e6))["all"] == 0


def test_cpc_targets_are_not_stop_gradient():
    g = wm_grad_norms(dict(reward_scale=0, continue_scale=0, reconstruction_scale=0, dyn_scale=0,
                      rep_scale=0))
    for k in range(debug_agent().model.cpc_steps):
        assert g[f"cpc_representations_{k}"] > 0
        assert g[f"cpc_predictors_{k}"] > 0
    assert g["encoder"] > 0 and g["decoder"] == 0
