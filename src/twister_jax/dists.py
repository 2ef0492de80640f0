"""Sampling and densities of the latent and action distributions (pure functions over arrays).

Latents and discrete actions are one-hot categoricals whose logits already include the 1%
uniform mix; continuous actions are a Normal with mean tanh(mu) and std in [0.1, 1].
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def sample_onehot(key: jax.Array, logits: jnp.ndarray) -> jnp.ndarray:
    """One-hot sample over the last axis with straight-through gradients.

    The forward value is the one-hot sample; the gradient is that of softmax(logits).
    """
    probs = jax.nn.softmax(logits.astype(jnp.float32), axis=-1)
    index = jax.random.categorical(key, logits.astype(jnp.float32), axis=-1)
    onehot = jax.nn.one_hot(index, logits.shape[-1], dtype=jnp.float32)
    return onehot + probs - jax.lax.stop_gradient(probs)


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
    if discrete:
        return jax.lax.stop_gradient(sample_onehot(key, out))
    mean, std = normal_params(out)
    return jax.lax.stop_gradient(mean + std * jax.random.normal(key, mean.shape))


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
