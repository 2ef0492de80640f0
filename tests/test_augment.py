"""Checks of `twister_jax.augment` against a NumPy bilinear reference and hand values."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from twister_jax import augment

VARIANTS = pytest.mark.parametrize("variant", [jax.jit, lambda f: f], ids=["jit", "nojit"])


def np_crop_and_resize(image, top, left, height, width, out_h, out_w):
    """Per-pixel bilinear sampling at pixel centres, float64, edge pixels repeated."""
    image = np.asarray(image, np.float64)
    in_h, in_w, _ = image.shape
    out = np.zeros((out_h, out_w, image.shape[2]))
    for i in range(out_h):
        y = min(max(top + (i + 0.5) * height / out_h - 0.5, 0.0), in_h - 1.0)
        y0 = int(np.floor(y))
        y1, wy = min(y0 + 1, in_h - 1), y - y0
        for j in range(out_w):
            x = min(max(left + (j + 0.5) * width / out_w - 0.5, 0.0), in_w - 1.0)
            x0 = int(np.floor(x))
            x1, wx = min(x0 + 1, in_w - 1), x - x0
            out[i, j] = (
                (1 - wy) * (1 - wx) * image[y0, x0]
                + (1 - wy) * wx * image[y0, x1]
                + wy * (1 - wx) * image[y1, x0]
                + wy * wx * image[y1, x1]
            )
    return out


# jax.image's linear (triangle-kernel) scale-and-translate, an independent reference.
_jax_resample = jax.jit(
    lambda image, scale, translation: jax.image.scale_and_translate(
        image, (16, 12, 3), (0, 1), scale, translation, method="linear", antialias=False
    )
)


def _ramp(height, width):
    """image[y, x] = (y, x, y + x), float32: bilinear sampling of it is exact."""
    ys, xs = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    return np.stack([ys, xs, ys + xs], axis=-1).astype(np.float32)


def _image(shape, seed=0):
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


@VARIANTS
def test_full_crop_is_identity(variant):
    images = _image((2, 3, 16, 12, 3))
    got = variant(augment.random_resized_crop)(jax.random.key(0), images, (1.0, 1.0), (1.0, 1.0))
    assert got.shape == images.shape and got.dtype == jnp.float32
    np.testing.assert_allclose(got, images.astype(np.float32), atol=1e-5, rtol=0)


@VARIANTS
@pytest.mark.parametrize(
    "crop", [(2.3, 1.7, 9.4, 7.9), (0.0, 0.0, 4.0, 4.0), (0.1, 5.5, 15.9, 6.5)]
)
def test_crop_and_resize_matches_numpy(variant, crop):
    image = _image((16, 12, 3), seed=1)
    got = variant(augment.crop_and_resize)(image, *crop)
    assert got.shape == (16, 12, 3) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, np_crop_and_resize(image, *crop, 16, 12), atol=1e-3)
    # The same sampling as jax.image's scale-and-translate.
    top, left, height, width = crop
    scale = jnp.array([16 / height, 12 / width])
    ref = _jax_resample(image.astype(np.float32), scale, -jnp.array([top, left]) * scale)
    np.testing.assert_allclose(got, ref, atol=1e-3)


def test_crop_and_resize_hand_values():
    image = _image((16, 16, 3), seed=2)
    # An aligned 8x8 crop at its own size samples exactly the pixels image[4:12, 2:10].
    got = jax.jit(augment.crop_and_resize, static_argnames="size")(
        image, 4.0, 2.0, 8.0, 8.0, size=(8, 8)
    )
    np.testing.assert_array_equal(got, image[4:12, 2:10].astype(np.float32))
    # Half a pixel of shift averages neighbouring pixels: y = 0.5 + i.
    got = jax.jit(augment.crop_and_resize, static_argnames="size")(
        image, 0.5, 0.0, 15.0, 16.0, size=(15, 16)
    )
    want = (image[:-1].astype(np.float64) + image[1:]) / 2
    np.testing.assert_allclose(got, want, atol=1e-4)


@VARIANTS
@pytest.mark.parametrize("area, aspect", [(0.25, 1.0), (0.5, 4 / 3), (0.4, 3 / 4)])
def test_crop_size_follows_scale_and_ratio(variant, area, aspect):
    # On ramps image[y, x] = (y, x) bilinear sampling is exact, so the output's slope along
    # each axis is crop_size / image_size: height = H sqrt(s / r), width = W sqrt(s r).
    height, width = 16, 12
    ramp = _ramp(height, width)
    images = np.broadcast_to(ramp, (2, 3, height, width, 3))
    crop = variant(augment.random_resized_crop)
    got = np.asarray(crop(jax.random.key(1), images, (area, area), (aspect, aspect)))
    # Interior rows/columns, away from any clipped edge sample.
    dy = np.diff(got[..., 4:-4, :, 0], axis=-2)
    dx = np.diff(got[..., :, 4:-4, 1], axis=-1)
    np.testing.assert_allclose(dy, np.sqrt(area / aspect), atol=1e-4)
    np.testing.assert_allclose(dx, np.sqrt(area * aspect), atol=1e-4)
    # Offsets are independent per image and keep the crop inside: first row's centre sample.
    top = got[..., 0, 0, 0].reshape(-1)
    assert len(np.unique(np.round(top, 3))) == 6
    assert np.all(got[..., 0] >= 0.0) and np.all(got[..., 0] <= height - 1)
    assert np.all(got[..., 1] >= 0.0) and np.all(got[..., 1] <= width - 1)


@VARIANTS
def test_crops_that_do_not_fit_are_drawn_again(variant):
    # Slopes on ramps give each crop's size: dy = h / H = sqrt(s / r), dx = w / W = sqrt(s r).
    # With the default ranges 17.5 % of single draws do not fit (NumPy, 1e6 draws); clipped to
    # the image, each would span its full height or width. Redrawn, no crop does (none of 400
    # falls back: 0.175^10 per image), and every area and aspect ratio is in its range.
    height, width = 16, 12
    ramp = _ramp(height, width)
    images = np.broadcast_to(ramp, (400, height, width, 3))
    crop = variant(augment.random_resized_crop)
    got = np.asarray(crop(jax.random.key(5), images))
    dy = got[:, 8, 0, 0] - got[:, 7, 0, 0]  # interior rows and columns: no clipped samples
    dx = got[:, 0, 6, 1] - got[:, 0, 5, 1]
    assert np.all(np.maximum(dy, dx) < 0.999)
    area, aspect = dy * dx, dx / dy
    assert np.all(area >= 0.25 - 1e-4) and np.all(area <= 1.0 + 1e-4)
    assert np.all(aspect >= 3 / 4 - 1e-4) and np.all(aspect <= 4 / 3 + 1e-4)
    assert area.max() > 0.9 and area.min() < 0.3  # the whole range is drawn
    # No draw can fit (every crop of area 1 and aspect 2 is wider than the image): the whole image.
    whole = np.asarray(crop(jax.random.key(6), images[:4], (1.0, 1.0), (2.0, 2.0)))
    np.testing.assert_allclose(whole, images[:4], atol=1e-4)


@pytest.mark.parametrize("tries", [0, 1.5])
def test_random_resized_crop_rejects_bad_tries(tries):
    with pytest.raises(ValueError, match="tries"):
        augment.random_resized_crop(jax.random.key(0), np.zeros((1, 8, 8, 3)), tries=tries)


def test_random_resized_crop_independent_and_deterministic():
    images = np.broadcast_to(_image((1, 1, 16, 12, 3), seed=3), (2, 3, 16, 12, 3))
    key = jax.random.key(2)
    crop = jax.jit(augment.random_resized_crop)
    got = np.asarray(crop(key, images))
    assert got.shape == (2, 3, 16, 12, 3)
    flat = got.reshape(6, -1)
    assert all(not np.allclose(flat[0], flat[i]) for i in range(1, 6))
    np.testing.assert_array_equal(got, crop(key, images))
    assert got.min() >= 0.0 and got.max() <= 255.0
    float_images = images.astype(np.float32) / 255 - 0.5
    got_f = crop(key, float_images)
    np.testing.assert_allclose(got_f, got / 255 - 0.5, atol=1e-5)
