"""SmolVLA's backbone (the interface in backbone.py): a truncated SmolVLM (vision + first N text
layers) and our action expert, over the shared pieces in layers.py.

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
    router context: [ MaskedMeanPool(final prefix states) || W_s s (the prefix's last token) ]   (B, 2 D_vlm)

Conventions (SmolVLA's, which the published weights were trained with; the shared ones in layers.py):
- Cumsum-rule block starts: image/language 0, state 1, actions 1 each. So the prefix is
  bidirectional, never sees the suffix, and actions are causal among themselves.
- Positions p = cumsum(pad) - 1 over [prefix; suffix]; RoPE with base 10000 applied here (not the
  VLM config's rope_theta); the expert's queries in cross-attention layers use suffix positions
  re-based to start at 0.
Because the prefix never attends to the suffix, prefix-pass-then-suffix-pass equals the joint pass
(tests/test_model.py checks it).
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from transformers import AutoModel, SmolVLMConfig
from transformers.models.llama.modeling_llama import LlamaRMSNorm
from transformers.models.smolvlm.modeling_smolvlm import SmolVLMConnector, SmolVLMVisionTransformer

from backbone import Prefix, VLAConfig
from layers import ExpertLayer, prefix_pass, time_embedding


def tiny_vlm_config(vocab_size: int, scale_factor: int = 4) -> dict:
    """A CPU-sized SmolVLM with the real one's structure (GQA, head_dim 16). Tokens per image:
    (64 / 8)^2 patches / scale_factor^2: 4 at the real model's scale factor 4, 16 at 2."""
    return SmolVLMConfig(
        vision_config=dict(
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=64,
            patch_size=8,
        ),  # 8x8 patches -> pixel shuffle -> 64 / scale_factor^2
        text_config=dict(
            model_type="llama",
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            vocab_size=vocab_size,
            rms_norm_eps=1e-5,
        ),
        scale_factor=scale_factor,
    ).to_dict()


def expert_intermediate_size(hidden: int, multiplier: int = 4, multiple_of: int = 256) -> int:
    """SmolVLA's FFN width rule: round_up(4 * int(2/3 * hidden), 256); 720 -> 2048."""
    return multiple_of * math.ceil(multiplier * int(2 * hidden / 3) / multiple_of)


