"""Shapes of every network output, and the parameter counts of the paper configuration."""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import random_batch

from twister_jax import losses
from twister_jax.agent import make_agent
from twister_jax.config import AgentConfig, debug_agent
from twister_jax.envs.base import ActionSpec
from twister_jax.info import component_counts, count
from twister_jax.networks import WorldModel, make_networks
from twister_jax.networks.heads import CPCHeads
from twister_jax.networks.vision import (
    StridedConv,
    StridedConvTranspose,
    conv_patches,
    dense_init,
    row_layer_norm,
)
from twister_jax.world_model import flat


@pytest.mark.parametrize("discrete", [True, False])
def test_output_shapes(discrete):
    config = debug_agent()
    c = config.model
    A, B, T = 4, 2, 7
    agent = make_agent(config, ActionSpec(discrete, A))
    state = agent.init(jax.random.PRNGKey(0))
    wm = agent.networks.world_model
    apply = lambda m, *a, **kw: wm.apply({"params": state.wm_params}, *a, method=m, **kw)
    obs = jnp.zeros((B, T, 64, 64, 3), jnp.uint8)
    post = apply(WorldModel.encode, obs)
    chex.assert_shape(post, (B, T, c.num_latents, c.num_classes))
    # Unimix: every class keeps at least 1% / C of the mass.
    assert float(jnp.exp(post).min()) >= 0.01 / c.num_classes - 1e-7
    z = flat(jax.nn.one_hot(jnp.argmax(post, -1), c.num_classes))
    chex.assert_shape(apply(WorldModel.decode, z), (B, T, 64, 64, 3))
    a = jnp.zeros((B, T, A))
    h, keys, values = apply(WorldModel.observe, z, a, jnp.zeros((B, T), bool))
    chex.assert_shape(h, (B, T, c.width))
    chex.assert_shape([keys, values], (c.num_blocks, B, T, c.num_heads, c.width // c.num_heads))
    chex.assert_shape(apply(WorldModel.prior, h), (B, T, c.num_latents, c.num_classes))
    feat = jnp.concatenate([z, h], -1)
    chex.assert_shape(feat, (B, T, c.feat_dim))
    reward = apply(WorldModel.reward, feat)
    chex.assert_shape(reward, (B, T, c.num_bins))
    np.testing.assert_array_equal(reward, 0.0)  # zero-initialised output layer
    chex.assert_shape(apply(WorldModel.cont, feat), (B, T))
    preds, targets = apply(WorldModel.cpc, feat, a, z)
    chex.assert_shape([preds, targets], (c.cpc_steps, B, T, c.cpc_units))
    chex.assert_type([preds, targets], jnp.float32)
    out = agent.networks.actor.apply({"params": state.actor_params}, feat)
    chex.assert_shape(out, (B, T, A if discrete else 2 * A))
    value = agent.networks.critic.apply({"params": state.critic_params}, feat)
    chex.assert_shape(value, (B, T, c.num_bins))
    np.testing.assert_array_equal(value, 0.0)
    pstate = agent.initial_policy_state(3)
    action, pstate = agent.policy_step(state.wm_params, state.actor_params, pstate,
                                       obs[0, :3], jnp.ones(3, bool), jax.random.PRNGKey(1))
    chex.assert_shape(action, (3, A))
    chex.assert_shape(pstate.cache.k, (c.num_blocks, 3, c.context, c.num_heads,
                                       c.width // c.num_heads))
    if discrete:
        np.testing.assert_array_equal(action.sum(-1), 1.0)
    else:
        assert bool(jnp.isfinite(action).all())


def cpc_setup(cpc_actions: bool, A: int = 4, B: int = 3, T: int = 9):
    """The debug world model's AC-CPC heads, their parameters and random inputs."""
    c = debug_agent().model
    wm = make_networks(c, A, True, cpc_actions).world_model
    rng = np.random.default_rng(0)
    feat = rng.normal(size=(B, T, c.feat_dim)).astype(np.float32)
    actions = np.eye(A, dtype=np.float32)[rng.integers(0, A, (B, T))]
    z_aug = rng.normal(size=(B, T, c.num_latents * c.num_classes)).astype(np.float32)
    params = wm.init(jax.random.PRNGKey(0), feat, actions, z_aug, method=WorldModel.cpc)["params"]
    return wm, params, (feat, actions, z_aug)


@pytest.mark.parametrize("cpc_actions", [True, False])
def test_cpc_head_parameters(cpc_actions):
    """Head k of each kind is Dense(in_k -> U) -> Dense(U -> U), initialised as nn.Dense is:
    LeCun-normal kernels (std 1 / sqrt(fan_in)) and zero biases, in_k = F + k A for the
    action-conditioned predictors, F without actions and L*C for the representations."""
    wm, params, (feat, actions, z_aug) = cpc_setup(cpc_actions)
    c, A = wm.config, actions.shape[-1]
    K, U = c.cpc_steps, c.cpc_units
    in_dims = {"cpc_predictors": [feat.shape[-1] + (k * A if cpc_actions else 0) for k in range(K)],
               "cpc_representations": [z_aug.shape[-1]] * K}
    assert set(params) == set(in_dims)
    for kind, dims in in_dims.items():
        assert len(params[kind]) == 4 * K
        for k, in_dim in enumerate(dims):
            p = {name: np.asarray(params[kind][f"{name}_{k}"])
                 for name in ("kernel1", "bias1", "kernel2", "bias2")}
            assert p["kernel1"].shape == (in_dim, U) and p["kernel2"].shape == (U, U)
            np.testing.assert_array_equal(p["bias1"], np.zeros(U))
            np.testing.assert_array_equal(p["bias2"], np.zeros(U))
            for kernel in (p["kernel1"], p["kernel2"]):
                np.testing.assert_allclose(kernel.std(), 1 / np.sqrt(kernel.shape[0]), rtol=0.05)
                assert abs(kernel.mean()) < 0.05 / np.sqrt(kernel.shape[0])


def perturb(params, seed: int = 1):
    """Every parameter, kernels and biases, plus random noise (biases start at zero, which would
    hide a bias given to the wrong head or dropped)."""
    leaves, treedef = jax.tree_util.tree_flatten(params)
    rng = np.random.default_rng(seed)
    noisy = [np.asarray(x) + rng.normal(size=x.shape).astype(np.float32)
             * (0.5 / np.sqrt(x.shape[0]) if x.ndim == 2 else 0.3) for x in leaves]
    return jax.tree_util.tree_unflatten(treedef, noisy)


def np_elu(x):
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


def np_cpc_loss(params, feat, actions, z_aug, weights, cpc_actions):
    """AC-CPC one head at a time, float64: head k on the concatenated inputs
    x_k = [s_t, a_t .. a_{t+k-1}] for t < T-k against z'_{t+k}, then its InfoNCE over the
    B (T-k) flattened positions. Returns (loss, per-k losses, predictions, targets)."""
    f64 = lambda tree: {name: np.asarray(x, np.float64) for name, x in tree.items()}
    pred_params, rep_params = f64(params["cpc_predictors"]), f64(params["cpc_representations"])
    feat, actions, z_aug = (np.asarray(x, np.float64) for x in (feat, actions, z_aug))

    def head(p, k, x):
        h = np_elu(x @ p[f"kernel1_{k}"] + p[f"bias1_{k}"])
        return np_elu(h @ p[f"kernel2_{k}"] + p[f"bias2_{k}"])

    T = feat.shape[1]
    per_k, preds, targets = [], [], []
    for k in range(len(weights)):
        x = feat[:, : T - k]
        if cpc_actions:
            x = np.concatenate([x] + [actions[:, i : T - k + i] for i in range(k)], axis=-1)
        pred, target = head(pred_params, k, x), head(rep_params, k, z_aug[:, k:])  # (B, T-k, U)
        logits = pred.reshape(-1, pred.shape[-1]) @ target.reshape(-1, target.shape[-1]).T
        top = logits.max(-1)
        lse = top + np.log(np.exp(logits - top[:, None]).sum(-1))
        per_k.append(np.mean(lse - np.diagonal(logits)))
        preds.append(pred)
        targets.append(target)
    per_k = np.array(per_k)
    return float(np.sum(np.asarray(weights, np.float64) * per_k)), per_k, preds, targets


@pytest.mark.parametrize("cpc_actions", [True, False])
def test_cpc_heads_equal_one_head_at_a_time(cpc_actions):
    """All K heads at once, masked and shifted, give the loss of the heads one at a time."""
    wm, params, inputs = cpc_setup(cpc_actions)
    params = perturb(params)
    weights = losses.cpc_weights(wm.config.cpc_steps)

    @jax.jit
    def loss_fn(params, feat, actions, z_aug):
        preds, targets = wm.apply({"params": params}, feat, actions, z_aug, method=WorldModel.cpc)
        return losses.ac_cpc_loss(preds, targets, weights), preds, targets

    (loss, metrics), preds, targets = loss_fn(params, *inputs)
    want, want_per_k, want_preds, want_targets = np_cpc_loss(params, *inputs, weights, cpc_actions)
    T = inputs[0].shape[1]
    for k in range(wm.config.cpc_steps):
        np.testing.assert_allclose(preds[k][:, : T - k], want_preds[k], atol=1e-5)
        np.testing.assert_allclose(targets[k][:, : T - k], want_targets[k], atol=1e-5)
    np.testing.assert_allclose(metrics["cpc_loss"], want_per_k, atol=1e-5)
    np.testing.assert_allclose(loss, want, atol=1e-5)


def dense_heads(params, x, extra, num_heads, step, dtype):
    """K separate `nn.Dense -> ELU -> nn.Dense -> ELU` heads in `dtype`, head k on
    `[x, extra[..., :k step]]`, with CPCHeads' parameters: [K, ..., U] in `dtype`."""
    outs = []
    for k in range(num_heads):
        h = x if k * step == 0 else jnp.concatenate([x, extra[..., : k * step]], axis=-1)
        for layer in (1, 2):
            kernel = params[f"kernel{layer}_{k}"]
            dense = nn.Dense(kernel.shape[-1], dtype=dtype)
            h = nn.elu(dense.apply({"params": {"kernel": kernel,
                                               "bias": params[f"bias{layer}_{k}"]}}, h))
        outs.append(h)
    return jnp.stack(outs)


def heads_setup(step: int, dtype, K: int = 4, U: int = 32, F: int = 24, B: int = 3, T: int = 5):
    """CPCHeads with perturbed parameters and random inputs (extra None when step is 0)."""
    heads = CPCHeads(K, U, step, dtype)
    rng = np.random.default_rng(2)
    x = rng.normal(size=(B, T, F)).astype(np.float32)
    extra = rng.normal(size=(B, T, (K - 1) * step)).astype(np.float32) if step else None
    params = perturb(heads.init(jax.random.PRNGKey(0), x, extra)["params"])
    return heads, params, x, extra


@pytest.mark.parametrize("step", [3, 0])
def test_cpc_heads_bfloat16_equal_dense_heads(step):
    """In bfloat16, the heads at once round as K nn.Dense(dtype=bfloat16) heads of the
    concatenated inputs do: every output within two bfloat16 ulps (2^-7 relative) of theirs,
    and few outputs off at all (rounding the first layer twice, as a matmul of x plus one of
    extra would, moves about 30% of them by an ulp)."""
    heads, params, x, extra = heads_setup(step, jnp.bfloat16)
    got = jax.jit(lambda p: heads.apply({"params": p}, x, extra))(params)
    want = jax.jit(lambda p: dense_heads(p, x, extra, heads.num_heads, step, jnp.bfloat16))(params)
    chex.assert_type([got, want], jnp.bfloat16)
    chex.assert_shape(got, want.shape)
    got, want = np.asarray(got, np.float32), np.asarray(want, np.float32)
    assert float(jnp.abs(want).mean()) > 0.3  # O(1) outputs
    np.testing.assert_allclose(got, want, rtol=1e-2, atol=1e-2)
    assert float(jnp.mean(got != want)) < 0.05


@pytest.mark.parametrize("step", [3, 0])
def test_cpc_heads_gradient_equals_dense_heads(step):
    """float32: the gradient of a scalar of the outputs, w.r.t. every parameter and the inputs,
    equals that of the K heads one at a time."""
    heads, params, x, extra = heads_setup(step, jnp.float32)
    w = np.random.default_rng(3).normal(size=(heads.num_heads,) + x.shape[:-1] + (heads.units,))

    def scalar(out):
        return jnp.sum(jnp.asarray(w, jnp.float32) * out)

    def got_fn(p, x, extra):
        return scalar(heads.apply({"params": p}, x, extra))

    def want_fn(p, x, extra):
        return scalar(dense_heads(p, x, extra, heads.num_heads, step, jnp.float32))

    args = (0, 1, 2) if step else (0, 1)
    got = jax.jit(jax.grad(got_fn, args))(params, x, extra)
    want = jax.jit(jax.grad(want_fn, args))(params, x, extra)
    chex.assert_trees_all_equal_shapes(got, want)
    for g, v in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
        assert np.abs(v).max() > 0
        np.testing.assert_allclose(g, v, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape,kernel,stride", [((2, 9, 7, 3), (4, 4, 3, 5), 2),
                                                 ((2, 6, 5, 8), (2, 2, 8, 12), 1),
                                                 ((1, 10, 10, 4), (3, 2, 4, 6), 3)])
def test_conv_patches_equals_lax(shape, kernel, stride):
    """conv_patches, jitted and not, gives lax.conv_general_dilated's VALID convolution and
    its gradients w.r.t. the input and the kernel (non-square images and kernels, strides that
    leave rows over)."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    k = jnp.asarray(rng.normal(size=kernel), jnp.float32)

    def lax_conv(x, k):
        return jax.lax.conv_general_dilated(x, k, (stride, stride), "VALID",
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"))

    want = lax_conv(x, k)
    w = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
    for fn in (conv_patches, jax.jit(conv_patches, static_argnums=2)):
        np.testing.assert_allclose(fn(x, k, stride), want, rtol=1e-5, atol=1e-4)
    want_grad = jax.grad(lambda x, k: jnp.sum(w * lax_conv(x, k)), (0, 1))(x, k)
    got_grad = jax.jit(jax.grad(lambda x, k: jnp.sum(w * conv_patches(x, k, stride)),
                                (0, 1)))(x, k)
    for g, v in zip(got_grad, want_grad, strict=True):
        assert np.abs(v).max() > 0
        np.testing.assert_allclose(g, v, rtol=1e-5, atol=1e-4)


def test_conv_patches_refuses_a_channel_mismatch():
    with pytest.raises(ValueError, match="input has 3 channels, the kernel 4"):
        conv_patches(jnp.zeros((1, 4, 4, 3)), jnp.zeros((2, 2, 4, 1)))


@pytest.mark.parametrize("cin,cout,size", [(3, 32, (8, 6)), (16, 8, (8, 6)), (4, 5, (7, 9))])
def test_strided_conv_equals_flax(cin, cout, size):
    """StridedConv, jitted and not, gives nn.Conv (kernel 4, stride 2, padding 1, no bias): the
    same parameter, name and initial value, output and gradients, on even and odd sizes."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, *size, cin)), jnp.float32)
    new = StridedConv(cout)
    old = nn.Conv(cout, (4, 4), strides=(2, 2), padding=((1, 1), (1, 1)), use_bias=False,
                  kernel_init=dense_init)
    params = new.init(jax.random.PRNGKey(1), x)
    chex.assert_trees_all_equal(params, old.init(jax.random.PRNGKey(1), x))
    want = old.apply(params, x)
    chex.assert_shape(want, (2, size[0] // 2, size[1] // 2, cout))
    for fn in (new.apply, jax.jit(new.apply)):
        np.testing.assert_allclose(fn(params, x), want, rtol=1e-5, atol=1e-5)
    w = jnp.asarray(rng.normal(size=want.shape), jnp.float32)
    want_grad = jax.grad(lambda p, x: jnp.sum(w * old.apply(p, x)), (0, 1))(params, x)
    got_grad = jax.jit(jax.grad(lambda p, x: jnp.sum(w * new.apply(p, x)), (0, 1)))(params, x)
    for g, v in zip(jax.tree_util.tree_leaves(got_grad), jax.tree_util.tree_leaves(want_grad),
                    strict=True):
        np.testing.assert_allclose(g, v, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("cin,cout", [(32, 3), (3, 32), (16, 8)])
def test_strided_conv_transpose_equals_flax(cin, cout):
    """StridedConvTranspose, jitted and not, gives nn.ConvTranspose's output and gradients
    (w.r.t. the input and every parameter) with the same parameters, which have the same names,
    shapes and initial values."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 8, 6, cin)), jnp.float32)  # a non-square image
    new = StridedConvTranspose(cout, use_bias=True)
    old = nn.ConvTranspose(cout, (4, 4), strides=(2, 2), padding=((2, 2), (2, 2)),
                           kernel_init=dense_init)
    params = new.init(jax.random.PRNGKey(1), x)
    chex.assert_trees_all_equal(params, old.init(jax.random.PRNGKey(1), x))
    # A non-zero bias, so that its gradient and its addition are checked too.
    params = jax.tree_util.tree_map(lambda p: p + 0.1 * rng.normal(size=p.shape), params)
    w = jnp.asarray(rng.normal(size=(2, 16, 12, cout)), jnp.float32)

    def scalar(module, p, x):
        return jnp.sum(w * module.apply(p, x))

    want = old.apply(params, x)
    chex.assert_shape(want, (2, 16, 12, cout))
    for fn in (new.apply, jax.jit(new.apply)):
        np.testing.assert_allclose(fn(params, x), want, rtol=1e-5, atol=1e-5)
    want_grad = jax.grad(lambda p, x: scalar(old, p, x), (0, 1))(params, x)
    got_grad = jax.jit(jax.grad(lambda p, x: scalar(new, p, x), (0, 1)))(params, x)
    chex.assert_trees_all_equal_shapes(got_grad, want_grad)
    for g, v in zip(jax.tree_util.tree_leaves(got_grad), jax.tree_util.tree_leaves(want_grad),
                    strict=True):
        np.testing.assert_allclose(g, v, rtol=1e-4, atol=1e-4)


def test_strided_conv_transpose_bfloat16():
    """In bfloat16 the output is bfloat16 and within bfloat16 rounding of the float32 one."""
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 8, 8, 32)), jnp.float32)
    params = StridedConvTranspose(3).init(jax.random.PRNGKey(1), x)
    got = StridedConvTranspose(3, dtype=jnp.bfloat16).apply(params, x)
    chex.assert_type(got, jnp.bfloat16)
    want = StridedConvTranspose(3).apply(params, x)
    np.testing.assert_allclose(np.asarray(got, np.float32), want, rtol=0.05, atol=0.05)


@pytest.mark.parametrize("jit", [False, True])
def test_row_layer_norm_is_the_two_pass_norm(jit):
    # Rows far from zero with a small spread: E[x^2] - E[x]^2 cancels to rounding noise in
    # float32 there (the one-pass form misses by more than 1 on these rows), the mean of
    # squared deviations does not.
    x = (100.0 + 0.01 * np.random.default_rng(0).standard_normal((4, 512))).astype(np.float32)
    ln = row_layer_norm(1e-6)
    params = ln.init(jax.random.PRNGKey(0), x)
    apply = jax.jit(ln.apply) if jit else ln.apply
    got = np.asarray(apply(params, x))
    x64 = x.astype(np.float64)
    dev = x64 - x64.mean(-1, keepdims=True)
    want = dev / np.sqrt((dev ** 2).mean(-1, keepdims=True) + 1e-6)  # scale 1, bias 0 at init
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-2)


def test_paper_parameter_counts():
    """The original built for Pong: world model 41,299,075 (about 19M in the CPC heads), actor
    1,053,702, critic 1,181,439. Ours has the same actor and critic and a world model 1,536
    parameters (0.004 %) smaller, a gap whose place the notes do not let us find; the counts are
    pinned so that any change to the architecture shows here."""
    agent = make_agent(AgentConfig(), ActionSpec(True, 6))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    assert count(state.wm_params) == 41_299_075 - 1_536
    parts = component_counts(state.wm_params)
    assert parts["cpc_predictors"] + parts["cpc_representations"] == 18_508_800
    assert count(state.actor_params) == 1_053_702
    assert count(state.critic_params) == 1_181_439


PAPER_SMALL_BATCH = dataclasses.replace(AgentConfig(), batch_size=2, seq_len=16)


def test_paper_train_step_traces():
    """The paper's agent, whole, on a 2 x 16 batch: its train step traces and gives back a state
    of the same structure, shapes and dtypes, and scalar float32 metrics (compiling and running
    it on a CPU is the next test, in `make test-all`)."""
    agent = make_agent(PAPER_SMALL_BATCH, ActionSpec(True, 6))
    state = jax.eval_shape(agent.init, jax.random.PRNGKey(0))
    batch = random_batch(np.random.default_rng(0), 2, 16, 6)
    new_state, metrics = jax.eval_shape(agent.update, state, batch, jax.random.PRNGKey(1))
    leaves = lambda tree: [(x.shape, x.dtype) for x in jax.tree_util.tree_leaves(tree)]
    assert jax.tree_util.tree_structure(new_state) == jax.tree_util.tree_structure(state)
    assert leaves(new_state) == leaves(state)
    assert metrics and all(m.shape == () and m.dtype == jnp.float32 for m in metrics.values())


@pytest.mark.extra  # about 150 s on 2 cores, nearly all of it compilation
def test_paper_train_step_runs_on_cpu():
    """The paper's agent, whole, on a 2 x 16 batch: it compiles, runs and moves every network
    (world model, actor, critic and the slow critic)."""
    config = PAPER_SMALL_BATCH
    agent = make_agent(config, ActionSpec(True, 6))
    state = agent.init(jax.random.PRNGKey(0))
    names = ("wm_params", "actor_params", "critic_params", "slow_critic_params")
    before = [jax.tree_util.tree_map(np.asarray, getattr(state, name)) for name in names]
    batch = random_batch(np.random.default_rng(0), 2, 16, 6)
    state, metrics = agent.train_step(state, batch, jax.random.PRNGKey(1))
    assert int(state.step) == 1
    assert all(np.isfinite(float(v)) for v in metrics.values())
    for name, old in zip(names, before, strict=True):
        moved = jax.tree_util.tree_map(lambda a, b: float(np.abs(np.asarray(b) - a).max()),
                                       old, getattr(state, name))
        assert max(jax.tree_util.tree_leaves(moved)) > 0, name
