"""SmolVLA's network: a truncated SmolVLM (vision + first N text layers) and our action expert.

    images ---> SigLIP vision ---> connector (pixel shuffle, Linear) * sqrt(D_vlm) --.
    instruction tokens ---> embed_tokens * sqrt(D_vlm) -----------------------------+--> prefix
    state (padded to 32) ---> state_proj (W_s) -------------------------------------'    (B, Lp, D_vlm)
                                                                                           |
    prefix pass (once per chunk): N VLM text layers, our attention, keep (K, V) per layer  v
    cache = [(K_l, V_l)] ----------------------------------------------------------+  final states
                                                                                    |   -> router
    x_t, t ---> action_in_proj, sin/cos(t) ---> action_time_mlp ---> suffix (B, H, D_exp)
    suffix pass (each Euler step): N expert layers, layer l attends to cache[l]:
        even l: joint self-attention, keys/values = [K_l, V_l ; expert's own k, v]
        odd  l: cross-attention, keys/values = expert k/v projections of (K_l, V_l) only
        FFN   : lora_moe.LoRAMoEFFN with the one routing decision of this forward pass
    ---> expert.norm ---> action_out_proj ---> velocity v (B, H, 32)

Conventions (SmolVLA's, which the published weights were trained with):
- Attention mask, big_vision's cumsum rule: each token carries a flag a_j (image/language 0, state 1,
  actions 1 each); token i may attend to j iff cumsum(a)_j <= cumsum(a)_i and both are real tokens.
  So the prefix is bidirectional, never sees the suffix, and actions are causal among themselves.
- Positions p = cumsum(pad) - 1 over [prefix; suffix]; RoPE with base 10000 applied here (not the
  VLM config's rope_theta); the expert's queries in cross-attention layers use suffix positions
  re-based to start at 0. Attention logits scaled by 1/sqrt(head_dim), softmax in fp32.
- Time embedding: [sin | cos](2 pi t / period), period = 4e-3 * (4 / 4e-3)^linspace(0, 1, D/2), in fp64.
Because the prefix never attends to the suffix, prefix-pass-then-suffix-pass equals the joint pass
(tests/test_model.py checks it).
"""

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
from transformers import AutoModel, SmolVLMConfig
from transformers.models.llama.modeling_llama import LlamaRMSNorm
from transformers.models.smolvlm.modeling_smolvlm import SmolVLMConnector, SmolVLMVisionTransformer

from lora_moe import LoRAMoEFFN


@dataclass
class VLAConfig:
    """Everything that defines a policy's network and I/O; saved as config.json with every checkpoint."""
    backbone: str = "smolvla"  # preset name this config started from (PRESETS)
    vlm_model_name: str | None = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"  # hub id or folder: config + tokenizer
    vlm_config: dict | None = None  # SmolVLMConfig.to_dict(); filled from vlm_model_name when None
    num_vlm_layers: int = 16  # SmolVLA keeps only the first 16 of SmolVLM2's 32 text layers
    expert_width_multiplier: float = 0.75  # expert hidden = 0.75 * 960 = 720
    self_attn_every_n_layers: int = 2  # expert layer l is joint self-attention iff l % n == 0, else cross
    image_keys: tuple = ("observation.images.image", "observation.images.image2")  # camera order in the prefix
    image_size: int = 512  # resize-with-pad target of the vision model
    tokenizer_max_length: int = 48  # instruction tokens (with a trailing "\n"), right-padded
    state_dim: int = 8  # robot state width (LIBERO: eef pos 3 + axis-angle 3 + gripper 2)
    action_dim: int = 7  # action width (LIBERO: delta eef 6 + gripper)
    max_state_dim: int = 32  # state zero-padded to this width before state_proj
    max_action_dim: int = 32  # actions zero-padded to this width inside the model
    chunk_size: int = 50  # H, actions per chunk
    num_steps: int = 10  # Euler steps at inference
    rope_base: float = 10000.0  # SmolVLA's own RoPE base (not the VLM config's rope_theta)
    min_period: float = 4e-3  # time embedding periods
    max_period: float = 4.0
    # the paper's MoE (Sec. 3); num_experts = 0 is the dense baseline
    num_experts: int = 0  # E
    top_k: int = 1  # k experts mixed per forward pass
    lora_rank: int = 16  # r
    lora_alpha: float = 16.0  # alpha; LoRA scale alpha / r
    lora_targets: tuple = ("gate", "up", "down")  # which FFN projections carry expert deltas
    router_hidden: int = 256  # router MLP width
    router_sees_action: bool = False  # router also sees the pooled noised chunk and time (Fig. 1 caption)
    lb_coef: float = 0.01  # lambda_LB, Switch balancing loss weight (paper: 0.01)
    z_coef: float = 0.0  # ST-MoE router z-loss weight (off in the paper)


