"""The three networks of the agent: world model, actor and critic (Flax Linen).

`WorldModel` groups the encoder, decoder, TSSM, dynamics / reward / continue heads and the K
AC-CPC predictor and representation heads; its methods are called through
`apply(params, ..., method=WorldModel.<name>)`. `make_networks` builds all three from the config.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from twister_jax import losses
from twister_jax.config import ModelConfig
from twister_jax.networks.heads import MLP, CPCHeads
from twister_jax.networks.tssm import TSSM
from twister_jax.networks.vision import Decoder, Encoder, dense_init
from twister_jax.types import KVCache


def preprocess_action(action: jnp.ndarray, discrete: bool) -> jnp.ndarray:
    """Actions as fed to the model: one-hot as is; continuous scaled by 1 / max(1, |a|)."""
    if discrete:
        return action
    return action / jax.lax.stop_gradient(jnp.maximum(1.0, jnp.abs(action)))


class WorldModel(nn.Module):
    """Encoder, decoder, TSSM and heads. Shapes: L*C latent, D width, A action size."""

    config: ModelConfig
    action_dim: int
    cpc_actions: bool = True  # condition the AC-CPC predictors on the future actions

    def setup(self):
        c = self.config
        dtype = jnp.dtype(c.compute_dtype)
        self.encoder = Encoder(c.encoder_channels, c.latent_dim, c.ln_eps, dtype)
        self.decoder = Decoder(c.encoder_channels, c.image_size, c.ln_eps, dtype)
        self.tssm = TSSM(c.latent_dim, c.num_classes, c.width, c.num_blocks, c.num_heads,
                         c.ff_dim, c.context, c.dropout, c.ln_eps, c.transformer_ln_eps, dtype)
        self.dynamics = nn.Dense(c.latent_dim, kernel_init=dense_init, dtype=dtype)
        self.reward_head = MLP(c.num_bins, c.mlp_units, c.mlp_layers, True, c.ln_eps, dtype)
        self.continue_head = MLP(1, c.mlp_units, c.mlp_layers, False, c.ln_eps, dtype)
        action_step = self.action_dim if self.cpc_actions else 0
        self.cpc_predictors = CPCHeads(c.cpc_steps, c.cpc_units, action_step, dtype)
        self.cpc_representations = CPCHeads(c.cpc_steps, c.cpc_units, 0, dtype)

    def _latent_logits(self, x):
        c = self.config
        x = x.astype(jnp.float32).reshape(x.shape[:-1] + (c.num_latents, c.num_classes))
        return losses.unimix_logits(x, c.unimix)

    def encode(self, obs):
        """o [..., 64, 64, 3] uint8 -> posterior logits [..., L, C] (with unimix)."""
        return self._latent_logits(self.encoder(obs))

    def decode(self, z):
        """z [..., L*C] -> image [..., 64, 64, 3] on the [-0.5, 0.5] scale."""
        return self.decoder(z)

    def prior(self, h):
        """h [..., D] -> prior logits [..., L, C] (with unimix)."""
        return self._latent_logits(self.dynamics(h))

    def reward(self, feat):
        """s [..., L*C + D] -> reward logits [..., bins]."""
        return self.reward_head(feat)

    def cont(self, feat):
        """s [..., L*C + D] -> continue logit [...]."""
        return self.continue_head(feat)[..., 0]

    def observe(self, z_prev, a_prev, is_first, deterministic: bool = True):
        """Parallel TSSM pass: see `TSSM.observe`."""
        return self.tssm.observe(z_prev, a_prev, is_first, deterministic)

    def step(self, z_prev, a_prev, is_first, cache: KVCache):
        """Cached TSSM step: see `TSSM.step`."""
        return self.tssm.step(z_prev, a_prev, is_first, cache)

    def cpc(self, feat, actions, z_aug):
        """AC-CPC predictions and targets of the K steps k = 0..K-1, all heads at once.

        Args:
          feat: [B, T, L*C + D] prior-side model states [z_hat_t, h_t].
          actions: [B, T, A] a_t (as fed to the model).
          z_aug: [B, T, L*C] latents of the augmented views.
        Returns:
          (predictions, targets), each [K, B, T, cpc_units] in the compute dtype:
          predictions[k][:, t] is p^k(s_t, a_t..a_{t+k-1}) and targets[k][:, t] is
          q^k(z'_{t+k}). Only t < T-k is meaningful; the rest is padding (predictions from zero
          actions past the window, zero targets), for the loss to mask.
        """
        K, T = self.config.cpc_steps, feat.shape[1]
        if self.cpc_actions:
            # future[:, t, i*A:(i+1)*A] = a_{t+i} for i < K-1, zero where t+i >= T.
            t_plus_i = jnp.arange(T)[:, None] + jnp.arange(K - 1)[None, :]  # (T, K-1)
            future = jnp.take(actions, t_plus_i, axis=1, mode="fill", fill_value=0)
            future = future.reshape(feat.shape[:2] + (-1,))  # (B, T, (K-1) A)
            preds = self.cpc_predictors(feat, future)  # (K, B, T, U)
        else:
            preds = self.cpc_predictors(feat)
        reps = self.cpc_representations(z_aug)  # (K, B, T, U): q^k(z'_t) at every t
        # targets[k][:, t] = reps[k][:, t+k], zero where t+k >= T: static slices and pads, whose
        # backward is a slice too (no scatter-add).
        targets = jnp.stack([jnp.pad(reps[k, :, k:], ((0, 0), (0, k), (0, 0)))
                             for k in range(K)])  # (K, B, T, U)
        return preds, targets

    def __call__(self, obs, action, is_first):
        """Touches every submodule (used by `init`); obs [B, T, 64, 64, 3], action [B, T, A]."""
        logits = self.encode(obs)
        z = logits.reshape(logits.shape[:-2] + (-1,))
        h, _, _ = self.observe(z, action, is_first)
        feat = jnp.concatenate([z, h], axis=-1)
        preds, targets = self.cpc(feat, action, z)
        return (self.decode(z), self.prior(h), self.reward(feat), self.cont(feat), preds, targets)


class Actor(nn.Module):
    """s [..., F] -> policy output: unimix logits [..., A] (discrete) or [..., 2A] (mu, s)."""

    config: ModelConfig
    action_dim: int
    discrete: bool

    @nn.compact
    def __call__(self, feat):
        c = self.config
        out_dim = self.action_dim if self.discrete else 2 * self.action_dim
        out = MLP(out_dim, c.mlp_units, c.mlp_layers, False, c.ln_eps,
                  jnp.dtype(c.compute_dtype))(feat)
        return losses.unimix_logits(out, c.unimix) if self.discrete else out


class Critic(nn.Module):
    """s [..., F] -> value logits [..., bins] (zero-initialised output layer)."""

    config: ModelConfig

    @nn.compact
    def __call__(self, feat):
        c = self.config
        return MLP(c.num_bins, c.mlp_units, c.mlp_layers, True, c.ln_eps,
                   jnp.dtype(c.compute_dtype))(feat)


class Networks(NamedTuple):
    world_model: WorldModel
    actor: Actor
    critic: Critic
    bins: np.ndarray  # (num_bins,) symlog-space bin centres of the reward and critic heads


def make_networks(config: ModelConfig, action_dim: int, discrete: bool,
                  cpc_actions: bool = True) -> Networks:
    return Networks(
        world_model=WorldModel(config, action_dim, cpc_actions),
        actor=Actor(config, action_dim, discrete),
        critic=Critic(config),
        bins=np.asarray(losses.symlog_bins(config.num_bins)),
    )


def init_params(networks: Networks, key: jax.Array):
    """Parameter pytrees (world model, actor, critic) from dummy inputs."""
    c = networks.world_model.config
    seq_len = c.cpc_steps + 1
    key_wm, key_actor, key_critic = jax.random.split(key, 3)
    obs = jnp.zeros((1, seq_len, c.image_size, c.image_size, 3), jnp.uint8)
    action = jnp.zeros((1, seq_len, networks.world_model.action_dim), jnp.float32)
    first = jnp.ones((1, seq_len), bool)
    feat = jnp.zeros((1, c.feat_dim), jnp.float32)
    return (
        networks.world_model.init(key_wm, obs, action, first)["params"],
        networks.actor.init(key_actor, feat)["params"],
        networks.critic.init(key_critic, feat)["params"],
    )
