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

    def adapted(self, name: str, x: torch.Tensor, base: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """base + (alpha/r) B_e A_e x for each of the k picks: x (B, T, in), base (B, T, out) -> (B, k, T, out).

        The add and the scale ride inside one batched matmul (baddbmm): at small widths every separate
        full-width op costs as much as the rank-r matmuls themselves.
        """
        batch, k = indices.shape
        if name not in self.targets:
            return base[:, None].expand(batch, k, *base.shape[1:])
        A = getattr(self, f"lora_A_{name}")[indices].to(x.dtype)  # (B, k, r, in): gathered, no loop over samples
        B = getattr(self, f"lora_B_{name}")[indices].to(x.dtype)  # (B, k, out, r)
        z = torch.matmul(x[:, None], A.transpose(-1, -2)).flatten(0, 1)  # (B k, T, r)
        out = torch.baddbmm(base[:, None].expand(batch, k, *base.shape[1:]).flatten(0, 1), z,
                            B.transpose(-1, -2).flatten(0, 1), alpha=self.scale)  # (B k, T, out)
        return out.view(batch, k, *base.shape[1:])

    def forward(self, x: torch.Tensor, routing=None) -> torch.Tensor:
        """x (B, T, hidden); routing: a router.Routing (indices, weights (B, k)), None = dense -> (B, T, hidden)."""
        g, u = self.gate_proj(x), self.up_proj(x)  # (B, T, F) each, computed once
        h0 = self.activation(g) * u  # (B, T, F): the base FFN's hidden
        if self.num_experts == 0 or routing is None:
            return self.down_proj(h0)
        indices, w = routing.indices, routing.weights.to(x.dtype)  # (B, k) each
        batch, k = indices.shape
        h_e = self.activation(self.adapted("gate", x, g, indices)) * self.adapted("up", x, u, indices)  # (B, k, T, F)
        if k == 1:  # h0 + w (h_e - h0) in one op
            h_mix = torch.lerp(h0, h_e[:, 0], w[:, :, None].to(h_e.dtype))  # (B, T, F); bf16 under autocast
        else:
            h_mix = h0 + (w[:, :, None, None] * (h_e - h0[:, None])).sum(dim=1)  # (B, T, F)
        out = self.down_proj(h_mix)  # (B, T, hidden): the one full-width down matmul
        if "down" not in self.targets:
            return out
        # + sum_e w_e (alpha/r) B_e A_e h_e: w_e scales the rank-r codes, the sum over picks is the (k, r)
        # contraction of one matmul
        A = self.lora_A_down[indices].to(x.dtype)  # (B, k, r, F)
        B = self.lora_B_down[indices].to(x.dtype)  # (B, k, hidden, r)
        z = torch.matmul(h_e, A.transpose(-1, -2)) * w[:, :, None, None]  # (B, k, T, r)
        z = z.transpose(1, 2).reshape(batch, -1, k * self.rank)  # (B, T, k r)
        return torch.baddbmm(out, z, B.permute(0, 1, 3, 2).reshape(batch, k * self.rank, -1), alpha=self.scale)
