"""Checks of `twister_jax.losses` against plain NumPy (float64) references and hand values."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twister_jax import losses

VARIANTS = pytest.mark.parametrize("variant", [jax.jit, lambda f: f], ids=["jit", "nojit"])


def _rng(seed=0):
    return np.random.default_rng(seed)


# ---------------------------------------------------------------------------------------------
# NumPy references (float64).


def np_log_softmax(x, axis=-1):
    x = np.asarray(x, np.float64)
    m = x.max(axis=axis, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(axis=axis, keepdims=True))


def np_softmax(x, axis=-1):
    return np.exp(np_log_softmax(x, axis))


def np_symlog(x):
    return np.sign(x) * np.log1p(np.abs(x))


def np_symexp(x):
    return np.sign(x) * np.expm1(np.abs(x))


def np_twohot(x, bins):
    """Loop over values: find the bracketing bins and interpolate."""
    x = np.asarray(x, np.float64)
    bins = np.asarray(bins, np.float64)
    out = np.zeros(x.shape + (len(bins),))
    for idx in np.ndindex(x.shape):
        v = x[idx]
        if v <= bins[0]:
            out[idx + (0,)] = 1.0
        elif v >= bins[-1]:
            out[idx + (len(bins) - 1,)] = 1.0
        else:
            i = int(np.nonzero(bins <= v)[0].max())
            w = (v - bins[i]) / (bins[i + 1] - bins[i])
            out[idx + (i,)] += 1.0 - w
            out[idx + (i + 1,)] += w
    return out


def np_twohot_loss(logits, target, bins):
    return -(np_twohot(np_symlog(target), bins) * np_log_softmax(logits)).sum(-1)


def np_kl(lp, lq):
    log_p, log_q = np_log_softmax(lp), np_log_softmax(lq)
    return (np.exp(log_p) * (log_p - log_q)).sum(axis=(-2, -1))


def np_lambda_returns(r, c, v, gamma, lam):
    horizon = r.shape[0] - 1
    out = np.zeros((horizon,) + r.shape[1:])
    ret = v[horizon]
    for t in reversed(range(horizon)):
        ret = r[t + 1] + gamma * c[t + 1] * ((1 - lam) * v[t + 1] + lam * ret)
        out[t] = ret
    return out


def np_infonce(q, k):
    logits = np.asarray(q, np.float64) @ np.asarray(k, np.float64).T
    loss = -np.diagonal(np_log_softmax(logits))
    acc = (logits.argmax(-1) == np.arange(len(q))).astype(np.float64)
    return loss, acc


# ---------------------------------------------------------------------------------------------
# Symlog and two-hot.


@VARIANTS
def test_symlog_symexp(variant):
    x = _rng().normal(size=(15, 4)) * 30
    np.testing.assert_allclose(variant(losses.symlog)(x), np_symlog(x), rtol=1e-6)
    np.testing.assert_allclose(variant(losses.symexp)(np_symlog(x)), x, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(variant(losses.symexp)(x / 10), np_symexp(x / 10), rtol=1e-5)
    assert losses.symlog(jnp.zeros(3, jnp.bfloat16)).dtype == jnp.float32


def test_symlog_bins():
    bins = np.asarray(losses.symlog_bins())
    assert bins.dtype == np.float32 and bins.shape == (255,)
    np.testing.assert_allclose(bins, np.linspace(-20, 20, 255), rtol=0, atol=1e-5)
    assert np.all(bins == -bins[::-1]) and bins[127] == 0.0
    assert np.all(np.diff(bins) > 0)
    even = np.asarray(losses.symlog_bins(6, -1.0, 1.0))
    assert np.all(even == -even[::-1])
    asym = np.asarray(losses.symlog_bins(5, -1.0, 3.0))
    np.testing.assert_allclose(asym, [-1, 0, 1, 2, 3], atol=1e-7)


@VARIANTS
def test_twohot_hand_values(variant):
    bins = jnp.array([0.0, 1.0, 2.0, 3.0])
    x = jnp.array([0.5, -5.0, 10.0, 2.0, 2.25, 3.0, 0.0])
    got = variant(losses.twohot)(x, bins)
    want = np.array(
        [
            [0.5, 0.5, 0, 0],  # exactly between bins 0 and 1
            [1, 0, 0, 0],  # below the range: clipped to the first bin
            [0, 0, 0, 1],  # above the range: clipped to the last bin
            [0, 0, 1, 0],  # on a bin
            [0, 0, 0.75, 0.25],  # a quarter of the way from 2 to 3
            [0, 0, 0, 1],  # on the last bin
            [1, 0, 0, 0],  # on the first bin
        ]
    )
    np.testing.assert_array_equal(got, want)


@VARIANTS
def test_twohot_random_nonuniform(variant):
    rng = _rng(1)
    bins = np.sort(rng.uniform(-3, 3, size=11))
    x = rng.uniform(-4, 4, size=(15, 4))
    got = variant(losses.twohot)(x, bins.astype(np.float32))
    assert got.shape == (15, 4, 11)
    np.testing.assert_allclose(
        got, np_twohot(x.astype(np.float32), bins.astype(np.float32)), atol=1e-5
    )
    # The encoding's mean is the (clipped) value.
    np.testing.assert_allclose(
        (np.asarray(got) * bins).sum(-1), np.clip(x, bins[0], bins[-1]), atol=1e-5
    )


@VARIANTS
def test_twohot_loss(variant):
    rng = _rng(2)
    bins = losses.symlog_bins()
    logits = rng.normal(size=(15, 4, 255)).astype(np.float32)
    target = (rng.normal(size=(15, 4)) * 20).astype(np.float32)
    target[0] = [1e9, -1e9, 4e8, 0.0]  # beyond symexp(20), clipped to the end bins
    got = variant(losses.twohot_loss)(logits, target, bins)
    assert got.shape == (15, 4)
    np.testing.assert_allclose(got, np_twohot_loss(logits, target, np.asarray(bins)), rtol=1e-5)
    got_bf16 = variant(losses.twohot_loss)(logits.astype(jnp.bfloat16), target, bins)
    assert got_bf16.dtype == jnp.float32


def test_twohot_loss_no_gradient_to_target():
    bins = losses.symlog_bins(31, -5.0, 5.0)
    logits = jnp.asarray(_rng(3).normal(size=(4, 31)), jnp.float32)
    target = jnp.array([0.3, -2.0, 7.0, 40.0])
    grad_fn = jax.jit(jax.grad(lambda lg, t: losses.twohot_loss(lg, t, bins).sum(), (0, 1)))
    grad_l, grad_t = grad_fn(logits, target)
    assert np.all(np.asarray(grad_t) == 0.0)
    assert np.abs(grad_l).max() > 1e-3


@VARIANTS
def test_twohot_mean(variant):
    bins = losses.symlog_bins()
    logits = (_rng(4).normal(size=(15, 4, 255)) * 3).astype(np.float32)
    logits[0] = 0.0  # uniform
    logits[1] = -1e4  # peaked on bin 200
    logits[1, :, 200] = 0.0
    got = np.asarray(variant(losses.twohot_mean)(logits, bins))
    assert np.all(got[0] == 0.0)  # uniform distributions decode to exactly zero
    np.testing.assert_allclose(got[1], np_symexp(bins[200]), rtol=1e-5)
    want = np_symexp((np_softmax(logits) * np.asarray(bins, np.float64)).sum(-1))
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
    zeros_bf16 = jnp.zeros((15, 4, 255), jnp.bfloat16)
    assert np.all(np.asarray(variant(losses.twohot_mean)(zeros_bf16, bins)) == 0.0)
    # An even number of bins (no middle bin) is handled too.
    even = losses.symlog_bins(6, -1.0, 1.0)
    lg = np.arange(6, dtype=np.float32) / 3
    want = np_symexp((np_softmax(lg) * np.asarray(even, np.float64)).sum())
    np.testing.assert_allclose(variant(losses.twohot_mean)(lg, even), want, rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Categorical latents and world-model losses.


@VARIANTS
def test_unimix_logits(variant):
    logits = (_rng(5).normal(size=(15, 4, 32)) * 5).astype(np.float32)
    got = variant(functools.partial(losses.unimix_logits, unimix=0.01))(logits)
    want = np.log(0.99 * np_softmax(logits) + 0.01 / 32)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    assert np.exp(np.asarray(got)).min() >= 0.01 / 32 * (1 - 1e-5)
    np.testing.assert_allclose(np.exp(np.asarray(got)).sum(-1), 1.0, rtol=1e-6)
    got0 = variant(functools.partial(losses.unimix_logits, unimix=0.0))(logits)
    np.testing.assert_allclose(got0, np_log_softmax(logits), rtol=1e-5, atol=1e-6)


@VARIANTS
def test_categorical_kl(variant):
    rng = _rng(6)
    lp, lq = rng.normal(size=(2, 15, 4, 8, 6)).astype(np.float32) * 2
    got = variant(losses.categorical_kl)(lp, lq)
    assert got.shape == (15, 4)
    np.testing.assert_allclose(got, np_kl(lp, lq), rtol=1e-5)
    np.testing.assert_allclose(losses.categorical_kl(lp, lp), 0.0, atol=1e-6)


@VARIANTS
def test_kl_loss_values(variant):
    rng = _rng(7)
    post, prior = rng.normal(size=(2, 15, 4, 8, 6)).astype(np.float32) * 1.5
    kl = np_kl(post, prior)
    dyn, rep = variant(losses.kl_terms)(post, prior)
    np.testing.assert_allclose(dyn, kl, rtol=1e-5)
    np.testing.assert_allclose(rep, kl, rtol=1e-5)
    for free in (1.0, float(np.median(kl))):  # the second clips about half the positions
        fn = functools.partial(losses.kl_loss, dyn_scale=0.5, rep_scale=0.1, free_nats=free)
        got = variant(fn)(post, prior)
        assert got.shape == (15, 4)
        np.testing.assert_allclose(got, 0.6 * np.maximum(free, kl), rtol=1e-5)


def test_kl_loss_gradients():
    rng = _rng(8)
    post, prior = rng.normal(size=(2, 15, 4, 8, 6)).astype(np.float32) * 2
    assert np.asarray(losses.categorical_kl(post, prior)).min() > 1.0  # above the free nats

    def grads(dyn_scale, rep_scale):
        fn = lambda a, b: losses.kl_loss(a, b, dyn_scale, rep_scale, free_nats=1.0).sum()
        return jax.jit(jax.grad(fn, (0, 1)))(post, prior)

    g_post, g_prior = grads(1.0, 0.0)  # dynamics term only: trains the prior
    assert np.all(np.asarray(g_post) == 0.0) and np.abs(g_prior).max() > 1e-3
    g_post, g_prior = grads(0.0, 1.0)  # representation term only: trains the posterior
    assert np.all(np.asarray(g_prior) == 0.0) and np.abs(g_post).max() > 1e-3
    # Below the free nats nothing is trained.
    g_post, g_prior = jax.jit(
        jax.grad(lambda a, b: losses.kl_loss(a, b, free_nats=1e6).sum(), (0, 1))
    )(post, prior)
    assert np.all(np.asarray(g_post) == 0.0) and np.all(np.asarray(g_prior) == 0.0)


@VARIANTS
def test_binary_cross_entropy(variant):
    rng = _rng(9)
    x = (rng.normal(size=(15, 4)) * 4).astype(np.float32)
    y = rng.uniform(size=(15, 4)).astype(np.float32)
    p = 1 / (1 + np.exp(-x.astype(np.float64)))
    want = -(y * np.log(p) + (1 - y) * np.log(1 - p))
    np.testing.assert_allclose(variant(losses.binary_cross_entropy)(x, y), want, rtol=1e-5)
    # Stable at large logits: log(1 + e^-100) ~ 0 and -log sigmoid(-100) ~ 100.
    big = variant(losses.binary_cross_entropy)(jnp.array([100.0, -100.0]), jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(big, [0.0, 100.0], atol=1e-6)
    g = jax.jit(jax.grad(lambda t: losses.binary_cross_entropy(x, t).sum()))(y)
    assert np.all(np.asarray(g) == 0.0)


@VARIANTS
def test_reconstruction_loss(variant):
    rng = _rng(10)
    pred, target = rng.normal(size=(2, 15, 4, 4, 5, 3)).astype(np.float32)
    got = variant(losses.reconstruction_loss)(pred, target)
    assert got.shape == (15, 4)
    want = ((pred.astype(np.float64) - target) ** 2).sum(axis=(-3, -2, -1))
    np.testing.assert_allclose(got, want, rtol=1e-5)


# ---------------------------------------------------------------------------------------------
# Returns and weights.


@VARIANTS
@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
@pytest.mark.parametrize("unroll", [True, 1, 4])  # whole, none, and one that leaves a remainder
def test_lambda_returns(variant, lam, unroll):
    rng = _rng(11)
    r = rng.normal(size=(16, 4))
    c = (rng.uniform(size=(16, 4)) > 0.2).astype(np.float64)
    v = rng.normal(size=(16, 4))
    fn = functools.partial(losses.lambda_returns, gamma=0.997, lambda_=lam, unroll=unroll)
    got = variant(fn)(r.astype(np.float32), c.astype(np.float32), v.astype(np.float32))
    assert got.shape == (15, 4)
    np.testing.assert_allclose(got, np_lambda_returns(r, c, v, 0.997, lam), rtol=1e-5, atol=1e-5)


def test_lambda_returns_hand():
    # H = 2, gamma = 0.5, lambda = 0.5, c = 1:
    # R_2 = v_2 = 4; R_1 = r_2 + 0.5 (0.5 v_2 + 0.5 R_2) = 2 + 2 = 4;
    # R_0 = r_1 + 0.5 (0.5 v_1 + 0.5 R_1) = 1 + 0.5 (1 + 2) = 2.5.
    r = jnp.array([9.0, 1.0, 2.0])
    c = jnp.array([0.0, 1.0, 1.0])
    v = jnp.array([9.0, 2.0, 4.0])
    np.testing.assert_allclose(losses.lambda_returns(r, c, v, 0.5, 0.5), [2.5, 4.0])


@VARIANTS
def test_discount_weights(variant):
    # cumprod(0.5 * [1, 1, 0, 1]) / 0.5 = [0.5, 0.25, 0, 0] / 0.5.
    c = jnp.array([1.0, 1.0, 0.0, 1.0])
    got = variant(functools.partial(losses.discount_weights, gamma=0.5))(c)
    np.testing.assert_array_equal(got, [1.0, 0.5, 0.0, 0.0])
    c = _rng(12).uniform(size=(16, 4))
    want = np.cumprod(0.9 * c, axis=0) / 0.9
    got = variant(functools.partial(losses.discount_weights, gamma=0.9))(c.astype(np.float32))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    g = jax.jit(jax.grad(lambda x: losses.discount_weights(x, 0.9).sum()))(c.astype(np.float32))
    assert np.all(np.asarray(g) == 0.0)


# ---------------------------------------------------------------------------------------------
# AC-CPC.


@VARIANTS
def test_infonce(variant):
    rng = _rng(13)
    q, k = rng.normal(size=(2, 12, 4)).astype(np.float32)
    k = k + q  # make some rows right and some wrong
    loss, acc = variant(losses.infonce)(q, k)
    want_loss, want_acc = np_infonce(q, k)
    assert 0 < want_acc.mean() < 1
    np.testing.assert_allclose(loss, want_loss, rtol=1e-5)
    np.testing.assert_array_equal(acc, want_acc)
    # Hand: keys equal to their (distinct) queries are all right, rolled keys all wrong;
    # loss_i = log(e^25 + 3 e^0) - 25.
    eye = 5.0 * np.eye(4, dtype=np.float32)
    loss, acc = variant(losses.infonce)(eye, eye)
    np.testing.assert_array_equal(acc, np.ones(4))
    np.testing.assert_allclose(loss, np.log1p(3 * np.exp(-25.0)), atol=1e-6)
    _, acc = variant(losses.infonce)(eye, np.roll(eye, 1, axis=0))
    np.testing.assert_array_equal(acc, np.zeros(4))
    # bfloat16 inputs: float32 results, whose scores are exact products of the bfloat16 values
    # (a bfloat16 matmul accumulated in float32), so they match float64 of those values.
    qb, kb = q.astype(jnp.bfloat16), k.astype(jnp.bfloat16)
    loss_bf16, acc_bf16 = variant(losses.infonce)(qb, kb)
    assert loss_bf16.dtype == acc_bf16.dtype == jnp.float32
    want_loss, want_acc = np_infonce(np.asarray(qb, np.float64), np.asarray(kb, np.float64))
    np.testing.assert_allclose(loss_bf16, want_loss, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(acc_bf16, want_acc)
    # One input bfloat16, one float32: scored in float32.
    loss_mixed, _ = variant(losses.infonce)(qb, k)
    want_loss, _ = np_infonce(np.asarray(qb, np.float64), k.astype(np.float64))
    np.testing.assert_allclose(loss_mixed, want_loss, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bfloat16])
def test_infonce_has_no_gather_or_scatter(dtype):
    """The positives are masked from the scores, not gathered by jnp.diagonal: neither the loss
    nor its gradient gathers or scatters (a diagonal's gradient scatters into an N x N array)."""
    q, k = _rng(14).normal(size=(2, 16, 8)).astype(np.float32)
    fn = jax.grad(lambda a, b: losses.infonce(a, b)[0].sum(), (0, 1))
    text = jax.jit(fn).lower(q.astype(dtype), k.astype(dtype)).as_text()
    assert "dot_general" in text
    assert "gather" not in text and "scatter" not in text


@VARIANTS
def test_infonce_mask(variant):
    """Masked InfoNCE is the InfoNCE of the valid rows, with invalid rows 0."""
    rng = _rng(20)
    q, k = rng.normal(size=(2, 12, 4)).astype(np.float32)
    k = k + q
    valid = rng.random(12) < 0.6
    valid[[0, 5]] = True, False
    loss, acc = variant(losses.infonce)(q, k, valid)
    want_loss, want_acc = np_infonce(q[valid], k[valid])
    assert 0 < want_acc.mean() < 1
    np.testing.assert_allclose(loss[valid], want_loss, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(acc[valid], want_acc)
    np.testing.assert_array_equal(loss[~valid], 0.0)
    np.testing.assert_array_equal(acc[~valid], 0.0)
    # An invalid row's key is no negative: scaling it up changes nothing.
    big = k.copy()
    big[~valid] *= 1e3
    np.testing.assert_allclose(variant(losses.infonce)(q, big, valid)[0], loss, rtol=1e-6)
    # All valid is no mask; none valid is all zeros, with a finite (zero) gradient.
    np.testing.assert_allclose(variant(losses.infonce)(q, k, np.ones(12, bool))[0],
                               variant(losses.infonce)(q, k)[0], rtol=1e-6)
    none = np.zeros(12, bool)
    loss_none, acc_none = variant(losses.infonce)(q, k, none)
    np.testing.assert_array_equal(loss_none, 0.0)
    np.testing.assert_array_equal(acc_none, 0.0)
    g = jax.grad(lambda a: losses.infonce(a, k, none)[0].sum())(q)
    np.testing.assert_array_equal(g, 0.0)


def test_infonce_gradients_to_both_sides():
    q, k = _rng(14).normal(size=(2, 12, 4)).astype(np.float32)
    mean_loss = jax.jit(lambda a, b: losses.infonce(a, b)[0].mean())
    g_q, g_k = jax.jit(jax.grad(mean_loss, (0, 1)))(q, k)
    assert np.abs(g_q).max() > 1e-3 and np.abs(g_k).max() > 1e-3
    # Central finite differences of one entry of each side.
    eps = 1e-2
    delta = np.zeros(q.shape, np.float32)
    delta[2, 1] = eps
    fd_q = (mean_loss(q + delta, k) - mean_loss(q - delta, k)) / (2 * eps)
    fd_k = (mean_loss(q, k + delta) - mean_loss(q, k - delta)) / (2 * eps)
    np.testing.assert_allclose(fd_q, g_q[2, 1], rtol=1e-2)
    np.testing.assert_allclose(fd_k, g_k[2, 1], rtol=1e-2)


def test_cpc_weights():
    w = np.asarray(losses.cpc_weights(10))
    want = 0.75 ** np.arange(10) / (0.75 ** np.arange(10)).sum()
    np.testing.assert_allclose(w, want, rtol=1e-6)
    assert w.dtype == np.float32
    np.testing.assert_allclose(losses.cpc_weights(4, None), np.full(4, 0.25))
    np.testing.assert_allclose(losses.cpc_weights(4, 1.0), np.full(4, 0.25))


@VARIANTS
@pytest.mark.parametrize("decay", [None, 0.75])
def test_ac_cpc_loss(variant, decay):
    rng = _rng(15)
    batch, time, dim, steps = 2, 6, 4, 3
    preds = [rng.normal(size=(batch, time - k, dim)).astype(np.float32) for k in range(steps)]
    # Targets near their predictions, so that many positions are right and the accuracy is far
    # from chance (1 / N_k).
    targets = [(p + 0.5 * rng.normal(size=p.shape)).astype(np.float32) for p in preds]
    # The stacked [K, B, T, D] form: step k valid for t < T-k, large random padding after, so
    # that padding taking any part changes the loss.
    stacked_preds, stacked_targets = 10 * rng.normal(size=(2, steps, batch, time, dim))
    for k in range(steps):
        stacked_preds[k, :, : time - k] = preds[k]
        stacked_targets[k, :, : time - k] = targets[k]
    weights = losses.cpc_weights(steps, decay)
    loss, metrics = variant(losses.ac_cpc_loss)(stacked_preds.astype(np.float32),
                                                stacked_targets.astype(np.float32), weights)
    per_k = [
        np_infonce(p.reshape(-1, dim), t.reshape(-1, dim))
        for p, t in zip(preds, targets, strict=True)
    ]
    want_loss = np.array([lk.mean() for lk, _ in per_k])
    want_acc = np.array([ak.mean() for _, ak in per_k])
    assert np.all(want_acc > 0.3) and np.all(want_acc < 1), want_acc  # chance: 1/12 .. 1/8
    np_w = np.ones(steps) if decay is None else decay ** np.arange(steps)
    np_w = np_w / np_w.sum()
    np.testing.assert_allclose(metrics["cpc_loss"], want_loss, rtol=1e-5)
    np.testing.assert_allclose(metrics["cpc_accuracy"], want_acc, rtol=1e-6)
    np.testing.assert_allclose(loss, (np_w * want_loss).sum(), rtol=1e-5)
    assert metrics["cpc_loss"].shape == (steps,) and loss.shape == ()
    # No gradient reaches the padding.
    g_p, g_t = jax.grad(lambda p, t: losses.ac_cpc_loss(p, t, weights)[0], (0, 1))(
        stacked_preds.astype(np.float32), stacked_targets.astype(np.float32))
    for k in range(steps):
        for g in (g_p, g_t):
            assert np.abs(g[k, :, : time - k]).max() > 0
            np.testing.assert_array_equal(g[k, :, time - k :], 0.0)


def test_ac_cpc_loss_checks_its_shapes():
    x = np.zeros((3, 2, 5, 4), np.float32)
    with pytest.raises(ValueError, match="3 prediction steps and 2 weights"):
        losses.ac_cpc_loss(x, x, losses.cpc_weights(2))
    short = np.zeros((3, 2, 2, 4), np.float32)
    with pytest.raises(ValueError, match="need T >= K"):
        losses.ac_cpc_loss(short, short, losses.cpc_weights(3))
    with pytest.raises(AssertionError):
        losses.ac_cpc_loss(x, x[:, :, :4], losses.cpc_weights(3))
    with pytest.raises(AssertionError):
        losses.ac_cpc_loss(x[0], x[0], losses.cpc_weights(2))  # rank 3
    losses.ac_cpc_loss(x[:, :, :3], x[:, :, :3], losses.cpc_weights(3))  # T = K is enough
    # The per-step list form is refused by name.
    per_step = [x[k, :, : 5 - k] for k in range(3)]
    with pytest.raises(TypeError, match=r"stacked \[K, B, T, D\]"):
        losses.ac_cpc_loss(per_step, per_step, losses.cpc_weights(3))
    with pytest.raises(TypeError, match="targets"):
        losses.ac_cpc_loss(x, tuple(x), losses.cpc_weights(3))


# ---------------------------------------------------------------------------------------------
# Actor-critic.


@VARIANTS
def test_return_normalisation(variant):
    rng = _rng(16)
    returns = (rng.normal(size=(15, 4)) * 3).astype(np.float32)
    values = rng.normal(size=(15, 4)).astype(np.float32)
    got = variant(losses.percentile_range)(returns)
    want = np.percentile(returns, 95) - np.percentile(returns, 5)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    got = variant(losses.update_return_scale)(jnp.float32(2.0), returns)
    np.testing.assert_allclose(got, 0.99 * 2.0 + 0.01 * want, rtol=1e-5)
    got = variant(functools.partial(losses.percentile_range, low=10.0, high=80.0))(returns)
    np.testing.assert_allclose(
        got, np.percentile(returns, 80) - np.percentile(returns, 10), rtol=1e-5
    )
    for scale, div in ((0.5, 1.0), (3.0, 3.0)):  # max(1, S)
        got = variant(losses.normalized_advantage)(returns, values, jnp.float32(scale))
        np.testing.assert_allclose(got, (returns - values) / div, rtol=1e-6)
    g = jax.jit(jax.grad(lambda x: losses.update_return_scale(jnp.float32(1.0), x)))(returns)
    assert np.all(np.asarray(g) == 0.0)
    g = jax.jit(jax.grad(lambda x: losses.normalized_advantage(x, values, jnp.float32(1.0)).sum()))(
        returns
    )
    assert np.all(np.asarray(g) == 0.0)


@VARIANTS
def test_reinforce_loss(variant):
    rng = _rng(17)
    logp, adv, ent, w = rng.normal(size=(4, 15, 4)).astype(np.float32)
    w = np.abs(w)
    got = variant(functools.partial(losses.reinforce_loss, entropy_scale=0.1))(logp, adv, ent, w)
    want = np.mean(w * (-adv * logp - 0.1 * ent))
    np.testing.assert_allclose(got, want, rtol=1e-5)
    g_logp, g_adv, g_ent, g_w = jax.jit(jax.grad(losses.reinforce_loss, (0, 1, 2, 3)))(
        logp, adv, ent, w
    )
    np.testing.assert_allclose(g_logp, -w * adv / w.size, rtol=1e-5)
    np.testing.assert_allclose(g_ent, -3e-4 * w / w.size, rtol=1e-5)
    assert np.all(np.asarray(g_adv) == 0.0) and np.all(np.asarray(g_w) == 0.0)


@VARIANTS
def test_critic_loss(variant):
    rng = _rng(18)
    bins = losses.symlog_bins()
    logits = rng.normal(size=(15, 4, 255)).astype(np.float32)
    returns, slow = (rng.normal(size=(2, 15, 4)) * 10).astype(np.float32)
    w = rng.uniform(size=(15, 4)).astype(np.float32)
    fn = functools.partial(losses.critic_loss, slow_reg=0.7)
    got = variant(fn)(logits, returns, slow, w, bins)
    np_bins = np.asarray(bins)
    want = np.mean(
        w * (np_twohot_loss(logits, returns, np_bins) + 0.7 * np_twohot_loss(logits, slow, np_bins))
    )
    np.testing.assert_allclose(got, want, rtol=1e-5)
    grads = jax.jit(jax.grad(lambda *a: losses.critic_loss(*a, bins), (0, 1, 2, 3)))(
        logits, returns, slow, w
    )
    assert np.abs(grads[0]).max() > 1e-4
    for g in grads[1:]:
        assert np.all(np.asarray(g) == 0.0)


# ---------------------------------------------------------------------------------------------
# vmap equals the loop.


def test_vmap_equals_loop():
    rng = _rng(19)
    bins = losses.symlog_bins(21, -4.0, 4.0)
    logits = rng.normal(size=(3, 5, 21)).astype(np.float32)
    target = (rng.normal(size=(3, 5)) * 5).astype(np.float32)
    got = jax.jit(jax.vmap(losses.twohot_loss, (0, 0, None)))(logits, target, bins)
    single = jax.jit(losses.twohot_loss)
    want = np.stack([single(logits[i], target[i], bins) for i in range(3)])
    np.testing.assert_allclose(got, want, rtol=1e-6)

    q, k = rng.normal(size=(2, 3, 7, 4)).astype(np.float32)
    got_l, got_a = jax.jit(jax.vmap(losses.infonce))(q, k)
    single = jax.jit(losses.infonce)
    for i in range(3):
        loss_i, acc_i = single(q[i], k[i])
        np.testing.assert_allclose(got_l[i], loss_i, rtol=1e-6)
        np.testing.assert_array_equal(got_a[i], acc_i)

    r, c, v = rng.uniform(size=(3, 9, 4)).astype(np.float32)
    fn = jax.jit(functools.partial(losses.lambda_returns, gamma=0.99, lambda_=0.9))
    got = jax.jit(jax.vmap(fn, in_axes=1, out_axes=1))(r, c, v)  # over B of [H+1, B]
    for b in range(4):
        np.testing.assert_allclose(got[:, b], fn(r[:, b], c[:, b], v[:, b]), rtol=1e-6)

    lp, lq = rng.normal(size=(2, 3, 4, 5)).astype(np.float32)
    got = jax.jit(jax.vmap(losses.kl_loss))(lp[:, None], lq[:, None])
    single = jax.jit(losses.kl_loss)
    for i in range(3):
        np.testing.assert_allclose(got[i], single(lp[i : i + 1], lq[i : i + 1]), rtol=1e-6)
