"""Random resized crops for the augmented views of AC-CPC, as pure array functions.

Coordinates are continuous pixel coordinates: pixel `i` covers `[i, i+1)` and its centre is at
`i + 0.5`. A crop `(top, left, height, width)` is the rectangle
`[top, top + height) x [left, left + width)`, which need not be aligned to pixels.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def _sample_positions(start: chex.Array, length: chex.Array, size_in: int, size_out: int):
    """Source indices and weights of linear interpolation along one axis.

    Output pixel `i` samples the source at the continuous index
    `y_i = start + (i + 0.5) length / size_out - 0.5` (pixel centre to pixel centre), clipped to
    `[0, size_in - 1]` (edge pixels are repeated). Returns `(i0, i1, w1)`, each `[size_out]`, with
    `value = (1 - w1) x[i0] + w1 x[i1]`.
    """
    centres = jnp.arange(size_out, dtype=jnp.float32) + 0.5
    y = start + centres * (length / size_out) - 0.5
    y = jnp.clip(y, 0.0, size_in - 1.0)
    i0 = jnp.floor(y)
    w1 = y - i0
    i0 = i0.astype(jnp.int32)
    i1 = jnp.minimum(i0 + 1, size_in - 1)
    return i0, i1, w1


def crop_and_resize(
    image: chex.Array,
    top: chex.Array,
    left: chex.Array,
    height: chex.Array,
    width: chex.Array,
    size: tuple[int, int] | None = None,
) -> chex.Array:
    """Bilinear resampling of the crop `[top, top+height) x [left, left+width)` of one image.

    Output pixel `(i, j)` of an `out_h x out_w` result takes the bilinear interpolation of the
    source at `(top + (i + 0.5) height / out_h - 0.5, left + (j + 0.5) width / out_w - 0.5)`,
    with source coordinates clipped to the image (edge pixels repeated). The full crop
    `(0, 0, H, W)` at the input size returns the image unchanged.

    Args:
      image: `[H, W, C]`, uint8 or float.
      top, left, height, width: scalars in pixels (float, not necessarily integral).
      size: `(out_h, out_w)`, the input's `(H, W)` by default.

    Returns:
      `[out_h, out_w, C]` float32, in the input's value range.
    """
    chex.assert_rank(image, 3)
    in_h, in_w = image.shape[0], image.shape[1]
    out_h, out_w = (in_h, in_w) if size is None else size
    image = image.astype(jnp.float32)
    y0, y1, wy = _sample_positions(jnp.float32(top), jnp.float32(height), in_h, out_h)
    x0, x1, wx = _sample_positions(jnp.float32(left), jnp.float32(width), in_w, out_w)
    rows = (1.0 - wy)[:, None, None] * image[y0] + wy[:, None, None] * image[y1]  # (out_h, W, C)
    return (1.0 - wx)[None, :, None] * rows[:, x0] + wx[None, :, None] * rows[:, x1]


def random_resized_crop(
    key: chex.PRNGKey,
    images: chex.Array,
    scale: tuple[float, float] = (0.25, 1.0),
    ratio: tuple[float, float] = (3.0 / 4.0, 4.0 / 3.0),
    tries: int = 10,
) -> chex.Array:
    """Random resized crop of each image, resampled back to its size, independently per image.

    Per image: area fraction `s ~ U(scale)`, aspect ratio `r = exp(u)` with
    `u ~ U(log ratio[0], log ratio[1])`, crop size `h = H sqrt(s / r)`, `w = W sqrt(s r)`
    (continuous, not rounded). A draw whose crop does not fit in the image is redrawn: the crop is
    the first of `tries` independent draws that fits, or the whole image if none does, as in
    torchvision's `RandomResizedCrop` (clipped to the image instead, the 17.5 % of the default
    ranges' draws that do not fit would be crops of the full height or width, smaller than
    drawn). Offsets `top ~ U(0, H - h)`,
    `left ~ U(0, W - w)`, then `crop_and_resize` to `H x W` (bilinear, at pixel centres).

    Args:
      key: PRNG key.
      images: `[..., H, W, C]`, uint8 or float.
      scale: `(low, high)`, range of the crop's area as a fraction of the image's.
      ratio: `(low, high)`, range of the crop's aspect ratio `width / height` (relative to the
        image's). Both may be Python floats or traced scalars.
      tries: draws of `(s, r)` per image before falling back to the whole image (static).

    Returns:
      `[..., H, W, C]` float32, in the input's value range (the caller casts or rescales).
    """
    chex.assert_rank(images, {*range(3, 10)})
    if not isinstance(tries, int) or tries < 1:
        raise ValueError(f"tries must be a positive int, got {tries!r}")
    *lead, in_h, in_w, channels = images.shape
    flat = images.reshape((-1, in_h, in_w, channels))  # (N, H, W, C)
    num = flat.shape[0]
    key_s, key_r, key_y, key_x = jax.random.split(key, 4)
    scale = jnp.asarray(scale, jnp.float32)
    log_ratio = jnp.log(jnp.asarray(ratio, jnp.float32))
    s = jax.random.uniform(key_s, (tries, num), minval=scale[0], maxval=scale[1])
    r = jnp.exp(jax.random.uniform(key_r, (tries, num), minval=log_ratio[0],
                                   maxval=log_ratio[1]))
    fits = (s / r <= 1.0) & (s * r <= 1.0)  # h <= H and w <= W
    first = jnp.argmax(fits, axis=0)  # the first draw that fits (0 when none does)
    pick = lambda x: jnp.where(fits.any(axis=0), jnp.take_along_axis(x, first[None], 0)[0], 1.0)
    s, r = pick(s), pick(r)
    height = jnp.minimum(in_h * jnp.sqrt(s / r), in_h)  # the minimum only absorbs rounding
    width = jnp.minimum(in_w * jnp.sqrt(s * r), in_w)
    top = jax.random.uniform(key_y, (num,)) * (in_h - height)
    left = jax.random.uniform(key_x, (num,)) * (in_w - width)
    crops = jax.vmap(crop_and_resize)(flat, top, left, height, width)  # (N, H, W, C)
    return crops.reshape((*lead, in_h, in_w, channels))