# Presets (nanoGPT's config_args): the published architecture, and the same code at CPU size.
PRESETS = {
    "smolvla": dict(),
    "smolvla-tiny": dict(vlm_model_name=None, num_vlm_layers=2, image_size=64),  # vlm_config: tiny_vlm_config
}


def tiny_vlm_config(vocab_size: int) -> dict:
    """A CPU-sized SmolVLM with the real one's structure (scale factor 4, GQA, head_dim 16)."""
    return SmolVLMConfig(
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=64, patch_size=8),  # 8x8 patches -> pixel shuffle x4 -> 4 tokens
        text_config=dict(model_type="llama", hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, head_dim=16, vocab_size=vocab_size,
                         rms_norm_eps=1e-5),
        scale_factor=4,
    ).to_dict()


def expert_intermediate_size(hidden: int, multiplier: int = 4, multiple_of: int = 256) -> int:
    """SmolVLA's FFN width rule: round_up(4 * int(2/3 * hidden), 256); 720 -> 2048."""
    return multiple_of * math.ceil(multiplier * int(2 * hidden / 3) / multiple_of)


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
    """Masked multi-head attention with grouped K/V heads, logits and softmax in fp32.

    q (B, Lq, Hq, d), k/v (B, Lk, Hkv, d), mask (B, Lq, Lk) bool -> (B, Lq, Hq * d).
    A fully masked row (a padding query) gets uniform weights, never NaN.
    """
    B, Lq, Hq, d = q.shape
    k = k.repeat_interleave(Hq // k.shape[2], dim=2)  # (B, Lk, Hq, d): each KV head serves Hq/Hkv queries
    v = v.repeat_interleave(Hq // v.shape[2], dim=2)
    with torch.autocast(q.device.type, enabled=False):  # keep logits fp32 under bf16 autocast
        logits = torch.einsum("bqhd,bkhd->bhqk", q.float(), k.float()) * d**-0.5  # (B, Hq, Lq, Lk)
        logits = logits.masked_fill(~mask[:, None], torch.finfo(torch.float32).min)
        probs = logits.softmax(dim=-1).to(v.dtype)
    return torch.einsum("bhqk,bkhd->bqhd", probs, v).reshape(B, Lq, Hq * d)


def attention_mask(pad: torch.Tensor, flags: torch.Tensor) -> torch.Tensor:
    """The cumsum rule: pad, flags (B, L) -> mask (B, L, L), mask[b, i, j] = may i attend to j."""
    c = flags.long().cumsum(dim=1)  # (B, L)
    return (c[:, None, :] <= c[:, :, None]) & pad[:, None, :] & pad[:, :, None]


def time_embedding(t: torch.Tensor, dim: int, min_period: float, max_period: float) -> torch.Tensor:
    """[sin | cos](2 pi t / period) with log-spaced periods, computed in fp64: t (B,) -> (B, dim)."""
    frac = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** frac  # (dim/2,)
    arg = (2 * math.pi / period)[None, :] * t.double()[:, None]  # (B, dim/2)
    return torch.cat([arg.sin(), arg.cos()], dim=1).float()


class ExpertAttention(nn.Module):
    def __init__(self, hidden, heads, kv_heads, head_dim, kv_in):
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = heads, kv_heads, head_dim
        self.q_proj = nn.Linear(hidden, heads * head_dim, bias=False)
        self.k_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)  # kv_in: hidden, or VLM K width
        self.v_proj = nn.Linear(kv_in, kv_heads * head_dim, bias=False)
        self.o_proj = nn.Linear(heads * head_dim, hidden, bias=False)


class ExpertLayer(nn.Module):
    """A Llama-style block whose FFN is the LoRA-MoE FFN; names match lerobot's `lm_expert` keys."""

    def __init__(self, cfg: VLAConfig, text, hidden, cross: bool):
        super().__init__()
        kv_in = text["num_key_value_heads"] * text["head_dim"] if cross else hidden
        self.cross = cross
        self.self_attn = ExpertAttention(hidden, text["num_attention_heads"], text["num_key_value_heads"],
                                         text["head_dim"], kv_in)
        self.mlp = LoRAMoEFFN(hidden, expert_intermediate_size(hidden), cfg.num_experts, cfg.lora_rank,
                              cfg.lora_alpha, cfg.lora_targets)
        self.input_layernorm = LlamaRMSNorm(hidden, eps=text["rms_norm_eps"])
        self.post_attention_layernorm = LlamaRMSNorm(hidden, eps=text["rms_norm_eps"])


class SmolVLABackbone(nn.Module):
    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.cfg = cfg
        vlm_cfg = SmolVLMConfig(**cfg.vlm_config)
        text = vlm_cfg.text_config.to_dict()
        text.setdefault("head_dim", text["hidden_size"] // text["num_attention_heads"])
        if cfg.num_vlm_layers > text["num_hidden_layers"]:
            raise ValueError(f"num_vlm_layers={cfg.num_vlm_layers} > the VLM's {text['num_hidden_layers']} layers")
        vlm_cfg.text_config.num_hidden_layers = cfg.num_vlm_layers  # build only the layers we use
        self.text_cfg = text
        self.vlm = nn.Module()  # holds exactly the three parts SmolVLA uses (no lm_head)
        self.vlm.vision_model = SmolVLMVisionTransformer._from_config(vlm_cfg.vision_config)
        self.vlm.connector = SmolVLMConnector(vlm_cfg)
        self.vlm.text_model = AutoModel.from_config(vlm_cfg.text_config)  # LlamaModel: embeddings, layers, norm
        d_vlm = text["hidden_size"]
        d_exp = int(d_vlm * cfg.expert_width_multiplier)
        n = cfg.self_attn_every_n_layers
        self.expert = nn.Module()
        self.expert.layers = nn.ModuleList(
            ExpertLayer(cfg, text, d_exp, cross=n > 0 and l % n != 0) for l in range(cfg.num_vlm_layers))
        self.expert.norm = LlamaRMSNorm(d_exp, eps=text["rms_norm_eps"])
        self.state_proj = nn.Linear(cfg.max_state_dim, d_vlm)  # W_s, shared with the router (eq. 2)
        self.action_in_proj = nn.Linear(cfg.max_action_dim, d_exp)
        self.action_time_mlp_in = nn.Linear(2 * d_exp, d_exp)
        self.action_time_mlp_out = nn.Linear(d_exp, d_exp)
        self.action_out_proj = nn.Linear(d_exp, cfg.max_action_dim)
        self.d_vlm, self.d_exp = d_vlm, d_exp

    # ---- prefix: images, language, state -> per-layer K/V ---------------------------------------
    def vision_features(self, img):
        """SigLIP on a full (unpadded) image: (B, 3, S, S) -> (B, (S/patch)^2, D_vis).

        We add the position embeddings ourselves: patch i has position i. transformers >= 4.5x's
        bucketing (`i / n * (1 - 1e-6)` against boundaries k / n) maps patch 1 of every row to position
        0, which is not what the published SmolVLA weights were trained with (transformers 4.51).
        """
        vm = self.vlm.vision_model
        x = vm.embeddings.patch_embedding(img.to(vm.embeddings.patch_embedding.weight.dtype))  # (B, D, n, n)
        x = x.flatten(2).transpose(1, 2)  # (B, n*n, D_vis)
        x = x + vm.embeddings.position_embedding(torch.arange(x.shape[1], device=x.device))[None]
        return vm.post_layernorm(vm.encoder(inputs_embeds=x).last_hidden_state)

    def embed_prefix(self, images, lang_tokens, lang_mask, state):
        """images: list of (B, 3, S, S) in [-1, 1]; lang (B, Lt); state (B, 32) -> emb, pad, flags."""
        embs, pads = [], []
        for img in images:
            tok = self.vlm.connector(self.vision_features(img))  # (B, n_img, D_vlm)
            embs.append(tok * math.sqrt(tok.shape[-1]))
            pads.append(torch.ones(tok.shape[:2], dtype=torch.bool, device=tok.device))
        lang = self.vlm.text_model.embed_tokens(lang_tokens)  # (B, Lt, D_vlm)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(lang_mask.bool())
        embs.append(self.state_proj(state)[:, None])  # (B, 1, D_vlm), not scaled
        pads.append(torch.ones_like(pads[-1][:, :1]))
        emb = torch.cat([e.to(embs[-1].dtype) for e in embs], dim=1)  # (B, Lp, D_vlm)
        pad = torch.cat(pads, dim=1)  # (B, Lp)
        flags = torch.zeros_like(pad)
        flags[:, -1] = True  # state starts a new block: image/lang 0, state 1
        return emb, pad, flags

    def prefix_forward(self, emb, pad, flags):
        """Run the VLM layers over the prefix. Returns the per-layer (K, V) cache and the final states."""
        mask = attention_mask(pad, flags)  # (B, Lp, Lp)
        pos = pad.long().cumsum(dim=1) - 1  # (B, Lp)
        text, cache, x = self.text_cfg, [], emb
        for layer in self.vlm.text_model.layers:
            a = layer.self_attn
            h = layer.input_layernorm(x)
            B, L, _ = h.shape
            q = rope(a.q_proj(h).view(B, L, -1, text["head_dim"]), pos, self.cfg.rope_base)
            k = rope(a.k_proj(h).view(B, L, -1, text["head_dim"]), pos, self.cfg.rope_base)
            v = a.v_proj(h).view(B, L, -1, text["head_dim"])
            cache.append((k, v))  # (B, Lp, Hkv, d): keys after RoPE, as the suffix will use them
            x = x + a.o_proj(attend(q, k, v, mask).to(x.dtype))
            x = x + layer.mlp(layer.post_attention_layernorm(x))
        return cache, self.vlm.text_model.norm(x)  # final states (B, Lp, D_vlm) feed the router

    # ---- suffix: noised chunk + time -> velocity --------------------------------------------------
    def embed_suffix(self, x_t, t):
        """x_t (B, H, 32), t (B,) -> action tokens (B, H, D_exp)."""
        a = self.action_in_proj(x_t)  # (B, H, D_exp)
        te = time_embedding(t, self.d_exp, self.cfg.min_period, self.cfg.max_period).to(a.dtype)  # (B, D_exp)
        at = torch.cat([a, te[:, None].expand_as(a)], dim=-1)  # (B, H, 2 D_exp)
        return self.action_time_mlp_out(F.silu(self.action_time_mlp_in(at)))

    def suffix_forward(self, suffix, cache, prefix_pad, routing=None):
        """Action tokens (B, H, D_exp) against the prefix cache -> velocity (B, H, max_action_dim).

        routing: (indices, weights), each (B, k), used by every layer's FFN; None for dense.
        """
        B, H, _ = suffix.shape
        hd = self.text_cfg["head_dim"]
        n_prefix = prefix_pad.sum(dim=1, keepdim=True)  # (B, 1) real prefix tokens
        pos_self = n_prefix + torch.arange(H, device=suffix.device)[None]  # (B, H): continues the prefix
        pos_cross = torch.arange(H, device=suffix.device)[None].expand(B, H)  # (B, H): re-based to 0
        causal = torch.ones(H, H, dtype=torch.bool, device=suffix.device).tril()  # actions flags all 1
        to_prefix = prefix_pad[:, None, :].expand(B, H, -1)  # (B, H, Lp)
        mask_self = torch.cat([to_prefix, causal[None].expand(B, H, H)], dim=2)  # (B, H, Lp + H)
        idx, w = routing if routing is not None else (None, None)
        x = suffix
        for layer, (k_p, v_p) in zip(self.expert.layers, cache):
            a = layer.self_attn
            h = layer.input_layernorm(x)
            if layer.cross:  # queries see only the prefix, through the expert's own k/v projections
                q = rope(a.q_proj(h).view(B, H, -1, hd), pos_cross, self.cfg.rope_base)
                k = a.k_proj(k_p.flatten(2).to(h.dtype)).view(B, -1, a.kv_heads, hd)  # (B, Lp, Hkv, d)
                v = a.v_proj(v_p.flatten(2).to(h.dtype)).view(B, -1, a.kv_heads, hd)
                out = attend(q, k, v, to_prefix)
            else:  # joint self-attention over [prefix ; suffix]
                q = rope(a.q_proj(h).view(B, H, -1, hd), pos_self, self.cfg.rope_base)
                k = rope(a.k_proj(h).view(B, H, -1, hd), pos_self, self.cfg.rope_base)
                v = a.v_proj(h).view(B, H, -1, hd)
                k = torch.cat([k_p.to(k.dtype), k], dim=1)  # (B, Lp + H, Hkv, d)
                v = torch.cat([v_p.to(v.dtype), v], dim=1)
                out = attend(q, k, v, mask_self)
            x = x + a.o_proj(out.to(x.dtype))
            x = x + layer.mlp(layer.post_attention_layernorm(x), idx, w)
        return self.action_out_proj(self.expert.norm(x))  # (B, H, max_action_dim)


# One explicit table from lerobot SmolVLA checkpoint keys to ours (first matching prefix wins).
LEROBOT_KEY_MAP = (
    ("model.vlm_with_expert.vlm.model.", "backbone.vlm."),
    ("model.vlm_with_expert.lm_expert.", "backbone.expert."),
    ("model.state_proj.", "backbone.state_proj."),
    ("model.action_in_proj.", "backbone.action_in_proj."),
    ("model.action_out_proj.", "backbone.action_out_proj."),
    ("model.action_time_mlp_in.", "backbone.action_time_mlp_in."),
    ("model.action_time_mlp_out.", "backbone.action_time_mlp_out."),
)
# Checkpoint keys SmolVLA stores but never uses for actions (the VLM's LM head), or handled apart.
LEROBOT_IGNORED = ("model.vlm_with_expert.vlm.lm_head.", "normalize_", "unnormalize_")


def map_lerobot_key(key: str) -> str | None:
    """A lerobot key -> our parameter name; None for an ignored key; KeyError for an unknown one."""
    key = key.replace("._orig_mod.", ".").removeprefix("_orig_mod.")  # torch.compile'd checkpoints
    if key.startswith(LEROBOT_IGNORED):
        return None
    for theirs, ours in LEROBOT_KEY_MAP:
        if key.startswith(theirs):
            return ours + key[len(theirs):]
    raise KeyError(f"checkpoint key {key!r} is not in backbone.LEROBOT_KEY_MAP: is this a SmolVLA checkpoint?")
