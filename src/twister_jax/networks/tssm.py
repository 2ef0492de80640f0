"""The Transformer state-space model: action mixer, Transformer-XL relative attention, KV cache.

Token t is built from (z_{t-1}, a_{t-1}) by the action mixer and the Transformer maps it to h_t.
Each query attends to itself and the `context` previous tokens of the same episode. Positions
enter only through the distance between query and key (sinusoidal relative encodings projected
by a learned linear layer, with the global content bias u and position bias v of
Transformer-XL), so a token's output does not depend on its absolute time: the same code serves
the parallel masked pass over a replay window (`memory=None`) and the cached step of
imagination and acting (`memory` = the keys and values of the last `context` tokens), with the
same parameters and projections; only the attention's arithmetic differs (batched matmuls and a
one-hot lookup of the position scores in the differentiated pass, and slot by slot for the
step's single query, `_one_query_attention`).
"""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from twister_jax.networks.vision import dense_init, row_layer_norm
from twister_jax.types import KVCache

NEG_INF = -1e30


def sinusoid_encoding(distances: np.ndarray, width: int) -> np.ndarray:
    """[n] distances -> [n, width] encodings [sin(d w_i), cos(d w_i)], w_i = 10000^(-2i/width).
    """
    inv_freq = 1.0 / (10000.0 ** (np.arange(0, width, 2, dtype=np.float64) / width))
    angles = distances.astype(np.float64)[:, None] * inv_freq[None, :]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=-1).astype(np.float32)


def window_mask(is_first: jnp.ndarray, context: int) -> tuple[jnp.ndarray, np.ndarray]:
    """Attention mask and distances of the parallel pass over a window.

    Args:
      is_first: [B, T] bool; position 0 is treated as an episode start.
      context: previous tokens each query may see.
    Returns:
      mask [B, T, T] bool: key j is visible to query t iff t - context <= j <= t and both lie in the
        same episode; dist [T, T] int32: clip(t - j, 0, context).
    """
    T = is_first.shape[1]
    first = jnp.asarray(is_first).at[:, 0].set(True)
    episode = jnp.cumsum(first.astype(jnp.int32), axis=1)  # (B, T)
    t = np.arange(T)
    delta = t[:, None] - t[None, :]
    band = (delta >= 0) & (delta <= context)
    same = episode[:, :, None] == episode[:, None, :]
    return same & band[None], np.clip(delta, 0, context).astype(np.int32)


class DenseParams(nn.Module):
    """The float32 kernel [d_in, features] and bias [features] of an
    `nn.Dense(features, kernel_init=dense_init)` of the same name (the same parameter tree and
    initialisation), for a caller that extends them before the matmul."""

    features: int

    @nn.compact
    def __call__(self, d_in: int):
        kernel = self.param("kernel", dense_init, (d_in, self.features), jnp.float32)
        return kernel, self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)


