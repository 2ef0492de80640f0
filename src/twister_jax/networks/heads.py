"""MLP heads: reward, continue, actor, critic, and the AC-CPC predictor / representation heads."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from twister_jax.networks.vision import dense_init, row_layer_norm


class MLP(nn.Module):
    """`layers` x (Linear without bias -> LayerNorm -> SiLU), then a Linear output with bias.

    x [..., in] -> [..., out_dim]. `zero_out` zero-initialises the output layer (reward and
    critic heads, so that their first predictions are exactly 0).
    """

    out_dim: int
    units: int = 512
    layers: int = 2
    zero_out: bool = False
    ln_eps: float = 1e-3
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        x = x.astype(self.dtype)
        for _ in range(self.layers):
            x = nn.Dense(self.units, use_bias=False, kernel_init=dense_init, dtype=self.dtype)(x)
            x = row_layer_norm(self.ln_eps)(x)
            x = nn.silu(x).astype(self.dtype)
        out_init = nn.initializers.zeros if self.zero_out else dense_init
        x = nn.Dense(self.out_dim, kernel_init=out_init, dtype=self.dtype)(x)
        return x.astype(jnp.float32)


class CPCHeads(nn.Module):
    """K = `num_heads` AC-CPC heads `h_k(x) = ELU(ELU(x_k W1_k + b1_k) W2_k + b2_k)`, with biases
    and no norm, computed together as batched matmuls.

    Head `k`'s input `x_k = [x, extra[..., :k * extra_step]]` is `x` followed by the first `k`
    blocks of `extra` (the predictors' future actions `a_t .. a_{t+k-1}`), so its first kernel
    `W1_k` is `[F + k * extra_step, units]`: the same parameters, initialisers (LeCun-normal
    kernels, zero biases) and maths as `K` separate `nn.Dense -> ELU -> nn.Dense -> ELU` stacks.
    Per head the parameters are `kernel1_k`, `bias1_k`, `kernel2_k` and `bias2_k`; the first
    layer is one matmul of `[x, extra]` against the `W1_k` zero-padded to a common height, the
    second one matmul batched over the heads.

    x [..., F], extra [..., (K-1) * extra_step] (only when `extra_step > 0`)
    -> [K, ..., units] in the compute dtype, element `k` the output of head `k` (in bfloat16
    they go to InfoNCE as they are: its scores of 16-bit inputs are exact products).
    """

    num_heads: int
    units: int = 512
    extra_step: int = 0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray, extra: jnp.ndarray | None = None) -> jnp.ndarray:
        K, U, step = self.num_heads, self.units, self.extra_step
        extra_dim = 0 if extra is None else extra.shape[-1]
        if extra_dim != (K - 1) * step:
            raise ValueError(f"{K} heads with extra_step={step} need extra [..., "
                             f"{(K - 1) * step}], got {None if extra is None else extra.shape}")
        F = x.shape[-1]
        kernel_init, bias_init = nn.initializers.lecun_normal(), nn.initializers.zeros
        w1 = [self.param(f"kernel1_{k}", kernel_init, (F + k * step, U)) for k in range(K)]
        b1 = [self.param(f"bias1_{k}", bias_init, (U,)) for k in range(K)]
        w2 = [self.param(f"kernel2_{k}", kernel_init, (U, U)) for k in range(K)]
        b2 = [self.param(f"bias2_{k}", bias_init, (U,)) for k in range(K)]
        dtype = self.dtype

        # First layer: one matmul of [x, extra] against every head's W1_k, zero-padded to
        # F + (K-1) * step rows so that head k sees only its first k blocks of extra (the padding
        # is no parameter and gets no gradient). In the compute dtype, forward and backward, with
        # the one rounding of K `nn.Dense(dtype=dtype)` layers of the concatenated inputs.
        rows = F + (K - 1) * step
        inputs = x.astype(dtype)
        if extra is not None:
            inputs = jnp.concatenate([inputs, extra.astype(dtype)], axis=-1)  # (..., rows)
        w1 = jnp.stack([jnp.pad(w, ((0, rows - w.shape[0]), (0, 0))) for w in w1])  # (K, rows, U)
        h = jnp.einsum("...f,kfu->...ku", inputs, w1.astype(dtype))  # (..., K, U)
        h = nn.elu(h + jnp.stack(b1).astype(dtype))
        # Second layer: one matmul batched over the heads, head axis first.
        h = jnp.einsum("...ku,kuv->k...v", h, jnp.stack(w2).astype(dtype))  # (K, ..., U)
        b2 = jnp.stack(b2).astype(dtype).reshape((K,) + (1,) * (h.ndim - 2) + (U,))
        return nn.elu(h + b2)
