"""The paper's router (Sec. 3.2): one decision per forward pass, shared by every action-expert layer.

    c      = [ MaskedMeanPool(VLM(I, l, s)) || W_s s ]        (B, 2 * vlm_hidden)   paper eq. (2)
             (+ MeanPool(suffix tokens) when router_sees_action: the noised chunk a_t and time t,
              as the paper's Fig. 1 caption allows; router_input = state: the normalised state alone,
              an ablation, policy.encode)
    logits = MLP(c)                                            (B, E)
    p      = softmax(logits)
    R      = top-k(p);  w_e = p_e / sum_{j in R} p_j           renormalised (Mixtral)

Top-1 pitfall: with k = 1 the renormalised weight is p_e / p_e = 1 whatever the logits, so the
flow-matching loss sends no gradient into the router and only the balancing loss trains it. Our fix is
a straight-through weight for k = 1: w = (p_e - stopgrad(p_e)) + 1. Its value is exactly 1 (the forward
pass is the renormalised one, weights still sum to 1) while dL/dlogits = dL/dw * dp_e/dlogits, the
gradient Switch Transformer gets by scaling with the raw probability. For k >= 2 the renormalised
weights already depend on the logits and are used as they are.

Balancing loss (Switch Transformer), with our scale convention:

    f_i  = (# of the B*k picks that chose expert i) / (B*k)     fraction of picks, no gradient
    P_i  = mean over the batch of p_i                           mean full-softmax probability
    L_LB = E * sum_i f_i * P_i

With f divided by k (megablocks' convention, not transformers' Mixtral one) L_LB = 1 at perfectly
uniform routing for every k, and E when every sample picks the same expert with certainty.
Optional ST-MoE z-loss: mean(logsumexp(logits)^2), which keeps logits small.

Routing is per sample, so a batch of B gives only B*k picks for E experts: per-batch balance is noisy
for small B. Use a larger batch (or gradient accumulation window in train.py's statistics) when
reading the routing health numbers.
"""

from typing import NamedTuple

import torch
import torch.nn as nn
import torch.nn.functional as F


class Routing(NamedTuple):
    indices: torch.Tensor  # (B, k) long: the chosen experts, most probable first
    weights: torch.Tensor  # (B, k): mixing weights, sum to 1 per sample
    probs: torch.Tensor | None = None  # (B, E): full softmax, for the balancing loss and for logging
    logits: torch.Tensor | None = None  # (B, E): pre-softmax, for the z-loss
    steps: torch.Tensor | None = (
        None  # (B, K) long: top-1 expert at each Euler step (a router that sees a_t fires at each)
    )


def chunk_expert(routing: Routing) -> torch.Tensor:
    """The expert behind a chunk, (B,) long: the top-1 pick of a router that fires once per chunk; for one
    that fires at every Euler step (router_sees_action), the expert most steps used (ties: the lowest id),
    i.e. the one that integrated most of the chunk's velocity field."""
    if routing.steps is None:
        return routing.indices[:, 0]
    E = int(routing.steps.max()) + 1
    counts = F.one_hot(routing.steps, E).sum(dim=1)  # (B, E) steps per expert
    return counts.argmax(dim=-1)  # first maximum = lowest id


class Router(nn.Module):
    """A small MLP g_phi: context c (B, context_dim) -> logits over E experts -> top-k Routing."""

    def __init__(self, context_dim: int, num_experts: int, top_k: int = 1, hidden_dim: int = 256):
        super().__init__()
        if not 1 <= top_k <= num_experts:
            raise ValueError(f"top_k={top_k} must be in [1, num_experts={num_experts}]")
        self.num_experts, self.top_k = num_experts, top_k
        self.mlp = nn.Sequential(
            nn.Linear(context_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, num_experts)
        )
        # Small output weights start the router near uniform, so no expert wins by initialisation.
        nn.init.normal_(self.mlp[2].weight, std=1e-3)
        nn.init.zeros_(self.mlp[2].bias)

    def forward(self, context: torch.Tensor, force_expert=None) -> Routing:
        """context (B, context_dim) -> Routing. force_expert: None, an int, or (B,) long with -1 = free."""
        logits = self.mlp(context.float())  # (B, E); fp32 so softmax/top-k are stable under autocast
        probs = logits.softmax(dim=-1)  # (B, E)
        top_p, indices = probs.topk(self.top_k, dim=-1)  # (B, k), (B, k)
        if self.top_k == 1:
            # straight-through: value exactly 1, gradient of p_e. (p - p) + 1 is 1.0 bit for bit; 1 + p - p is
            # not (1 - 2^-24 for a quarter of p's), and forcing the router's own pick (weight 1.0) must
            # repeat the free rollout bit for bit (experiments/interventions.py)
            weights = top_p - top_p.detach() + 1.0
        else:
            weights = top_p / top_p.sum(dim=-1, keepdim=True)  # (B, k) renormalised
        if force_expert is not None:
            indices, weights = apply_override(indices, weights, force_expert, self.num_experts)
        return Routing(indices, weights, probs, logits)


def apply_override(indices, weights, force_expert, num_experts: int):
    """Manual routing (paper Sec. 4.4): forced samples use exactly one expert with weight 1.

    force_expert: int (all samples) or (B,) long where -1 keeps the router's choice. A forced sample
    gets indices [e, e, ...] and weights [1, 0, ...], so its FFN is FFN_base + (FFN_e - FFN_base).
    """
    B, k = indices.shape
    force = torch.as_tensor(force_expert, device=indices.device, dtype=torch.long).expand(B)  # (B,)
    if (force >= num_experts).any() or (force < -1).any():
        raise ValueError(f"force_expert must be -1 or in [0, {num_experts - 1}], got {force.tolist()}")
    forced = force >= 0  # (B,)
    one_hot = torch.zeros_like(weights)
    one_hot[:, 0] = 1.0  # (B, k): [1, 0, ..., 0]
    indices = torch.where(forced[:, None], force[:, None].expand(B, k), indices)  # (B, k)
    weights = torch.where(forced[:, None], one_hot, weights)  # (B, k)
    return indices, weights


def load_balancing_loss(routing: Routing) -> torch.Tensor:
    """L_LB = E * sum_i f_i * P_i (f = fraction of the B*k picks, P = mean softmax). 1 at uniform."""
    B, E = routing.probs.shape
    counts = F.one_hot(routing.indices, E).sum(dim=(0, 1)).float()  # (E,) picks per expert
    f = counts / counts.sum()  # (E,), no gradient: argmax is not differentiable
    P = routing.probs.mean(dim=0)  # (E,), carries the gradient
    return E * (f * P).sum()


def z_loss(routing: Routing) -> torch.Tensor:
    """ST-MoE router z-loss: mean(logsumexp(logits)^2)."""
    return routing.logits.logsumexp(dim=-1).pow(2).mean()


def routing_stats(indices: torch.Tensor, num_experts: int) -> dict:
    """Routing health over a window of decisions: experts used, entropy (nats) and largest share."""
    counts = torch.bincount(indices.flatten().cpu(), minlength=num_experts).float()  # (E,)
    share = counts / counts.sum().clamp(min=1.0)
    nz = share[share > 0]
    return {
        "experts_used": int((counts > 0).sum()),
        "route_entropy": float(-(nz * nz.log()).sum()),
        "max_share": float(share.max()),
    }
