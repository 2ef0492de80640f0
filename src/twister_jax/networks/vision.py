"""Convolutional encoder and decoder of 64x64 RGB observations (channels last)."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

# Hidden weights: truncated normal, fan-average (the original's initialiser).
dense_init = nn.initializers.variance_scaling(1.0, "fan_avg", "truncated_normal")


def preprocess_obs(obs: jnp.ndarray, dtype=jnp.float32) -> jnp.ndarray:
    """uint8 pixels in [0, 255] -> floats in [-0.5, 0.5]."""
    return (obs.astype(jnp.float32) / 255.0 - 0.5).astype(dtype)


class Encoder(nn.Module):
    """o_t [..., 64, 64, 3] uint8 -> logits [..., L * C] (before unimix).

    Four convolutions (kernel 4, stride 2, padding 1, no bias), each followed by a LayerNorm over
    channels (float32) and SiLU: 64 -> 32 -> 16 -> 8 -> 4; flatten 4 * 4 * 256 = 4096 -> Linear.
    """

    channels: Sequence[int]
    out_dim: int
    ln_eps: float = 1e-3
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> jnp.ndarray:
        lead = obs.shape[:-3]
        x = preprocess_obs(obs, self.dtype).reshape((-1,) + obs.shape[-3:])
        for ch in self.channels:
            x = nn.Conv(ch, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)), use_bias=False,
                        kernel_init=dense_init, dtype=self.dtype)(x)
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=jnp.float32)(x)
            x = nn.silu(x).astype(self.dtype)
        x = x.reshape((x.shape[0], -1))  # (N, 4096)
        x = nn.Dense(self.out_dim, kernel_init=dense_init, dtype=self.dtype)(x)
        return x.reshape(lead + (self.out_dim,)).astype(jnp.float32)


class Decoder(nn.Module):
    """z_t [..., L * C] -> reconstruction [..., 64, 64, 3] on the [-0.5, 0.5] pixel scale.

    Linear -> 4 x 4 x 256, then transposed convolutions (kernel 4, stride 2, padding 1) with
    LayerNorm + SiLU, 4 -> 8 -> 16 -> 32, and a last one to 3 channels at 64 x 64.
    """

    channels: Sequence[int]
    image_size: int = 64
    ln_eps: float = 1e-3
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, z: jnp.ndarray) -> jnp.ndarray:
        lead = z.shape[:-1]
        chans = list(self.channels)[::-1]  # (256, 128, 64, 32)
        base = self.image_size // 2 ** len(chans)
        x = z.reshape((-1, z.shape[-1])).astype(self.dtype)
        x = nn.Dense(base * base * chans[0], kernel_init=dense_init, dtype=self.dtype)(x)
        x = x.reshape((-1, base, base, chans[0]))  # (N, 4, 4, 256)
        # PyTorch's ConvTranspose2d(k=4, s=2, p=1) is a dilated convolution padded by k - 1 - p.
        pad = ((2, 2), (2, 2))
        for ch in chans[1:]:
            x = nn.ConvTranspose(ch, (4, 4), strides=(2, 2), padding=pad, use_bias=False,
                                 kernel_init=dense_init, dtype=self.dtype)(x)
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=jnp.float32)(x)
            x = nn.silu(x).astype(self.dtype)
        x = nn.ConvTranspose(3, (4, 4), strides=(2, 2), padding=pad, kernel_init=dense_init,
                             dtype=self.dtype)(x)
        return x.reshape(lead + x.shape[1:]).astype(jnp.float32)
