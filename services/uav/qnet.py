"""A swarm's Q-networks as one set of stacked weight tensors, run in one batched matmul per layer.

Agent a's MLP is ``params["w{l}"][a]`` ([in, out]) and ``params["b{l}"][a]`` ([out]) for each layer
l, ReLU between layers, 11 Q-values out. Stacking the A networks turns A small matmuls into one
``torch.baddbmm`` per layer (forward and backward), which is what makes 150 independent DQNs cost
about as much as one big one; the agents still never share a weight between aggregation rounds.
The federated aggregators (``services/aggregator/federated.py``) take and return the same dicts.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

Params = dict[str, Tensor]


def layer_sizes(obs_dim: int, hidden: tuple[int, ...], n_actions: int) -> list[int]:
    return [obs_dim, *hidden, n_actions]


def init_params(n_agents: int, sizes: list[int], generator: torch.Generator) -> Params:
    """PyTorch's default Linear initialisation (uniform +-1/sqrt(fan_in)), drawn per agent."""
    params = {}
    for l, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        bound = 1.0 / math.sqrt(fan_in)
        params[f"w{l}"] = (torch.rand(n_agents, fan_in, fan_out, generator=generator) * 2 - 1) * bound
        params[f"b{l}"] = (torch.rand(n_agents, fan_out, generator=generator) * 2 - 1) * bound
    return params


def n_layers(params: Params) -> int:
    return len(params) // 2


def forward(params: Params, x: Tensor) -> Tensor:
    """Q-values [A, B, n_actions] of observations x [A, B, D], each agent with its own weights."""
    last = n_layers(params) - 1
    for l in range(last + 1):
        x = torch.baddbmm(params[f"b{l}"].unsqueeze(1), x, params[f"w{l}"])
        if l < last:
            x = torch.relu_(x)  # in place: baddbmm's backward does not need its output
    return x


def forward_one(params: Params, agent: int, x: Tensor) -> Tensor:
    """Agent ``agent``'s Q-values for x [B, D], layer by layer (the reference for tests)."""
    last = n_layers(params) - 1
    for l in range(last + 1):
        x = x @ params[f"w{l}"][agent] + params[f"b{l}"][agent]
        if l < last:
            x = torch.relu(x)
    return x


def flops_per_sample(sizes: list[int]) -> int:
    """Multiply-adds x 2 of one forward pass of one sample."""
    return 2 * sum(i * o for i, o in zip(sizes[:-1], sizes[1:], strict=True))


def architecture(params: Params) -> list[int]:
    """Layer sizes [D, h1, ..., n_actions] of stacked (or global) parameters."""
    ws = [params[f"w{l}"] for l in range(n_layers(params))]
    return [ws[0].shape[-2], *(w.shape[-1] for w in ws)]
