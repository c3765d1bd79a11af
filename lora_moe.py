"""The paper's LoRA mixture-of-experts FFN, eq. (1), for a gated FFN (SiLU: Llama/SmolVLA, tanh-GELU:
Gemma/pi0).

    FFN_base(x) = down( act(gate x) * (up x) )
    expert e    : W_e = W + (alpha / r) B_e A_e   on each targeted projection (gate, up, down)
    FFN_e(x)    = down_e( act(gate_e x) * (up_e x) )
    FFN(x)      = FFN_base(x) + sum_{e in R} w_e (FFN_e(x) - FFN_base(x))              eq. (1)

One routing decision (router.Routing: indices (B, k), weights (B, k)) per sample, applied to every token of
that sample and shared by every layer. B_e starts at zero, so at step 0 FFN_e = FFN_base exactly and the
policy is the pretrained one. The gradient with respect to w_e is that of eq. (1), the dot product of
dL/dFFN with FFN_e - FFN_base: exactly 0 at init, so the router gets no spurious signal (tests/test_maths.py).

This file is the maths as written: each picked expert's FFN_e is computed whole. fast/fused_lora.py computes
the same function arranged for speed (one full-width `down` matmul, hand-written backwards, in-place
sampling); train.py, eval_libero.py and bench switch it on with fast.enable(policy).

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
    def __init__(
        self,
        hidden: int,
        intermediate: int,
        num_experts: int = 0,
        rank: int = 16,
        alpha: float = 16.0,
        targets: tuple = PROJECTIONS,
        activation=F.silu,
    ):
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

    def adapted(self, name: str, x: torch.Tensor, wx: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """W_e x = W x + (alpha/r) B_e A_e x for each pick e of each sample.

        x (B, T, in) shared by the picks, or (B, k, T, in) one per pick; wx = W x of the same shape, its
        last dim `out`; indices (B, k) -> (B, k, T, out)."""
        if x.dim() == 3:
            x, wx = x[:, None], wx[:, None]  # (B, 1, T, .): broadcast over the k picks
        if name not in self.targets:
            return wx.expand(indices.shape[0], indices.shape[1], *wx.shape[2:])
        A = getattr(self, f"lora_A_{name}")[indices]  # (B, k, r, in)
        B = getattr(self, f"lora_B_{name}")[indices]  # (B, k, out, r)
        return wx + self.scale * (x @ A.transpose(-1, -2)) @ B.transpose(-1, -2)  # (B, k, T, out)

    def forward(self, x: torch.Tensor, routing=None) -> torch.Tensor:
        """x (B, T, hidden); routing: a router.Routing (indices, weights (B, k)), None = dense -> (B, T,
        hidden)."""
        g, u = self.gate_proj(x), self.up_proj(x)  # (B, T, F) each
        base = self.down_proj(self.activation(g) * u)  # (B, T, hidden): FFN_base(x)
        if self.num_experts == 0 or routing is None:
            return base
        indices, w = routing.indices, routing.weights.to(base.dtype)  # (B, k) each
        h_e = self.activation(self.adapted("gate", x, g, indices)) * self.adapted(
            "up", x, u, indices
        )  # (B, k, T, F)
        ffn_e = self.adapted("down", h_e, self.down_proj(h_e), indices)  # (B, k, T, hidden): FFN_e(x)
        return base + (w[:, :, None, None] * (ffn_e - base[:, None])).sum(dim=1)  # eq. (1)
