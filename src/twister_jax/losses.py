"""Pure loss and return functions of TWISTER (world model, AC-CPC, actor-critic).

Every function here is a stateless function of arrays, safe under `jax.jit`, `jax.vmap` and
`jax.grad`. Inputs may be float32 or bfloat16; every loss is computed in float32. Arguments named
`bins`, `num_bins`, `unimix`, `decay` and the scales are configuration values, not data. Each
function that computes on arrays runs in a `jax.named_scope` of its own name, so that a profile
of a jitted step attributes its kernels to it.

Shape conventions: `[...]` is any leading shape (usually `[B, T]` or `[H+1, B*T]`); categorical
latents are `[..., L, C]` (32 latents of 32 classes); two-hot heads are `[..., K]` (255 bins).
Actor-critic arrays are time-major, `[H+1, ...]`, index 0 being the imagination start state.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import chex
import jax
import jax.numpy as jnp
import numpy as np

sg = jax.lax.stop_gradient
_Fn = TypeVar("_Fn", bound=Callable)


def _named(fn: _Fn) -> _Fn:
    """`fn` run in a `jax.named_scope` of its name (metadata only: the computation is the same)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with jax.named_scope(fn.__name__):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


def _f32(x: chex.Array) -> chex.Array:
    return jnp.asarray(x).astype(jnp.float32)


# ---------------------------------------------------------------------------------------------
# Symlog and two-hot distributions (DreamerV3).


@_named
def symlog(x: chex.Array) -> chex.Array:
    """`symlog(x) = sign(x) log(1 + |x|)`, elementwise, in float32."""
    x = _f32(x)
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


@_named
def symexp(x: chex.Array) -> chex.Array:
    """`symexp(x) = sign(x) (exp(|x|) - 1)`, the inverse of `symlog`, elementwise, in float32."""
    x = _f32(x)
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def symlog_bins(num_bins: int = 255, low: float = -20.0, high: float = 20.0) -> chex.Array:
    """Bin centres `linspace(low, high, num_bins)` in symlog space, float32 `[num_bins]`.

    When `low == -high` the bins are built as `b_i = (l_i - l_{n-1-i}) / 2` from the float64
    linspace `l`, which makes them exactly antisymmetric (`b_i == -b_{n-1-i}`, and the middle
    bin exactly 0 for odd `num_bins`), so a uniform distribution has mean exactly 0.
    """
    if num_bins < 2:
        raise ValueError(f"num_bins must be at least 2, got {num_bins}")
    bins = np.linspace(low, high, num_bins, dtype=np.float64)
    if low == -high:
        bins = (bins - bins[::-1]) / 2.0
    return jnp.asarray(bins, dtype=jnp.float32)


@_named
def twohot(x: chex.Array, bins: chex.Array) -> chex.Array:
    """Two-hot encoding of `x` on increasing (not necessarily uniform) `bins`.

    With `x` clipped to `[b_0, b_{K-1}]` and `b_i <= x <= b_{i+1}`:
    `w_{i+1} = (x - b_i) / (b_{i+1} - b_i)`, `w_i = 1 - w_{i+1}`, all other weights 0.
    `x` is already in the bins' space (apply `symlog` first for symlog bins).

    Args:
      x: `[...]`.
      bins: `[K]`, strictly increasing, `K >= 2`.

    Returns:
      `[..., K]` float32 weights summing to 1 over the last axis.
    """
    chex.assert_rank(bins, 1)
    bins = _f32(bins)
    num_bins = bins.shape[0]
    x = jnp.clip(_f32(x), bins[0], bins[-1])
    # Index of the largest bin <= x, kept one below the last bin so that `above` exists.
    below = jnp.searchsorted(bins, x, side="right", method="compare_all") - 1
    below = jnp.clip(below, 0, num_bins - 2)
    above = below + 1
    b_below, b_above = bins[below], bins[above]
    w_above = (x - b_below) / (b_above - b_below)
    w_below = 1.0 - w_above
    return (
        jax.nn.one_hot(below, num_bins, dtype=jnp.float32) * w_below[..., None]
        + jax.nn.one_hot(above, num_bins, dtype=jnp.float32) * w_above[..., None]
    )  # (..., K)


