"""CPU kernels for the frozen VLM, drop-ins for transformers' modules (fast.enable switches them on).

Why they exist, measured on a 2-core AMD Zen 4 (docs/speed.md):
- OneDNNLinear: torch's CPU F.linear calls MKL's sgemm, ~0.7-0.8x oneDNN's speed at SigLIP's and the VLM's
  sizes.
- OneDNNGeluMLP: SigLIP's fc1 and its tanh GELU as one oneDNN call (the GELU was a separate pass).
- bf16_product_attention: SigLIP's attention under CPU bf16 autocast as oneDNN bf16 products (SDPA's flash
  kernel runs bf16 at fp32's speed there): 0.6x its time.
Each applies only where it is exact up to rounding (no gradient, a CPU, the dtypes named); everything else
goes to the plain path. tests/test_speed_paths.py checks each against it.
"""

import torch
import torch.nn as nn
from transformers import AttentionInterface
from transformers.integrations.sdpa_attention import sdpa_attention_forward

# oneDNN's fp32 GEMM beside torch's default (MKL's sgemm), for products of at least this many multiply-adds
ONEDNN = torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")
ONEDNN_MIN_MACS = 1 << 24
# its bf16 products need AVX512 (BW, VL, DQ) or AVX-NE-CONVERT; elsewhere _linear_pointwise refuses bf16
ONEDNN_BF16 = ONEDNN and getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)()
# native bf16 dot products (AVX512-BF16) without AMX: SDPA's CPU kernel then runs bf16 at fp32's speed
BF16_PRODUCTS = (
    ONEDNN_BF16
    and getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)()
    and not getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
)
LOGITS_BLOCK = 1 << 20  # bf16_product_attention's logits per block of heads: 2 MB, within a core's L2


def onednn_dtype(linear: nn.Linear, x: torch.Tensor, autocast_bf16: bool = False):
    """The dtype in which `linear(x)` runs on oneDNN, or None for F.linear: a CPU product of at least
    ONEDNN_MIN_MACS multiply-adds with no gradient through it, in fp32 outside autocast, or (autocast_bf16)
    in bf16 under CPU bf16 autocast, whose casts it then makes itself."""
    tensors = [t for t in (x, linear.weight, linear.bias) if t is not None]
    graph = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    if not ONEDNN or graph or x.device.type != "cpu" or x.numel() * linear.out_features < ONEDNN_MIN_MACS:
        return None
    if torch.is_autocast_enabled("cpu"):
        bf16 = autocast_bf16 and ONEDNN_BF16 and torch.get_autocast_dtype("cpu") == torch.bfloat16
        return torch.bfloat16 if bf16 else None
    return torch.float32 if x.dtype == linear.weight.dtype == torch.float32 else None


class OneDNNLinear(nn.Linear):
    """nn.Linear that runs a large fp32 product on oneDNN on a CPU when no gradient flows through it (the
    frozen VLM: SigLIP, the prefix pass). Why: torch's CPU F.linear calls MKL's sgemm, which on an AMD Zen 4
    runs at ~0.7-0.8x oneDNN's speed at SigLIP's and the VLM's sizes (~1e-6 relative difference, rounding);
    bench/speed.py times SigLIP both ways. Small products stay on F.linear (oneDNN's ~20 us per call costs
    more), and so does anything with autograd, autocast (its bf16 matmuls are oneDNN's already) or a GPU."""

    def forward(self, x):
        if onednn_dtype(self, x) is not None:
            return torch.ops.mkldnn._linear_pointwise(x, self.weight, self.bias, "none", [], "")  # (..., out)
        return super().forward(x)


class OneDNNGeluMLP(nn.Module):
    """transformers' SigLIP MLP, fc2(gelu_tanh(fc1(x))), with fc1 and its GELU fused into one oneDNN call
    wherever onednn_dtype allows, bf16 autocast included. Why: the GELU is a separate pass over a
    (tokens, 3072) tensor, ~20% of fc1's time in bf16; fused, it is applied to the fp32 accumulator and
    rounded once (autocast's linear-then-GELU rounds twice, so the fused bf16 output is nearer fp32's)."""

    def forward(self, x):
        fc1, dtype = self.fc1, onednn_dtype(self.fc1, x, autocast_bf16=True)
        if dtype is None:
            return self.fc2(self.activation_fn(fc1(x)))
        bias = None if fc1.bias is None else fc1.bias.to(dtype)
        h = torch.ops.mkldnn._linear_pointwise(x.to(dtype), fc1.weight.to(dtype), bias, "gelu", [], "tanh")
        return self.fc2(h)  # h (..., intermediate)


