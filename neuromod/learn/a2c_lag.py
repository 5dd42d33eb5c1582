"""A2C-Lag: one policy update from one rollout, top to bottom.

Advantage actor-critic (Mnih et al. 2016, "Asynchronous methods for deep reinforcement
learning", synchronous variant) on the Lagrangian advantage of the safety accountant,

    A_t = (A^r_t - sum_i lambda_i A^ci_t) / (1 + sum_i lambda_i),

with one gradient step per rollout: the actor follows the policy gradient (Sutton et al.
2000; Williams 1992)

    L_pi = -E_t[ log pi_theta(a_t|s_t) A_t ] - c_H E_t[H(pi(.|s_t))],

and critic k (reward, then each constrained cost) takes one step on 1/2 E_t[(V_k(s_t) -
R^k_t)^2] against its GAE(lambda) target. Adam for both (A2C's original RMSprop works too;
Adam with eps 1e-5 is what our PPO uses, so the two differ only in the update rule).
"""

from __future__ import annotations

import torch
from torch import nn

from neuromod.learn.config import A2CLagConfig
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
    cfg: A2CLagConfig,
    generator: torch.Generator,
) -> dict[str, float | list[float]]:
    """One actor step and one critic step on the whole rollout; returns the losses."""
    # The priced advantage: A = (A_r - sum_i lambda_i A_ci) / (1 + sum_i lambda_i), with A_r
    # standardised and each A_ci centred first (``normalize_advantages``).
    # With an event-triggered action, over its decisions only (``w``; None: all).
    adv, w = decision_advantage(accountant, batch, cfg.normalize_advantages)
    logp, entropy = actor.log_prob_entropy(batch.obs, batch.actions)
    if w is None:
        policy_loss = -(logp * adv).mean()
        ent = entropy.mean()
    else:
        m = w.sum().clamp(min=1.0)
        policy_loss = -(logp * adv * w).sum() / m
        ent = (entropy * w).sum() / m

    # Actor: the policy gradient with the priced advantage.
    actor_loss = policy_loss - cfg.ent_coef * ent
    actor_opt.zero_grad(set_to_none=True)
    actor_loss.backward()
    nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
    actor_opt.step()

    # Critics: one squared error per channel, each critic clipped on its own.
    values = critics(batch.obs)
    value_loss = 0.5 * (values - batch.targets).square().mean(0)
    critic_opt.zero_grad(set_to_none=True)
    value_loss.sum().backward()
    critics.clip_grad_norm_(cfg.max_grad_norm)
    critic_opt.step()

    with torch.no_grad():
        # KL(pi_old || pi_new) of the step just taken: the updated actor's log-probabilities
        # (before the step, the actor equals the rollout policy and the estimate is ~0).
        logp_new, _ = actor.log_prob_entropy(batch.obs, batch.actions)
        log_ratio = logp_new - batch.logp
        approx_kl = ((log_ratio.exp() - 1) - log_ratio).mean()
    return {
        "policy_loss": float(policy_loss.detach()),
        "entropy": float(ent.detach()),
        "approx_kl": float(approx_kl),
        "value_loss": value_loss.detach().tolist(),
        "gradient_steps": 1,
    }