@_named
def twohot_loss(logits: chex.Array, target: chex.Array, bins: chex.Array) -> chex.Array:
    """Symlog two-hot cross-entropy, `-sum_i twohot(symlog(sg(y)))_i log softmax(logits)_i`.

    Args:
      logits: `[..., K]`.
      target: `[...]`, in the original (not symlog) space; no gradient flows to it.
      bins: `[K]`, in symlog space.

    Returns:
      `[...]` float32.
    """
    chex.assert_rank(bins, 1)
    chex.assert_shape(target, logits.shape[:-1])
    chex.assert_axis_dimension(logits, -1, bins.shape[0])
    weights = twohot(symlog(sg(target)), bins)  # (..., K)
    return -jnp.sum(weights * jax.nn.log_softmax(_f32(logits), axis=-1), axis=-1)


@_named
def twohot_mean(logits: chex.Array, bins: chex.Array) -> chex.Array:
    """Decoded value of a two-hot head, `symexp(sum_i softmax(logits)_i b_i)`.

    As in DreamerV3 the sum pairs bin `i` with its mirror `K-1-i` (plus the middle bin for odd
    `K`), each pair as `p_h b_h + p_l b_l = ((p_h - p_l)(b_h - b_l) + (p_h + p_l)(b_h + b_l)) / 2`:
    both terms are exactly 0 for symmetric bins and a symmetric distribution, so zero logits
    decode to exactly 0.0 even where the compiler contracts `p_l b_l + p_h b_h` into an FMA.

    Args:
      logits: `[..., K]`.
      bins: `[K]`, in symlog space.

    Returns:
      `[...]` float32.
    """
    chex.assert_rank(bins, 1)
    chex.assert_axis_dimension(logits, -1, bins.shape[0])
    probs = jax.nn.softmax(_f32(logits), axis=-1)  # (..., K)
    bins = _f32(bins)
    num_bins = bins.shape[0]
    half = num_bins // 2
    p_lo, p_hi = probs[..., :half][..., ::-1], probs[..., num_bins - half :]  # (..., K // 2)
    b_lo, b_hi = bins[:half][::-1], bins[num_bins - half :]  # (K // 2,)
    pairs = 0.5 * ((p_hi - p_lo) * (b_hi - b_lo) + (p_hi + p_lo) * (b_hi + b_lo))
    mean = jnp.sum(pairs, axis=-1)
    if num_bins % 2:
        mean = mean + probs[..., half] * bins[half]
    return symexp(mean)


# ---------------------------------------------------------------------------------------------
# Categorical latents and the world-model losses.


@_named
def unimix_logits(logits: chex.Array, unimix: float = 0.01) -> chex.Array:
    """Logits of the uniform mixture `(1 - u) softmax(logits) + u / C` over the last axis.

    Returns `log` of the mixed probabilities (so `softmax` of the result is the mixture);
    `unimix == 0` returns `log_softmax(logits)`. Shape and leading axes are kept, float32.
    `unimix` is a Python float (configuration), not a traced value.
    """
    logits = _f32(logits)
    if unimix == 0.0:
        return jax.nn.log_softmax(logits, axis=-1)
    probs = jax.nn.softmax(logits, axis=-1)
    probs = (1.0 - unimix) * probs + unimix / logits.shape[-1]
    return jnp.log(probs)


@_named
def categorical_kl(logits_p: chex.Array, logits_q: chex.Array) -> chex.Array:
    """`KL(p || q) = sum_{l, c} p_{lc} (log p_{lc} - log q_{lc})`, `[..., L, C]` -> `[...]`.

    `L` categoricals of `C` classes each; float32, summed over latents and classes.
    """
    chex.assert_equal_shape([logits_p, logits_q])
    chex.assert_rank(logits_p, {*range(2, 10)})
    log_p = jax.nn.log_softmax(_f32(logits_p), axis=-1)
    log_q = jax.nn.log_softmax(_f32(logits_q), axis=-1)
    return jnp.sum(jnp.exp(log_p) * (log_p - log_q), axis=(-2, -1))


