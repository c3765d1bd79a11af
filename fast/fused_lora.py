"""The LoRA-MoE FFN's fast path: lora_moe.LoRAMoEFFN with hand-written backwards and in-place sampling.

The same maths as lora_moe.py's eq. (1), arranged for speed (fast.enable swaps it in; tests/test_maths.py
checks the loss and every gradient against the plain module):

    FFN(x) = down( h_0 + sum_e w_e (h_e - h_0) ) + sum_e w_e (alpha/r) B_e^down A_e^down h_e,
    h_0 = act(gate x) * (up x),   h_e = act(gate x + d_e^gate) * (up x + d_e^up),

because `down` is linear: one full-width `down` matmul, and each expert adds only its rank-r deltas
(k * r * (in + out) multiply-adds per projection and token against in * out for the base: about 3% for
SmolVLA's 720 -> 2048 with r = 16, k = 1). The rank-r adds ride inside `baddbmm`.

At small widths the cost is per op and per (B, T, F) pass, not per FLOP, so two autograd nodes have
hand-written backwards: TopOneHidden, the expert's hidden at k = 1 (w = 1 in value, so the forward never
forms h_0), and LoRADelta, one rank-r delta (the down projection's at k = 1, every projection's at k > 1).
Without a graph (sampling) the same maths runs as plain ops, the k = 1 deltas added in place into the base
projections: the smolvla-tiny chunk (batch 1, 1 CPU thread) goes from 1.28x to 1.18x dense.
"""

import torch
import torch.nn.functional as F

from lora_moe import LoRAMoEFFN


def delta(x, base, A, B, w, scale, inplace=False):
    """base + s (w z) B^T with z = x A^T: x (N, T, in), A (N, r, in), B (N, out, r), base (N, T, out) or None
    (0), w (N, 1, 1) or None (1) -> (y (N, T, out), z (N, T, r)). inplace: y is base, overwritten (sampling:
    no graph keeps base, so its copy is saved)."""
    z = torch.bmm(x, A.transpose(1, 2))  # (N, T, r)
    zw = z if w is None else z * w  # (N, T, r)
    if base is None:
        return torch.bmm(zw, B.transpose(1, 2)) * scale, z  # (N, T, out)
    if inplace:
        return base.baddbmm_(zw, B.transpose(1, 2), alpha=scale), z
    return torch.baddbmm(
        base, zw, B.transpose(1, 2), alpha=scale
    ), z  # (N, T, out): the add rides in the matmul


def delta_grads(grad, x, A, B, z, w, scale):
    """The backward of delta() by hand, grad (N, T, out) -> (dx, dA, dB, dw); dbase = grad:
    dB = s G^T (w z),   d(wz) = s G B,   dw = sum_{T, r} d(wz) z,   dA = (w d(wz))^T x,   dx = (w d(wz)) A"""
    dzw = torch.bmm(grad, B) * scale  # (N, T, r)
    dB = torch.bmm(grad.transpose(1, 2), z if w is None else z * w) * scale  # (N, out, r)
    dw = None if w is None else (dzw * z).sum(dim=(1, 2), keepdim=True)  # (N, 1, 1)
    dz = dzw if w is None else dzw * w  # (N, T, r)
    return torch.bmm(dz, A), torch.bmm(dz.transpose(1, 2), x), dB, dw  # dx (N, T, in), dA (N, r, in)


def activation_grad(activation, pre, grad):
    """grad * act'(pre): aten's closed form for SiLU and tanh-GELU; any other activation by autograd on the
    one op."""
    if activation is F.silu:
        return torch.ops.aten.silu_backward(grad, pre)
    if getattr(activation, "gelu_approximate", None) == "tanh":  # pi0's gelu_tanh
        return torch.ops.aten.gelu_backward(grad, pre, approximate="tanh")
    with torch.enable_grad():
        p = pre.detach().requires_grad_()
        return torch.autograd.grad(activation(p), p, grad)[0]


