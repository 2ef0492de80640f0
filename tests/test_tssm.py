"""The TSSM: the cached step equals the parallel masked pass, positions are relative only, and
each imagination start gets the cache of its own last tokens."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twister_jax.agent import make_agent
from twister_jax.config import debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.imagine import start_caches
from twister_jax.networks import WorldModel
from twister_jax.world_model import Posterior, shift_right

A = 5


@pytest.fixture(scope="module")
def model():
    config = debug_agent()
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, num_blocks=3))
    agent = make_agent(config, ActionSpec(True, A))
    return agent, agent.init(jax.random.PRNGKey(0)).wm_params


def tokens(seed: int, B: int, T: int, latent_dim: int, classes: int):
    rng = np.random.default_rng(seed)
    z = np.eye(classes, dtype=np.float32)[rng.integers(0, classes, (B, T, latent_dim // classes))]
    a = np.eye(A, dtype=np.float32)[rng.integers(0, A, (B, T))]
    return jnp.asarray(z.reshape(B, T, latent_dim)), jnp.asarray(a)


def observe(agent, params, z, a, first):
    wm = agent.networks.world_model
    return wm.apply({"params": params}, shift_right(z), shift_right(a), first,
                    method=WorldModel.observe)


def test_cached_steps_equal_parallel_pass(model):
    agent, params = model
    c = agent.config.model
    B, T = 3, 24
    z, a = tokens(1, B, T, c.latent_dim, c.num_classes)
    first = np.zeros((B, T), bool)
    first[0, 0] = first[1, 7] = first[2, 13] = first[2, 15] = True
    h_par, _, _ = observe(agent, params, z, a, jnp.asarray(first))

    wm = agent.networks.world_model
    step = jax.jit(lambda *x: wm.apply({"params": params}, *x, method=WorldModel.step))
    pstate = agent.initial_policy_state(B)
    cache, z_prev, a_prev = pstate.cache, jnp.zeros_like(z[:, 0]), jnp.zeros_like(a[:, 0])
    hs = []
    for t in range(T):
        is_first = jnp.asarray(first[:, t] | (t == 0))
        h, cache = step(z_prev, a_prev, is_first, cache)
        hs.append(h)
        z_prev, a_prev = z[:, t], a[:, t]
    h_step = jnp.stack(hs, axis=1)
    assert h_step.shape == (B, T, c.width)
    np.testing.assert_allclose(h_step, h_par, atol=1e-5, rtol=0)


def test_outputs_do_not_depend_on_absolute_time(model):
    agent, params = model
    c = agent.config.model
    reach = c.num_blocks * c.context  # tokens further back than this cannot influence h_t
    T, shift = reach + 12, 9
    z, a = tokens(2, 1, T + shift, c.latent_dim, c.num_classes)
    first = jnp.zeros((1, T + shift), bool)
    h_long, _, _ = observe(agent, params, z, a, first)  # the window starts `shift` steps earlier
    h_short, _, _ = observe(agent, params, z[:, shift:], a[:, shift:], first[:, shift:])
    np.testing.assert_allclose(h_short[:, reach + 1:], h_long[:, shift + reach + 1:], atol=1e-5)
    # Positions within reach of the window start do see the difference (the test can fail).
    assert not np.allclose(h_short[:, 1], h_long[:, shift + 1], atol=1e-3)


def test_imagination_starts_continue_the_window(model):
    """One cached step from start t with the real (z_t, a_t) reproduces h_{t+1} of the window,
    also right after episode starts (where the cache must be masked at the same position)."""
    agent, params = model
    c = agent.config.model
    B, T = 2, 20
    z, a = tokens(3, B, T, c.latent_dim, c.num_classes)
    first = np.zeros((B, T), bool)
    first[:, 0] = True
    first[0, 5] = first[1, 11] = first[1, 12] = True
    first = jnp.asarray(first)
    h, keys, values = observe(agent, params, z, a, first)
    posterior = Posterior(z, h, keys, values, first, jnp.ones((B, T)))
    cache = start_caches(posterior, c.context)
    assert cache.k.shape == (c.num_blocks, B * T, c.context, c.num_heads, c.width // c.num_heads)
    wm = agent.networks.world_model
    h_next, _ = wm.apply({"params": params}, z.reshape(B * T, -1), a.reshape(B * T, -1),
                         jnp.zeros((B * T,), bool), cache, method=WorldModel.step)
    h_next = h_next.reshape(B, T, -1)
    continues = ~np.asarray(first[:, 1:])  # where t + 1 is not an episode start
    np.testing.assert_allclose(np.asarray(h_next[:, :-1])[continues],
                               np.asarray(h[:, 1:])[continues], atol=1e-5)
    # Start t caches tokens t - context + 1 .. t: at t = 0 only token 0 itself is valid, and one
    # step after the episode start at t = 5 only tokens 5 and 6.
    slots = np.arange(c.context)
    np.testing.assert_array_equal(np.asarray(cache.valid[0]), slots == c.context - 1)
    np.testing.assert_array_equal(np.asarray(cache.valid[6]), slots >= c.context - 2)
    np.testing.assert_array_equal(np.asarray(cache.valid[T + 12]), slots >= c.context - 1)
