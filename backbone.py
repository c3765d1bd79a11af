"""The backbone interface, the network configuration (VLAConfig) and the presets.

Every backbone (smolvla.py; pi0 beside it) is an nn.Module with this interface, which policy.py uses
and nothing else:

    prefix = embed_prefix(images, lang_tokens, lang_mask, state)   # Prefix(tokens, pad, block_starts,
                                                                   #   state_token)
    cache, pad, router_context = prefix_forward(prefix)            # per-layer (K, V), (B, Lp),
                                                                   #   (B, context_dim)
    suffix = embed_suffix(x_t, t, state)                           # (B, Ls, D_exp) expert tokens
    action_context(suffix)                                         # (B, action_context_dim): mean of the
                                                                   #   suffix's action tokens
                                                                   #   (router_sees_action)
    velocity = suffix_forward(suffix, cache, pad, routing)         # (B, H, max_action_dim); routing:
                                                                   #   router.Routing
    context_dim, action_context_dim                                # the router's input widths

The prefix (images, language, state) is run once per action chunk and cached; each Euler step runs
only the suffix (the noised actions and time) against that cache. The backbone builds the router's
context (paper eq. 2, c = [MaskedMeanPool(VLM(I, l, s)) || W_s s]), so the policy never needs to know
where its state token sits. The layer pieces both backbones share are in layers.py.
"""

import importlib
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch


class Prefix(NamedTuple):
    tokens: torch.Tensor  # (B, Lp, D_vlm): image, language (and for SmolVLA state) embeddings
    pad: torch.Tensor  # (B, Lp) bool: real tokens
    block_starts: torch.Tensor  # (B, Lp) bool: the cumsum mask rule's flags (layers.attention_mask)
    state_token: torch.Tensor  # (B, D): W_s s, the router context's second half


@dataclass
class VLAConfig:
    """Everything that defines a policy's network and I/O; saved as config.json with every checkpoint."""

    backbone: str = "smolvla"  # preset name this config started from (PRESETS)
    vlm_model_name: str | None = (
        "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"  # hub id or folder: config + tokenizer
    )
    vlm_config: dict | None = None  # SmolVLMConfig.to_dict(); filled from vlm_model_name when None
    num_vlm_layers: int = 16  # SmolVLA keeps only the first 16 of SmolVLM2's 32 text layers
    expert_width_multiplier: float = 0.75  # expert hidden = 0.75 * 960 = 720
    self_attn_every_n_layers: int = 2  # expert layer l is joint self-attention iff l % n == 0, else cross
    image_keys: tuple = (
        "observation.images.image",
        "observation.images.image2",
    )  # camera order in the prefix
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
    router_input: str = (
        "context"  # context: eq. (2)'s [pool(VLM) || W_s s] | state: the normalised state alone (ablation)
    )
    # openpi's LIBERO convention (pi0_libero, `extra_delta_transform`): a'[:N] = a[:N] - s[:N] before
    # normalisation, s added back after sampling (policy.to_delta); the gripper stays absolute.
    delta_action_dims: int = 0  # N action dims learnt relative to the state (openpi LIBERO: 6); 0 = off
    lb_coef: float = 0.01  # lambda_LB, Switch balancing loss weight (paper: 0.01)
    z_coef: float = 0.0  # ST-MoE router z-loss weight (off in the paper)


# The paper's MoE settings: train.py's options and what a trainable-only checkpoint passes to its base.
MOE_OPTIONS = (
    "num_experts",
    "top_k",
    "lora_rank",
    "lora_alpha",
    "lora_targets",
    "router_hidden",
    "router_sees_action",
    "router_input",
    "lb_coef",
    "z_coef",
)

# Presets (nanoGPT's config_args): the published architecture, and the same code at CPU size. A preset's
# backbone family is its name up to the first "-"; a preset with vlm_model_name=None is CPU-sized and
# random-init (a byte tokenizer, the family's tiny_vlm_config called with the preset's `tiny_vlm`).
PRESETS = {
    "smolvla": dict(),
    "smolvla-tiny": dict(vlm_model_name=None, num_vlm_layers=2, image_size=64),  # 4 tokens per camera
    # 16 tokens per 64x64 camera (pixel shuffle x2): finer object positions; the offline pilot
    # (docs/offline.md)
    "smolvla-tiny16": dict(
        vlm_model_name=None, num_vlm_layers=2, image_size=64, tiny_vlm=dict(scale_factor=2)
    ),
    # pi0: sizes from pi0.published_vlm_config (lerobot hard-codes them); vlm_model_name gives the tokenizer
    "pi0": dict(vlm_model_name="google/paligemma-3b-pt-224", num_vlm_layers=18, image_size=224),
    "pi0-tiny": dict(vlm_model_name=None, num_vlm_layers=2, image_size=64),  # 16 tokens per camera
}
BACKBONES = {
    "smolvla": "smolvla.SmolVLABackbone",
    "pi0": "pi0.Pi0Backbone",
}  # family -> module.class, imported on use


def is_tiny(preset: str) -> bool:
    return PRESETS[preset].get("vlm_model_name", VLAConfig.vlm_model_name) is None


def backbone_class(preset: str):
    """The nn.Module class for a preset name (smolvla, smolvla-tiny, ...)."""
    family = preset.split("-")[0]
    if family not in BACKBONES:
        raise ValueError(
            f"unknown backbone {preset!r}: its family {family!r} is not in backbone.BACKBONES "
            f"{sorted(BACKBONES)}"
        )
    module, name = BACKBONES[family].rsplit(".", 1)
    return getattr(importlib.import_module(module), name)


def config_from_dict(d: dict) -> "VLAConfig":
    """A saved config.json -> VLAConfig (tuples restored, unknown keys an error)."""
    names = {f.name for f in fields(VLAConfig)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"config has unknown fields {sorted(unknown)}; known: {sorted(names)}")
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return VLAConfig(**d)