class LoRADelta(torch.autograd.Function):
    """One expert's rank-r delta per sample, y = base + s (w z) B^T, as one autograd node (see delta()).

    At small widths the view/expand/matmul nodes autograd would record cost as much as the rank-r products
    themselves, so the backward is delta_grads(), by hand.
    """

    @staticmethod
    def forward(ctx, x, base, A, B, w, scale):
        y, z = delta(x, base, A, B, w, scale)
        ctx.save_for_backward(x, A, B, z, w)
        ctx.scale = scale
        return y

    @staticmethod
    def backward(ctx, grad):  # grad (N, T, out) -> grads of (x, base, A, B, w, scale)
        x, A, B, z, w = ctx.saved_tensors
        dx, dA, dB, dw = delta_grads(grad, x, A, B, z, w, ctx.scale)
        return (
            dx if ctx.needs_input_grad[0] else None,
            grad if ctx.needs_input_grad[1] else None,
            dA,
            dB,
            dw,
            None,
        )


def top_one_hidden(x, g, u, A_g, B_g, A_u, B_u, scale, activation, inplace=False):
    """p = base + s (x A^T) B^T for gate and up, and h_e = act(p_g) * p_u: x (B, T, in), g, u (B, T, F) ->
    p_g, p_u, z_g, z_u, act(p_g), h_e. inplace (sampling): p_g, p_u overwrite g, u."""
    p_g, z_g = delta(x, g, A_g, B_g, None, scale, inplace)  # (B, T, F), (B, T, r)
    p_u, z_u = delta(x, u, A_u, B_u, None, scale, inplace)
    a = activation(p_g)  # (B, T, F)
    return p_g, p_u, z_g, z_u, a, a * p_u


class TopOneHidden(torch.autograd.Function):
    """k = 1: the expert's hidden h_e = act(p_g) * p_u, p = base + s (x A^T) B^T (gate, up), as one node.

    The mix h = h_0 + w (h_e - h_0) is h_e in value (w = 1: router.py's straight-through weight), so the
    forward never forms h_0. It returns h_e twice: as the mix, which `down` reads, and as FFN_e's own
    hidden, which the down delta reads (eq. (1): FFN_e's down acts on h_e). The backward is autograd's for
    eq. (1) at w = 1, with G = dL/dh_mix + dL/dh_own:
        dL/dp_u = G act(p_g),   dL/dp_g = act'(p_g) G p_u,   dL/dw = sum_{T, F} dL/dh_mix (h_e - h_0),
    dL/d(gate x) = dL/dp_g and dL/d(up x) = dL/dp_u (the base FFN's own gradients: dL/dh_0 = (1 - w) G = 0),
    and h_0 = act(gate x) (up x) formed once, for the router's dot product only. At smolvla-tiny's width every
    (B, T, F) pass counts: one node, no views, none of autograd's (B, T, F) temporaries.
    """

    @staticmethod
    def forward(
        ctx, x, g, u, A_g, B_g, A_u, B_u, w, scale, activation
    ):  # x (B, T, in); g, u (B, T, F); w (B, 1)
        p_g, p_u, z_g, z_u, a, h_e = top_one_hidden(x, g, u, A_g, B_g, A_u, B_u, scale, activation)
        ctx.save_for_backward(x, g, u, A_g, B_g, A_u, B_u, z_g, z_u, p_g, p_u, a, h_e)
        ctx.scale, ctx.activation = scale, activation
        return h_e, h_e.view_as(h_e)  # the mix h, and FFN_e's own hidden for the down delta (same values)

    @staticmethod
    def backward(ctx, grad_mix, grad_own):  # (B, T, F) each -> grads of the forward's inputs
        x, g, u, A_g, B_g, A_u, B_u, z_g, z_u, p_g, p_u, a, h_e = ctx.saved_tensors
        act, s = ctx.activation, ctx.scale
        grad = grad_mix + grad_own  # dL/dh_e (B, T, F); only the mix's part carries w
        grad_u = grad * a  # (B, T, F)
        grad_g = activation_grad(act, p_g, grad * p_u)  # (B, T, F)
        # (B, T, F): h_e - h_0, exactly 0 at init (B = 0; an FMA would leave its rounding)
        h_diff = h_e - act(g) * u
        grad_w = (grad_mix * h_diff).sum(dim=(1, 2))[:, None]  # (B, 1)
        dx_g, dA_g, dB_g, _ = delta_grads(grad_g, x, A_g, B_g, z_g, None, s)
        dx_u, dA_u, dB_u, _ = delta_grads(grad_u, x, A_u, B_u, z_u, None, s)
        return dx_g + dx_u, grad_g, grad_u, dA_g, dB_g, dA_u, dB_u, grad_w, None, None


