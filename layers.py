"""The layer pieces every backbone shares: RoPE, masked attention, the cumsum mask rule, the time
embedding, and the action expert's transformer layer (one forward, joint or cross mode).

Conventions (SmolVLA's and pi0's, which their published weights were trained with):
- Attention mask, big_vision's cumsum rule: each token carries a flag a_j (a new block starts where
  a_j = 1); token i may attend to j iff cumsum(a)_j <= cumsum(a)_i and both are real tokens.
- RoPE on halves, angle = p / base^(2i/d); attention logits scaled by 1/sqrt(head_dim), softmax in fp32.
- Time embedding: [sin | cos](2 pi t / period), period = min_period * (max_period / min_period)^linspace(0, 1,
  D/2), in fp64.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from lora_moe import LoRAMoEFFN

# scaled_dot_product_attention's enable_gqa (torch >= 2.5); older torch uses the einsum reference.
SDPA_GQA = "enable_gqa" in (F.scaled_dot_product_attention.__doc__ or "")


def rope(x: torch.Tensor, positions: torch.Tensor, base: float) -> torch.Tensor:
    """Rotary embedding on halves: x (B, L, heads, d), positions (B, L) -> (B, L, heads, d).

    [x1, x2] -> [x1 cos - x2 sin, x2 cos + x1 sin], angle = p / base^(2i/d), i < d/2.
    """
    d_half = x.shape[-1] // 2
    inv_freq = base ** (-torch.arange(d_half, dtype=torch.float32, device=x.device) * 2.0 / x.shape[-1])
    angle = positions.float()[..., None, None] * inv_freq  # (B, L, 1, d/2)
    cos, sin = angle.cos(), angle.sin()
    x1, x2 = x.float().split(d_half, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


def attend(q, k, v, mask) -> torch.Tensor:
    """Masked multi-head attention with grouped K/V heads, softmax(q k^T / sqrt(d)) v with fp32 logits.

    q (B, Lq, Hq, d), k/v (B, Lk, Hkv, d), mask (B, Lq, Lk) bool -> (B, Lq, Hq * d).
    A fully masked row (a padding query) gets uniform weights over all keys, never NaN (SDPA would give
    NaN there, and 0 * NaN would poison every later layer): its query is zeroed and its mask opened.
    """
    batch, len_q, heads, head_dim = q.shape
    if not SDPA_GQA:
        return attend_einsum(q, k, v, mask)
    empty = ~mask.any(dim=-1, keepdim=True)  # (B, Lq, 1)
    q = q.masked_fill(empty[..., None], 0.0)  # equal logits -> uniform weights, as the masked_fill reference
    # SDPA's CPU and CUDA kernels accumulate q k^T and the softmax in fp32 for bf16 inputs; GQA is done
    # by the kernel, without materialising K/V repeated Hq/Hkv times.
    out = F.scaled_dot_product_attention(
        q.transpose(1, 2),
        k.to(q.dtype).transpose(1, 2),
        v.to(q.dtype).transpose(1, 2),
        attn_mask=(mask | empty)[:, None],
        enable_gqa=True,
        scale=head_dim**-0.5,
    )  # (B, Hq, Lq, d)
    return out.transpose(1, 2).reshape(batch, len_q, heads * head_dim)


def attend_einsum(q, k, v, mask) -> torch.Tensor:
    """The reference attend (torch < 2.5, no SDPA GQA): repeated K/V, fp32 logits, masked_fill, softmax."""
    batch, len_q, heads, head_dim = q.shape
    k = k.repeat_interleave(heads // k.shape[2], dim=2)  # (B, Lk, Hq, d): each KV head serves Hq/Hkv queries
    v = v.repeat_interleave(heads // v.shape[2], dim=2)
    with torch.autocast(q.device.type, enabled=False):  # keep logits fp32 under bf16 autocast
        logits = torch.einsum("bqhd,bkhd->bhqk", q.float(), k.float()) * head_dim**-0.5  # (B, Hq, Lq, Lk)
        logits = logits.masked_fill(~mask[:, None], torch.finfo(torch.float32).min)
        probs = logits.softmax(dim=-1).to(v.dtype)
    return torch.einsum("bhqk,bkhd->bqhd", probs, v).reshape(batch, len_q, heads * head_dim)


def attention_mask(pad: torch.Tensor, block_starts: torch.Tensor) -> torch.Tensor:
    """The cumsum rule: pad, block_starts (B, L) -> mask (B, L, L), mask[b, i, j] = may i attend to j."""
    block = block_starts.long().cumsum(dim=1)  # (B, L)
    return (block[:, None, :] <= block[:, :, None]) & pad[:, None, :] & pad[:, :, None]


def time_embedding(t: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """[sin | cos](2 pi t / period) with log-spaced periods, computed in fp64: t (B,) -> (B, dim)."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** frac  # (dim/2,)
    arg = (2 * math.pi / period)[None, :] * t.double()[:, None]  # (B, dim/2)
    return torch.cat([arg.sin(), arg.cos()], dim=1).float()