def bf16_product_attention(module, query, key, value, attention_mask, dropout=0.0, scaling=None, **kwargs):
    """transformers' SDPA attention (the interface SigLIP calls), except on a CPU with BF16_PRODUCTS, for bf16
    self-attention with no mask, GQA, causality, dropout or gradient (the frozen SigLIP under bf16 autocast):
    softmax(s q k^T) v as oneDNN bf16 products, a block of heads at a time.
    q, k, v (B, H, L, d) -> ((B, L, H, d), None).

    Why: there SDPA's flash kernel computes in fp32 (~75 GFLOP/s on a Zen 4 core; oneDNN's bf16 products
    reach ~200): 0.6x its time at SigLIP's sizes. Each block's (L, L) logits stay in L2 (LOGITS_BLOCK).
    Accuracy: the logits s q.k are rounded to bf16 (|error| <= 2^-8 |s q.k|, as transformers' eager attention
    rounds them in a bf16 model) before the softmax, which runs in fp32 and rounds its probabilities to bf16
    once, as the flash kernel's are. Against fp32 attention of the unrounded q, k, v, the output's error is
    1.3-2x the flash kernel's (logit std 1 to 8; most of either is q, k and v's own bf16 rounding:
    tests/test_speed_paths.py)."""
    graph = torch.is_grad_enabled() and any(t.requires_grad for t in (query, key, value))
    # as SDPA
    causal = getattr(module, "is_causal", True) if kwargs.get("is_causal") is None else kwargs["is_causal"]
    if (
        not (ONEDNN and BF16_PRODUCTS)
        or query.device.type != "cpu"
        or query.dtype != torch.bfloat16
        or graph
        or key.shape != query.shape
        or attention_mask is not None
        or dropout
        or causal
    ):
        return sdpa_attention_forward(
            module, query, key, value, attention_mask, dropout=dropout, scaling=scaling, **kwargs
        )
    batch, heads, length, head_dim = query.shape
    scaling = head_dim**-0.5 if scaling is None else scaling
    q, k, v = (t.reshape(batch * heads, length, head_dim) for t in (query, key, value))  # (B H, L, d) copies
    out = torch.empty_like(q)  # (B H, L, d)
    step = max(1, LOGITS_BLOCK // length**2)  # heads per block
    for i in range(0, batch * heads, step):
        # s q k^T: the scale applied to the fp32 accumulator, then one rounding to bf16 (beta = 0: no input)
        logits = torch.baddbmm(
            q.new_zeros(()), q[i : i + step], k[i : i + step].transpose(1, 2), beta=0, alpha=scaling
        )
        torch.bmm(logits.softmax(dim=-1), v[i : i + step], out=out[i : i + step])  # logits (step, L, L)
    return out.view(batch, heads, length, head_dim).transpose(1, 2), None


def cpu_fast_paths(module: nn.Module) -> nn.Module:
    """Every plain nn.Linear in `module` becomes a OneDNNLinear, every transformers MLP with fc1, a tanh GELU
    and fc2 (SigLIP's) a OneDNNGeluMLP (the same weights, names and state dict), and every vision model on
    transformers' SDPA attention (SigLIP's: a config with a patch size) uses bf16_product_attention."""
    AttentionInterface.register(
        "bf16_products", bf16_product_attention
    )  # a name transformers' configs can pick
    for m in module.modules():
        config = getattr(m, "config", None)
        if type(m) is nn.Linear:
            m.__class__ = OneDNNLinear
        elif getattr(config, "hidden_act", None) == "gelu_pytorch_tanh" and hasattr(m, "fc1"):
            m.__class__ = OneDNNGeluMLP
        if hasattr(config, "patch_size") and config._attn_implementation == "sdpa":
            config._attn_implementation = "bf16_products"
    return module
