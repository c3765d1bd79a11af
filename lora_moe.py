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

At small widths the cost is per op, not per FLOP, so two pieces have hand-written backwards (tested
against autograd through eq. (1) in tests/test_maths.py): LoRADelta, the rank-r delta as one node, and
TopOneMix, which at k = 1 (w = 1 in value) never forms h_0 in the forward.

num_experts = 0 is the dense baseline: exactly the backbone's FFN, no extra parameters.
Parameter names keep the checkpoint's (`gate_proj`, `up_proj`, `down_proj`); the experts are stacked
tensors `lora_A_<proj>` (E, r, in) and `lora_B_<proj>` (E, out, r).
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

PROJECTIONS = ("gate", "up", "down")


class LoRADelta(torch.autograd.Function):
    """One expert's rank-r delta per sample, y = base + s (w z) B^T with z = x A^T, as one autograd node.

    x (N, T, in), A (N, r, in), B (N, out, r), base (N, T, out) or None (0); w (N, 1, 1) or None (1).
    Backward by hand: at small widths the view/expand/matmul nodes autograd would record cost as much as
    the rank-r products themselves.
        dbase = G,   dB = s G^T (w z),   d(wz) = s G B,   dw = sum_{T, r} d(wz) z,   dA = (w d(wz))^T x,
        dx = (w d(wz)) A
    """

    @staticmethod
    def forward(ctx, x, base, A, B, w, scale):
        z = torch.bmm(x, A.transpose(1, 2))  # (N, T, r)
        zw = z if w is None else z * w  # (N, T, r)
        ctx.save_for_backward(x, A, B, z, w)
        ctx.scale = scale
        if base is None:
            return torch.bmm(zw, B.transpose(1, 2)) * scale  # (N, T, out)
        return torch.baddbmm(base, zw, B.transpose(1, 2), alpha=scale)  # (N, T, out): the add rides in the matmul

    @staticmethod
    def backward(ctx, grad):  # grad (N, T, out) -> grads of (x, base, A, B, w, scale)
        x, A, B, z, w = ctx.saved_tensors
        dzw = torch.bmm(grad, B) * ctx.scale  # (N, T, r)
        dB = torch.bmm(grad.transpose(1, 2), z if w is None else z * w) * ctx.scale  # (N, out, r)
        dw = None if w is None else (dzw * z).sum(dim=(1, 2), keepdim=True)  # (N, 1, 1)
        dz = dzw if w is None else dzw * w  # (N, T, r)
        dx = torch.bmm(dz, A) if ctx.needs_input_grad[0] else None  # (N, T, in)
        return dx, grad if ctx.needs_input_grad[1] else None, torch.bmm(dz.transpose(1, 2), x), dB, dw, None


class TopOneMix(torch.autograd.Function):
    """k = 1's mix h = h_0 + w (h_e - h_0), where w is 1 in value (router.py's straight-through weight).

    Forward: h = h_e, so h_0 = act(g) * u is never formed. Backward: autograd's gradients of eq. (1) at w = 1,
        dL/dh_e = dL/dh,   dL/dw = sum_{T, F} dL/dh * (h_e - h_0),   dL/dh_0 = (1 - w) dL/dh = 0,
    with h_0 formed once, in the backward, for the router's dot product only. With LoRADelta this took the
    smolvla-tiny FFN from 2.73x to 2.43x dense, fwd + bwd (README, Speed): its extra cost is per op.
    """

    @staticmethod
    def forward(ctx, h_e, w, g, u, activation):  # h_e, g, u (B, T, F); w (B, 1)
        ctx.save_for_backward(h_e, g, u)
        ctx.activation = activation
        return h_e.view_as(h_e)  # (B, T, F): a view, no copy (a Function may not return an input as it is)

    @staticmethod
    def backward(ctx, grad):  # grad (B, T, F) -> grads of (h_e, w, g, u, activation)
        h_e, g, u = ctx.saved_tensors
        h_0 = ctx.activation(g) * u  # (B, T, F)
        grad_w = (grad * (h_e - h_0)).sum(dim=(1, 2))[:, None]  # (B, 1)
        return grad, grad_w, None, None, None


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

    def lora(self, name: str, x: torch.Tensor, base, indices: torch.Tensor, w=None) -> torch.Tensor:
        """base + w (alpha/r) B_e A_e x, pick by pick: x (B k, T, in), base (B k, T, out) or None, indices (B, k),
        w (B k,) or None -> (B k, T, out). Picks are sample-major: row b k + j is sample b's j-th pick."""
        dtype = x.dtype if base is None else base.dtype  # bf16 under autocast: the projection's output
        A = getattr(self, f"lora_A_{name}")[indices.flatten()].to(dtype)  # (B k, r, in): gathered, no loop
        B = getattr(self, f"lora_B_{name}")[indices.flatten()].to(dtype)  # (B k, out, r)
        w = None if w is None else w.to(dtype)[:, None, None]  # (B k, 1, 1)
        return LoRADelta.apply(x.to(dtype), base, A, B, w, self.scale)

    def adapted(self, name: str, x: torch.Tensor, base: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """The projection of each pick's expert: x (B, T, in), base (B, T, out) -> (B, k, T, out)."""
        batch, k = indices.shape
        if name not in self.targets:
            return base[:, None].expand(batch, k, *base.shape[1:])  # a view: no copy at any k
        picks = lambda t: t[:, None].expand(batch, k, *t.shape[1:]).flatten(0, 1)  # (B k, T, .): views at k = 1
        return self.lora(name, picks(x), picks(base), indices).view(batch, k, *base.shape[1:])

    def forward(self, x: torch.Tensor, routing=None) -> torch.Tensor:
        """x (B, T, hidden); routing: a router.Routing (indices, weights (B, k)), None = dense -> (B, T, hidden)."""
        g, u = self.gate_proj(x), self.up_proj(x)  # (B, T, F) each, computed once
        if self.num_experts == 0 or routing is None:
            return self.down_proj(self.activation(g) * u)  # the base FFN
        indices, w = routing.indices, routing.weights.to(x.dtype)  # (B, k) each
        batch, k = indices.shape
        h_e = self.activation(self.adapted("gate", x, g, indices)) * self.adapted("up", x, u, indices)  # (B, k, T, F)
        if k == 1:
            # h = h_e in value; with grad, TopOneMix gives w its gradient of eq. (1) without forming h_0
            h_mix = TopOneMix.apply(h_e[:, 0], w, g, u, self.activation) if torch.is_grad_enabled() else h_e[:, 0]
        else:
            h0 = self.activation(g) * u  # (B, T, F): the base FFN's hidden
            h_mix = h0 + (w[:, :, None, None] * (h_e - h0[:, None])).sum(dim=1)  # (B, T, F)
        out = self.down_proj(h_mix)  # (B, T, hidden): the one full-width down matmul
        if "down" not in self.targets:
            return out
        # + sum_e w_e (alpha/r) B_e A_e h_e: w_e scales the rank-r codes; at k = 1 the add rides in the matmul
        if k == 1:
            return self.lora("down", h_e[:, 0], out, indices, w.flatten())  # (B, T, hidden)
        deltas = self.lora("down", h_e.flatten(0, 1), None, indices, w.flatten())  # (B k, T, hidden)
        return out + deltas.view(batch, k, *out.shape[1:]).sum(dim=1)
