"""Losses and targets as pure functions of tensors (no optimizer, no module state).

Shapes: batch-first; rewards, dones, Q and V values are ``(B, 1)``; actions ``(B, act_dim)``.
Every function also takes a leading seed dimension (``(S, B, 1)``, ``(S, B, act_dim)``, as the
stacked seeds of ``a2pr_core.stacked`` pass): means are taken over each seed's batch
(``batch_mean``), so a loss is then one value per seed.
"""

from __future__ import annotations

import torch


def batch_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean over the batch and feature dimensions (the last two): a scalar for ``(B, D)``, one
    value per seed for ``(S, B, D)``."""
    return x.mean(dim=(-2, -1))


def mse(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``mean((pred - target)^2)`` over each batch."""
    return batch_mean((pred - target).square())


def smoothed_target_action(
    target_action: torch.Tensor,
    noise: torch.Tensor,
    noise_clip: float,
    max_action: float,
) -> torch.Tensor:
    """TD3 target policy smoothing: ``clip(pi'(s') + clip(noise, -c, c), -max_a, max_a)``.

    ``noise`` is already scaled (``policy_noise * N(0, 1)``); it is passed in so that this
    stays a pure function.
    """
    return (target_action + noise.clamp(-noise_clip, noise_clip)).clamp(-max_action, max_action)


def td_target(reward: torch.Tensor, done: torch.Tensor, gamma: float, next_value: torch.Tensor) -> torch.Tensor:
    """``r + gamma * (1 - d) * next_value``."""
    return reward + gamma * (1.0 - done) * next_value


def twin_critic_loss(q1: torch.Tensor, q2: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """``MSE(Q1, y) + MSE(Q2, y)``."""
    return mse(q1, target) + mse(q2, target)


def a2pr_value_target(
    reward: torch.Tensor,
    done: torch.Tensor,
    gamma: float,
    next_q_updated: torch.Tensor,
    td3_target: torch.Tensor,
) -> torch.Tensor:
    """Official A2PR V target: ``min(r + gamma (1-d) min_i Q_i(s', a'), y)`` where ``Q_i`` are the
    just-updated critics and ``y`` is the TD3 target of the same step."""
    return torch.minimum(td_target(reward, done, gamma, next_q_updated), td3_target)


def vae_sample_weights(advantage: torch.Tensor, w1: float, threshold: float, advantage_weighted: bool) -> torch.Tensor:
    """EPBL weights ``f = w1 * 1(A(s, a) > eps_A)``; the base-VAE ablation uses ``w1`` everywhere."""
    if not advantage_weighted:
        return torch.full_like(advantage, w1)
    return w1 * (advantage > threshold).to(advantage.dtype)


def vae_loss(
    recon: torch.Tensor,
    action: torch.Tensor,
    mean: torch.Tensor,
    std: torch.Tensor,
    weights: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``mean(f (recon - a)^2) + 0.5 * KL(N(mean, std) || N(0, 1))``, KL averaged over all samples
    and latent dims (as the official code). Returns (total, recon_term, kl_term)."""
    recon_term = batch_mean(weights * (recon - action).square())
    kl = -0.5 * batch_mean(1.0 + torch.log(std.square()) - mean.square() - std.square())
    return recon_term + 0.5 * kl, recon_term, kl


def q_normalizer(alpha: float, q_pi: torch.Tensor) -> torch.Tensor:
    """``lambda = alpha / mean(|Q(s, pi(s))|)``, detached (TD3+BC's normalization)."""
    return alpha / batch_mean(q_pi.abs()).detach()


def official_constraint(
    a_vae: torch.Tensor,
    a_data: torch.Tensor,
    adv_vae: torch.Tensor,
    adv_data: torch.Tensor,
    scale: float,
    threshold: float,
    use_aapc: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The official code's AAPC target and weight (docs/algorithm.md section 2).

    ``a_tilde = a_vae if A_vae >= A_data else a``;
    ``weight = scale * (1(A_vae >= eps_A) OR 1(A_data > eps_A))``: 0 or scale, never 2 scale (the
    authors add two bool tensors, which torch evaluates as a logical OR), or ``scale`` everywhere
    when the advantage test is ablated. The authors' scale is w2; A2PR passes 1 and multiplies
    every rule's mask by w2 in its actor step. ``a_vae`` is not detached (the official code lets
    gradient flow through the VAE path). Returns (a_tilde, weight, chose_vae).
    """
    chose_vae = adv_vae >= adv_data
    a_tilde = torch.where(chose_vae, a_vae, a_data)
    if use_aapc:
        weight = scale * torch.logical_or(adv_vae >= threshold, adv_data > threshold).to(a_data.dtype)
    else:
        weight = torch.full_like(adv_data, scale)
    return a_tilde, weight, chose_vae


def paper_constraint(
    a_hat: torch.Tensor,
    a_data: torch.Tensor,
    adv_hat: torch.Tensor,
    adv_data: torch.Tensor,
    pi: torch.Tensor,
    threshold: float,
    use_aapc: bool,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's AAPC target: ``a_tilde = argmax_{a, a_hat} A``, ``a_bar = a_tilde if
    A(s, a_tilde) >= eps_A else pi(s)`` (a low-advantage state adds no constraint). All targets
    detached. Returns (a_bar, chose_vae)."""
    chose_vae = adv_hat >= adv_data
    a_tilde = torch.where(chose_vae, a_hat, a_data)
    if use_aapc:
        adv_tilde = torch.maximum(adv_hat, adv_data)
        a_bar = torch.where(adv_tilde >= threshold, a_tilde, pi)
    else:
        a_bar = a_tilde
    return a_bar.detach(), chose_vae


def regularized_actor_loss(
    lmbda: torch.Tensor, q_pi: torch.Tensor, pi: torch.Tensor, target: torch.Tensor, weight: torch.Tensor | float
) -> tuple[torch.Tensor, torch.Tensor]:
    """``-lambda mean(Q(s, pi)) + mean(weight (pi - target)^2)``. Returns (total, constraint term)."""
    constraint = batch_mean(weight * (pi - target).square())
    return -lmbda * batch_mean(q_pi) + constraint, constraint


def expectile_loss(diff: torch.Tensor, expectile: float) -> torch.Tensor:
    """IQL's asymmetric L2: ``mean(|tau - 1(u < 0)| u^2)`` with ``u = Q - V``."""
    weight = torch.where(diff < 0, 1.0 - expectile, expectile)
    return batch_mean(weight * diff.square())


def awr_actor_loss(
    pi: torch.Tensor, action: torch.Tensor, advantage: torch.Tensor, beta: float, max_weight: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """IQL's advantage-weighted regression on a deterministic actor:
    ``mean(min(exp(beta A), max_weight) * sum((pi - a)^2))``. Returns (loss, weights)."""
    weights = torch.exp(beta * advantage.detach()).clamp(max=max_weight)
    return batch_mean(weights * (pi - action).square().sum(dim=-1, keepdim=True)), weights
