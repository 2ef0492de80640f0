"""Sampling and densities of the latent and action distributions (pure functions over arrays).

Latents and discrete actions are one-hot categoricals whose logits already include the 1%
uniform mix; continuous actions are a Normal with mean tanh(mu) and std in [0.1, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def sample_onehot(key: jax.Array, logits: jnp.ndarray, straight_through: bool = True
                  ) -> jnp.ndarray:
    """One-hot sample over the last axis, with straight-through gradients by default.

    The forward value is the one-hot sample; the gradient is that of softmax(logits), or none
    with `straight_through=False` (acting: the same sample, without the softmax). Draws the
    same sample as `jax.random.categorical(key, logits.astype(float32))`.
    """
    gumbel = jax.random.gumbel(key, logits.shape, jnp.float32)
    return onehot_from_gumbel(logits, gumbel) if straight_through else gumbel_max(logits, gumbel)


def onehot_from_gumbel(logits: jnp.ndarray, gumbel: jnp.ndarray) -> jnp.ndarray:
    """`sample_onehot` with its noise given: the one-hot of argmax(logits + gumbel), where
    gumbel [..., C] holds standard Gumbel draws (the Gumbel-max trick), straight-through."""
    logits = logits.astype(jnp.float32)
    probs = jax.nn.softmax(logits, axis=-1)
    # probs - probs is exactly 0, so the value is exactly the one-hot ((onehot + probs) - probs
    # is not: 1 + p - p can round to 1 - 2^-24).
    return gumbel_max(logits, gumbel) + (probs - jax.lax.stop_gradient(probs))


def gumbel_max(logits: jnp.ndarray, gumbel: jnp.ndarray) -> jnp.ndarray:
    """The one-hot of argmax(logits + gumbel) over the last axis, without gradient (the argmax
    is an integer): the value of `onehot_from_gumbel` where no gradient is taken (imagination,
    acting), without the softmax that its straight-through term costs (XLA keeps
    probs - probs, which is not 0 for NaN)."""
    index = jnp.argmax(logits.astype(jnp.float32) + gumbel, axis=-1)
    return jax.nn.one_hot(index, logits.shape[-1], dtype=jnp.float32)


def mode_onehot(logits: jnp.ndarray) -> jnp.ndarray:
    """The most likely class as a one-hot vector (no gradient)."""
    return jax.nn.one_hot(jnp.argmax(logits, axis=-1), logits.shape[-1], dtype=jnp.float32)


def normal_params(out: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Actor output [..., 2A] -> (mean = tanh(mu), std = 0.9 sigmoid(s + 2) + 0.1), each [..., A].
    """
    mu, s = jnp.split(out.astype(jnp.float32), 2, axis=-1)
    return jnp.tanh(mu), 0.9 * jax.nn.sigmoid(s + 2.0) + 0.1


def policy_sample(key: jax.Array, out: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """Draw an action: one-hot [..., A] for discrete logits, or a Normal sample [..., A]."""
    return policy_from_noise(out, policy_noise(key, out.shape[:-1], action_dim(out, discrete),
                                               discrete), discrete)


def action_dim(out: jnp.ndarray, discrete: bool) -> int:
    """A, from the policy output [..., A] (discrete) or [..., 2A] (continuous)."""
    return out.shape[-1] if discrete else out.shape[-1] // 2


def policy_noise(key: jax.Array, shape: tuple[int, ...], dim: int, discrete: bool
                 ) -> jnp.ndarray:
    """The noise of `policy_from_noise` for actions of `shape` + (dim,): Gumbel draws for
    discrete actions, standard normal draws for continuous ones."""
    draw = jax.random.gumbel if discrete else jax.random.normal
    return draw(key, (*shape, dim), jnp.float32)


def policy_from_noise(out: jnp.ndarray, noise: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """`policy_sample` with its noise given (from `policy_noise`), without gradient."""
    if discrete:
        return gumbel_max(out, noise)
    mean, std = normal_params(out)
    return jax.lax.stop_gradient(mean + std * noise)


def policy_mode(out: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """The greedy action: argmax one-hot, or the Normal's mean."""
    return mode_onehot(out) if discrete else normal_params(out)[0]


def policy_log_prob(out: jnp.ndarray, action: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """log pi(a | s) -> [...]; for continuous actions summed over the action dimensions."""
    if discrete:
        return jnp.sum(action * jax.nn.log_softmax(out.astype(jnp.float32), axis=-1), axis=-1)
    mean, std = normal_params(out)
    logp = -0.5 * ((action - mean) / std) ** 2 - jnp.log(std) - 0.5 * jnp.log(2.0 * jnp.pi)
    return jnp.sum(logp, axis=-1)


def policy_entropy(out: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """Entropy of the policy -> [...]."""
    if discrete:
        logp = jax.nn.log_softmax(out.astype(jnp.float32), axis=-1)
        return -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    _, std = normal_params(out)
    return jnp.sum(0.5 * jnp.log(2.0 * jnp.pi * jnp.e) + jnp.log(std), axis=-1)
