"""The actor (a Gaussian policy mapped into the action box) and the critics.

Initialisation follows the PPO implementation study of Engstrom et al. 2020 / Andrychowicz et
al. 2021: orthogonal weights, gain sqrt(2) in hidden layers, 0.01 on the policy's output (so
the first policy is near the box centre) and 1 on the values', zero biases.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from neuromod.learn.ensemble import EnsembleMLP, FastTanh


class Tanh(nn.Module):
    """tanh through :class:`~neuromod.learn.ensemble.FastTanh` (2 sigmoid(2x) - 1; several
    times faster than ``torch.tanh`` on CPUs without a vectorised tanh, within 2e-7 of it)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return FastTanh.apply(x)


_ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": Tanh, "relu": nn.ReLU}
_LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


def _mlp(sizes: list[int], activation: str, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        lin = nn.Linear(a, b)
        last = i == len(sizes) - 2
        nn.init.orthogonal_(lin.weight, out_gain if last else math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers.append(lin)
        if not last:
            layers.append(_ACTIVATIONS[activation]())
    return nn.Sequential(*layers)


def checked_box(low: Any, high: Any) -> tuple[np.ndarray, np.ndarray]:
    """An action box's bounds as flat float64 arrays; ValueError unless they are finite, of
    one shape, and low <= high."""
    low = np.asarray(low, dtype=np.float64).reshape(-1)
    high = np.asarray(high, dtype=np.float64).reshape(-1)
    if low.shape != high.shape or not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise ValueError("the action box must have finite bounds of one shape")
    if np.any(high < low):
        raise ValueError("the action box has high < low")
    return low, high


def spec_kwargs(spec: dict[str, Any]) -> dict[str, Any]:
    """An actor's saved ``spec`` as its constructor's keyword arguments."""
    kw = {k: v for k, v in spec.items() if k != "kind"}
    kw["hidden_sizes"] = tuple(kw["hidden_sizes"])
    return kw


class Actor(nn.Module):
    """pi(a | s) = N(mu_theta(s), diag(exp(2 log_std))), state-independent log_std.

    The sample ``a`` (unbounded) is what the policy gradient sees; the env gets
    ``u = low + (f(a) + 1) / 2 (high - low)`` with f = tanh or clip(., -1, 1), an affine map of
    the squashed sample onto the action box in its physical units (mA for the neuromodulation
    tasks). As f is applied after sampling, the probability ratios of PPO need no Jacobian.
    """

    def __init__(
        self,
        obs_dim: int,
        low: np.ndarray,
        high: np.ndarray,
        hidden_sizes: tuple[int, ...] = (64, 64),
        activation: str = "tanh",
        init_log_std: float = -0.5,
        squash: str = "tanh",
    ) -> None:
        super().__init__()
        low, high = checked_box(low, high)
        if squash not in ("tanh", "clip"):
            raise ValueError(f"squash must be 'tanh' or 'clip', got {squash!r}")
        act_dim = low.size
        self.spec = {
            "obs_dim": int(obs_dim),
            "low": low.tolist(),
            "high": high.tolist(),
            "hidden_sizes": list(hidden_sizes),
            "activation": activation,
            "init_log_std": float(init_log_std),
            "squash": squash,
        }
        self.squash = squash
        self.mean = _mlp([obs_dim, *hidden_sizes, act_dim], activation, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), float(init_log_std)))
        self.register_buffer("low", torch.tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(high, dtype=torch.float32))

    @classmethod
    def from_spec(cls, spec: dict[str, Any]) -> Actor:
        """Rebuild from :attr:`spec` (the weights come from a state dict)."""
        return cls(**spec_kwargs(spec))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The Gaussian's mean (before squashing), ``(batch, act_dim)``."""
        return self.mean(obs)

    @torch.no_grad()
    def sample(
        self, obs: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(a, log pi(a|s), u)`` for standard-normal ``noise`` (drawn by the caller, so the
        random stream is the caller's generator)."""
        mu = self.mean(obs)
        a = mu + self.log_std.exp() * noise
        logp = (-0.5 * noise.square() - self.log_std - _LOG_SQRT_2PI).sum(-1)
        return a, logp, self.to_box(a)

    def log_prob_entropy(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """log pi(a|s) and the Gaussian's entropy, both ``(batch,)``."""
        mu = self.mean(obs)
        z = (actions - mu) * torch.exp(-self.log_std)
        logp = (-0.5 * z.square() - self.log_std - _LOG_SQRT_2PI).sum(-1)
        entropy = (0.5 + _LOG_SQRT_2PI + self.log_std).sum().expand(obs.shape[0])
        return logp, entropy

    def to_box(self, a: torch.Tensor) -> torch.Tensor:
        """Map unbounded samples onto the action box, in its units."""
        f = torch.tanh(a) if self.squash == "tanh" else a.clamp(-1.0, 1.0)
        return self.low + (f + 1.0) * 0.5 * (self.high - self.low)

    @torch.no_grad()
    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """The evaluation action: the mean, mapped onto the box."""
        return self.to_box(self.mean(obs))


class Critics(nn.Module):
    """K independent MLP critics (one for the reward, one per cost channel) in one module.

    Critic k has its own weights ``W_l[k]``; all K are evaluated in one batched matrix product
    per layer by :class:`~neuromod.learn.ensemble.EnsembleMLP` (K times fewer kernel calls
    than K ``nn.Linear`` stacks, and a written-out backward that skips the input gradient),
    as TD3-Lag's critics are. Output ``(batch, K)``: critic k's value (in its standardised
    units, see ``LearnerConfig.reward_scaling``).
    """

    def __init__(
        self,
        obs_dim: int,
        n_critics: int,
        hidden_sizes: tuple[int, ...] = (64, 64),
        activation: str = "tanh",
    ) -> None:
        super().__init__()
        sizes = [obs_dim, *hidden_sizes, 1]
        self.n_critics = n_critics
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
            gain = 1.0 if i == len(sizes) - 2 else math.sqrt(2)
            w = torch.empty(n_critics, a, b)
            for k in range(n_critics):
                q = torch.empty(b, a)  # nn.Linear's (out, in) layout, as _mlp initialises
                nn.init.orthogonal_(q, gain)
                w[k] = q.T
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(n_critics, 1, b)))
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        self.activation = activation

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        params = [p for wb in zip(self.weights, self.biases, strict=True) for p in wb]
        return EnsembleMLP.apply(obs, self.activation, *params).T

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """Clip each critic's gradient norm separately (so one channel's large gradient does
        not shrink another's step); returns the K norms before clipping."""
        grads = [p.grad for p in self.parameters() if p.grad is not None]
        if not grads:
            return torch.zeros(self.n_critics)
        sq = sum(g.reshape(self.n_critics, -1).square().sum(1) for g in grads)
        norms = sq.sqrt()
        scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
        for g in grads:
            g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
        return norms