def project_qkv(attn: nn.Module, h: torch.Tensor, positions: torch.Tensor, rope_base: float, head_dim: int):
    """Self-attention inputs: h (B, L, D) -> q (B, L, Hq, d), k, v (B, L, Hkv, d), RoPE on q and k.

    attn: any module with q_proj, k_proj, v_proj (ours, or a transformers Llama/Gemma attention).
    """
    batch, length, _ = h.shape
    q = rope(attn.q_proj(h).view(batch, length, -1, head_dim), positions, rope_base)
    k = rope(attn.k_proj(h).view(batch, length, -1, head_dim), positions, rope_base)
    v = attn.v_proj(h).view(batch, length, -1, head_dim)
    return q, k, v


def prefix_layer(layer: nn.Module, x, positions, mask, rope_base: float, head_dim: int, past=None):
    """One VLM decoder layer (pre-norm, residual) over prefix tokens x -> new x (B, L, D), its (K, V).

    past: the (K, V) of earlier prefix tokens that x attends to as well (mask then covers [past ; x]);
    the returned (K, V) include them.
    """
    attn = layer.self_attn
    q, k, v = project_qkv(attn, layer.input_layernorm(x), positions, rope_base, head_dim)
    if past is not None:
        k, v = torch.cat([past[0], k], dim=1), torch.cat([past[1], v], dim=1)  # (B, Lpast + L, Hkv, d)
    x = x + attn.o_proj(attend(q, k, v, mask).to(x.dtype))
    return x + layer.mlp(layer.post_attention_layernorm(x)), (
        k,
        v,
    )  # keys after RoPE, as the suffix uses them


def prefix_pass(layers, final_norm, prefix, rope_base: float, head_dim: int, last_alone: bool = False):
    """The VLM layers over a backbone.Prefix -> per-layer (K, V) cache, pad (B, Lp), router context.

    Router context, paper eq. (2): c = [MaskedMeanPool(final normed prefix states) || W_s s].
    last_alone: the caller's promise that the layers are frozen and only the last token, a block of its own
    (SmolVLA's state, W_s s), can carry a gradient. Then the other tokens never attend to it (the cumsum
    rule), so their per-layer K/V depend on no trainable weight: they run without a graph, and only the last
    token runs with grad, against their K/V. The same numbers, and no backward (nor stored activations)
    for Lp - 1 of the Lp tokens (tests/test_speed_paths.py checks the loss and every gradient).
    """
    mask = attention_mask(prefix.pad, prefix.block_starts)  # (B, Lp, Lp)
    positions = prefix.pad.long().cumsum(dim=1) - 1  # (B, Lp)
    if last_alone and torch.is_grad_enabled() and prefix.tokens.requires_grad:
        with torch.no_grad():
            context, past = prefix.tokens[:, :-1], []
            for layer in layers:
                context, kv = prefix_layer(
                    layer, context, positions[:, :-1], mask[:, :-1, :-1], rope_base, head_dim
                )
                past.append(kv)
        x, cache = prefix.tokens[:, -1:], []
        for layer, kv in zip(layers, past):
            x, kv = prefix_layer(layer, x, positions[:, -1:], mask[:, -1:], rope_base, head_dim, past=kv)
            cache.append(kv)  # (B, Lp, Hkv, d) each
        x = torch.cat([context, x], dim=1)  # (B, Lp, D_vlm)
    else:
        cache, x = [], prefix.tokens
        for layer in layers:
            x, kv = prefix_layer(layer, x, positions, mask, rope_base, head_dim)
            cache.append(kv)  # (B, Lp, Hkv, d) each
    final = final_norm(x)  # (B, Lp, D_vlm)
    real = prefix.pad[:, :, None].to(final.dtype)  # (B, Lp, 1)
    pooled = (final * real).sum(dim=1) / real.sum(dim=1)  # (B, D_vlm): mean over real tokens only
    return cache, prefix.pad, torch.cat([pooled, prefix.state_token.to(pooled.dtype)], dim=-1)


