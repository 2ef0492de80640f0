"""Sampling and densities of `twister_jax.dists` against NumPy, jitted and not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twister_jax import dists

# mode(f, static_argnums=...) -> f itself, or jitted.
MODES = [pytest.param(lambda f, **_: f, id="eager"), pytest.param(jax.jit, id="jit")]


@pytest.mark.parametrize("mode", MODES)
def test_sample_onehot_is_the_categorical_sample(mode):
    logits = jax.random.normal(jax.random.PRNGKey(0), (6, 5, 7))
    key = jax.random.PRNGKey(1)
    index = jax.random.categorical(key, logits)
    for straight_through in (True, False):
        sample = mode(dists.sample_onehot, static_argnames="straight_through")(
            key, logits, straight_through=straight_through)
        np.testing.assert_array_equal(sample, jax.nn.one_hot(index, 7))  # exactly, not to an ulp


def test_onehot_from_gumbel_by_hand():
    logits = jnp.array([[0.0, 1.0, 2.0], [3.0, 0.0, 0.0]])
    gumbel = jnp.array([[5.0, 0.0, 0.0], [0.0, 0.0, 3.5]])  # argmax: class 0, then class 2
    np.testing.assert_array_equal(dists.onehot_from_gumbel(logits, gumbel), [[1, 0, 0], [0, 0, 1]])


@pytest.mark.parametrize("mode", MODES)
def test_gumbel_max_is_the_straight_through_sample_without_gradient(mode):
    logits = jax.random.normal(jax.random.PRNGKey(6), (64, 32, 32)) * 3
    noise = jax.random.gumbel(jax.random.PRNGKey(7), (64, 32, 32))
    np.testing.assert_array_equal(mode(dists.gumbel_max)(logits, noise),
                                  dists.onehot_from_gumbel(logits, noise))
    grad = jax.grad(lambda x: jnp.sum(logits * dists.gumbel_max(x, noise)))(logits)
    np.testing.assert_array_equal(grad, 0)


def test_sample_onehot_frequencies_match_the_softmax():
    logits = jnp.array([1.0, 0.0, -1.0, 2.0])
    samples = dists.sample_onehot(jax.random.PRNGKey(2), jnp.broadcast_to(logits, (20_000, 4)))
    probs = np.exp(logits) / np.exp(logits).sum()
    # 20,000 draws: the standard error of each frequency is below 0.0036.
    np.testing.assert_allclose(np.asarray(samples).mean(0), probs, atol=0.015)


@pytest.mark.parametrize("mode", MODES)
def test_straight_through_gradient_is_the_softmax_gradient(mode):
    logits = jax.random.normal(jax.random.PRNGKey(3), (4, 6))
    w = jax.random.normal(jax.random.PRNGKey(4), (4, 6))
    noise = jax.random.gumbel(jax.random.PRNGKey(5), (4, 6))
    grad = mode(jax.grad(lambda x: jnp.sum(w * dists.onehot_from_gumbel(x, noise))))(logits)
    expected = jax.grad(lambda x: jnp.sum(w * jax.nn.softmax(x)))(logits)
    np.testing.assert_allclose(grad, expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("discrete", [True, False])
def test_policy_sample_is_policy_from_noise(mode, discrete):
    dim = 3
    out = jax.random.normal(jax.random.PRNGKey(6), (5, dim if discrete else 2 * dim))
    key = jax.random.PRNGKey(7)
    action = mode(dists.policy_sample, static_argnums=2)(key, out, discrete)
    noise = dists.policy_noise(key, (5,), dim, discrete)
    assert noise.shape == (5, dim)
    np.testing.assert_allclose(action, dists.policy_from_noise(out, noise, discrete), atol=1e-6)
    if discrete:  # the categorical sample of the logits, one-hot
        np.testing.assert_allclose(action, jax.nn.one_hot(jax.random.categorical(key, out), dim),
                                   atol=1e-6)
    else:  # mean + std * standard normal noise
        mean, std = np.tanh(out[:, :dim]), 0.9 / (1 + np.exp(-(out[:, dim:] + 2))) + 0.1
        np.testing.assert_allclose(action, mean + std * np.asarray(noise), rtol=1e-5,
                                   atol=1e-6)


def test_normal_params_by_hand():
    mean, std = dists.normal_params(jnp.zeros((1, 4)))
    np.testing.assert_allclose(mean, 0.0)
    np.testing.assert_allclose(std, 0.9 / (1 + np.exp(-2.0)) + 0.1, rtol=1e-6)
    _, std = dists.normal_params(jnp.array([[0.0, -1e4], [0.0, 1e4]]))
    np.testing.assert_allclose(std[:, 0], [0.1, 1.0], rtol=1e-6)


@pytest.mark.parametrize("mode", MODES)
def test_log_prob_and_entropy_against_numpy(mode):
    rng = np.random.default_rng(8)
    logits = rng.normal(size=(5, 4)).astype(np.float32)
    onehot = np.eye(4, dtype=np.float32)[rng.integers(0, 4, 5)]
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    f_logp = mode(dists.policy_log_prob, static_argnums=2)
    f_ent = mode(dists.policy_entropy, static_argnums=1)
    np.testing.assert_allclose(f_logp(logits, onehot, True), (onehot * logp).sum(-1),
                               rtol=1e-5)
    np.testing.assert_allclose(f_ent(logits, True), -(np.exp(logp) * logp).sum(-1), rtol=1e-5)

    out = rng.normal(size=(5, 6)).astype(np.float32)  # 3 continuous dimensions
    action = rng.uniform(-1, 1, (5, 3)).astype(np.float32)
    mean, std = np.tanh(out[:, :3]), 0.9 / (1 + np.exp(-(out[:, 3:] + 2))) + 0.1
    normal_logp = -0.5 * ((action - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(f_logp(out, action, False), normal_logp.sum(-1), rtol=1e-5)
    np.testing.assert_allclose(f_ent(out, False),
                               (0.5 * np.log(2 * np.pi * np.e) + np.log(std)).sum(-1), rtol=1e-5)