@_named
def kl_terms(post_logits: chex.Array, prior_logits: chex.Array) -> tuple[chex.Array, chex.Array]:
    """The raw dynamics and representation KLs (before free nats), each `[...]`.

    `dyn = KL(sg(post) || prior)` trains the prior; `rep = KL(post || sg(prior))` trains the
    posterior. Both have the same value; they differ in where the gradient goes.

    Args:
      post_logits: `[..., L, C]` posterior (encoder) logits.
      prior_logits: `[..., L, C]` prior (dynamics head) logits.
    """
    dyn_kl = categorical_kl(sg(post_logits), prior_logits)
    rep_kl = categorical_kl(post_logits, sg(prior_logits))
    return dyn_kl, rep_kl


@_named
def kl_loss(
    post_logits: chex.Array,
    prior_logits: chex.Array,
    dyn_scale: float = 0.5,
    rep_scale: float = 0.1,
    free_nats: float = 1.0,
) -> chex.Array:
    """`dyn_scale max(f, KL(sg(post) || prior)) + rep_scale max(f, KL(post || sg(prior)))`.

    Free nats `f` are applied per position, after summing over the latents.

    Args:
      post_logits: `[..., L, C]`.
      prior_logits: `[..., L, C]`.

    Returns:
      `[...]` float32 (e.g. `[B, T]`); the caller averages.
    """
    dyn_kl, rep_kl = kl_terms(post_logits, prior_logits)
    return dyn_scale * jnp.maximum(free_nats, dyn_kl) + rep_scale * jnp.maximum(free_nats, rep_kl)


@_named
def binary_cross_entropy(logits: chex.Array, targets: chex.Array) -> chex.Array:
    """Elementwise `-(y log sigmoid(x) + (1 - y) log sigmoid(-x))`, targets stop-gradient.

    `logits` and `targets` (in `[0, 1]`) are `[...]`; computed stably in float32 as
    `max(x, 0) - x y + log(1 + exp(-|x|))`.
    """
    chex.assert_equal_shape([logits, targets])
    x, y = _f32(logits), sg(_f32(targets))
    return jnp.maximum(x, 0.0) - x * y + jnp.log1p(jnp.exp(-jnp.abs(x)))


@_named
def reconstruction_loss(pred: chex.Array, target: chex.Array) -> chex.Array:
    """`sum_{h, w, c} (pred - sg(target))^2`, `[..., H, W, C]` -> `[...]` float32."""
    chex.assert_equal_shape([pred, target])
    chex.assert_rank(pred, {*range(3, 10)})
    return jnp.sum(jnp.square(_f32(pred) - sg(_f32(target))), axis=(-3, -2, -1))


# ---------------------------------------------------------------------------------------------
# Imagined returns and their weights.


