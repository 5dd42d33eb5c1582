"""PPO-Lag: one policy update from one rollout, top to bottom.

Ray, Achiam & Amodei 2019 ("Benchmarking safe exploration in deep reinforcement learning"):
PPO (Schulman et al. 2017, "Proximal policy optimization algorithms", eq. 7) on the
Lagrangian advantage. With the probability ratio rho_t(theta) = pi_theta(a_t|s_t) /
pi_old(a_t|s_t) and the priced advantage of the safety accountant

    A_t = (A^r_t - sum_i lambda_i A^ci_t) / (1 + sum_i lambda_i),

the actor minimises

    L_pi = -E_t[ min(rho_t A_t, clip(rho_t, 1 - eps, 1 + eps) A_t) ] - c_H E_t[H(pi(.|s_t))]

and critic k (reward, then each constrained cost) minimises 1/2 E_t[(V_k(s_t) - R^k_t)^2]
against its GAE(lambda) target, both over ``update_epochs`` passes of ``num_minibatches``
shuffled minibatches. Actor and critics have their own optimisers and learning rates (the
critics faster); the multipliers already moved once, before this update, from the rollout's
costs (see ``neuromod.learn.trainer``).
"""

from __future__ import annotations

import torch
from torch import nn

from neuromod.learn.config import PPOLagConfig
from neuromod.learn.lagrangian import decision_advantage
from neuromod.learn.networks import Actor, Critics
from neuromod.learn.rollout import Batch
from safety import Accountant


def update(
    actor: Actor,
    critics: Critics,
    actor_opt: torch.optim.Optimizer,
    critic_opt: torch.optim.Optimizer,
    batch: Batch,
    accountant: Accountant,
    cfg: PPOLagConfig,
    generator: torch.Generator,
) -> dict[str, float | list[float]]:
    """Several epochs of clipped-surrogate minibatch steps; returns the update's losses."""
    # The priced advantage: A = (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i), with A_r
    # standardised and each A_ci centred first (``normalize_advantages``).
    # With an event-triggered action, over its decisions only (``weight``; None: all).
    adv, weight = decision_advantage(accountant, batch, cfg.normalize_advantages)

    n = batch.size
    mb_size = max(1, -(-n // cfg.num_minibatches))
    sums = torch.zeros(5, device=adv.device)  # policy loss, entropy, approx KL, clip frac, steps
    value_sums = torch.zeros(batch.targets.shape[1], device=adv.device)
    epochs_run = 0
    for _ in range(cfg.update_epochs):
        epochs_run += 1
        order = torch.randperm(n, generator=generator).to(adv.device)
        epoch_kl = torch.zeros((), device=adv.device)
        for start in range(0, n, mb_size):
            idx = order[start : start + mb_size]

            # Actor: the clipped surrogate.
            logp, entropy = actor.log_prob_entropy(batch.obs[idx], batch.actions[idx])
            log_ratio = logp - batch.logp[idx]
            ratio = log_ratio.exp()
            a = adv[idx]
            surrogate = torch.min(ratio * a, ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef) * a)
            if weight is None:
                policy_loss = -surrogate.mean()
                ent = entropy.mean()
            else:
                w = weight[idx]
                m = w.sum().clamp(min=1.0)
                policy_loss = -(surrogate * w).sum() / m
                ent = (entropy * w).sum() / m
            actor_loss = policy_loss - cfg.ent_coef * ent
            actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
            actor_opt.step()

            # Critics: one squared error per channel, each critic clipped on its own.
            values = critics(batch.obs[idx])
            value_loss = 0.5 * (values - batch.targets[idx]).square().mean(0)
            critic_opt.zero_grad(set_to_none=True)
            value_loss.sum().backward()
            critics.clip_grad_norm_(cfg.max_grad_norm)
            critic_opt.step()

            with torch.no_grad():
                # Schulman's unbiased, positive KL estimate (k3): E[(rho - 1) - log rho].
                k3 = (ratio - 1) - log_ratio
                out = ((ratio - 1).abs() > cfg.clip_coef).float()
                if weight is None:
                    approx_kl, clipped = k3.mean(), out.mean()
                else:
                    approx_kl, clipped = (k3 * w).sum() / m, (out * w).sum() / m
                sums += torch.stack(
                    [policy_loss.detach(), ent.detach(), approx_kl, clipped]
                    + [torch.ones((), device=adv.device)]
                )
                value_sums += value_loss.detach()
                epoch_kl = approx_kl
        if cfg.target_kl is not None and float(epoch_kl) > cfg.target_kl:
            break

    steps = float(sums[4])
    return {
        "policy_loss": float(sums[0]) / steps,
        "entropy": float(sums[1]) / steps,
        "approx_kl": float(sums[2]) / steps,
        "clip_fraction": float(sums[3]) / steps,
        "value_loss": (value_sums / steps).tolist(),
        "epochs": epochs_run,
        "gradient_steps": int(steps),
    }
