"""MLP heads: reward, continue, actor, critic, and the AC-CPC predictor / representation heads."""

from __future__ import annotations

import flax.linen as nn
import jax.numpy as jnp

from twister_jax.networks.vision import dense_init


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
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=jnp.float32)(x)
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
    Per head the parameters are `kernel1_k`, `bias1_k`, `kernel2_k` and `bias2_k`.

    x [..., F], extra [..., (K-1) * extra_step] (only when `extra_step > 0`)
    -> [K, ..., units] float32, element `k` the output of head `k`.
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

        # First layer: x against every head's first F rows in one matmul, plus the extra inputs
        # against the remaining rows, zero-padded to (K-1) * step (so head k sees k blocks).
        # Both parts are summed in float32 and rounded once, as one matmul of [x, extra] would.
        w1_x = jnp.stack([w[:F] for w in w1]).astype(dtype)  # (K, F, U)
        h = jnp.einsum("...f,kfu->...ku", x.astype(dtype), w1_x,
                       preferred_element_type=jnp.float32)  # (..., K, U)
        if extra_dim:
            w1_extra = jnp.stack([jnp.pad(w[F:], ((0, (K - 1 - k) * step), (0, 0)))
                                  for k, w in enumerate(w1)]).astype(dtype)  # (K, (K-1) step, U)
            h = h + jnp.einsum("...j,kju->...ku", extra.astype(dtype), w1_extra,
                               preferred_element_type=jnp.float32)
        h = nn.elu(h.astype(dtype) + jnp.stack(b1).astype(dtype))
        # Second layer: one matmul batched over the heads, head axis first.
        h = jnp.einsum("...ku,kuv->k...v", h, jnp.stack(w2).astype(dtype))  # (K, ..., U)
        b2 = jnp.stack(b2).astype(dtype).reshape((K,) + (1,) * (h.ndim - 2) + (U,))
        return nn.elu(h + b2).astype(jnp.float32)
