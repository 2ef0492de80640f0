"""bfloat16 compute (float32 parameters and losses) against float32 on the same batches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic import moving_dot_batch, world_model_trainer

from twister_jax.networks.tssm import RelativeAttention, window_mask

# The stated tolerance, over a sequence of updates on the same batches, keys and initial
# parameters: every world-model loss term within 2% of float32 plus 0.03 nats. The floor matters
# only for the continue loss, which falls from 1.1 to 0.1 in these 10 updates, so that a slightly
# different speed of that fall shows as up to 0.03 nats of difference (5% of 0.55 nats).
RTOL, ATOL = 0.02, 0.03
TERMS = ("wm/loss", "wm/reconstruction", "wm/reward", "wm/continue", "wm/kl", "wm/cpc")


def loss_curve(dtype: str, steps: int = 10) -> dict[str, np.ndarray]:
    config, agent, step = world_model_trainer(dtype)
    state = agent.init(jax.random.PRNGKey(0))

    rng = np.random.default_rng(0)
    curve = {k: [] for k in TERMS}
    for i in range(steps):
        batch = moving_dot_batch(rng, config.batch_size, config.seq_len)
        state, metrics = step(state, batch, jax.random.PRNGKey(i))
        assert jax.tree_util.tree_leaves(state.wm_params)[0].dtype == np.float32
        for k in TERMS:
            curve[k].append(float(metrics[k]))
    return {k: np.asarray(v) for k, v in curve.items()}


@pytest.mark.xdist_group("wm-steps")  # with test_learning.py: one float32 step between them
@pytest.mark.slow(seconds=55)
def test_bfloat16_losses_track_float32():
    f32, bf16 = loss_curve("float32"), loss_curve("bfloat16")
    far = {k: (f32[k], bf16[k]) for k in TERMS
           if not np.all(np.abs(bf16[k] - f32[k]) <= RTOL * np.abs(f32[k]) + ATOL)}
    assert not far, far


def test_bfloat16_attention_gradients_track_float32():
    """The gradients of the attention's projections (qkv, pos, u, v) in bfloat16 within 2%
    (relative L2 norm) of float32's. The bias-like terms sum N x T rows: summed in bfloat16 they
    were 2 to 3.5% off here (v's 6 to 10% with u = v = 0, their initial values, once the
    position projection folded into the qkv bias); summed in float32, under 1%. The output layer
    is an `nn.Dense`, whose bias gradient is summed in the compute dtype (3% here): left out."""
    width, heads, context, n, T = 256, 4, 8, 16, 64
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, T, width)), jnp.float32)
    cotangent = jnp.asarray(rng.normal(size=(n, T, width)), jnp.float32)
    mask, dist = window_mask(jnp.zeros((n, T), bool), context)
    params = RelativeAttention(width, heads, context).init(
        jax.random.PRNGKey(0), x, None, mask, dist, True)["params"]
    params = jax.tree_util.tree_map_with_path(  # non-zero biases, u and v
        lambda path, a: a if path[-1].key == "kernel"
        else jnp.asarray(rng.normal(scale=0.1, size=a.shape), jnp.float32), params)

    def grad(dtype):
        module = RelativeAttention(width, heads, context, dtype=dtype)
        loss = lambda p: jnp.sum(module.apply({"params": p}, x, None, mask, dist, True)[0]
                                 .astype(jnp.float32) * cotangent)
        return jax.jit(jax.grad(loss))(params)

    f32, bf16 = grad(jnp.float32), grad(jnp.bfloat16)
    error = jax.tree_util.tree_map(
        lambda a, b: float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)), f32, bf16)
    far = {jax.tree_util.keystr(k): e for k, e in jax.tree_util.tree_leaves_with_path(error)
           if e > 0.02 and k[0].key != "out"}
    assert not far, far
