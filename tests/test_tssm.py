"""The TSSM: the attention is Transformer-XL's formula, the cached step equals the parallel
masked pass, positions are relative only, and each imagination start gets the cache of its own
last tokens."""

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
from twister_jax.networks.tssm import RelativeAttention, sinusoid_encoding, window_mask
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


def attention_reference(p, x, memory, mask, dist, heads, context):
    """Transformer-XL attention in float64 NumPy, with the parameters of `RelativeAttention`."""
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), p)
    n, tq, width = x.shape
    dh = width // heads
    qkv = np.asarray(x, np.float64) @ p["qkv"]["kernel"] + p["qkv"]["bias"]
    q, k, v = np.split(qkv.reshape(n, tq, 3 * heads, dh), 3, axis=2)
    new_kv = (k, v)
    if memory is not None:
        k = np.concatenate([np.asarray(memory[0], np.float64), k], axis=1)
        v = np.concatenate([np.asarray(memory[1], np.float64), v], axis=1)
    r = sinusoid_encoding(np.arange(context + 1), width) @ p["pos"]["kernel"]
    r = r.reshape(context + 1, heads, dh)[np.asarray(dist)]  # R_{t-j}: (Tq, Tk, heads, dh)
    scores = (np.einsum("nqhd,nkhd->nhqk", q + p["u"], k)
              + np.einsum("nqhd,qkhd->nhqk", q + p["v"], r)) / np.sqrt(dh)
    scores = np.where(np.asarray(mask)[:, None], scores, -np.inf)
    w = np.exp(scores - scores.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    out = np.einsum("nhqk,nkhd->nqhd", w, v).reshape(n, tq, width)
    return out @ p["out"]["kernel"] + p["out"]["bias"], new_kv


def test_attention_equals_numpy_formula():
    """score(t, j) = [(q_t + u) . k_j + (q_t + v) . R_{t-j}] / sqrt(d_head), in the parallel pass
    and in a cached step, with non-zero biases and u, v."""
    width, heads, context, n, T, M = 16, 2, 3, 2, 6, 3
    module = RelativeAttention(width, heads, context)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, T, width)), jnp.float32)
    first = np.zeros((n, T), bool)
    first[1, 4] = True
    mask, dist = window_mask(jnp.asarray(first), context)
    params = module.init(jax.random.PRNGKey(0), x, None, mask, dist, True)["params"]
    params = jax.tree_util.tree_map(
        lambda a: jnp.asarray(rng.normal(scale=0.3, size=a.shape), jnp.float32), params)
    apply = jax.jit(lambda *a: module.apply({"params": params}, *a, True))

    out, kv = apply(x, None, mask, dist)
    ref, ref_kv = attention_reference(params, x, None, mask, dist, heads, context)
    np.testing.assert_allclose(out, ref, atol=1e-4, rtol=1e-4)
    for got, want in zip(kv, ref_kv, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-4, rtol=1e-4)

    # One query after M cached keys/values, one of them masked, at distances in ring order.
    memory = tuple(jnp.asarray(rng.normal(size=(n, M, heads, width // heads)), jnp.float32)
                   for _ in range(2))
    x1 = x[:, :1]
    mask1 = jnp.asarray(np.array([[True, True, True, True], [False, True, True, True]])[:, None])
    dist1 = jnp.asarray([[2, 1, 3, 0]], jnp.int32)
    out1, _ = apply(x1, memory, mask1, dist1)
    ref1, _ = attention_reference(params, x1, memory, mask1, dist1, heads, context)
    np.testing.assert_allclose(out1, ref1, atol=1e-4, rtol=1e-4)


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