@_named
def lambda_returns(
    rewards: chex.Array,
    continues: chex.Array,
    values: chex.Array,
    gamma: float,
    lambda_: float,
    unroll: int | bool = True,
) -> chex.Array:
    """TD(lambda) returns of an imagined trajectory, by a reverse scan.

    `R_H = v_H`, `R_t = r_{t+1} + gamma c_{t+1} ((1 - lambda) v_{t+1} + lambda R_{t+1})`
    for `t = 0 .. H-1`. `r_0` and `c_0` are not used.

    Args:
      rewards: `[H+1, ...]` `r_t`, the reward predicted at state `t`.
      continues: `[H+1, ...]` `c_t`, the continue flag (probability or mode) of state `t`.
      values: `[H+1, ...]` `v_t`, the critic's value of state `t`.
      gamma: discount.
      lambda_: the TD(lambda) mixing.
      unroll: `lax.scan`'s unroll. The default, the whole horizon, makes the returns one fused
        kernel instead of a device loop of H iterations (on an H100, 1.1 ms less per
        actor-critic step of the paper's H = 15); give a number for long horizons.

    Returns:
      `[H, ...]` float32, `R_0 .. R_{H-1}`.
    """
    chex.assert_equal_shape([rewards, continues, values])
    chex.assert_rank(rewards, {*range(1, 10)})
    r_t, c_t, v_t = _f32(rewards), _f32(continues), _f32(values)

    def step(ret_tp1, inputs):
        r_tp1, c_tp1, v_tp1 = inputs
        ret_t = r_tp1 + gamma * c_tp1 * ((1.0 - lambda_) * v_tp1 + lambda_ * ret_tp1)
        return ret_t, ret_t

    # R_H = v_H; the scan runs t = H-1 .. 0 over the inputs of step t+1.
    _, returns = jax.lax.scan(step, v_t[-1], (r_t[1:], c_t[1:], v_t[1:]), reverse=True,
                              unroll=unroll)
    return returns  # (H, ...)


@_named
def discount_weights(continues: chex.Array, gamma: float) -> chex.Array:
    """Loss weights of imagined steps, `w_t = prod_{i <= t} (gamma c_i) / gamma`, stop-gradient.

    `w_0 = c_0` (the real `1 - terminal` of the start state), `w_t = c_0 prod_{i=1}^t gamma c_i`.

    Args:
      continues: `[H+1, ...]`.

    Returns:
      `[H+1, ...]` float32.
    """
    chex.assert_rank(continues, {*range(1, 10)})
    return sg(jnp.cumprod(gamma * _f32(continues), axis=0) / gamma)


# ---------------------------------------------------------------------------------------------
# AC-CPC.


@_named
def infonce(
    queries: chex.Array, keys: chex.Array, valid: chex.Array | None = None
) -> tuple[chex.Array, chex.Array]:
    """InfoNCE with in-batch negatives and dot-product scores, in float32.

    `s_ij = q_i . k_j`, `loss_i = logsumexp_j s_ij - s_ii`, `accuracy_i = [argmax_j s_ij == i]`.
    No normalisation, no temperature; gradient flows to both queries and keys. The scores are
    float32 sums of exact products: of the inputs as given when both are 16-bit floats (for
    bfloat16 heads, a bfloat16 matmul with float32 accumulation), else of their float32 values.

    With a mask, `j` runs over the valid rows only: invalid keys are no negatives (excluded from
    the logsumexp and the argmax), and invalid rows get loss 0 and accuracy 0 (and no gradient),
    so `sum(loss) / sum(valid)` is the mean over the valid rows. This is the InfoNCE of the
    valid subset, computed at a fixed shape.

    Args:
      queries: `[N, D]` predictions; row `i`'s positive is `keys[i]`.
      keys: `[N, D]` targets; every other (valid) row is a negative for row `i`.
      valid: optional `[N]` bool, which rows take part; all of them when `None`.

    Returns:
      `(loss, accuracy)`, each `[N]` float32.
    """
    chex.assert_rank([queries, keys], 2)
    chex.assert_equal_shape([queries, keys])
    queries, keys = jnp.asarray(queries), jnp.asarray(keys)
    dtype = jnp.result_type(queries, keys)
    if jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).bits <= 16:
        # Products of 16-bit floats are exact in float32, so the inputs' own matmul accumulated
        # in float32 is as exact as one of their float32 copies (and runs on tensor cores).
        logits = jnp.matmul(queries, keys.T, preferred_element_type=jnp.float32)  # (N, N)
    else:
        logits = jnp.matmul(_f32(queries), _f32(keys).T, precision=jax.lax.Precision.HIGHEST)
    # s_ii picked by an elementwise mask (which fuses with the logsumexp), not by jnp.diagonal: a
    # gather whose gradient is a scatter into an N x N array of zeros.
    index = jnp.arange(logits.shape[0])
    positives = jnp.sum(jnp.where(index[:, None] == index[None, :], logits, 0.0), axis=-1)
    if valid is not None:
        chex.assert_shape(valid, logits.shape[:1])
        valid = jnp.asarray(valid, bool)
        # The lowest finite float rather than -inf keeps every row finite, even with no valid key.
        logits = jnp.where(valid[None, :], logits, jnp.finfo(jnp.float32).min)
    loss = jax.nn.logsumexp(logits, axis=-1) - positives
    accuracy = (jnp.argmax(logits, axis=-1) == index).astype(jnp.float32)
    if valid is not None:
        loss = jnp.where(valid, loss, 0.0)
        accuracy = jnp.where(valid, accuracy, 0.0)
    return loss, accuracy


