"""Multilayer perceptrons, one per agent evaluated in one grouped computation.

The paper instantiates every function approximator as an MLP with hidden layers 1024-1024-256,
ReLU activations and Xavier normal initialisation (Hyperparameters appendix). Per-agent
networks (the safety functions F_i* and the actors pi_i*) are stored as stacked weights
``[K, in, out]`` and evaluated with one batched matmul per layer, not a Python loop over agents.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Sequence

import torch
from torch import nn

from shieldkit.shield_meta import PAPER_HIDDEN

__all__ = ["GroupedLinear", "GroupedMLP", "adam", "mlp"]


class GroupedLinear(nn.Module):
    """K independent linear layers applied to K inputs at once.

    ``weight`` is ``[K, in, out]``; ``forward`` maps ``[B, K, in] -> [B, K, out]``.
    """

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        self.members = members
        self.in_features = in_features
        self.out_features = out_features
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features))
        self.bias = nn.Parameter(torch.zeros(members, out_features))
        for k in range(members):
            # Xavier normal per member: fan_in = in, fan_out = out (as nn.Linear would see it).
            nn.init.xavier_normal_(self.weight.data[k].T)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Member-major ``x``: [K, B, in] -> [K, B, out] (one bmm for all members)."""
        return torch.baddbmm(self.bias.unsqueeze(1), x, self.weight)


class GroupedMLP(nn.Module):
    """K independent MLPs (ReLU, Xavier normal) evaluated together: [B, K, in] -> [B, K, out]."""

    def __init__(
        self,
        members: int,
        in_features: int,
        out_features: int,
        hidden: Sequence[int] = PAPER_HIDDEN,
    ) -> None:
        super().__init__()
        sizes = [in_features, *hidden, out_features]
        self.layers = nn.ModuleList(
            GroupedLinear(members, a, b) for a, b in itertools.pairwise(sizes)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x``: [B, K, in] -> [B, K, out]."""
        h = x.transpose(0, 1).contiguous()
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            # GroupedLinear.forward without nn.Module's call machinery (no hooks are used):
            # at B = 64 that machinery cost as much as the three matmuls' dispatch.
            h = layer.forward(h)
            if i < last:
                h = torch.relu(h)
        return h.transpose(0, 1)


def mlp(in_features: int, out_features: int, hidden: Sequence[int] = PAPER_HIDDEN) -> nn.Sequential:
    """A plain MLP (ReLU, Xavier normal weights, zero biases): [B, in] -> [B, out]."""
    sizes = [in_features, *hidden, out_features]
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        linear = nn.Linear(a, b)
        nn.init.xavier_normal_(linear.weight)
        nn.init.zeros_(linear.bias)
        layers.append(linear)
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam (the paper's optimizer) with torch's fused kernel.

    The same update as the default implementation, which on the CPU loops over the
    parameters with several passes each and costs more than the minibatch's matmuls
    (docs/measurements.md).
    """
    return torch.optim.Adam(params, lr=lr, fused=True)
