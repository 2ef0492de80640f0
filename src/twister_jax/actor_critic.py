"""Behaviour learning on imagined trajectories (DreamerV3 rules), as pure loss functions.

    R_t = r_{t+1} + gamma c_{t+1} ((1 - lambda) v_{t+1} + lambda R_{t+1}),   R_H = v_H
    w_t = prod_{i<=t} (gamma c_i) / gamma                  (stop-gradient loss weights)
    S   <- 0.99 S + 0.01 (P95(R) - P5(R))                  (return scale EMA)
    L_actor  = mean_t w_t [-sg((R_t - v_t) / max(1, S)) log pi(a_t | s_t) - eta H(pi(. | s_t))]
    L_critic = mean_t w_t [CE(twohot(R_t), V(s_t)) + CE(twohot(V_slow(s_t)), V(s_t))]

The values v_t that bootstrap the returns come from the online critic (stop-gradient).
"""

from __future__ import annotations

from twister_jax import dists, losses
from twister_jax.config import ActorCriticConfig
from twister_jax.imagine import Trajectory
from twister_jax.networks import Networks


def actor_critic_loss(actor_params, critic_params, slow_critic_params, return_scale,
                      traj: Trajectory, networks: Networks, config: ActorCriticConfig,
                      discrete: bool):
    """Returns (actor_loss + critic_loss, (metrics, new_return_scale)).

    The actor term depends only on `actor_params` and the critic term only on `critic_params`
    (advantages and targets are stop-gradient), so one gradient of the sum with respect to both
    gives each network its own gradient.
    """
    bins = networks.bins
    critic = lambda p, feat: networks.critic.apply({"params": p}, feat)
    values = losses.twohot_mean(critic(critic_params, traj.feat), bins)  # (H+1, N)
    returns = losses.lambda_returns(traj.reward, traj.cont, values, config.gamma,
                                    config.lambda_)  # (H, N)
    weights = losses.discount_weights(traj.cont, config.gamma)[:-1]  # (H, N)
    scale = losses.update_return_scale(return_scale, returns, config.return_norm_decay,
                                       config.return_norm_low, config.return_norm_high)
    advantage = losses.normalized_advantage(returns, values[:-1], scale)

    out = networks.actor.apply({"params": actor_params}, traj.feat[:-1])
    log_prob = dists.policy_log_prob(out, traj.action, discrete)
    entropy = dists.policy_entropy(out, discrete)
    actor_loss = losses.reinforce_loss(log_prob, advantage, entropy, weights,
                                       config.entropy_scale)

    logits = critic(critic_params, traj.feat[:-1])
    slow_values = losses.twohot_mean(critic(slow_critic_params, traj.feat[:-1]), bins)
    critic_loss = losses.critic_loss(logits, returns, slow_values, weights, bins,
                                     config.slow_critic_reg)
    metrics = {
        "ac/actor_loss": actor_loss,
        "ac/critic_loss": critic_loss,
        "ac/entropy": entropy.mean(),
        "ac/return": returns.mean(),
        "ac/value": values.mean(),
        "ac/return_scale": scale,
        "ac/advantage": advantage.mean(),
        "ac/imag_reward": traj.reward[1:].mean(),
        "ac/imag_continue": traj.cont[1:].mean(),
    }
    return actor_loss + critic_loss, (metrics, scale)