class RelativeAttention(nn.Module):
    """Multi-head self-attention with Transformer-XL relative positions.

    score(t, j) = [(q_t + u) . k_j + (q_t + v) . R_{t-j}] / sqrt(d_head), R_d = W_r sinusoid(d).
    """

    width: int
    num_heads: int
    context: int
    dropout: float = 0.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, memory, mask, dist, deterministic: bool):
        """x [N, Tq, D]; memory None or (k, v) [N, M, heads, d_head] (then Tq = 1); mask
        [N, Tq, M + Tq] bool; dist [Tq, M + Tq] int32 in [0, context], a constant or traced (a
        ring buffer's slots).
        Returns (out [N, Tq, D], (k, v) of the new tokens)."""
        n, tq, d_in = x.shape
        heads, dh, c = self.num_heads, self.width // self.num_heads, self.context + 1
        kernel, bias = DenseParams(3 * self.width, name="qkv")(d_in)
        u = self.param("u", nn.initializers.zeros, (heads, dh))
        vb = self.param("v", nn.initializers.zeros, (heads, dh))
        rel = sinusoid_encoding(np.arange(c), self.width)  # (C+1, D)
        r = nn.Dense(self.width, use_bias=False, kernel_init=dense_init,
                     name="pos")(rel).reshape(c, heads, dh)
        # One matmul gives q + u, k, v and the position scores (q + v) . R_d of every distance:
        # with q = x W_q + b_q, (q + v) . R_d = x (W_q R_d) + (b_q + v) . R_d, so R folds into
        # extra columns of the kernel and the bias (from the parameters alone, on every call).
        wq = kernel[:, :self.width].reshape(d_in, heads, dh)
        bq = bias[:self.width].reshape(heads, dh)
        w_all = jnp.concatenate(
            [kernel, jnp.einsum("ihd,chd->ihc", wq, r).reshape(d_in, heads * c)], axis=1)
        b_all = jnp.concatenate([(bq + u).reshape(-1), bias[self.width:],
                                 jnp.einsum("hd,chd->hc", bq + vb, r).reshape(-1)])
        # The bias is added in float32, so that its gradient (a sum over all N x Tq rows, which
        # for the position columns cancels over the distances) is summed in float32 too.
        y = x.astype(self.dtype) @ w_all.astype(self.dtype)
        y = (y.astype(jnp.float32) + b_all).astype(self.dtype)
        qkv, by_dist = jnp.split(y, [3 * self.width], axis=-1)
        q_u, k, v = jnp.split(qkv.reshape(n, tq, 3 * heads, dh), 3, axis=2)  # (N, Tq, heads, dh)
        by_dist = by_dist.reshape(n, tq, heads, c).transpose(0, 2, 1, 3)  # (N, heads, Tq, C+1)
        new_kv = (k, v)
        if memory is None:
            content = jnp.einsum("nqhd,nkhd->nhqk", q_u, k)
            # The parallel pass is differentiated: a one-hot matmul, whose gradient is a matmul
            # too (a gather's is a scatter-add).
            onehot = jax.nn.one_hot(dist, c, dtype=by_dist.dtype)  # (Tq, Tk, C+1)
            position = jnp.einsum("nhqc,qkc->nhqk", by_dist, onehot)
            scores = (content + position).astype(jnp.float32) / np.sqrt(dh)
            scores = jnp.where(mask[:, None], scores, NEG_INF)
            weights = jax.nn.softmax(scores, axis=-1)
            weights = nn.Dropout(self.dropout)(weights, deterministic=deterministic)
            out = jnp.einsum("nhqk,nkhd->nqhd", weights.astype(self.dtype), v)
        else:
            # The cached step (imagination and acting, never differentiated), one query a
            # sequence: slot by slot, with the position scores picked by the ring buffer's
            # distances.
            if tq != 1:
                raise ValueError(f"the cached step takes one query per sequence, got {tq}")
            out = _one_query_attention(q_u[:, 0], k[:, 0], v[:, 0], memory, by_dist[:, :, 0],
                                       mask[:, 0], dist[0], dh)
        out = out.astype(self.dtype).reshape(n, tq, -1)
        out = nn.Dense(self.width, kernel_init=dense_init, dtype=self.dtype, name="out")(out)
        out = nn.Dropout(self.dropout)(out, deterministic=deterministic)
        return out, new_kv


def _one_query_attention(q, k, v, memory, by_dist, mask, dist, dh):
    """The cached step's attention of one query per sequence, slot by slot: the score of each
    of the M cached keys and the new one is its own product summed over d_head, and the softmax
    and the weighted sum of the values are elementwise over the M + 1 slots, so that no
    contraction of a single query goes through a batched matmul. q, k, v [N, heads, d_head];
    memory (k, v) [N, M, heads, d_head]; by_dist [N, heads, C+1] the position scores by
    distance; mask [N, M + 1] bool; dist [M + 1] int32. Returns [N, heads, d_head] float32."""
    f32 = jnp.float32
    m = memory[0].shape[1]
    keys = [memory[0][:, i] for i in range(m)] + [k]
    values = [memory[1][:, i] for i in range(m)] + [v]
    q = q.astype(f32)
    scores = []
    for i, key in enumerate(keys):
        position = jax.lax.dynamic_index_in_dim(by_dist, dist[i], axis=-1, keepdims=False)
        score = (jnp.sum(q * key.astype(f32), axis=-1) + position.astype(f32)) / np.sqrt(dh)
        scores.append(jnp.where(mask[:, i, None], score, NEG_INF))  # (N, heads)
    top = functools.reduce(jnp.maximum, scores)
    weights = [jnp.exp(score - top) for score in scores]
    total = functools.reduce(jnp.add, weights)
    return functools.reduce(jnp.add, [(w / total)[..., None] * value.astype(f32)
                                      for w, value in zip(weights, values, strict=True)])


class Block(nn.Module):
    """Post-LN Transformer block: x2 = LN(x + MHSA(x)); out = LN(x2 + FF(x2)), FF with ReLU."""

    width: int
    num_heads: int
    ff_dim: int
    context: int
    dropout: float = 0.0
    ln_eps: float = 1e-6
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x, memory, mask, dist, deterministic: bool):
        att, kv = RelativeAttention(self.width, self.num_heads, self.context, self.dropout,
                                    self.dtype, name="attention")(x, memory, mask, dist,
                                                                  deterministic)
        x = row_layer_norm(self.ln_eps)(x + att).astype(self.dtype)
        f = nn.relu(nn.Dense(self.ff_dim, kernel_init=dense_init, dtype=self.dtype)(x))
        f = nn.Dense(self.width, kernel_init=dense_init, dtype=self.dtype)(f)
        f = nn.Dropout(self.dropout)(f, deterministic=deterministic)
        x = row_layer_norm(self.ln_eps)(x + f).astype(self.dtype)
        return x, kv


