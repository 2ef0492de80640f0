"""Convolutional encoder and decoder of 64x64 RGB observations (channels last).

The decoder's transposed convolutions (kernel 4, stride 2, padding 1) are computed as dense
2 x 2 convolutions with four times the output channels, followed by a depth-to-space
interleave of the four output phases (`StridedConvTranspose`), and each 2 x 2 convolution as
one matmul over the four shifted views of its input (`conv_patches`). The result and the
parameters (a `kernel` [4, 4, in, out] under the names `ConvTranspose_i`) are those of
`nn.ConvTranspose`. As cuDNN convolutions in bfloat16 on an H200, the decoder's forward and
backward passes took 6.7 ms of a 12.9 ms world-model update, 3.9 ms of it the input gradient of
its last layer; as matmuls, 2.1 ms. The encoder's first layer, with its 3 input channels, is one
patch matmul on the space-to-depth view of its input (`StridedConv`; cuDNN ran its forward pass
in a generic kernel, 0.41 ms on an H200); its other layers keep `nn.Conv`, whose patches were
slower to gather than cuDNN's convolutions (experiments/README.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

# Hidden weights: truncated normal, fan-average (the original's initialiser).
dense_init = nn.initializers.variance_scaling(1.0, "fan_avg", "truncated_normal")


def row_layer_norm(eps: float) -> nn.LayerNorm:
    """The LayerNorm of the MLP heads and the TSSM (rows of 512 features at the paper's sizes):
    float32, with the variance as the mean of squared deviations from the mean (two passes)
    rather than E[x^2] - E[x]^2. Besides being the more accurate form in floating point, it let
    XLA fuse those norms into fewer GPU kernels: on an H100 the actor-critic step ran 1,116
    kernels instead of 1,458, and the two steps' busy time fell by 0.44 ms
    (experiments/README.md). The convolutional layers keep the one-pass form: with every
    LayerNorm in two passes, theirs included, the world-model step's kernels took 0.8 ms more
    on an H200 (an earlier version, with cuDNN's decoder), which points at theirs.
    """
    return nn.LayerNorm(epsilon=eps, use_fast_variance=False, dtype=jnp.float32)


def conv_patches(x: jnp.ndarray, kernel: jnp.ndarray, stride: int = 1) -> jnp.ndarray:
    """VALID convolution of x [N, H, W, C] with kernel [kh, kw, C, O] (NHWC x HWIO, as
    `lax.conv_general_dilated`), computed as one matmul: the kh * kw strided views of the
    input, concatenated over channels in the kernel's (row, column, channel) order, times the
    kernel reshaped to [kh * kw * C, O]. Its gradients are a matmul and a sum of padded views.
    """
    kh, kw, c, o = kernel.shape
    if x.shape[-1] != c:
        raise ValueError(f"input has {x.shape[-1]} channels, the kernel {c}")
    ho, wo = (x.shape[1] - kh) // stride + 1, (x.shape[2] - kw) // stride + 1
    views = [x[:, i:i + stride * (ho - 1) + 1:stride, j:j + stride * (wo - 1) + 1:stride]
             for i in range(kh) for j in range(kw)]
    patches = jnp.concatenate(views, axis=-1)  # [N, Ho, Wo, kh * kw * C]
    return jnp.dot(patches, kernel.reshape(kh * kw * c, o))


class StridedConv(nn.Module):
    """`nn.Conv(features, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)), use_bias=False)`,
    [N, H, W, C] -> [N, floor(H / 2), floor(W / 2), features], as one patch matmul.

    Kernel row 2t + p (t, p in {0, 1}) meets padded input row 2(i + t) + p at output row i: on
    the padded input's space-to-depth view [N, H' / 2, W' / 2, 4 C] (channels in (p, q, c)
    order) the convolution is a 2 x 2 one with stride 1, whose patches are four shifted views.
    The encoder's first layer uses it: with 3 input channels cuDNN's convolution runs there in
    a generic, slow kernel.
    """

    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        n, h, w, c = x.shape
        f = self.features
        kernel = self.param("kernel", dense_init, (4, 4, c, f))
        ho, wo = h // 2, w // 2
        # Padding 1 on each side, and one more row or column at the end of an odd size (past
        # the last output's window), so that the space-to-depth view divides evenly.
        x = jnp.pad(x.astype(self.dtype), ((0, 0), (1, 1 + h % 2), (1, 1 + w % 2), (0, 0)))
        hp, wp = x.shape[1] // 2, x.shape[2] // 2
        x = x.reshape(n, hp, 2, wp, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(n, hp, wp, 4 * c)
        k = kernel.reshape(2, 2, 2, 2, c, f).transpose(0, 2, 1, 3, 4, 5)  # (t, u, p, q, c, f)
        out = conv_patches(x, k.reshape(2, 2, 4 * c, f).astype(self.dtype))
        return out[:, :ho, :wo]


class StridedConvTranspose(nn.Module):
    """`nn.ConvTranspose(features, (4, 4), strides=(2, 2), padding=2)` (PyTorch's
    `ConvTranspose2d(k=4, s=2, p=1)`), [N, H, W, C] -> [N, 2H, 2W, features].

    Output row 2i + a (phase a in {0, 1}) sums input rows i - 1 + a + t with kernel row
    2t + a, t in {0, 1}: one 2 x 2 convolution of the input padded by 1 gives all four phases
    (a, b) as 4 * features channels at [N, H + 1, W + 1], and phase (a, b) of output (i, j)
    is its value at (i + a, j + b).
    """

    features: int
    use_bias: bool = False
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        n, h, w, c = x.shape
        f = self.features
        kernel = self.param("kernel", dense_init, (4, 4, c, f))
        x = jnp.pad(x.astype(self.dtype), ((0, 0), (1, 1), (1, 1), (0, 0)))
        k = kernel.reshape(2, 2, 2, 2, c, f).transpose(0, 2, 4, 1, 3, 5)  # (t, t', c, a, b, f)
        out = conv_patches(x, k.reshape(2, 2, c, 4 * f).astype(self.dtype))
        out = out.reshape(n, h + 1, w + 1, 2, 2, f)
        rows = [jnp.stack([out[:, a:a + h, b:b + w, a, b] for b in (0, 1)], axis=3)
                for a in (0, 1)]  # each [N, H, W, 2 (b), f]
        y = jnp.stack(rows, axis=2).reshape(n, 2 * h, 2 * w, f)  # (N, H, a, W, b, f)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (f,)).astype(self.dtype)
        return y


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
        for i, ch in enumerate(self.channels):
            if i == 0:
                x = StridedConv(ch, self.dtype, name="Conv_0")(x)
            else:
                x = nn.Conv(ch, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)),
                            use_bias=False, kernel_init=dense_init, dtype=self.dtype,
                            name=f"Conv_{i}")(x)
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=jnp.float32)(x)
            x = nn.silu(x).astype(self.dtype)
        x = x.reshape((x.shape[0], -1))  # (N, 4096)
        x = nn.Dense(self.out_dim, kernel_init=dense_init, dtype=self.dtype)(x)
        return x.reshape(lead + (self.out_dim,)).astype(jnp.float32)


class Decoder(nn.Module):
    """z_t [..., L * C] -> reconstruction [..., 64, 64, 3] on the [-0.5, 0.5] pixel scale.

    Linear -> 4 x 4 x 256, then transposed convolutions (kernel 4, stride 2, padding 1;
    `StridedConvTranspose`) with LayerNorm + SiLU, 4 -> 8 -> 16 -> 32, and a last one (with a
    bias) to 3 channels at 64 x 64.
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
        for i, ch in enumerate(chans[1:]):
            x = StridedConvTranspose(ch, False, self.dtype, name=f"ConvTranspose_{i}")(x)
            x = nn.LayerNorm(epsilon=self.ln_eps, dtype=jnp.float32)(x)
            x = nn.silu(x).astype(self.dtype)
        x = StridedConvTranspose(3, True, self.dtype, name=f"ConvTranspose_{len(chans) - 1}")(x)
        return x.reshape(lead + x.shape[1:]).astype(jnp.float32)