def cpc_weights(num_steps: int, decay: float | None = 0.75) -> chex.Array:
    """Weights over the CPC steps, `w_k = decay^k / sum_j decay^j`, float32 `[num_steps]`.

    `decay=None` or `1.0` gives the uniform `1 / K` of the paper's equation; the default 0.75 is
    what the original code uses.
    """
    if decay is None:
        decay = 1.0
    weights = np.power(float(decay), np.arange(num_steps, dtype=np.float64))
    return jnp.asarray(weights / weights.sum(), dtype=jnp.float32)


@_named
def ac_cpc_loss(
    predictions: chex.Array,
    targets: chex.Array,
    weights: chex.Array,
) -> tuple[chex.Array, dict[str, chex.Array]]:
    """AC-CPC loss, `sum_k w_k mean_{b, t} InfoNCE_k`, one InfoNCE per step `k`.

    For step `k` the `N_k = B (T-k)` valid positions `t < T-k` are flattened into one batch:
    the positive of the prediction at `(b, t)` is the target at `(b, t)` (the representation of
    `z'_{b, t+k}`), every other valid position is a negative; positions `t >= T-k` are padding
    and take no part. All `K` steps are one batched `[K, B*T, B*T]` score matmul.

    Args:
      predictions: `[K, B, T, D]`, element `[k, b, t]` the step-`k` predictor output at `(b, t)`.
      targets: `[K, B, T, D]`, element `[k, b, t]` the step-`k` representation of `z'_{b, t+k}`.
      weights: `[K]`, e.g. `cpc_weights(K)`.

    Returns:
      `(loss, metrics)`: scalar float32 loss and `{"cpc_loss": [K], "cpc_accuracy": [K]}`, the
      mean InfoNCE and accuracy of each step over its `N_k` valid positions.

    Raises:
      TypeError: if `predictions` or `targets` is a list or tuple (one array per step) rather
        than the stacked `[K, B, T, D]` array.
      ValueError: if `weights` does not hold `K` values, or `T < K` (no valid position for step
        `K-1`).
      AssertionError: (chex) if the ranks are not 4, 4 and 1, or `predictions` and `targets`
        differ in shape.
    """
    for name, x in (("predictions", predictions), ("targets", targets)):
        if isinstance(x, (list, tuple)):
            raise TypeError(f"{name} must be one stacked [K, B, T, D] array (step k valid for "
                            f"t < T-k), not a {type(x).__name__} of per-step arrays")
    chex.assert_rank([predictions, targets, weights], [4, 4, 1])
    chex.assert_equal_shape([predictions, targets])
    K, B, T, D = predictions.shape
    if weights.shape[0] != K:
        raise ValueError(f"got {K} prediction steps and {weights.shape[0]} weights")
    if T < K:
        raise ValueError(f"T = {T} positions leave none for step k = {K - 1}; need T >= K = {K}")
    steps = np.arange(K)
    valid = np.arange(T)[None, :] < (T - steps)[:, None]  # (K, T): t < T - k
    valid = np.broadcast_to(valid[:, None, :], (K, B, T)).reshape(K, B * T)
    loss_k, accuracy_k = jax.vmap(infonce)(
        predictions.reshape(K, B * T, D), targets.reshape(K, B * T, D), valid
    )  # (K, B*T) each, 0 at the padding
    count = (B * (T - steps)).astype(np.float32)  # (K,) N_k
    cpc_loss = jnp.sum(loss_k, axis=-1) / count
    cpc_accuracy = jnp.sum(accuracy_k, axis=-1) / count
    loss = jnp.sum(_f32(weights) * cpc_loss)
    return loss, {"cpc_loss": cpc_loss, "cpc_accuracy": cpc_accuracy}


