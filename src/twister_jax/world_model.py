"""World-model learning: the loss of one batch of replay windows, as a pure function.

Given B windows of T steps, the encoder gives posterior latents z_t ~ q(z_t | o_t); token t is
built from (z_{t-1}, a_{t-1}) and the TSSM outputs h_t; the dynamics head gives the prior
p(z_hat_t | h_t); the model state s_t = [z_t, h_t] feeds the reward and continue heads and the
decoder reconstructs o_t from z_t. The loss (per (b, t), averaged) is

    L = L_rew + L_con + L_rec + beta_dyn max(1, KL[sg(q) || p]) + beta_rep max(1, KL[q || sg(p)])
        + L_cpc,

with L_cpc the AC-CPC InfoNCE of the prior-side states [z_hat_t, h_t] and the next k actions
against the latents z'_{t+k} of randomly cropped views, weighted over k = 0..K-1.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from twister_jax import losses
from twister_jax.augment import random_resized_crop
from twister_jax.config import AgentConfig
from twister_jax.dists import sample_onehot
from twister_jax.networks import Networks, WorldModel, preprocess_action
from twister_jax.types import Batch


class Posterior(NamedTuple):
    """What imagination needs from the world-model pass, all stop-gradient."""

    z: jnp.ndarray  # (B, T, L*C) posterior samples
    h: jnp.ndarray  # (B, T, D)
    keys: jnp.ndarray  # (layers, B, T, heads, d_head)
    values: jnp.ndarray  # (layers, B, T, heads, d_head)
    is_first: jnp.ndarray  # (B, T) bool, with position 0 set
    continues: jnp.ndarray  # (B, T) 1 - is_terminal


def flat(logits: jnp.ndarray) -> jnp.ndarray:
    """[..., L, C] -> [..., L*C]."""
    return logits.reshape(logits.shape[:-2] + (-1,))


def shift_right(x: jnp.ndarray) -> jnp.ndarray:
    """[B, T, ...] -> x_{t-1} along time, zeros at t = 0."""
    return jnp.concatenate([jnp.zeros_like(x[:, :1]), x[:, :-1]], axis=1)


def world_model_loss(params, batch: Batch, key: jax.Array, networks: Networks,
                     config: AgentConfig, discrete: bool):
    """Returns (loss, (metrics, posterior)); `loss` is a float32 scalar."""
    wm: WorldModel = networks.world_model
    lc = config.loss
    key_drop, key_post, key_prior, key_crop, key_aug = jax.random.split(key, 5)
    apply = lambda method, *a, **kw: wm.apply({"params": params}, *a, method=method, **kw)

    use_cpc = lc.cpc_scale > 0
    if use_cpc and lc.augment:
        # One encoder pass over the frames and their augmented views together.
        views = random_resized_crop(key_crop, batch.obs, lc.crop_scale, lc.crop_ratio)
        both = jnp.concatenate([batch.obs.astype(jnp.float32), views], axis=0)
        post_logits, aug_logits = jnp.split(apply(WorldModel.encode, both), 2, axis=0)
    else:
        post_logits = apply(WorldModel.encode, batch.obs)  # (B, T, L, C)
        aug_logits = post_logits  # an independent sample of the same posterior
    z = flat(sample_onehot(key_post, post_logits))  # (B, T, L*C)
    action = preprocess_action(jnp.asarray(batch.action, jnp.float32), discrete)
    first = jnp.asarray(batch.is_first).at[:, 0].set(True)
    h, keys, values = apply(WorldModel.observe, shift_right(z), shift_right(action), first,
                            deterministic=False, rngs={"dropout": key_drop})
    prior_logits = apply(WorldModel.prior, h)
    feat = jnp.concatenate([z, h.astype(z.dtype)], axis=-1)

    target = batch.obs.astype(jnp.float32) / 255.0 - 0.5
    rec = losses.reconstruction_loss(apply(WorldModel.decode, z), target)
    rew = losses.twohot_loss(apply(WorldModel.reward, feat), batch.reward, networks.bins)
    continues = 1.0 - jnp.asarray(batch.is_terminal, jnp.float32)
    con = losses.binary_cross_entropy(apply(WorldModel.cont, feat), continues)
    kl = losses.kl_loss(post_logits, prior_logits, lc.dyn_scale, lc.rep_scale, lc.free_nats)
    dyn_kl, rep_kl = losses.kl_terms(post_logits, prior_logits)

    loss = (lc.reconstruction_scale * rec.mean() + lc.reward_scale * rew.mean()
            + lc.continue_scale * con.mean() + kl.mean())
    metrics = {
        "wm/reconstruction": rec.mean(),
        "wm/reward": rew.mean(),
        "wm/continue": con.mean(),
        "wm/kl": kl.mean(),
        "wm/dyn_kl": dyn_kl.mean(),
        "wm/rep_kl": rep_kl.mean(),
        "wm/prior_entropy": -jnp.sum(
            jax.nn.softmax(prior_logits) * jax.nn.log_softmax(prior_logits), (-2, -1)).mean(),
    }

    if use_cpc:
        z_hat = flat(sample_onehot(key_prior, prior_logits))
        feat_hat = jnp.concatenate([z_hat, h.astype(z_hat.dtype)], axis=-1)
        z_aug = flat(sample_onehot(key_aug, aug_logits))
        preds, targets = apply(WorldModel.cpc, feat_hat, action, z_aug)  # (K, B, T, U) each
        num_steps = preds.shape[0]
        decay = lc.cpc_decay if lc.cpc_weighting == "geometric" else None
        weights = losses.cpc_weights(num_steps, decay)
        cpc, cpc_metrics = losses.ac_cpc_loss(preds, targets, weights)
        loss = loss + lc.cpc_scale * cpc
        metrics["wm/cpc"] = cpc
        for k in range(num_steps):
            metrics[f"cpc/loss_{k}"] = cpc_metrics["cpc_loss"][k]
            metrics[f"cpc/accuracy_{k}"] = cpc_metrics["cpc_accuracy"][k]

    metrics["wm/loss"] = loss
    posterior = Posterior(z, h, keys, values, first, continues)
    return loss, (metrics, jax.tree_util.tree_map(jax.lax.stop_gradient, posterior))