class FusedLoRAMoEFFN(LoRAMoEFFN):
    """LoRAMoEFFN with the same parameters and state dict; only the arithmetic's arrangement differs."""

    def experts(self, name: str, picks: torch.Tensor, dtype) -> tuple:
        """Each pick's (A (N, r, in), B (N, out, r)), gathered (index_select: no loop) and cast to `dtype`."""
        return tuple(getattr(self, f"lora_{ab}_{name}").index_select(0, picks).to(dtype) for ab in "AB")

    def lora(
        self, name: str, x: torch.Tensor, base, indices: torch.Tensor, w=None, inplace=False
    ) -> torch.Tensor:
        """base + w (alpha/r) B_e A_e x, pick by pick: x (B k, T, in), base (B k, T, out) or None, indices (B,
        k), w (B k,) or None -> (B k, T, out). Picks are sample-major: row b k + j is sample b's j-th pick.
        inplace: without a graph, the result overwrites base (which must be no other tensor's view)."""
        dtype = x.dtype if base is None else base.dtype  # bf16 under autocast: the projection's output
        w = None if w is None else w.to(dtype)[:, None, None]  # (B k, 1, 1)
        args = (x.to(dtype), base, *self.experts(name, indices.flatten(), dtype), w, self.scale)
        if torch.is_grad_enabled():
            return LoRADelta.apply(*args)
        return delta(*args, inplace=inplace)[0]  # sampling: no graph, no node

    def adapted(self, name: str, x: torch.Tensor, base: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
        """The projection of each pick's expert: x (B, T, in), base (B, T, out) -> (B, k, T, out)."""
        batch, k = indices.shape
        if name not in self.targets:
            return base[:, None].expand(batch, k, *base.shape[1:])  # a view: no copy at any k
        picks = lambda t: (
            t[:, None].expand(batch, k, *t.shape[1:]).flatten(0, 1)
        )  # (B k, T, .): views at k = 1
        return self.lora(name, picks(x), picks(base), indices).view(batch, k, *base.shape[1:])

    def forward(self, x: torch.Tensor, routing=None) -> torch.Tensor:
        """x (B, T, hidden); routing: a router.Routing (indices, weights (B, k)), None = dense -> (B, T,
        hidden)."""
        g, u = self.gate_proj(x), self.up_proj(x)  # (B, T, F) each, computed once
        if self.num_experts == 0 or routing is None:
            return self.down_proj(self.activation(g) * u)  # the base FFN
        indices, w = routing.indices, routing.weights.to(x.dtype)  # (B, k) each
        batch, k = indices.shape
        if k == 1 and {"gate", "up"} <= set(self.targets):  # h = h_e in value, and one node (TopOneHidden)
            args = (
                x.to(g.dtype),
                g,
                u,
                *self.experts("gate", indices[:, 0], g.dtype),
                *self.experts("up", indices[:, 0], g.dtype),
            )
            if torch.is_grad_enabled():
                h_mix, h_e = TopOneHidden.apply(*args, w, self.scale, self.activation)
            else:  # sampling: no graph, no node, and the deltas land in g and u in place
                h_mix = h_e = top_one_hidden(*args, self.scale, self.activation, inplace=True)[-1]
        else:  # eq. (1) as written: h = h_0 + sum_e w_e (h_e - h_0)
            h_e = self.activation(self.adapted("gate", x, g, indices)) * self.adapted(
                "up", x, u, indices
            )  # (B, k, T, F)
            h0 = self.activation(g) * u  # (B, T, F): the base FFN's hidden
            h_mix = h0 + (w[:, :, None, None] * (h_e - h0[:, None])).sum(dim=1)  # (B, T, F)
            h_e = h_e[:, 0] if k == 1 else h_e  # at k = 1 the down delta reads FFN_e's own hidden
        out = self.down_proj(h_mix)  # (B, T, hidden): the one full-width down matmul
        if "down" not in self.targets:
            return out
        # + sum_e w_e (alpha/r) B_e A_e h_e: w_e scales the rank-r codes; at k = 1 the add rides in the matmul
        if k == 1:
            return self.lora("down", h_e, out, indices, w.flatten(), inplace=True)  # (B, T, hidden)
        deltas = self.lora("down", h_e.flatten(0, 1), None, indices, w.flatten())  # (B k, T, hidden)
        return out + deltas.view(batch, k, *out.shape[1:]).sum(dim=1)