# ---------------------------------------------------------------------------------------------
# Actor-critic (DreamerV3).


@_named
def percentile_range(x: chex.Array, low: float = 5.0, high: float = 95.0) -> chex.Array:
    """`P_high(x) - P_low(x)` over all elements (linear interpolation), scalar float32."""
    x = _f32(x).reshape(-1)
    return jnp.percentile(x, high) - jnp.percentile(x, low)


@_named
def update_return_scale(
    scale: chex.Array,
    returns: chex.Array,
    decay: float = 0.99,
    low: float = 5.0,
    high: float = 95.0,
) -> chex.Array:
    """EMA of the returns' range, `S' = decay S + (1 - decay) (P_high(R) - P_low(R))`.

    Args:
      scale: scalar, the current `S`.
      returns: `[H, ...]` lambda returns (no gradient flows to them).

    Returns:
      scalar float32, the new `S`.
    """
    chex.assert_rank(scale, 0)
    return decay * _f32(scale) + (1.0 - decay) * percentile_range(sg(returns), low, high)


@_named
def normalized_advantage(returns: chex.Array, values: chex.Array, scale: chex.Array) -> chex.Array:
    """`A_t = sg((R_t - v_t) / max(1, S))`.

    Args:
      returns: `[H, ...]`.
      values: `[H, ...]` critic values of the same states.
      scale: scalar return scale `S`.

    Returns:
      `[H, ...]` float32.
    """
    chex.assert_equal_shape([returns, values])
    chex.assert_rank(scale, 0)
    return sg((_f32(returns) - _f32(values)) / jnp.maximum(1.0, _f32(scale)))


@_named
def reinforce_loss(
    log_prob: chex.Array,
    advantage: chex.Array,
    entropy: chex.Array,
    weights: chex.Array,
    entropy_scale: float = 3e-4,
) -> chex.Array:
    """`mean_t w_t (-sg(A_t) log pi(a_t | s_t) - eta H[pi(. | s_t)])`, scalar float32.

    Args:
      log_prob: `[H, ...]` log-probability of the imagined actions.
      advantage: `[H, ...]` (no gradient flows to it).
      entropy: `[H, ...]` policy entropy.
      weights: `[H, ...]` loss weights (no gradient flows to them).
      entropy_scale: `eta`.
    """
    chex.assert_equal_shape([log_prob, advantage, entropy, weights])
    loss = -sg(_f32(advantage)) * _f32(log_prob) - entropy_scale * _f32(entropy)
    return jnp.mean(sg(_f32(weights)) * loss)


@_named
def critic_loss(
    logits: chex.Array,
    returns: chex.Array,
    slow_values: chex.Array,
    weights: chex.Array,
    bins: chex.Array,
    slow_reg: float = 1.0,
) -> chex.Array:
    """`mean_t w_t (CE(v_t, sg(R_t)) + slow_reg CE(v_t, sg(v'_t)))`, scalar float32.

    `CE` is the symlog two-hot cross-entropy (`twohot_loss`) and `v'` the slow critic's value.

    Args:
      logits: `[H, ..., K]` critic logits.
      returns: `[H, ...]` lambda returns.
      slow_values: `[H, ...]` decoded values of the slow (EMA) critic.
      weights: `[H, ...]` loss weights (no gradient flows to them).
      bins: `[K]`.
    """
    chex.assert_equal_shape([returns, slow_values, weights])
    loss = twohot_loss(logits, returns, bins) + slow_reg * twohot_loss(logits, slow_values, bins)
    return jnp.mean(sg(_f32(weights)) * loss)
