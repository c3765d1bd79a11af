"""pi0's network: PaliGemma (SigLIP + projector + Gemma-2B) and a Gemma-300M-style action expert.

    images --> SigLIP So400m/14 --> multi_modal_projector ------------------.   (unscaled)
    instruction "<bos> ... \\n" --> embed_tokens * sqrt(D_vlm) ------------+--> prefix (B, Lp, D_vlm)
    prefix pass (once per chunk): 18 Gemma-2B layers, our attention,      |    one bidirectional block
        keep (K, V) per layer -------------------------------------------+--> cache
        final norm -> masked mean pool --.
    state (padded to 32) --> state_proj (W_s) --+--> router context c = [pool || W_s s]  (D_vlm + D_exp)
                                         |
    x_t, t --> action_in_proj, sin/cos(t) --> action_time_mlp --> H action tokens
    suffix = [W_s s ; action tokens]  (B, 1 + H, D_exp), block starts [1, 1, 0, ..., 0]
    suffix pass (each Euler step): 18 expert layers, layer l attends to [cache[l] ; its own k, v]
        FFN: lora_moe.LoRAMoEFFN (GeGLU) with the one routing decision of this forward pass
    ---> expert.norm ---> action_out_proj (action tokens only) ---> velocity v (B, H, 32)

Conventions (pi0's as lerobot 0.3.2 runs it, which its published weights were trained with):
- Attention mask, big_vision's cumsum rule (layers.attention_mask): the cumsum of the block starts is 0
  on the prefix, 1 on the state, 2 on every action token. So the prefix is bidirectional and never sees the
  suffix, the state token sees the prefix and itself, and actions see everything and each other
  (bidirectional, unlike SmolVLA's causal actions). The prefix cache is therefore exact.
- Joint attention in EVERY layer: the expert's queries attend to [prefix K/V of that VLM layer ; suffix
  K/V]; both stacks share heads and head_dim (8 x 256, one KV head), scale 1/sqrt(256), fp32 softmax.
- Positions p = cumsum(pad) - 1 over [prefix ; suffix]; RoPE base 10000 on queries and keys.
- Gemma blocks: RMSNorm x * rsqrt(mean(x^2) + 1e-6) * (1 + w), GeGLU FFN down(gelu_tanh(gate x) * up x).
- Images are NOT rescaled after the projector: transformers' get_image_features divides by sqrt(D_vlm)
  and lerobot multiplies back; GemmaModel.forward would multiply every input by sqrt(D_vlm). So we
  drive the vision tower, projector, embed_tokens, layers[i] and norm ourselves.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from transformers import GemmaConfig, PaliGemmaConfig
from transformers.models.gemma.modeling_gemma import GemmaModel, GemmaRMSNorm
from transformers.models.paligemma.modeling_paligemma import PaliGemmaMultiModalProjector
from transformers.models.siglip.modeling_siglip import SiglipVisionModel

from backbone import Prefix
from layers import ExpertLayer, attention_mask, prefix_pass, time_embedding

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"  # the tokenizer pi0 was trained with (<bos> prepended)
GELU_TANH = "gelu_pytorch_tanh"


def gemma(**kw) -> dict:
    """A Gemma config dict with the activation set explicitly (transformers' default moved over time)."""
    return dict(
        model_type="gemma", rms_norm_eps=1e-6, hidden_act=GELU_TANH, hidden_activation=GELU_TANH, **kw
    )


def vlm_config(text: dict, vision: dict, expert: dict) -> dict:
    """{"paligemma": PaliGemmaConfig dict, "expert": GemmaConfig dict}: what VLAConfig.vlm_config holds."""
    pg = PaliGemmaConfig(
        text_config=text,
        vision_config=vision,
        projection_dim=text["hidden_size"],
        hidden_size=text["hidden_size"],
        vocab_size=text["vocab_size"],
    )
    return {"paligemma": pg.to_dict(), "expert": GemmaConfig(**expert).to_dict()}


def published_vlm_config() -> dict:
    """The sizes lerobot 0.3.x hard-codes for pi0 (they are not in its config.json)."""
    return vlm_config(
        text=gemma(
            hidden_size=2048,
            intermediate_size=16384,
            num_hidden_layers=18,
            num_attention_heads=8,
            num_key_value_heads=1,
            head_dim=256,
            vocab_size=257152,
        ),  # Gemma-2B
        vision=dict(
            model_type="siglip_vision_model",
            hidden_size=1152,
            intermediate_size=4304,
            num_hidden_layers=27,
            num_attention_heads=16,
            image_size=224,
            patch_size=14,
            vision_use_head=False,
        ),  # So400m/14
        expert=gemma(
            hidden_size=1024,
            intermediate_size=4096,
            num_hidden_layers=18,
            num_attention_heads=8,
            num_key_value_heads=1,
            head_dim=256,
            vocab_size=257152,
        ),
    )  # Gemma-300M


def tiny_vlm_config(vocab_size: int, image_size: int = 64, patch_size: int = 16) -> dict:
    """pi0 at CPU size, the same structure: 2 layers, 4 query heads / 1 KV head of 16, (image_size /
    patch_size)^2 patches per image: 16 at 64 px, smolvla-tiny's input (docs/pi0.md, "pi0-tiny")."""
    return vlm_config(
        text=gemma(
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=1,
            head_dim=16,
            vocab_size=vocab_size,
        ),
        vision=dict(
            model_type="siglip_vision_model",
            hidden_size=32,
            intermediate_size=64,
            num_hidden_layers=2,
            num_attention_heads=2,
            image_size=image_size,
            patch_size=patch_size,
            vision_use_head=False,
        ),
        expert=gemma(
            hidden_size=48,
            intermediate_size=96,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=1,
            head_dim=16,
            vocab_size=vocab_size,
        ),
    )


def byte_tokenizer_with_bos():
    """pi0-tiny's offline tokenizer: 256 byte tokens after <pad> 0, <eos> 1, <bos> 2, and <bos> prepended
    as PaliGemma's tokenizer does."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {"<pad>": 0, "<eos>": 1, "<bos>": 2}
    vocab.update({ch: 3 + i for i, ch in enumerate(sorted(pre_tokenizers.ByteLevel.alphabet()))})
    tok = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>"
    )


def gelu_tanh(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")  # GeGLU's gate activation (Gemma's gelu_pytorch_tanh)


gelu_tanh.gelu_approximate = "tanh"  # fast/fused_lora.py takes aten's closed-form backward for it


class Pi0Backbone(nn.Module):
    tiny_vlm_config = staticmethod(tiny_vlm_config)
    published_vlm_config = staticmethod(published_vlm_config)
    tiny_tokenizer = staticmethod(byte_tokenizer_with_bos)

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        pg = PaliGemmaConfig(**cfg.vlm_config["paligemma"])
        ex = GemmaConfig(**cfg.vlm_config["expert"]).to_dict()
        text = pg.text_config.to_dict()
        shared = ("num_hidden_layers", "num_attention_heads", "num_key_value_heads", "head_dim")
        if any(text[k] != ex[k] for k in shared):
            raise ValueError(
                f"pi0's expert must match the VLM in {shared} (joint attention concatenates their "
                f"queries, keys and values); got {[text[k] for k in shared]} vs {[ex[k] for k in shared]}"
            )
        if cfg.num_vlm_layers != text["num_hidden_layers"]:
            raise ValueError(
                f"num_vlm_layers={cfg.num_vlm_layers}, but pi0 runs all {text['num_hidden_layers']} "
                f"layers of its vlm_config (joint attention pairs each with an expert layer)"
            )
        if pg.vision_config.image_size != cfg.image_size:
            raise ValueError(
                f"image_size={cfg.image_size} but the vision tower expects {pg.vision_config.image_size}"
            )
        self.head_dim = text["head_dim"]
        self.vlm = nn.Module()  # the three PaliGemma parts pi0 uses (its lm_head is tied to embed_tokens)
        self.vlm.vision_tower = SiglipVisionModel(pg.vision_config)
        self.vlm.multi_modal_projector = PaliGemmaMultiModalProjector(pg)
        self.vlm.language_model = GemmaModel(
            pg.text_config
        )  # embed_tokens, layers, norm; its forward is unused
        vlm_width, expert_width = text["hidden_size"], ex["hidden_size"]
        ffn = dict(
            intermediate=ex["intermediate_size"],
            num_experts=cfg.num_experts,
            rank=cfg.lora_rank,
            alpha=cfg.lora_alpha,
            targets=cfg.lora_targets,
            activation=gelu_tanh,
        )
        self.expert = nn.Module()  # names as lerobot's gemma_expert.model
        self.expert.layers = nn.ModuleList(  # joint in every layer (prefix_kv_width only matters for cross)
            ExpertLayer(
                expert_width,
                ex["num_attention_heads"],
                ex["num_key_value_heads"],
                self.head_dim,
                "joint",
                0,
                ffn,
                GemmaRMSNorm,
                ex["rms_norm_eps"],
                cfg.rope_base,
            )
            for _ in range(ex["num_hidden_layers"])
        )
        self.expert.norm = GemmaRMSNorm(expert_width, eps=ex["rms_norm_eps"])
        self.state_proj = nn.Linear(
            cfg.max_state_dim, expert_width
        )  # W_s: the first suffix token, and the router's
        self.action_in_proj = nn.Linear(cfg.max_action_dim, expert_width)
        self.action_time_mlp_in = nn.Linear(2 * expert_width, expert_width)
        self.action_time_mlp_out = nn.Linear(expert_width, expert_width)
        self.action_out_proj = nn.Linear(expert_width, cfg.max_action_dim)
        self.vlm_width, self.expert_width = vlm_width, expert_width
        self.context_dim = vlm_width + expert_width  # router input [MeanPool(final prefix) || W_s s]
        self.action_context_dim = expert_width

    # ---- prefix: images, language -> per-layer K/V ----------------------------------------------
    def embed_prefix(self, images, lang_tokens, lang_mask, state) -> Prefix:
        """images: list of (B, 3, S, S) in [-1, 1]; lang (B, Lt); state (B, 32) -> Prefix (state not in
        it)."""
        embs, pads = [], []
        for img in images:
            feats = self.vlm.vision_tower(
                pixel_values=img.to(self.vlm.multi_modal_projector.linear.weight.dtype)
            )
            embs.append(
                self.vlm.multi_modal_projector(feats.last_hidden_state)
            )  # (B, n_img, D_vlm), unscaled
            pads.append(torch.ones(embs[-1].shape[:2], dtype=torch.bool, device=img.device))
        lang = self.vlm.language_model.embed_tokens(lang_tokens)  # (B, Lt, D_vlm)
        embs.append(lang * math.sqrt(lang.shape[-1]))
        pads.append(lang_mask.bool())
        tokens = torch.cat([e.to(lang.dtype) for e in embs], dim=1)  # (B, Lp, D_vlm)
        pad = torch.cat(pads, dim=1)  # (B, Lp)
        # one bidirectional block (no block starts); W_s s rides along for the router context
        return Prefix(tokens, pad, torch.zeros_like(pad), self.state_proj(state))

    def prefix_forward(self, prefix: Prefix):
        """The Gemma-2B layers over the prefix -> per-layer (K, V) cache, pad (B, Lp), router context."""
        lm = self.vlm.language_model
        return prefix_pass(
            lm.layers, lm.norm, prefix, self.cfg.rope_base, self.head_dim
        )  # (B, D_vlm + D_exp)

    # ---- suffix: state + noised chunk + time -> velocity -----------------------------------------
    def embed_suffix(self, x_t, t, state):
        """x_t (B, H, 32), t (B,), state (B, 32) -> suffix tokens (B, 1 + H, D_exp): [W_s s ; actions]."""
        actions = self.action_in_proj(x_t)  # (B, H, D_exp)
        time_emb = time_embedding(t, self.expert_width, self.cfg.min_period, self.cfg.max_period).to(
            actions.dtype
        )
        action_time = torch.cat([actions, time_emb[:, None].expand_as(actions)], dim=-1)  # (B, H, 2 D_exp)
        actions = self.action_time_mlp_out(F.silu(self.action_time_mlp_in(action_time)))  # (B, H, D_exp)
        return torch.cat([self.state_proj(state)[:, None].to(actions.dtype), actions], dim=1)

    def action_context(self, suffix):
        """The router's view of a_t and t (router_sees_action): mean of the action tokens, (B, D_exp)."""
        return suffix[:, 1:].mean(dim=1)  # token 0 is the state

    @staticmethod
    def suffix_layout(prefix_pad, length: int):
        """The suffix's attention mask (B, Ls, Lp + Ls) over [prefix ; suffix] and its positions (B, Ls)."""
        batch = prefix_pad.shape[0]
        block_starts = torch.zeros(batch, length, dtype=torch.bool, device=prefix_pad.device)
        block_starts[:, :2] = True  # state 1, first action 1, other actions 0 -> cumsum 1, 2, 2, ...
        own = attention_mask(torch.ones_like(block_starts), block_starts)  # (B, Ls, Ls)
        mask = torch.cat([prefix_pad[:, None, :].expand(batch, length, -1), own], dim=2)  # (B, Ls, Lp + Ls)
        positions = prefix_pad.sum(dim=1, keepdim=True) + torch.arange(
            length, device=prefix_pad.device
        )  # (B, Ls)
        return mask, positions

    def suffix_forward(self, suffix, cache, prefix_pad, routing=None):
        """Suffix tokens (B, 1 + H, D_exp) against the prefix cache -> velocity (B, H, max_action_dim).

        routing: router.Routing, used by every layer's FFN; None for dense.
        """
        mask, positions = self.suffix_layout(prefix_pad, suffix.shape[1])
        x = suffix
        for layer, prefix_kv in zip(self.expert.layers, cache):
            x = layer(x, prefix_kv, positions, mask, routing)  # joint attention over [prefix ; suffix]
        return self.action_out_proj(
            self.expert.norm(x[:, 1:])
        )  # (B, H, max_action_dim): drop the state token


# lerobot pi0 checkpoint keys -> ours (first matching prefix wins), after dropping a leading "model."
# (lerobot 0.3.x) and "_orig_mod." (torch.compile). Both transformers layouts of PaliGemma appear:
# < 4.52 (lerobot/pi0: paligemma.language_model.model.*) and >= 4.52 (paligemma.model.language_model.*).
LEROBOT_KEY_MAP = (
    ("paligemma_with_expert.paligemma.model.vision_tower.", "backbone.vlm.vision_tower."),
    ("paligemma_with_expert.paligemma.vision_tower.", "backbone.vlm.vision_tower."),
    ("paligemma_with_expert.paligemma.model.multi_modal_projector.", "backbone.vlm.multi_modal_projector."),
    ("paligemma_with_expert.paligemma.multi_modal_projector.", "backbone.vlm.multi_modal_projector."),
    ("paligemma_with_expert.paligemma.model.language_model.", "backbone.vlm.language_model."),
    ("paligemma_with_expert.paligemma.language_model.model.", "backbone.vlm.language_model."),
    # PaliGemma ties lm_head to embed_tokens and the checkpoint stores only lm_head
    ("paligemma_with_expert.paligemma.lm_head.", "backbone.vlm.language_model.embed_tokens."),
    ("paligemma_with_expert.paligemma.language_model.lm_head.", "backbone.vlm.language_model.embed_tokens."),
    ("paligemma_with_expert.gemma_expert.model.", "backbone.expert."),
    ("state_proj.", "backbone.state_proj."),
    ("action_in_proj.", "backbone.action_in_proj."),
    ("action_out_proj.", "backbone.action_out_proj."),
    ("action_time_mlp_in.", "backbone.action_time_mlp_in."),
    ("action_time_mlp_out.", "backbone.action_time_mlp_out."),
)
# Stored but unused (the expert's LM head), or handled apart (normalisation stats).
LEROBOT_IGNORED = ("paligemma_with_expert.gemma_expert.lm_head.", "normalize_", "unnormalize_")
PI05_MARKERS = ("time_mlp_in.", "time_mlp_out.", ".dense.")  # pi0.5: adaRMS time conditioning, no state_proj


def map_lerobot_key(key: str) -> str | None:
    """A lerobot pi0 key -> our parameter name; None for an ignored key; an error for pi0.5 or unknown
    keys."""
    key = key.replace("._orig_mod.", ".").removeprefix("_orig_mod.").removeprefix("model.")
    if key.startswith(LEROBOT_IGNORED):
        return None
    for theirs, ours in LEROBOT_KEY_MAP:
        if key.startswith(theirs):
            return ours + key[len(theirs) :]
    if any(m in key for m in PI05_MARKERS):
        raise NotImplementedError(
            f"checkpoint key {key!r} is pi0.5's (adaRMSNorm time conditioning): only pi0 "
            f"checkpoints (lerobot/pi0, lerobot/pi0_base) are supported"
        )
    raise KeyError(f"checkpoint key {key!r} is not in pi0.LEROBOT_KEY_MAP: is this a pi0 checkpoint?")


def parameter_groups(backbone: Pi0Backbone) -> dict:
    """Parameter counts in the groups the README quotes (LoRA/router parameters are counted apart)."""
    groups = {
        "siglip+projector": ("vlm.vision_tower.", "vlm.multi_modal_projector."),
        "gemma": ("vlm.language_model.",),
        "expert+projections": ("expert.", "state_proj.", "action_"),
    }
    out = {g: 0 for g in groups} | {"lora": 0}
    for name, p in backbone.named_parameters():
        group = "lora" if ".lora_" in name else next(g for g, pre in groups.items() if name.startswith(pre))
        out[group] += p.numel()
    return out


def published_on_meta(**overrides) -> Pi0Backbone:
    """pi0 at the published sizes on the meta device: shapes and counts without allocating 13 GB."""
    from backbone import PRESETS, VLAConfig

    with torch.device("meta"):
        return Pi0Backbone(
            VLAConfig(
                **{**PRESETS["pi0"], "backbone": "pi0", "vlm_config": published_vlm_config(), **overrides}
            )
        )


if (
    __name__ == "__main__"
):  # python pi0.py: the published sizes' parameter counts (CPU time: python -m bench.pi0_chunk)
    print({k: f"{v:,}" for k, v in parameter_groups(published_on_meta()).items()})
