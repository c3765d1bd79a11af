"""The paper's LoRA mixture-of-experts FFN, eq. (1), for a gated FFN (SiLU: Llama/SmolVLA, tanh-GELU: Gemma/pi0).

    FFN_base(x) = down( act(gate x) * (up x) )
    expert e    : W_e = W + (alpha / r) B_e A_e   on each targeted projection (gate, up, down)
    FFN(x)      = FFN_base(x) + sum_{e in R} w_e (FFN_e(x) - FFN_base(x))              eq. (1)

One routing decision (router.Routing: indices (B, k), weights (B, k)) per sample, applied to every token of that
sample. B_e starts at zero, so at step 0 FFN = FFN_base exactly: the pretrained policy.

Cost: the base projections run once. Because `down` is linear,

    FFN(x) = down( h_0 + sum_e w_e (h_e - h_0) ) + sum_e w_e (alpha/r) B_e^down A_e^down h_e,
    h_0 = act(gate x) * (up x),   h_e = act(gate x + d_e^gate) * (up x + d_e^up),

so there is still a single full-width `down` matmul, and each expert adds only its rank-r deltas
(k * r * (in + out) multiply-adds per projection and token against in * out for the base: about 3% for
SmolVLA's 720 -> 2048 with r = 16, k = 1). Gradients with respect to w_e are those of eq. (1) itself,
i.e. proportional to FFN_e - FFN_base, so at init (B = 0) the router sees no spurious signal.

num_experts = 0 is the dense baseline: exactly the backbone's FFN, no extra parameters.
Parameter names keep the checkpoint's (`gate_proj`, `up_proj`, `down_proj`); the experts are stacked
tensors `lora_A_<proj>` (E, r, in) and `lora_B_<proj>` (E, out, r).
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

PROJECTIONS = ("gate", "up", "down")


class LoRAMoEFFN(nn.Module):
    def __init__(self, hidden: int, intermediate: int, num_experts: int = 0, rank: int = 16,
                 alpha: float = 16.0, targets: tuple = PROJECTIONS, activation=F.silu):
        super().__init__()
        self.activation = activation  # F.silu (SmolVLA), or GELU-tanh for pi0's GeGLU
        self.gate_proj = nn.Linear(hidden, intermediate, bias=False)
        self.up_proj = nn.Linear(hidden, intermediate, bias=False)
        self.down_proj = nn.Linear(intermediate, hidden, bias=False)
        unknown = set(targets) - set(PROJECTIONS)
        if unknown:
            raise ValueError(f"unknown LoRA targets {sorted(unknown)}; choose from {PROJECTIONS}")
        self.num_experts, self.rank, self.targets = num_experts, rank, tuple(targets)
        self.scale = alpha / rank  # the LoRA (alpha / r)
        if num_experts == 0:
            return
        for name in self.targets:
            lin = getattr(self, f"{name}_proj")
            A = torch.empty(num_experts, rank, lin.in_features)
            # Kaiming-uniform A (as peft does) and zero B: the delta B A is exactly zero at init.
            bound = 1.0 / math.sqrt(lin.in_features)
            setattr(self, f"lora_A_{name}", nn.Parameter(A.uniform_(-bound, bound)))
            setattr(self, f"lora_B_{name}", nn.Parameter(torch.zeros(num_experts, lin.out_features, rank)))

    def delta(self, name: str, x: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """The routed experts' LoRA delta (alpha/r) B_e A_e x for each of the k picks: (B, k, T, out).

        x: (B, T, in) shared by the k picks, or (B, k, T, in) per pick (the down projection's input).
        """
        A = getattr(self, f"lora_A_{name}")[indices]  # (B, k, r, in): gathered, no loop over samples
        B = getattr(self, f"lora_B_{name}")[indices]  # (B, k, out, r)
        if x.dim() == 3:
            h = torch.einsum("bti,bkri->bktr", x, A.to(x.dtype))  # (B, k, T, r)
        else:
            h = torch.einsum("bkti,bkri->bktr", x, A.to(x.dtype))  # (B, k, T, r)
        return self.scale * torch.einsum("bktr,bkor->bkto", h, B.to(x.dtype))  # (B, k, T, out)

    def forward(self, x: torch.Tensor, routing=None) -> torch.Tensor:
        """x (B, T, hidden); routing: a router.Routing (indices, weights (B, k)), None = dense -> (B, T, hidden)."""
        g, u = self.gate_proj(x), self.up_proj(x)  # (B, T, F) each, computed once
        h0 = self.activation(g) * u  # (B, T, F): the base FFN's hidden
        if self.num_experts == 0 or routing is None:
            return self.down_proj(h0)
        indices = routing.indices  # (B, k)
        w = routing.weights.to(x.dtype)[:, :, None, None]  # (B, k, 1, 1)
        g_e = g[:, None] + self.delta("gate", x, indices) if "gate" in self.targets else g[:, None]
        u_e = u[:, None] + self.delta("up", x, indices) if "up" in self.targets else u[:, None]
        h_e = self.activation(g_e) * u_e  # (B, k, T, F): each routed expert's hidden
        h_mix = h0 + (w * (h_e - h0[:, None])).sum(dim=1)  # (B, T, F)
        out = self.down_proj(h_mix)  # (B, T, hidden): the one full-width down matmul
        if "down" in self.targets:
            out = out + (w * self.delta("down", h_e, indices)).sum(dim=1)  # (B, T, hidden)
        return out
