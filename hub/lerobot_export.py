"""Export a dense policy of ours as a lerobot 0.3.2 SmolVLA or pi0 checkpoint, which lerobot's own
`from_pretrained` (and so `lerobot-eval`) loads: the inverse of checkpoint.py's lerobot loaders.

    python -m checkpoint export --to lerobot RUN_OR_CKPT OUT [--expert=E]
    python -m hub.lerobot_export RUN_OR_CKPT OUT [--expert=E]     # the same

RUN_OR_CKPT: a train.py run folder (its newest complete ckpt), a checkpoint folder or hub id of ours, or a
lerobot one. OUT gets what lerobot 0.3.2's save_pretrained writes: config.json (lerobot's fields: ours where
they exist, lerobot's defaults for its training options) and model.safetensors (lerobot's key names, the
normalisation stats as its normalize_inputs / normalize_targets / unnormalize_outputs buffers), plus a vlm/
folder when the VLM is not a hub model (SmolVLA's vlm_model_name names it: lerobot builds the VLM from its
config and tokenizer, then loads our weights over it). The keys are the loaders' own maps run backwards
(smolvla.LEROBOT_KEY_MAP, pi0.LEROBOT_KEY_MAP), each checked by mapping it forwards again.

lerobot has no mixture of experts, so a MoE policy is refused unless one expert is forced (--expert=E):
then every targeted projection becomes W + (alpha / r) B_E A_E, the dense network that computes what the MoE
policy computes with expert E forced (router.apply_override: weight 1 on E), checked on a probe batch before
anything is written. The LM heads neither model uses for actions are not ours: SmolVLA's VLM head is written
as zeros (lerobot 0.3.2's SmolVLA loader requires every key), pi0's expert head is left out (its loader is
not strict; at the published size it would be 1 GB of nothing).
lerobot-eval replans every n_action_steps actions: the export sets it to chunk_size, as lerobot's default;
pass --policy.n_action_steps=10 to lerobot-eval to match eval_libero.py's protocol.
"""

import json
import shutil
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

import pi0
import smolvla
from backbone import VLAConfig, is_tiny
from fileio import newest_complete, swap_in

