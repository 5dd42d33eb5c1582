"""K independent MLPs evaluated as one, with their backward pass written out.

Critic k maps x to ``q_k`` through layers ``h_{l+1} = f(h_l W_l[k] + b_l[k])`` (f = ReLU or
tanh, none after the last layer, whose width is 1); all K critics go through each layer in
one batched product. :class:`EnsembleMLP` is an autograd function whose backward is the
textbook one (Rumelhart, Hinton & Williams 1986), layer by layer from the output:

    dW_l = h_l' g_l,    db_l = sum_batch g_l,    g_{l-1} = (g_l W_l') * f'(h_l),

with f'(h) = 1[h > 0] for ReLU and 1 - h^2 for tanh, read from the saved activations.

Why not autograd on ``baddbmm``: on a CPU a TD3 step is dominated by passes over (K, 256, 256)
activations, and memory traffic, not arithmetic, sets their price. This backward computes
only what is asked for (no weight gradients when the weights are detached, as in the
actor's step; no input gradient in the critics' own step); the first layer takes its bias as
an extra input row (x gets a column of ones: one product, no bias pass, no bias-gradient
pass), and the activation derivatives are one pass each.
"""

from __future__ import annotations

from typing import Any

import torch


class EnsembleMLP(torch.autograd.Function):
    """``EnsembleMLP.apply(x, activation, W_0, b_0, ..., W_L, b_L) -> (K, B)``.

    ``x`` (B, in) is shared by the K critics; ``W_l`` (K, in_l, out_l), ``b_l`` (K, 1, out_l),
    ``out_L = 1``; ``activation`` "relu" or "tanh" (hidden layers only).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor, activation: str, *params: torch.Tensor) -> torch.Tensor:
        ws, bs = params[0::2], params[1::2]
        k = ws[0].shape[0]
        act = torch.relu_ if activation == "relu" else tanh_
        x1 = torch.cat([x, x.new_ones(x.shape[0], 1)], dim=1).unsqueeze(0).expand(k, -1, -1)
        h = act(torch.bmm(x1, torch.cat([ws[0], bs[0]], dim=1)))
        inputs = [x1, h]  # every layer's input
        for w, b in zip(ws[1:-1], bs[1:-1], strict=True):
            h = act(torch.baddbmm(b, h, w))
            inputs.append(h)
        q = torch.baddbmm(bs[-1], h, ws[-1]).squeeze(-1)
        ctx.activation = activation
        ctx.save_for_backward(*inputs, *params)
        return q

    @staticmethod
    def backward(ctx: Any, grad_q: torch.Tensor) -> tuple[torch.Tensor | None, ...]:
        saved = ctx.saved_tensors
        n_layers = len(saved) // 3
        inputs, params = saved[:n_layers], saved[n_layers:]
        ws = params[0::2]
        need_x = ctx.needs_input_grad[0]
        need = ctx.needs_input_grad[2:]
        grads: list[torch.Tensor | None] = [None] * len(params)

        g = grad_q.unsqueeze(-1)  # (K, B, 1)
        for i in range(n_layers - 1, 0, -1):
            h = inputs[i]
            if need[2 * i]:
                grads[2 * i] = torch.bmm(h.transpose(1, 2), g)
            if need[2 * i + 1]:
                grads[2 * i + 1] = g.sum(1, keepdim=True)
            if i == n_layers - 1:  # width 1: an outer product, not a degenerate bmm
                g = g * ws[i].transpose(1, 2)
            else:
                g = torch.bmm(g, ws[i].transpose(1, 2))
            g = _activation_grad(g, h, ctx.activation)
        # First layer: [x, 1] [W_0; b_0], so one product gives both gradients.
        if need[0] or need[1]:
            dwb = torch.bmm(inputs[0].transpose(1, 2), g)
            grads[0] = dwb[:, :-1].contiguous() if need[0] else None
            grads[1] = dwb[:, -1:].contiguous() if need[1] else None
        grad_x = torch.bmm(g, ws[0].transpose(1, 2)).sum(0) if need_x else None
        return (grad_x, None, *grads)


def tanh_(x: torch.Tensor) -> torch.Tensor:
    """tanh(x) = 2 sigmoid(2x) - 1, in place (no autograd; :class:`EnsembleMLP` writes its
    own backward). On CPUs without a vectorised tanh kernel (PyTorch 2.13's float32 tanh ran
    at about 7 ns per element on an AMD EPYC, its sigmoid at 1 ns) this is several times
    faster; it differs from ``torch.tanh`` by at most 2e-7 (float32 rounding of the sigmoid)."""
    return torch.sigmoid_(x.mul_(2.0)).mul_(2.0).sub_(1.0)


class FastTanh(torch.autograd.Function):
    """tanh as :func:`tanh_` computes it, with the backward g (1 - y^2) from the output."""

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        y = tanh_(x.clone())
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx: Any, g: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return g - g * y * y


def _activation_grad(g: torch.Tensor, h: torch.Tensor, activation: str) -> torch.Tensor:
    """g * f'(pre-activation), from the activation's output h (``g`` may be overwritten)."""
    if activation == "relu":
        # ReLU's own backward kernel: g where h > 0, else 0 (one pass; a bool mask is slower).
        return torch.ops.aten.threshold_backward(g, h, 0.0)
    return g.mul_(1.0 - h * h)
