"""Imagination: H-step latent rollouts of the world model from every posterior state.

Each of the B*T posterior states s_t = [z_t, h_t] of a replay window starts one trajectory, with
the cached keys/values of its own last `context` tokens (t - context + 1 .. t, masked before the
window start and across episode starts). Each step samples a_t from the actor, appends the
token (z_t, a_t) through the KV cache to get h_{t+1}, samples z_{t+1} from the prior and keeps
the last `context` tokens. Everything here is stop-gradient: the actor learns by REINFORCE.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from twister_jax import dists, losses
from twister_jax.networks import Networks, WorldModel, preprocess_action
from twister_jax.types import Batch, KVCache
from twister_jax.world_model import Posterior, flat


class Trajectory(NamedTuple):
    """Imagined trajectories, time-major: index 0 is the start state."""

    feat: jnp.ndarray  # (H+1, N, F) model states s_0..s_H
    action: jnp.ndarray  # (H, N, A) a_0..a_{H-1}
    reward: jnp.ndarray  # (H+1, N) decoded rewards; index 0 unused
    cont: jnp.ndarray  # (H+1, N) continue flags: real 1 - terminal at 0, the head's mode after


class ImagineCarry(NamedTuple):
    z: jnp.ndarray  # (N, L*C)
    h: jnp.ndarray  # (N, D)
    cache: KVCache
    feat: jnp.ndarray  # (H+1, N, F) the states s_0..s_H, written one step at a time


def start_caches(posterior: Posterior, context: int) -> KVCache:
    """The KV cache of each of the B*T start states: tokens t - context + 1 .. t.

    Slot m of start t holds token j = t - context + 1 + m; it is valid iff j >= 0 and token j is in
    the same episode as token t (slot 0 the oldest: `next` = 0). Returns keys/values
    [layers, B*T, context, heads, d_head].
    """
    layers, B, T = posterior.keys.shape[:3]
    j = jnp.arange(T)[:, None] - context + 1 + jnp.arange(context)[None, :]  # (T, context)
    episode = jnp.cumsum(posterior.is_first.astype(jnp.int32), axis=1)  # (B, T)
    jc = jnp.clip(j, 0, T - 1)
    valid = (j >= 0)[None] & (episode[:, jc] == episode[:, :, None])  # (B, T, context)

    def gather(x):  # (layers, B, T, heads, dh) -> (layers, B*T, context, heads, dh)
        g = x[:, :, jc]  # (layers, B, T, context, heads, dh)
        return g.reshape((layers, B * T) + g.shape[3:])

    return KVCache(gather(posterior.keys), gather(posterior.values), valid.reshape(B * T, -1),
                   jnp.zeros((), jnp.int32))


def imagine(wm_params, actor_params, posterior: Posterior, key: jax.Array, networks: Networks,
            horizon: int, discrete: bool, unroll: int = 1) -> Trajectory:
    """Roll out `horizon` steps from all B*T posterior states with `lax.scan`, under the name
    scope `imagination` (so that a profile tells its kernels from the world-model pass's, with
    the scan rolled or unrolled)."""
    with jax.named_scope("imagination"):
        wm = networks.world_model
        context = wm.config.context
        apply = lambda method, *a: wm.apply({"params": wm_params}, *a, method=method)
        policy = lambda feat: networks.actor.apply({"params": actor_params}, feat)
        n = posterior.z.shape[0] * posterior.z.shape[1]
        z0, h0 = posterior.z.reshape(n, -1), posterior.h.reshape(n, -1)
        feat0 = jnp.concatenate([z0, h0.astype(z0.dtype)], axis=-1)
        # The states go into one buffer carried by the scan, step i's at index i + 1 in place,
        # rather than out as the scan's outputs: unrolled, those are stacked by a concatenation
        # of all the steps' states at the end, which XLA compiles into slow kernels.
        feat = jnp.zeros((horizon + 1,) + feat0.shape, feat0.dtype).at[0].set(feat0)
        start = ImagineCarry(z0, h0, start_caches(posterior, context), feat)
        not_first = jnp.zeros((n,), bool)
        # The rollout's noise in two draws before the scan, so that each step runs no PRNG kernels.
        key_action, key_latent = jax.random.split(key)
        c = wm.config
        action_noise = dists.policy_noise(key_action, (horizon, n), wm.action_dim, discrete)
        latent_noise = jax.random.gumbel(key_latent, (horizon, n, c.num_latents, c.num_classes))

        def step(carry: ImagineCarry, inputs):
            i, noise_action, noise_latent = inputs
            out = policy(jax.lax.dynamic_index_in_dim(carry.feat, i, keepdims=False))
            action = dists.policy_from_noise(out, noise_action, discrete)
            h, cache = apply(WorldModel.step, carry.z, preprocess_action(action, discrete),
                             not_first, carry.cache)
            prior_logits = apply(WorldModel.prior, h)
            z = flat(dists.gumbel_max(prior_logits, noise_latent))
            feat = jax.lax.dynamic_update_index_in_dim(
                carry.feat, jnp.concatenate([z, h.astype(z.dtype)], -1), i + 1, axis=0)
            return ImagineCarry(z, h, cache, feat), action

        end, actions = jax.lax.scan(step, start, (jnp.arange(horizon), action_noise,
                                                  latent_noise), unroll=unroll)
        feat = end.feat  # (H+1, N, F)
        feats = feat[1:]
        reward = losses.twohot_mean(apply(WorldModel.reward, feats), networks.bins)  # (H, N)
        reward = jnp.concatenate([jnp.zeros_like(reward[:1]), reward], axis=0)
        cont = (apply(WorldModel.cont, feats) > 0).astype(jnp.float32)  # the mode: p > 0.5
        cont = jnp.concatenate([posterior.continues.reshape(1, n), cont], axis=0)
        traj = Trajectory(feat, actions, reward, cont)
        return jax.tree_util.tree_map(jax.lax.stop_gradient, traj)


def open_loop_predict(wm_params, networks: Networks, batch: Batch, cache: KVCache, context: int,
                      key: jax.Array, discrete: bool) -> jnp.ndarray:
    """Open-loop video prediction: posterior latents for the first `context` steps of each
    window, then latents sampled from the prior, driven by the recorded actions, all decoded.

    batch fields [B, T, ...]; cache an empty cache for B sequences. Returns uint8
    [B, T, 64, 64, 3].
    """
    wm = networks.world_model
    apply = lambda method, *a: wm.apply({"params": wm_params}, *a, method=method)
    key_post, key_prior = jax.random.split(key)
    T = batch.obs.shape[1]
    z_post = flat(dists.sample_onehot(key_post, apply(WorldModel.encode, batch.obs)))
    action = preprocess_action(jnp.asarray(batch.action, jnp.float32), discrete)
    first = jnp.asarray(batch.is_first).at[:, 0].set(True)

    def step(carry, inputs):
        cache, z_prev, a_prev = carry
        z_t, a_t, first_t, t, key = inputs
        h, cache = apply(WorldModel.step, z_prev, a_prev, first_t, cache)
        z_prior = flat(dists.sample_onehot(key, apply(WorldModel.prior, h)))
        z = jnp.where(t < context, z_t, z_prior)
        return (cache, z, a_t), z

    time_major = lambda x: jnp.swapaxes(x, 0, 1)
    inputs = (time_major(z_post), time_major(action), time_major(first), jnp.arange(T),
              jax.random.split(key_prior, T))
    start = (cache, jnp.zeros_like(z_post[:, 0]), jnp.zeros_like(action[:, 0]))
    _, z = jax.lax.scan(step, start, inputs)
    image = apply(WorldModel.decode, time_major(z))
    return jnp.clip((image + 0.5) * 255.0, 0, 255).astype(jnp.uint8)
