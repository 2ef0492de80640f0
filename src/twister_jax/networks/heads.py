"""MLP heads: reward, continue, actor, critic, and the AC-CPC predictor / representation pairs."""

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


class CPCHead(nn.Module):
    """Linear -> ELU -> Linear -> ELU, with biases and no norm: an AC-CPC predictor or
    representation head."""

    units: int = 512
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        x = nn.elu(nn.Dense(self.units, dtype=self.dtype)(x.astype(self.dtype)))
        x = nn.elu(nn.Dense(self.units, dtype=self.dtype)(x))
        return x.astype(jnp.float32)