class SmolVLABackbone(nn.Module):
    tiny_vlm_config = staticmethod(tiny_vlm_config)

    def __init__(self, cfg: VLAConfig):
        super().__init__()
        self.cfg = cfg
        vlm_cfg = SmolVLMConfig(**cfg.vlm_config)
        text = vlm_cfg.text_config.to_dict()
        text.setdefault("head_dim", text["hidden_size"] // text["num_attention_heads"])
        if cfg.num_vlm_layers > text["num_hidden_layers"]:
            raise ValueError(
                f"num_vlm_layers={cfg.num_vlm_layers} > the VLM's {text['num_hidden_layers']} layers"
            )
        vlm_cfg.text_config.num_hidden_layers = cfg.num_vlm_layers  # build only the layers we use
        self.head_dim = text["head_dim"]
        self.vlm = nn.Module()  # holds exactly the three parts SmolVLA uses (no lm_head)
        self.vlm.vision_model = SmolVLMVisionTransformer._from_config(vlm_cfg.vision_config)
        self.vlm.connector = SmolVLMConnector(vlm_cfg)
        self.vlm.text_model = AutoModel.from_config(
            vlm_cfg.text_config
        )  # LlamaModel: embeddings, layers, norm
        vlm_width = text["hidden_size"]
        expert_width = int(vlm_width * cfg.expert_width_multiplier)
        every = cfg.self_attn_every_n_layers
        heads, kv_heads, eps = text["num_attention_heads"], text["num_key_value_heads"], text["rms_norm_eps"]

        def expert_layer(index):
            ffn = dict(
                intermediate=expert_intermediate_size(expert_width),
                num_experts=cfg.num_experts,
                rank=cfg.lora_rank,
                alpha=cfg.lora_alpha,
                targets=cfg.lora_targets,
                activation=F.silu,
            )
            mode = "cross" if every > 0 and index % every != 0 else "joint"
            return ExpertLayer(
                expert_width,
                heads,
                kv_heads,
                self.head_dim,
                mode,
                kv_heads * self.head_dim,
                ffn,
                LlamaRMSNorm,
                eps,
                cfg.rope_base,
            )

        self.expert = nn.Module()
        self.expert.layers = nn.ModuleList(expert_layer(i) for i in range(cfg.num_vlm_layers))
        self.expert.norm = LlamaRMSNorm(expert_width, eps=eps)
        self.state_proj = nn.Linear(cfg.max_state_dim, vlm_width)  # W_s, shared with the router (eq. 2)
        self.action_in_proj = nn.Linear(cfg.max_action_dim, expert_width)
        self.action_time_mlp_in = nn.Linear(2 * expert_width, expert_width)
        self.action_time_mlp_out = nn.Linear(expert_width, expert_width)
        self.action_out_proj = nn.Linear(expert_width, cfg.max_action_dim)
        self.vlm_width, self.expert_width = vlm_width, expert_width
        self.context_dim = 2 * vlm_width  # [pooled prefix || W_s s]
        self.action_context_dim = expert_width

    # ---- prefix: images, language, state -> per-layer K/V ---------------------------------------
    def vision_features(self, image):
        """SigLIP on a full (unpadded) image: (B, 3, S, S) -> (B, (S/patch)^2, D_vis).

        We add the position embeddings ourselves: patch i has position i. transformers >= 4.5x's
        bucketing (`i / n * (1 - 1e-6)` against boundaries k / n) maps patch 1 of every row to position
        0, which is not what the published SmolVLA weights were trained with (transformers 4.51).
        """
        vision = self.vlm.vision_model
        x = vision.embeddings.patch_embedding(
            image.to(vision.embeddings.patch_embedding.weight.dtype)
        )  # (B, D, n, n)
        # contiguous: else the residual stream keeps the conv's channel-first strides and every LayerNorm
        # copies it (the same numbers; SigLIP 0.94x the time, median of 10 pairs at 512 px, batch 2)
        x = x.flatten(2).transpose(1, 2).contiguous()  # (B, n*n, D_vis)
        x = x + vision.embeddings.position_embedding(torch.arange(x.shape[1], device=x.device))[None]
        return vision.post_layernorm(vision.encoder(inputs_embeds=x).last_hidden_state)

    def embed_prefix(self, images, lang_tokens, lang_mask, state) -> Prefix:
        """images: list of (B, 3, S, S) in [-1, 1]; lang (B, Lt); state (B, 32) -> Prefix, state token
        last."""
        embs, pads = [], []
        for image in images:
            image_tokens = self.vlm.connector(self.vision_features(image))  # (B, n_img, D_vlm)
            embs.append(image_tokens * math.sqrt(image_tokens.shape[-1]))
            pads.append(torch.ones(image_tokens.shape[:2], dtype=torch.bool, device=image_tokens.device))
        lang = self.vlm.text_model.embed_tokens(lang_tokens)  # (B, Lt, D_vlm)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(lang_mask.bool())
        state_token = self.state_proj(state)  # (B, D_vlm), not scaled
        embs.append(state_token[:, None])
        pads.append(torch.ones_like(pads[-1][:, :1]))
        tokens = torch.cat([emb.to(embs[-1].dtype) for emb in embs], dim=1)  # (B, Lp, D_vlm)
        pad = torch.cat(pads, dim=1)  # (B, Lp)
        block_starts = torch.zeros_like(pad)
        block_starts[:, -1] = True  # state starts a new block: image/lang 0, state 1
        return Prefix(tokens, pad, block_starts, tokens[:, -1])

    def prefix_forward(self, prefix: Prefix):
        """Run the VLM layers over the prefix -> per-layer (K, V) cache, pad (B, Lp), router context (B, 2
        D_vlm)."""
        text = self.vlm.text_model
        frozen = not any(p.requires_grad for p in self.vlm.parameters())  # vision, embeddings and layers
        # frozen: only the state token (last, block 1) carries a gradient, so prefix_pass runs the rest
        # without one
        return prefix_pass(
            text.layers, text.norm, prefix, self.cfg.rope_base, self.head_dim, last_alone=frozen
        )

    # ---- suffix: noised chunk + time -> velocity --------------------------------------------------
    def embed_suffix(self, x_t, t, state=None):
        """x_t (B, H, 32), t (B,) -> action tokens (B, H, D_exp). SmolVLA's state is in the prefix."""
        actions = self.action_in_proj(x_t)  # (B, H, D_exp)
        time_emb = time_embedding(t, self.expert_width, self.cfg.min_period, self.cfg.max_period).to(
            actions.dtype
        )
        action_time = torch.cat([actions, time_emb[:, None].expand_as(actions)], dim=-1)  # (B, H, 2 D_exp)
        return self.action_time_mlp_out(F.silu(self.action_time_mlp_in(action_time)))

    def action_context(self, suffix):
        """The router's view of a_t and t (router_sees_action): mean of the action tokens, (B, D_exp)."""
        return suffix.mean(dim=1)  # the suffix is only action tokens

    def suffix_forward(self, suffix, cache, prefix_pad, routing=None):
        """Action tokens (B, H, D_exp) against the prefix cache -> velocity (B, H, max_action_dim).

        routing: router.Routing, used by every layer's FFN; None for dense.
        """
        batch, horizon, _ = suffix.shape
        steps = torch.arange(horizon, device=suffix.device)[None]  # (1, H)
        n_prefix = prefix_pad.sum(dim=1, keepdim=True)  # (B, 1) real prefix tokens
        positions = {
            "joint": n_prefix + steps,  # (B, H): continues the prefix
            "cross": steps.expand(batch, horizon),
        }  # (B, H): re-based to 0
        causal = torch.ones(
            horizon, horizon, dtype=torch.bool, device=suffix.device
        ).tril()  # action flags all 1
        to_prefix = prefix_pad[:, None, :].expand(batch, horizon, -1)  # (B, H, Lp)
        masks = {
            "joint": torch.cat(
                [to_prefix, causal[None].expand(batch, horizon, horizon)], dim=2
            ),  # (B, H, Lp + H)
            "cross": to_prefix,
        }
        x = suffix
        for layer, prefix_kv in zip(self.expert.layers, cache):
            x = layer(x, prefix_kv, positions[layer.mode], masks[layer.mode], routing)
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
            return ours + key[len(theirs) :]
    raise KeyError(f"checkpoint key {key!r} is not in smolvla.LEROBOT_KEY_MAP: is this a SmolVLA checkpoint?")