class Attention(nn.Module):
    """The action expert's projections (the maths: project_qkv, ExpertLayer.forward); kv_in is the expert
    width (joint) or the VLM's K/V width (cross)."""

    def __init__(self, hidden, heads, kv_heads, head_dim, kv_in):
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, head_dim
        self.q_proj = nn.Linear(hidden, heads * head_dim, bias=False)
        self.k_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)
        self.v_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(heads * head_dim, hidden, bias=False)


class ExpertLayer(nn.Module):
    """A pre-norm block of the action expert whose FFN is the LoRA-MoE FFN (names: lerobot's `lm_expert`).

    norm: the RMSNorm class (LlamaRMSNorm for SmolVLA, GemmaRMSNorm's (1 + w) for pi0).

    mode "joint": the suffix's own k, v appended to the prefix's cached (K_l, V_l);
    mode "cross": keys/values are the expert's k/v projections of the cached (K_l, V_l) only.
    """

    def __init__(
        self,
        hidden: int,
        heads: int,
        kv_heads: int,
        head_dim: int,
        mode: str,
        prefix_kv_width: int,
        ffn_args: dict,
        norm: type,
        eps: float,
        rope_base: float,
    ):
        super().__init__()
        if mode not in ("joint", "cross"):
            raise ValueError(f"mode must be 'joint' or 'cross', not {mode!r}")
        self.mode, self.rope_base = mode, rope_base
        self.self_attn = Attention(
            hidden, heads, kv_heads, head_dim, prefix_kv_width if mode == "cross" else hidden
        )
        self.mlp = LoRAMoEFFN(hidden, **ffn_args)  # intermediate, the MoE settings, the activation
        self.input_layernorm = norm(hidden, eps=eps)
        self.post_attention_layernorm = norm(hidden, eps=eps)

    def forward(self, x, prefix_kv, positions, mask, routing=None):
        """x (B, H, D) against this layer's cached prefix (K, V) (B, Lp, Hkv, d) -> (B, H, D).

        positions (B, H) of the queries; mask (B, H, Lp + H) joint or (B, H, Lp) cross; routing:
        router.Routing.
        """
        attn, head_dim = self.self_attn, self.self_attn.head_dim
        k_prefix, v_prefix = prefix_kv
        h = self.input_layernorm(x)
        if self.mode == "cross":  # queries see only the prefix, through the expert's own k/v projections
            batch, length, _ = h.shape
            q = rope(attn.q_proj(h).view(batch, length, -1, head_dim), positions, self.rope_base)
            k = attn.k_proj(k_prefix.flatten(2).to(h.dtype)).view(
                batch, -1, attn.kv_heads, head_dim
            )  # (B, Lp, Hkv, d)
            v = attn.v_proj(v_prefix.flatten(2).to(h.dtype)).view(batch, -1, attn.kv_heads, head_dim)
        else:  # joint self-attention over [prefix ; suffix]
            q, k, v = project_qkv(attn, h, positions, self.rope_base, head_dim)
            k = torch.cat([k_prefix.to(k.dtype), k], dim=1)  # (B, Lp + H, Hkv, d)
            v = torch.cat([v_prefix.to(v.dtype), v], dim=1)
        x = x + attn.o_proj(attend(q, k, v, mask).to(x.dtype))
        return x + self.mlp(self.post_attention_layernorm(x), routing)