# lerobot 0.3.2's config fields that ours do not hold (training options and switches), at its defaults
LEROBOT_COMMON = {
    "n_obs_steps": 1,
    "normalization_mapping": {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"},
    "device": "cpu",
    "use_amp": False,
    "push_to_hub": True,
    "repo_id": None,
    "private": None,
    "tags": None,
    "license": None,
    "empty_cameras": 0,
    "adapt_to_pi_aloha": False,
    "use_delta_joint_actions_aloha": False,
    "use_cache": True,
    "freeze_vision_encoder": True,
    "train_state_proj": True,
    "optimizer_betas": [0.9, 0.95],
    "optimizer_eps": 1e-08,
    "optimizer_weight_decay": 1e-10,
    "scheduler_warmup_steps": 1000,
    "scheduler_decay_steps": 30000,
    "scheduler_decay_lr": 2.5e-06,
}
SMOLVLA_ONLY = {
    "train_expert_only": True,
    "optimizer_lr": 0.0001,
    "optimizer_grad_clip_norm": 10,
    "load_vlm_weights": False,
    "add_image_special_tokens": False,
    "attention_mode": "cross_attn",
    "prefix_length": -1,
    "pad_language_to": "longest",
    "num_expert_layers": -1,
}
PI0_ONLY = {"attention_implementation": "eager", "train_expert_only": False, "optimizer_lr": 2.5e-05}
STATS_KEYS = {
    "normalize_inputs.buffer_observation_state": "state",
    "normalize_targets.buffer_action": "action",
    "unnormalize_outputs.buffer_action": "action",
}
# ours -> lerobot for the prefixes whose lerobot side is not unique in the load maps: pi0's PaliGemma as
# lerobot 0.3.2 writes it (transformers >= 4.52 layout, tests/fixtures/pi0_lerobot), its tied head as lm_head
PI0_EXPORT = {
    "backbone.vlm.vision_tower.": "paligemma_with_expert.paligemma.model.vision_tower.",
    "backbone.vlm.multi_modal_projector.": "paligemma_with_expert.paligemma.model.multi_modal_projector.",
    "backbone.vlm.language_model.embed_tokens.": "paligemma_with_expert.paligemma.lm_head.",
    "backbone.vlm.language_model.": "paligemma_with_expert.paligemma.model.language_model.",
}
SMOLVLA_LM_HEAD = "model.vlm_with_expert.vlm.lm_head.weight"  # written as zeros (see export)
VLM_FILES = ("*.json", "*.txt", "*.model", "*.jinja")  # config, tokenizer and processor: no weights


def lerobot_key(ours: str, family: str) -> str:
    """Our parameter name -> lerobot's, from the load map's table; mapped forwards again as the check."""
    if family == "pi0":
        table = list(PI0_EXPORT.items()) + [(o, t) for t, o in pi0.LEROBOT_KEY_MAP]
        forward, lead = pi0.map_lerobot_key, "model."
    else:
        table, forward, lead = [(o, t) for t, o in smolvla.LEROBOT_KEY_MAP], smolvla.map_lerobot_key, ""
    for ours_prefix, theirs in table:
        if ours.startswith(ours_prefix):
            key = lead + theirs + ours[len(ours_prefix) :]
            if forward(key) == ours:
                return key
    raise KeyError(f"{ours} has no lerobot {family} key (it is not in {family}.LEROBOT_KEY_MAP)")


def merge_expert(policy, expert: int):
    """The dense policy equal to `policy` with expert E forced: W <- W + (alpha / r) B_E A_E on each
    target."""
    from policy import VLAPolicy

    cfg = policy.config
    dense_cfg = VLAConfig(**{**vars(cfg), "num_experts": 0})
    dense = VLAPolicy(dense_cfg, policy.tokenizer)
    theirs = policy.state_dict()
    with torch.no_grad():
        for name, t in dense.state_dict().items():
            t.copy_(theirs[name])
        for (name, ffn), (_, target) in zip(_ffns(policy), _ffns(dense)):
            for proj in ffn.targets:
                A = getattr(ffn, f"lora_A_{proj}")[expert]  # (r, in)
                B = getattr(ffn, f"lora_B_{proj}")[expert]  # (out, r)
                getattr(target, f"{proj}_proj").weight += ffn.scale * (B @ A)  # (out, in)
    return dense.eval()


def _ffns(policy):
    from lora_moe import LoRAMoEFFN

    return [(n, m) for n, m in policy.named_modules() if isinstance(m, LoRAMoEFFN)]


def probe_batch(cfg, seed: int = 0) -> dict:
    """Two samples of random inputs in the policy's layout (the merge check; tests use it too)."""
    g = torch.Generator().manual_seed(seed)
    batch = {k: torch.rand(2, 3, cfg.image_size, cfg.image_size, generator=g) for k in cfg.image_keys}
    batch["observation.state"] = torch.randn(2, cfg.state_dim, generator=g)
    batch["task"] = ["pick up the black bowl and place it on the plate", "open the drawer"]
    return batch


def check_merge(moe, dense, expert: int, atol: float = 1e-5):
    """The merged policy's actions must equal the MoE policy's with `expert` forced (fp32 rounding only)."""
    batch = probe_batch(moe.config)
    noise = torch.randn(
        2, moe.config.chunk_size, moe.config.max_action_dim, generator=torch.Generator().manual_seed(1)
    )
    forced, _ = moe.sample_actions(batch, noise=noise, force_expert=expert)
    merged, _ = dense.sample_actions(batch, noise=noise)
    err = (forced - merged).abs().max().item()
    if not err <= atol:
        raise RuntimeError(
            f"merging expert {expert} changed the actions by {err:.2e} (> {atol}): not exported"
        )
    return err


def lerobot_config(cfg, vlm_model_name: str | None) -> dict:
    """lerobot 0.3.2's config.json for our config (its field names; the image shapes are our input size)."""
    family = cfg.backbone.split("-")[0]
    size = cfg.image_size
    feats = {k: {"type": "VISUAL", "shape": [3, size, size]} for k in cfg.image_keys}
    feats["observation.state"] = {"type": "STATE", "shape": [cfg.state_dim]}
    out = {
        "type": family,
        **LEROBOT_COMMON,
        "input_features": feats,
        "output_features": {"action": {"type": "ACTION", "shape": [cfg.action_dim]}},
        "chunk_size": cfg.chunk_size,
        "n_action_steps": cfg.chunk_size,
        "max_state_dim": cfg.max_state_dim,
        "max_action_dim": cfg.max_action_dim,
        "resize_imgs_with_padding": [size, size],
        "tokenizer_max_length": cfg.tokenizer_max_length,
        "num_steps": cfg.num_steps,
    }
    if family == "pi0":
        return out | PI0_ONLY | {"proj_width": cfg.vlm_config["expert"]["hidden_size"]}
    return (
        out
        | SMOLVLA_ONLY
        | {
            "vlm_model_name": vlm_model_name,
            "num_vlm_layers": cfg.num_vlm_layers,
            "self_attn_every_n_layers": cfg.self_attn_every_n_layers,
            "expert_width_multiplier": cfg.expert_width_multiplier,
            "min_period": cfg.min_period,
            "max_period": cfg.max_period,
        }
    )


def check_exportable(cfg, source: str, expert):
    """What lerobot cannot express is refused here, naming the option."""
    if cfg.num_experts and expert is None:
        raise SystemExit(
            f"{source} is a MoE policy ({cfg.num_experts} experts) and lerobot has no mixture of "
            f"experts: pass --expert=E (0..{cfg.num_experts - 1}) to export expert E merged into the "
            f"base FFN (W + alpha/r B_E A_E), or export a dense policy (--num-experts=0)"
        )
    if expert is not None and not (cfg.num_experts and 0 <= expert < cfg.num_experts):
        raise SystemExit(
            f"--expert={expert}: {source} has {cfg.num_experts} experts"
            + (f" (ids 0..{cfg.num_experts - 1})" if cfg.num_experts else "; a dense policy needs none")
        )
    bad = {
        k: v
        for k, v in (
            ("delta_action_dims", cfg.delta_action_dims),
            ("rope_base", cfg.rope_base),
            ("router_sees_action", cfg.router_sees_action and expert is None),
        )
        if v != getattr(VLAConfig, k)
    }
    if bad:
        raise SystemExit(
            f"{source}: {bad} have no lerobot 0.3.2 equivalent "
            f"(it uses {dict((k, getattr(VLAConfig, k)) for k in bad)})"
        )


def write_vlm_folder(policy, folder: Path):
    """SmolVLA's vlm_model_name for a VLM that is not on the hub: its config, the tokenizer, a processor."""
    from transformers import SmolVLMConfig

    cfg = policy.config
    source = Path(str(cfg.vlm_model_name or ""))
    folder.mkdir(parents=True)
    if cfg.vlm_model_name and source.is_dir():  # the folder it was loaded from: copied as it is
        for pattern in VLM_FILES:
            for f in source.glob(pattern):
                shutil.copy2(f, folder / f.name)
        return
    SmolVLMConfig(**cfg.vlm_config).save_pretrained(folder)  # a tiny preset: the config inline in ours
    policy.tokenizer.save_pretrained(folder)
    vision = cfg.vlm_config["vision_config"]
    size = vision["image_size"]
    edge = {
        "longest_edge": size
    }  # SmolVLA never runs the image processor, AutoProcessor needs one (4.51's fields)
    (folder / "preprocessor_config.json").write_text(
        json.dumps(
            {
                "do_convert_rgb": True,
                "do_image_splitting": False,
                "do_normalize": True,
                "do_pad": True,
                "do_rescale": True,
                "do_resize": True,
                "image_mean": [0.5] * 3,
                "image_processor_type": "SmolVLMImageProcessor",
                "image_std": [0.5] * 3,
                "max_image_size": edge,
                "resample": 1,
                "rescale_factor": 1 / 255,
                "size": edge,
                "video_sampling": {"fps": 1, "max_frames": 4, "video_size": edge},
            },
            indent=2,
        )
    )
    tokens_per_image = (size // vision["patch_size"]) ** 2 // cfg.vlm_config.get("scale_factor", 2) ** 2
    (folder / "processor_config.json").write_text(
        json.dumps({"image_seq_len": tokens_per_image, "processor_class": "SmolVLMProcessor"}, indent=2)
    )
    for name in (
        "preprocessor_config.json",
        "tokenizer_config.json",
    ):  # AutoProcessor reads the class from them
        extra = json.loads((folder / name).read_text())
        (folder / name).write_text(json.dumps(extra | {"processor_class": "SmolVLMProcessor"}, indent=2))
    tok_cfg = json.loads((folder / "tokenizer_config.json").read_text())
    # SmolVLA reads these ids at construction (only add_image_special_tokens uses them, off here): name tokens
    # the vocabulary has, so the ids exist and nothing is added to it
    pad = policy.tokenizer.pad_token
    tok_cfg.setdefault("extra_special_tokens", {}).update(
        {
            k: tok_cfg.get("extra_special_tokens", {}).get(k, pad)
            for k in ("fake_image_token", "global_image_token", "image_token", "end_of_utterance_token")
        }
    )
    (folder / "tokenizer_config.json").write_text(json.dumps(tok_cfg, indent=2))


def export(policy, out_dir, expert: int | None = None, source: str = "the policy") -> Path:
    """Write `policy` (ours) as a lerobot 0.3.2 checkpoint folder `out_dir` (atomic swap); returns it."""
    cfg = policy.config
    check_exportable(cfg, source, expert)
    policy = policy.float().cpu().eval()
    if expert is not None:
        dense = merge_expert(policy, expert)
        err = check_merge(policy, dense, expert)
        print(f"expert {expert} merged into the base FFN: actions equal the forced MoE policy's to {err:.1e}")
        policy = dense
    family = cfg.backbone.split("-")[0]
    own = policy.state_dict()
    stats = {f"{name}_{s}": own[f"{name}_{s}"] for name in ("state", "action") for s in ("mean", "std")}
    tensors = {lerobot_key(k, family): v for k, v in own.items() if not k.startswith(("state_", "action_"))}
    if (
        family == "smolvla"
    ):  # lerobot 0.3.2's SmolVLA loader demands every key but the stats; it never uses this one
        embed = own["backbone.vlm.text_model.embed_tokens.weight"]
        tensors[SMOLVLA_LM_HEAD] = torch.zeros_like(embed)  # (vocab, D_vlm)
    for prefix, name in STATS_KEYS.items():
        tensors[f"{prefix}.mean"], tensors[f"{prefix}.std"] = stats[f"{name}_mean"], stats[f"{name}_std"]
    on_hub = (
        family == "smolvla"
        and not is_tiny(cfg.backbone)
        and cfg.vlm_model_name
        and not Path(cfg.vlm_model_name).exists()
    )
    out_dir = Path(out_dir)
    if (
        out_dir.exists() and _lerobot_type(out_dir) is None
    ):  # replacing an earlier export is fine, nothing else
        raise SystemExit(f"{out_dir} exists and is not a lerobot checkpoint: choose a new OUT folder")

    def write(tmp: Path):
        vlm = cfg.vlm_model_name if on_hub else None
        if family == "smolvla" and not on_hub:  # lerobot needs the VLM's config + tokenizer by name
            write_vlm_folder(policy, tmp / "vlm")
            vlm = str((out_dir / "vlm").resolve())
        save_file({k: v.detach().clone().contiguous() for k, v in tensors.items()}, tmp / "model.safetensors")
        (tmp / "config.json").write_text(json.dumps(lerobot_config(cfg, vlm), indent=4))

    swap_in(out_dir, write)
    note = (
        ""
        if on_hub or family == "pi0"
        else f"; its vlm_model_name is {out_dir.resolve() / 'vlm'} (edit it if moved)"
    )
    print(f"wrote a lerobot 0.3.2 {family} checkpoint: {out_dir} ({len(tensors)} tensors){note}")
    return out_dir


def _lerobot_type(folder: Path):
    try:
        return json.loads((folder / "config.json").read_text()).get("type") in ("smolvla", "pi0") or None
    except (OSError, ValueError):
        return None


def load_source(source: str):
    """A run folder (its newest complete checkpoint), a checkpoint folder or a hub id -> our policy."""
    from policy import VLAPolicy

    path = Path(source)
    if (path / "ckpt").exists() or (path / "ckpt.incoming").exists() or (path / "ckpt.old").exists():
        ckpt = newest_complete(path / "ckpt")
        if ckpt is None:
            raise SystemExit(f"{source} is a run folder without a complete checkpoint: train it first")
        path = ckpt
    try:
        return VLAPolicy.from_pretrained(str(path)), str(path)
    except (FileNotFoundError, RuntimeError, ValueError, KeyError) as e:
        raise SystemExit(f"cannot load {source}: {e}") from e


def main(argv):
    """export --to lerobot RUN_OR_CKPT OUT [--expert=E] (the first two words optional)."""
    args = list(argv)
    if args[:1] == ["export"]:
        args = args[1:]
    flags = {a.split("=", 1)[0]: a.split("=", 1)[1] if "=" in a else None for a in args if a.startswith("--")}
    if "--to" in flags and flags["--to"] is None:  # "--to lerobot"
        i = args.index("--to")
        flags["--to"] = args[i + 1] if i + 1 < len(args) else None
        del args[i + 1]
    positional = [a for a in args if not a.startswith("--")]
    unknown = set(flags) - {"--to", "--expert"}
    if len(positional) != 2 or unknown or flags.get("--to", "lerobot") != "lerobot":
        raise SystemExit(
            "usage: python -m checkpoint export --to lerobot RUN_OR_CKPT OUT [--expert=E]"
            + (f" (unknown {sorted(unknown)})" if unknown else "")
            + (f" (--to={flags['--to']}: only lerobot)" if flags.get("--to", "lerobot") != "lerobot" else "")
        )
    expert = flags.get("--expert")
    try:
        expert = None if expert is None else int(expert)
    except ValueError:
        raise SystemExit(f"--expert={expert}: an expert id, e.g. --expert=3") from None
    src, out = positional
    policy, path = load_source(src)
    export(policy, out, expert, source=path)


if __name__ == "__main__":
    main(sys.argv[1:])