class TSSM(nn.Module):
    """Action mixer, learned initial state and the stack of Transformer blocks.

    Methods (through `apply(..., method=...)` on the enclosing world model):
      `observe`: the parallel masked pass over [B, T] tokens, returning every layer's keys/values;
      `step`: one token for each of N sequences through a KV cache of the last `context` tokens.
    """

    latent_dim: int
    num_classes: int
    width: int
    num_blocks: int
    num_heads: int
    ff_dim: int
    context: int
    dropout: float = 0.0
    ln_eps: float = 1e-3
    transformer_ln_eps: float = 1e-6
    dtype: jnp.dtype = jnp.float32

    def setup(self):
        # Starts as the probabilities of uniform categoricals: a point inside the latent space,
        # whose mixer output has non-zero variance (an all-zero token makes every post-LN
        # LayerNorm's gradient explode at initialisation).
        self.initial_latent = self.param(
            "initial_latent", nn.initializers.constant(1.0 / self.num_classes), (self.latent_dim,))
        dense = lambda: nn.Dense(self.width, use_bias=False, kernel_init=dense_init,
                                 dtype=self.dtype)
        self.mix_in = dense()
        self.mix_ln_in = row_layer_norm(self.ln_eps)
        self.mix_out = dense()
        self.mix_ln_out = row_layer_norm(self.ln_eps)
        self.blocks = [
            Block(self.width, self.num_heads, self.ff_dim, self.context, self.dropout,
                  self.transformer_ln_eps, self.dtype, name=f"block_{i}")
            for i in range(self.num_blocks)
        ]

    def tokens(self, z_prev, a_prev, is_first):
        """Action mixer: concat(z_{t-1}, a_{t-1}) -> Linear -> LN -> SiLU -> Linear -> LN.

        z_prev [..., L*C], a_prev [..., A], is_first [...] bool -> tokens [..., D]. At an episode
        start the learned initial latent and a zero action replace (z_{t-1}, a_{t-1}).
        """
        first = is_first[..., None]
        z_in = jnp.where(first, self.initial_latent.astype(z_prev.dtype), z_prev)
        a_in = jnp.where(first, jnp.zeros_like(a_prev), a_prev)
        x = jnp.concatenate([z_in, a_in], axis=-1).astype(self.dtype)
        x = nn.silu(self.mix_ln_in(self.mix_in(x))).astype(self.dtype)
        return self.mix_ln_out(self.mix_out(x)).astype(self.dtype)

    def _blocks(self, x, memory_k, memory_v, mask, dist, deterministic):
        keys, values = [], []
        for i, block in enumerate(self.blocks):
            memory = None if memory_k is None else (memory_k[i], memory_v[i])
            x, (k, v) = block(x, memory, mask, dist, deterministic)
            keys.append(k)
            values.append(v)
        return x, jnp.stack(keys), jnp.stack(values)

    def observe(self, z_prev, a_prev, is_first, deterministic: bool = True):
        """Parallel pass over windows.

        Args:
          z_prev: [B, T, L*C] z_{t-1} (anything at t = 0 and episode starts: replaced).
          a_prev: [B, T, A] a_{t-1}.
          is_first: [B, T] bool; position 0 always counts as a start.
        Returns:
          h [B, T, D], keys and values [layers, B, T, heads, d_head] of every token.
        """
        first = jnp.asarray(is_first).at[:, 0].set(True)
        x = self.tokens(z_prev, a_prev, first)
        mask, dist = window_mask(first, self.context)
        return self._blocks(x, None, None, mask, dist, deterministic)

    def step(self, z_prev, a_prev, is_first, cache: KVCache):
        """One token for each of N sequences, attending to its cache and itself (no dropout).

        z_prev [N, L*C], a_prev [N, A], is_first [N] bool (an episode start clears the cache);
        cache: the keys/values [layers, N, context, heads, d_head] of the last `context` tokens
        in a ring buffer (see `KVCache`). Returns h [N, D] and the cache with this token written
        over the oldest one, in place when the old cache is donated or carried by a scan.
        """
        valid = cache.valid & ~is_first[:, None]
        x = self.tokens(z_prev, a_prev, is_first)[:, None]  # (N, 1, D)
        mask = jnp.concatenate([valid, jnp.ones_like(valid[:, :1])], axis=1)[:, None]
        # Slot `next` holds the token `context` steps back, slot next - 1 the previous one.
        age = self.context - jnp.mod(jnp.arange(self.context) - cache.next, self.context)
        dist = jnp.concatenate([age, jnp.zeros((1,), age.dtype)])[None]  # (1, context + 1)
        h, k, v = self._blocks(x, cache.k, cache.v, mask, dist, True)

        def write(buf, new):  # new [layers, N, 1, heads, d_head] into slot `next`
            return jax.lax.dynamic_update_slice_in_dim(buf, new.astype(buf.dtype), cache.next,
                                                       axis=2)

        new_valid = jax.lax.dynamic_update_slice_in_dim(
            valid, jnp.ones_like(valid[:, :1]), cache.next, axis=1)
        new = KVCache(write(cache.k, k), write(cache.v, v), new_valid,
                      jnp.mod(cache.next + 1, self.context).astype(jnp.int32))
        return h[:, 0], new
